"""Headline numbers with bootstrap errors, and `shapecube compare` (shapecube.analysis, shapecube.report)."""

import json

import numpy as np
import pandas as pd
import pytest

import shapecube as sc
from shapecube.analysis import headline as analysis
from shapecube.analysis.calibration import calibrate
from shapecube.report import markdown as report
from shapecube.testing import synthetic_cube

NOISE = {"lsst": 0.35, "euclid": 0.25, "catcomb": 0.15, "jointpix": 0.12}


def _cube(seed, n=3000, **kw):
    return synthetic_cube(n, seed=seed, noise=kw.pop("noise", NOISE), **kw)


def test_counts_are_frequency_weights():
    """Unit counts change nothing; a count of 2 is the galaxy's weight doubled."""
    ds = _cube(1, n=2000)
    edges = analysis.precision_edges(ds, (2, 2))
    a = calibrate(ds, edges=edges)
    b = calibrate(ds, edges=edges, counts=np.ones(ds.sizes["galaxy"]))
    np.testing.assert_array_equal(a.delta_e.values, b.delta_e.values)
    np.testing.assert_array_equal(a.m.values, b.m.values)
    counts = np.zeros(ds.sizes["galaxy"])
    counts[::2] = 1
    half = calibrate(ds, edges=edges, counts=counts)
    assert int(half.n_galaxies.sum()) == int(a.n_galaxies.sum()) // 2
    counts[::2] = 2  # each kept galaxy twice: the same galaxy count as all of them once
    assert int(calibrate(ds, edges=edges, counts=counts).n_galaxies.sum()) == int(a.n_galaxies.sum())


@pytest.mark.slow  # ~30 s: 34 cubes; a statistical validation of the bootstrap
def test_bootstrap_errors_match_independent_cubes():
    """The bootstrap error of each headline number from one cube matches the scatter of that
    number over independent cubes (same truth distributions and noise, other seeds): the
    root-mean-square ratio over the numbers within 20%, each number within 50% (the scatter of
    32 cubes and 2 x 16 replicates is itself uncertain by ~15%)."""
    edges = analysis.precision_edges(_cube(1000), (2, 2))
    indep = pd.DataFrame([{q: v for q, (_, v) in analysis.headline_values(_cube(100 + i), edges).items()}
                          for i in range(32)]).std(ddof=1)
    boots = [analysis.bootstrap(_cube(200 + j), edges=edges, n_resamples=16, seed=j) for j in range(2)]
    assert boots[0].attrs["n_resamples"] == 16
    berr = np.sqrt(sum(b["error"] ** 2 for b in boots) / len(boots))
    ratio = (berr / indep).dropna()
    assert len(ratio) >= 8  # shrinkage and N_eff rows (the region rows are empty on a 2 x 2 grid)
    assert np.sqrt(np.mean(np.log(ratio) ** 2)) < 0.5
    assert abs(np.exp(np.mean(np.log(ratio))) - 1) < 0.2, ratio
    assert ratio.between(0.5, 1.5).all(), ratio


def test_store_labels():
    a = {"simulation_config": json.dumps(sc.SimConfig().to_dict()), "fit_config": json.dumps(sc.FitConfig().to_dict()),
         "seed": 1}
    b = dict(a, fit_config=json.dumps(sc.FitConfig(nsteps=100).to_dict()))
    assert report.store_labels([a, b], ["x.zarr", "y.zarr"]) == ["fit.nsteps=200", "fit.nsteps=100"]
    assert report.store_labels([a, a], ["x.zarr", "y.zarr"]) == ["x.zarr", "y.zarr"]
    assert report.store_labels([{}, {}], ["x", "y"]) == ["x", "y"]


def test_compare_command(tmp_path):
    """`shapecube compare` on two stores writes its table (values with errors, the number of
    resamplings stated, columns labelled by the setting that differs) and both figures (the
    report's errors: tests/test_cube.py::test_report_command)."""
    from shapecube.cli import main

    stores = []
    for i, nsteps in enumerate((200, 100)):
        cube = _cube(10 + i, n=2400, chunk=600, noise={**NOISE, "lsst": 0.35 + 0.1 * i})
        cube.attrs["fit_config"] = json.dumps(sc.FitConfig(nsteps=nsteps).to_dict())
        path = tmp_path / f"s{i}.zarr"
        cube.shapecube.to_store(path, progress=False)
        stores.append(str(path))
    out = tmp_path / "cmp"
    assert main(["compare", *stores, "--out", str(out), "--bootstrap", "5", "--precision-grid", "2", "2"]) == 0
    text = (out / "compare.md").read_text()
    # labelled by what differs: the chain length and the synthetic cubes' seeds
    assert "| quantity | fit.nsteps=200, run.seed=10 | fit.nsteps=100, run.seed=11 | paper |" in text
    assert "5 bootstrap resamplings" in text and " ± " in text and "2.32" in text
    assert "mean shrinkage delta_e^lsst / delta_e^jointpix" in text
    csv = pd.read_csv(out / "compare.csv")
    assert set(csv.run) == {"fit.nsteps=200, run.seed=10", "fit.nsteps=100, run.seed=11"}
    assert (csv.error.dropna() > 0).all()
    for name in ("compare_fig6.png", "compare_fig3.png"):
        assert (out / name).stat().st_size > 10_000
    # the lsst shrinkage follows the injected noise in each column
    lsst = csv[csv.quantity == "mean shrinkage delta_e^lsst / delta_e^jointpix"].set_index("run").value
    assert lsst["fit.nsteps=100, run.seed=11"] > lsst["fit.nsteps=200, run.seed=10"]



def test_compare_help_and_bad_input(tmp_path, capsys):
    import pytest

    from shapecube.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["compare", "--help"])
    assert exit_.value.code == 0 and "--bootstrap" in capsys.readouterr().out
    assert main(["compare", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_residuals_reading_reaches_the_numbers():
    """delta_e's unit (docs/decisions.md#robust-error: std(eta), or the paper's literal calibrated residuals
    std(eta)/|1+m_hat|) is an option of report and compare, applied to every number and grid.
    With m = -0.3 injected the calibrated errors are larger (by 1/|1+m_hat|, noisy per cell: why
    'observed' is the default), so the N_eff numbers move."""
    from shapecube.cli import _grids_for

    ds = _cube(5, n=3000, m=-0.3)
    edges = analysis.precision_edges(ds, (2, 2))
    obs = analysis.headline_values(ds, edges)
    cal = analysis.headline_values(ds, edges, residuals="calibrated")
    q = "N_eff gain jointpix vs lsst, 24.5-25.2"
    assert np.isfinite(cal[q][1]) and cal[q][1] != obs[q][1]
    choice, precision, accuracy = _grids_for(ds, (2, 2), residuals="calibrated")
    assert precision.attrs["residuals"] == accuracy.attrs["residuals"] == "calibrated"
    assert "residuals='calibrated'" in choice.note
    boot = analysis.bootstrap(ds, edges=edges, n_resamples=2, residuals="calibrated")
    assert boot.loc[q, "value"] == cal[q][1] and "'calibrated'" in report.error_note(boot)
