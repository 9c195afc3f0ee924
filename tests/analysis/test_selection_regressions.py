"""Regression tests: analysis on a subset of the methods, in any order, equals the full cube's
analysis selected to that subset (review defect 3); calibrate() and `shapecube report` choose
the same grid for the same cube (review defect 4)."""

import json
import re
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

import shapecube as sc
from shapecube.cli import main
from shapecube.testing import synthetic_cube

NOISE = {"lsst": 0.3, "euclid": 0.2, "catcomb": 0.12, "jointpix": 0.05}
METHODS = list(sc.METHODS)
subsets = st.lists(st.sampled_from(METHODS), min_size=1, max_size=len(METHODS), unique=True)
# no shrinking: the subsets are small already, and a failing run stays short
HYP = settings(deadline=None, database=None, phases=[Phase.explicit, Phase.generate],
               suppress_health_check=[HealthCheck.function_scoped_fixture])


def _quiet(f, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "too few galaxies for the precision grid ... using N x M"
        return f(*a, **k)


@pytest.fixture(scope="module")
def full():
    cube = synthetic_cube(3000, seed=11, noise=NOISE)
    cal = _quiet(cube.shapecube.calibrate)
    with_de = cube.shapecube.with_delta_e(cal)
    return cube, cal, with_de


def _sub(cube, methods):
    return cube.sel({"method": list(methods)})


def _close(got, want, what):
    got = got.transpose(*want.dims)
    assert [str(m) for m in got["method"].values] == [str(m) for m in want["method"].values], what
    np.testing.assert_allclose(got.values, want.values, rtol=1e-12, atol=0, equal_nan=True, err_msg=what)


def test_with_delta_e_on_reordered_pair_keeps_each_methods_values(full):
    """The reviewer's case: jointpix first, then lsst; jointpix must get jointpix's delta_e
    (median ~0.05), not lsst's (~0.3)."""
    cube, cal, with_de = full
    got = _sub(cube, ["jointpix", "lsst"]).shapecube.with_delta_e(cal)["delta_e"]
    jp = float(np.nanmedian(got.sel({"method": "jointpix"}).values))
    want = float(np.nanmedian(with_de["delta_e"].sel({"method": "jointpix"}).values))
    assert jp == pytest.approx(want, rel=1e-12), f"jointpix median delta_e {jp:.3f}, full cube's {want:.3f}"


@given(methods=subsets)
@settings(HYP, max_examples=40)
def test_with_delta_e_commutes_with_method_selection(full, methods):
    cube, cal, with_de = full
    got = _sub(cube, methods).shapecube.with_delta_e(cal)["delta_e"]
    _close(got, _sub(with_de, methods)["delta_e"], f"delta_e on {methods}")


@given(methods=subsets)
@settings(HYP, max_examples=12)
def test_neff_commutes_with_method_selection(full, methods):
    cube, cal, with_de = full
    ne_sub = _sub(cube, methods).shapecube.with_delta_e(cal).shapecube.neff()
    ne_full = with_de.shapecube.neff()
    for v in ("neff", "n_selected", "neff_fraction"):
        _close(ne_sub[v], _sub(ne_full, methods)[v], f"neff {v} on {methods}")


@given(methods=subsets)
@settings(HYP, max_examples=4)
def test_calibrate_chain_commutes_with_method_selection(full, methods):
    """Precision calibration of the subset, delta_e from it, then the robust-weight accuracy
    calibration: the full cube's numbers for those methods (the bootstrap weights are shared by
    all methods, so the results are exact, not statistical)."""
    cube, cal, with_de = full
    sub = _sub(cube, methods)
    cal_sub = _quiet(sub.shapecube.calibrate)
    for v in ("m", "c", "delta_e"):
        _close(cal_sub[v], _sub(cal, methods)[v], f"precision {v} on {methods}")
    acc_sub = _quiet(sub.shapecube.with_delta_e(cal_sub).shapecube.calibrate, grid="accuracy", weights="robust")
    acc_full = _quiet(with_de.shapecube.calibrate, grid="accuracy", weights="robust")
    for v in ("m", "c", "delta_e"):
        _close(acc_sub[v], _sub(acc_full, methods)[v], f"accuracy {v} on {methods}")


# --- defect 4: one grid policy for calibrate() and `shapecube report` -----------------------------

@pytest.fixture(scope="module")
def store8000(tmp_path_factory):
    path = tmp_path_factory.mktemp("grid") / "syn8000.zarr"
    synthetic_cube(8000, seed=4, noise=NOISE, chunk=2000).shapecube.to_store(path, progress=False,
                                                                             scheduler="synchronous")
    return path


def test_calibrate_picks_the_grid_report_picks(store8000, tmp_path, capsys):
    """README: the Python call picks its grid "as `shapecube report` does". On 8,000 galaxies
    calibrate() used 30 x 12 and the report 10 x 4."""
    cal = _quiet(sc.open_cube(store8000).shapecube.calibrate)
    shape = (cal.sizes["mag_bin"], cal.sizes["size_bin"])
    out = tmp_path / "rep"
    rc = main(["report", str(store8000), "--out", str(out), "--bootstrap", "2"])
    assert rc == 0, capsys.readouterr().err
    text = (out / "report.md").read_text()
    grids = {(int(a), int(b)) for a, b in re.findall(r"precision grid (\d+) x (\d+)", text)}
    assert grids, "report.md does not state its precision grid"
    assert grids == {shape}, f"calibrate() chose {shape[0]} x {shape[1]}, the report {sorted(grids)}"
    settings_block = re.search(r"```json\n(\{.*?\})\n```", text, re.S)
    precision_attrs = json.loads(settings_block.group(1))["precision"]
    grid_attrs = {k: v for k, v in cal.attrs.items() if "grid" in k}
    assert {k: precision_attrs.get(k) for k in grid_attrs} == json.loads(json.dumps(grid_attrs, default=str)), \
        "the grid recorded in the report's calibration attrs differs from calibrate()'s"
