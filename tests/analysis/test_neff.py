"""N_eff per magnitude bin (shapecube.analysis.neff) against a brute-force count on a hand-made cube."""

import numpy as np
import pytest
import xarray as xr

import shapecube  # noqa: F401
from shapecube.analysis import neff as neff_mod
from shapecube.errors import ConfigError, CubeError
from shapecube.testing import raise_if_dask_computes, synthetic_cube

METHODS = ["lsst", "euclid", "catcomb", "jointpix"]


def hand_cube():
    mag = np.array([20.1, 20.7, 21.2, 21.9, 22.0, 22.0, 21.5])
    de = np.array([[0.1, 0.2, 0.05, 0.04], [0.3, 0.1, 0.09, 0.08], [0.5, 0.6, 0.4, 0.3],
                   [0.2, 0.2, 0.15, 0.1], [1.0, 0.01, 0.01, 0.01], [0.28, np.nan, 0.2, 0.2],
                   [0.1, 0.1, 0.1, 0.1]])
    s2n = np.array([[50, 5, np.nan, 60], [9, 30, np.nan, 31], [11, 11, np.nan, 20],
                    [100, 3, np.nan, 90], [4, 8, np.nan, 9], [12, 40, np.nan, 50],
                    [30, 30, np.nan, 30]], dtype=float)
    flags = np.zeros((7, 4), dtype=np.int32)
    flags[6, 3] = 4  # a failed jointpix fit: not counted in N_eff, counted in N_tot
    return xr.Dataset(
        {"mag": ("galaxy", mag, {"units": "mag", "long_name": "true magnitude"}),
         "delta_e": (("galaxy", "method"), de, {"units": "1", "long_name": "robust error"}),
         "e_err": (("galaxy", "method"), de / 2, {"units": "1", "long_name": "fitter's error"}),
         "s2n": (("galaxy", "method"), s2n, {"units": "1", "long_name": "S/N"}),
         "fit_flags": (("galaxy", "method"), flags, {"units": "1", "long_name": "flags"})},
        coords={"method": METHODS})


def brute(ds, edges, err="delta_e", snr_min=10.0, sig=0.28):
    out = np.zeros((len(edges) - 1, 4))
    ntot = np.zeros(len(edges) - 1)
    for j in range(ds.sizes["galaxy"]):
        mg = float(ds.mag[j])
        b = [i for i in range(len(edges) - 1) if edges[i] <= mg < edges[i + 1] or (i == len(edges) - 2 and mg == edges[-1])]
        if not b:
            continue
        ntot[b[0]] += 1
        s_l, s_e = float(ds.s2n[j, 0]), float(ds.s2n[j, 1])
        for k in range(4):
            s = float(ds.s2n[j, k])
            if k == 2:
                s = np.sqrt(s_l**2 + s_e**2)  # the catcomb rule (stored value is NaN here)
            d = float(ds[err][j, k])
            if s > snr_min and int(ds.fit_flags[j, k]) == 0 and np.isfinite(d):
                out[b[0], k] += sig**2 / (d**2 + sig**2)
    return out, ntot


@pytest.mark.parametrize("err", ["delta_e", "e_err"])
def test_neff_equals_formula(err):
    ds = hand_cube()
    edges = [20.0, 21.0, 22.0]
    ne = neff_mod.neff(ds, mag_edges=edges, error=err).compute()
    exp, ntot = brute(ds, edges, err)
    np.testing.assert_allclose(ne.neff.transpose("mag_bin", "method").values, exp, rtol=1e-12)
    np.testing.assert_array_equal(ne.ntot.isel(method=0).values, ntot)
    np.testing.assert_allclose(ne.mag_bin.values, [20.5, 21.5])
    np.testing.assert_allclose(ne.mag_bin_hi.values, [21.0, 22.0])
    assert ne.neff.attrs["units"] == "1" and ne.ntot.attrs["long_name"]
    # 22.0 is the closed last edge: both galaxies at 22.0 are in the last bin
    assert ntot[1] == 5


def test_snr_cut_and_catcomb_rule():
    ds = hand_cube()
    lo = neff_mod.neff(ds, mag_edges=[20, 22], snr_min=0.0).compute()
    hi = neff_mod.neff(ds, mag_edges=[20, 22], snr_min=1e9).compute()
    assert (hi.neff == 0).all() and (lo.neff >= hi.neff).all()
    # catcomb: stored S/N is NaN; the rule fills it
    filled = neff_mod.catcomb_s2n(ds.s2n)
    np.testing.assert_allclose(filled.sel({"method": "catcomb"}), np.hypot(ds.s2n[:, 0], ds.s2n[:, 1]))
    # a stored catcomb S/N is used as stored
    ds2 = ds.copy(deep=True)
    ds2["s2n"][:, 2] = 1.0
    ne2 = neff_mod.neff(ds2, mag_edges=[20, 22]).compute()
    assert float(ne2.neff.sel({"method": "catcomb"}).sum()) == 0.0


def test_lazy_and_equal_to_eager():
    eager = synthetic_cube(5000, seed=1)
    lazy = synthetic_cube(5000, seed=1, chunk=1000, stamps=True)
    with raise_if_dask_computes():
        ne = neff_mod.neff(lazy, error="e_err")
    assert ne.neff.chunks is not None
    xr.testing.assert_allclose(ne.compute(), neff_mod.neff(eager, error="e_err"), rtol=1e-12)
    np.testing.assert_allclose(ne.ntot.sum("mag_bin").values, 5000)


def test_errors_and_accessor():
    ds = hand_cube()
    with pytest.raises(CubeError, match="'delta_e'"):
        neff_mod.neff(ds.drop_vars("delta_e"))
    with pytest.raises(ConfigError):
        neff_mod.neff(ds, error="bogus")
    with pytest.raises(ConfigError):
        neff_mod.neff(ds, mag_edges=[22, 21])
    xr.testing.assert_identical(ds.shapecube.neff(snr_min=5, mag_edges=[20, 22]).compute(),
                                neff_mod.neff(ds, snr_min=5, mag_edges=[20, 22]).compute())


def test_galaxies_on_interior_edges_bin_as_in_calibrate():
    """Bins are [lo, hi) with the last closed, in N_eff as in the calibration: a galaxy exactly
    on an interior edge belongs to the upper bin."""
    from shapecube.analysis.grids import _bin_index

    ds = hand_cube()
    edges = np.array([20.0, 21.0, 22.0])
    mags = np.resize([20.0, 21.0, 22.0, 20.5], ds.sizes["galaxy"])
    ds = ds.assign(mag=("galaxy", mags, ds.mag.attrs))
    ne = neff_mod.neff(ds, mag_edges=edges, error="delta_e").compute()
    exp, ntot = brute(ds, edges)
    np.testing.assert_allclose(ne.neff.transpose("mag_bin", "method").values, exp, rtol=1e-12)
    np.testing.assert_array_equal(ne.ntot.isel(method=0).values, np.bincount(_bin_index(mags, edges), minlength=2))


def test_mutation_survivors_killed():
    """Survivors of the mutation pass (tests/MUTATION.md): a cube with pending galaxies is refused
    by default; a bin of one galaxy has its N_eff fraction; methods without catcomb keep their S/N."""
    ds = hand_cube()
    status = np.ones(ds.sizes["galaxy"], dtype=np.uint8)
    status[0] = 0
    with pytest.raises(CubeError, match="1 of 7 galaxies are still pending"):
        neff_mod.neff(ds.assign(status=("galaxy", status)), mag_edges=[20, 22])
    part = neff_mod.neff(ds.assign(status=("galaxy", status)), mag_edges=[20, 22], partial=True).compute()
    assert float(part.ntot.isel(mag_bin=0, method=0)) == 6 and "partial" in part.attrs
    ne = neff_mod.neff(ds, mag_edges=[20.0, 20.5, 22.0]).compute()  # one galaxy (20.1) in the first bin
    assert float(ne.ntot.isel(mag_bin=0, method=0)) == 1
    np.testing.assert_allclose(ne.neff_fraction.isel(mag_bin=0).values, ne.neff.isel(mag_bin=0).values)
    two = ds.s2n.sel({"method": ["lsst", "euclid"]})
    xr.testing.assert_identical(neff_mod.catcomb_s2n(two), two)
    with pytest.raises(ConfigError, match="increasing"):
        neff_mod.neff(ds, mag_edges=[20, 21, 21, 22])  # a repeated edge
    sub = neff_mod.neff(ds, mag_edges=[20, 22], methods=["lsst", "euclid"]).compute()
    assert list(sub.method.values) == ["lsst", "euclid"]
