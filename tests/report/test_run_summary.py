"""The summary printed at the end of `shapecube run`: a command-line text, so no Python advice,
and no numpy warnings on a run whose fits are all flagged."""

import warnings

from shapecube.report.run_summary import quick_summary
from shapecube.testing import synthetic_cube


def test_tiny_run_says_what_m_and_c_need_without_python_advice():
    cube = synthetic_cube(6, seed=1, noise=0.1)
    text = quick_summary(cube)
    assert "edges=" not in text and "shapecube." not in text, text
    assert "needs at least 20 galaxies, this run has 6" in text, text
    assert len(text.splitlines()) == 2 + 1 + cube.sizes["method"]  # header, note, table head, one row per method


def test_all_flagged_fits_give_nan_columns_and_no_warning():
    cube = synthetic_cube(40, seed=2, noise=0.1)
    cube["fit_flags"] = cube["fit_flags"] * 0 + 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        text = quick_summary(cube)
    rows = text.splitlines()[-cube.sizes["method"]:]
    assert all("100.0%" in r and "nan" in r for r in rows), text
