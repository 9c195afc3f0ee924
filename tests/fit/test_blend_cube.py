"""The fit stage over a blended cube (fit.cube with shapecube.fit.blends): every galaxy of the
truth one row with its group record, the group fits where asked for, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest

from shapecube.errors import ConfigError, CubeError
from shapecube.fit.config import FLAG_UNDETECTED, FitConfig
from shapecube.fit.cube import fit_cube
from shapecube.schema import METHODS
from shapecube.sim.stamps import SimConfig, simulate

TINY = dict(nwalkers=12, nburn=4, nsteps=4, thin=1, sampler="stretch")


@pytest.fixture(scope="module")
def pairs():
    return simulate(8, seed=3, chunk=4, config=SimConfig(scene="pairs", pair_separation=[0.5, 1.5]))


def test_group_fits_over_a_pairs_cube(pairs):
    out = fit_cube(pairs, FitConfig(deblend="multi", detection="sep", **TINY)).compute()
    # every galaxy of the truth is one row, with what happened to it
    assert list(out["galaxy"].values) == list(range(8))
    assert out["e"].dims == ("galaxy", "method", "component") and list(out["method"].values) == list(METHODS)
    for name in ("group_size", "group_flags", "detection_lsst", "detection_euclid", "detection_joint"):
        assert name in out and out[name].attrs["units"] == "1" and out[name].attrs["long_name"]
    assert set(np.unique(out["detection_joint"].values)) <= {0, 1, 2}
    assert np.all(out["group_size"].values >= (out["detection_joint"].values < 2))
    fitted = ~(out["fit_flags"].values[:, 0] & FLAG_UNDETECTED).astype(bool)
    assert np.all(np.isfinite(out["e"].values[fitted][:, [0, 1, 3]]))  # lsst, euclid, jointpix
    undetected = out["detection_joint"].values == 2
    assert np.array_equal(~fitted, undetected)


def test_forced_groups_hold_both_members_of_close_pairs(pairs):
    out = fit_cube(pairs, FitConfig(deblend="multi", **TINY)).compute()
    # separations 0.5-1.5": every neighbour is on the 6.4" stamps, so every group holds both
    assert np.all(pairs["neighbour_distance"].values < 1.6) and np.all(out["group_size"].values == 2)
    assert "detection_joint" not in out  # forced: no detection record


def test_split_scene_refused(pairs):
    with pytest.raises(CubeError, match="split a scene"):
        fit_cube(pairs.chunk({"galaxy": 3}), FitConfig(deblend="multi", **TINY)).compute()


def test_group_fits_need_scenes():
    iso = simulate(4, seed=3, chunk=4)
    with pytest.raises(ConfigError, match="sim.scene"):
        fit_cube(iso, FitConfig(deblend="multi", **TINY))
