"""The calibration through groupby/flox (shapecube.analysis.calibration.binned_sums) against the estimator it
replaced (tests/calibrate_reference.py, the code of shapecube 880e7c0): the same numbers where no
resampling is involved, statistically the same bootstrap errors, and chunk-by-chunk on dask."""

import calibrate_reference as ref  # tests/ is on sys.path (rootdir conftest)
import numpy as np
import pytest
import xarray as xr

from shapecube.analysis import calibration as cal_mod
from shapecube.analysis import calibration_kernels as core
from shapecube.analysis import grids
from shapecube.testing import raise_if_dask_computes, synthetic_cube

NOISE = {"lsst": 0.30, "euclid": 0.20, "catcomb": 0.15, "jointpix": 0.10}
KEYS = ("m", "m_err", "c", "c_err", "mc_cov", "delta_e", "delta_e_direct")
COUNTS = ("n_galaxies", "n_excluded", "n_shear_bins_used")
# rounding of sums in another order; the old code's own sums are off by up to ~8e-13 relative
# (measured against long double for delta_e_direct), the new ones by ~1e-15
RTOL, ATOL = 1e-12, 1e-14


@pytest.fixture(scope="module")
def arrays():
    ds = synthetic_cube(120_000, seed=21, noise=NOISE, m={"lsst": 0.02, "euclid": -0.01, "catcomb": 0.0,
                                                          "jointpix": 0.005},
                        c=0.001, flag_fraction=0.05, e_err_scale=0.8)
    me, se = grids.ACCURACY_MAG_EDGES, grids.ACCURACY_SIZE_EDGES
    cell = cal_mod.cell_index(ds.mag.values, ds["size"].values, me, se)
    e, err = ds.e.values, ds.e_err.values
    good = np.isfinite(e).all(-1) & np.isfinite(err) & (ds.fit_flags.values == 0)
    return ds, (cell, ds.g_true.values, ds.e_true.values, e, err, good, 24)


def _new_sigma_g(cell, g_true, e_true, e, err, good, n_cells, counts=None, nsb=20, n_bootstrap=50, seed=0):
    """The new bootstrap's sigma_g (n_cells, nsb, k), through the named steps."""
    good = good & (cell >= 0)[:, None]
    sb = core.shear_bins(cell, g_true, n_cells, nsb)
    label = np.where(sb >= 0, cell[:, None] * nsb + sb, -1)
    terms = core.entry_terms(g_true, e_true, e, err, good, counts)
    sums = core.bin_sums(label, terms, n_cells * nsb).reshape(n_cells, nsb, e.shape[1], -1)
    boot = core.bootstrap_sums(label, core.bootstrap_columns(e, e_true, err, good, counts), n_cells * nsb,
                               n_bootstrap, seed).reshape(n_bootstrap, n_cells, nsb, -1)
    return core.bootstrap_sigma(boot, core.shear_bin_means(sums)[3])


def _assert_same(new, old):
    for key in KEYS:
        a, b = np.asarray(new[key]), np.asarray(old[key])
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=key)
        np.testing.assert_allclose(a, b, rtol=RTOL, atol=ATOL, err_msg=key)
    for key in COUNTS:
        np.testing.assert_array_equal(new[key], old[key], err_msg=key)


@pytest.mark.parametrize("with_counts", [False, True])
def test_same_numbers_as_before_given_the_same_bootstrap_errors(arrays, with_counts):
    """Everything but the resampling is today's estimator: given the new sigma_g, the old code
    gives the new m, c, their errors, delta_e and delta_e_direct to 1e-12 relative."""
    _, args = arrays
    counts = np.random.default_rng(5).poisson(1.0, args[0].size) if with_counts else None
    new = core.calibrate_arrays(*args, counts=counts)
    old = ref.calibrate_arrays(*args, counts=counts, sigma_g=_new_sigma_g(*args, counts=counts))
    _assert_same(new, old)
    assert np.isfinite(new["m"]).sum() >= 80  # most of the 24 x 4 cells are fitted


def test_a_replicate_with_sparse_cells_fits_what_the_old_code_fitted():
    """A bootstrap replicate of a small cube on a fine grid: cells with fewer galaxies than shear
    bins but drawn that many times (copies) are not fitted, as before (the new code once fitted
    them to 2-4 shear bins, m ~ 6, and one such replicate in 100 tripled a bootstrap error)."""
    ds = synthetic_cube(4000, seed=3, noise=NOISE, flag_fraction=0.02)
    e, err = ds.e.values, ds.e_err.values
    good = np.isfinite(e).all(-1) & np.isfinite(err) & (ds.fit_flags.values == 0)
    rng = np.random.default_rng(11)
    n_cells = 40
    share = np.geomspace(1.0, 0.02, n_cells)  # cells from ~400 down to ~8 galaxies
    cell = rng.choice(n_cells, size=4000, p=share / share.sum())
    counts = np.bincount(rng.integers(0, 4000, 4000), minlength=4000)
    n_all = np.bincount(cell, minlength=n_cells)
    counts[np.flatnonzero(cell == np.flatnonzero(n_all < 20)[0])] = 3  # at least one such cell
    drawn = np.bincount(cell, weights=counts, minlength=n_cells)
    sparse = (n_all < 20) & (drawn >= 20)
    assert sparse.any()
    args = (cell, ds.g_true.values, ds.e_true.values, e, err, good, n_cells)
    new = core.calibrate_arrays(*args, counts=counts)
    old = ref.calibrate_arrays(*args, counts=counts, sigma_g=_new_sigma_g(*args, counts=counts))
    _assert_same(new, old)
    assert np.isnan(new["m"][sparse]).all() and (new["n_shear_bins_used"][sparse] == 0).all()
    assert np.isfinite(new["m"][n_all >= 100]).all()


def test_calibrate_equals_calibrate_arrays(arrays):
    """The xarray layer (groupby/flox, dask chunks) and the numpy steps give the same numbers."""
    ds, args = arrays
    cal = cal_mod.calibrate(ds, grid="accuracy")
    out = core.calibrate_arrays(*args)
    for key in KEYS + COUNTS:
        a = cal[key].transpose("mag_bin", "size_bin", "method").values.reshape(24, -1)
        np.testing.assert_allclose(a, out[key], rtol=RTOL, atol=ATOL, err_msg=key)


def test_bootstrap_errors_statistically_as_before(arrays):
    """The Poisson bootstrap (counter-based weights per entry) against the old multinomial
    resampling of each bin: each sigma_g of 50 replicates has ~10% noise, so the ratio new / old
    of a bin scatters by ~14%; on average it is 1. m_err, c_err (fits over 20 bins) agree closer."""
    _, args = arrays
    sg_new = _new_sigma_g(*args)
    old = ref.calibrate_arrays(*args)
    r = (sg_new / old["sigma_g"]).ravel()
    r = r[np.isfinite(r)]
    assert r.size > 1500
    assert abs(np.mean(r) - 1) < 0.03 and abs(np.median(r) - 1) < 0.03
    assert 0.10 < np.std(r) < 0.20
    new = core.calibrate_arrays(*args)
    for key in ("m_err", "c_err"):
        q = (new[key] / old[key]).ravel()
        q = q[np.isfinite(q)]
        assert abs(np.mean(q) - 1) < 0.05 and np.std(q) < 0.12, key
    # the point estimates move by a fraction of their errors (the WLS weights changed)
    d = ((new["m"] - old["m"]) / old["m_err"]).ravel()
    assert np.sqrt(np.nanmean(d**2)) < 0.5


def test_dask_cube_equals_memory_cube_and_reductions_are_chunked():
    eager = synthetic_cube(30_000, seed=4, noise=NOISE, flag_fraction=0.02)
    lazy = synthetic_cube(30_000, seed=4, noise=NOISE, flag_fraction=0.02, chunk=3000, stamps=True)
    a = cal_mod.calibrate(eager, grid="accuracy", seed=3)
    # the whole calibration of a dask-backed cube: two computes, the truth pass and the
    # reductions (the poisoned stamps raise if touched)
    with raise_if_dask_computes(max_computes=2):
        b = cal_mod.calibrate(lazy, grid="accuracy", seed=3)
    xr.testing.assert_identical(a, b)  # the internal chunks are the same: bit for bit

    # building the reductions computes nothing; they run one task per chunk of galaxies
    truth = lazy[["mag", "size", "g_true"]].compute()
    me, se = grids.ACCURACY_MAG_EDGES, grids.ACCURACY_SIZE_EDGES
    cell = cal_mod.cell_index(truth.mag.values, truth["size"].values, me, se)
    sb = core.shear_bins(cell, truth.g_true.values, 24, 20)
    sub = lazy[["mag", "size", "g_true", "e_true", "e", "e_err", "fit_flags"]]
    with raise_if_dask_computes():
        sums, boot = cal_mod.binned_sums(sub, "e_err", me, se, sb, chunk=8192)
    assert sums.chunks is not None and boot.chunks is not None
    layers = sums.data.__dask_graph__().layers
    # the per-entry terms: one task per chunk, 30,000 galaxies in chunks of 8,192
    assert [len(layer) for name, layer in layers.items() if name.startswith("terms_block")] == [4]
    s, bt = (x.compute() for x in (sums, boot))
    assert s.dims == ("mag_bins", "size_bins", "shear_bin", "method", "term")
    assert bt.dims == ("replicate", "mag", "size", "shear_bin", "column")
    # the sums are those of the numpy steps (another chunking: equal to rounding)
    good = (np.isfinite(eager.e.values).all(-1) & np.isfinite(eager.e_err.values)
            & (eager.fit_flags.values == 0) & (cell >= 0)[:, None])
    label = np.where(sb >= 0, cell[:, None] * 20 + sb, -1)
    want = core.bin_sums(label, core.entry_terms(eager.g_true.values, eager.e_true.values, eager.e.values,
                                                 eager.e_err.values, good), 480)
    np.testing.assert_allclose(s.values.reshape(480, 4, -1), want, rtol=1e-12, atol=1e-12)
    n = s.sel(term="n_good").sum(("shear_bin", "method")).values.ravel() / 2
    assert n.sum() == good.sum()
