"""Unit tests of the calibration kernels (shapecube.analysis.calibration_kernels) step by step,
by hand and against the estimator they replaced (tests/analysis/calibrate_reference.py) on a
small cube: fast enough for the mutation pass (scripts/mutation.py, tests/MUTATION.md)."""

import calibrate_reference as ref  # tests/ is on sys.path (rootdir conftest)
import numpy as np
import pytest

from shapecube.analysis import calibration_kernels as core
from shapecube.analysis import grids
from shapecube.analysis.replicates import replicate_weights
from shapecube.errors import ConfigError
from shapecube.testing import synthetic_cube

SIG2 = 0.28**2  # shapecube.schema.SIGMA_SN squared


@pytest.fixture(scope="module")
def small():
    ds = synthetic_cube(6000, seed=8, noise={"lsst": 0.3, "euclid": 0.2, "catcomb": 0.15, "jointpix": 0.1},
                        m={"lsst": 0.02, "euclid": -0.01, "catcomb": 0.0, "jointpix": 0.005}, c=0.001,
                        flag_fraction=0.05, e_err_scale=0.8)
    me, se = grids.ACCURACY_LADDER[1]
    cell = grids.cell_index(ds.mag.values, ds["size"].values, me, se)
    e, err = ds.e.values, ds.e_err.values
    good = np.isfinite(e).all(-1) & np.isfinite(err) & (ds.fit_flags.values == 0)
    return cell, ds.g_true.values, ds.e_true.values, e, err, good, 4


def _sigma_g(cell, g_true, e_true, e, err, good, n_cells, counts=None, nsb=20, n_bootstrap=50, seed=0):
    good = good & (cell >= 0)[:, None]
    sb = core.shear_bins(cell, g_true, n_cells, nsb)
    label = np.where(sb >= 0, cell[:, None] * nsb + sb, -1)
    terms = core.entry_terms(g_true, e_true, e, err, good, counts)
    sums = core.bin_sums(label, terms, n_cells * nsb).reshape(n_cells, nsb, e.shape[1], -1)
    boot = core.bootstrap_sums(label, core.bootstrap_columns(e, e_true, err, good, counts), n_cells * nsb,
                               n_bootstrap, seed).reshape(n_bootstrap, n_cells, nsb, -1)
    return core.bootstrap_sigma(boot, core.shear_bin_means(sums)[3])


@pytest.mark.parametrize(("with_counts", "residuals"), [(False, "observed"), (True, "observed"),
                                                        (False, "calibrated")])
def test_same_numbers_as_the_reference_estimator(small, with_counts, residuals):
    counts = np.random.default_rng(5).poisson(1.0, small[0].size) if with_counts else None
    new = core.calibrate_arrays(*small, counts=counts, residuals=residuals)
    old = ref.calibrate_arrays(*small, counts=counts, residuals=residuals,
                               sigma_g=_sigma_g(*small, counts=counts))
    for key in ("m", "m_err", "c", "c_err", "mc_cov", "delta_e", "delta_e_direct"):
        np.testing.assert_array_equal(np.isnan(new[key]), np.isnan(old[key]), err_msg=key)
        np.testing.assert_allclose(new[key], old[key], rtol=1e-11, atol=1e-14, err_msg=key)
    for key in ("n_galaxies", "n_excluded", "n_shear_bins_used"):
        np.testing.assert_array_equal(new[key], old[key], err_msg=key)
    assert np.isfinite(new["m"]).all()


def test_chunked_equals_whole(small, monkeypatch):
    whole = core.calibrate_arrays(*small, n_bootstrap=10)
    monkeypatch.setattr(core, "CHUNK_GALAXIES", 1000)  # 6 chunks, the last one partial
    chunked = core.calibrate_arrays(*small, n_bootstrap=10)
    for key, val in whole.items():
        np.testing.assert_allclose(chunked[key], val, rtol=1e-12, atol=1e-15, err_msg=key)


def test_bootstrap_sigma_by_hand(small):
    """sigma_g: the ddof=1 standard deviation over replicates of sum(P w y) / sum(P w), with
    P the counter-based Poisson weight of each entry (counter 2 galaxy + component)."""
    cell, g_true, e_true, e, err, good, n_cells = small
    nsb, B, seed = 20, 8, 3
    sel = np.flatnonzero(cell == 2)[:300]  # one cell: galaxy positions kept as their counters
    good0 = good & (cell >= 0)[:, None]
    sb = core.shear_bins(cell, g_true, n_cells, nsb)
    got = _sigma_g(cell, g_true, e_true, e, err, good, n_cells, nsb=nsb, n_bootstrap=B, seed=seed)
    p = replicate_weights(np.arange(2 * cell.size), B, seed).reshape(cell.size, 2, B).astype(float)
    w = np.where(good0, 1.0 / (err**2 + SIG2), 0.0)  # (n, k)
    y = e - e_true[:, None, :]
    for b in range(nsb):
        for m in range(e.shape[1]):
            means = []
            for r in range(B):
                sw = swy = 0.0
                for j in np.flatnonzero(cell == 2):
                    for a in range(2):
                        if sb[j, a] == b and w[j, m] > 0:
                            sw += p[j, a, r] * w[j, m]
                            swy += p[j, a, r] * w[j, m] * y[j, m, a]
                means.append(swy / sw)
            np.testing.assert_allclose(got[2, b, m], np.std(means, ddof=1), rtol=1e-10)
        if b == 1:
            break
    assert sel.size > 0
    # fewer than 2 usable entries or replicates with weight: NaN
    boot = np.zeros((3, 2, 3))  # (B, bins, 1 + 2k), k = 1
    boot[:, 0, 1], boot[:, 0, 2] = [1.0, 2.0, 4.0], [0.5, 1.0, 1.0]  # means 0.5, 0.5, 0.25
    boot[:, 1, 1], boot[:, 1, 2] = [0.0, 0.0, 2.0], [0.0, 0.0, 1.0]  # one replicate with weight
    sg = core.bootstrap_sigma(boot, np.array([[5], [5]]))
    np.testing.assert_allclose(sg[0, 0], np.std([0.5, 0.5, 0.25], ddof=1), rtol=1e-14)
    assert np.isnan(sg[1, 0])
    assert np.isnan(core.bootstrap_sigma(boot, np.array([[1], [5]]))[0, 0])
    assert np.isfinite(core.bootstrap_sigma(boot, np.array([[2], [5]]))[0, 0])


def test_shear_bins_by_hand():
    cell = np.array([0, 1, 0, -1, 0])
    g = np.array([[0.3, -0.1], [0.0, 0.2], [0.05, np.nan], [0.9, 0.9], [0.05, 0.1]])
    sb = core.shear_bins(cell, g, 2, 3)
    # cell 0: entries (g): (0,0) .3, (0,1) -.1, (2,0) .05, (2,1) nan, (4,0) .05, (4,1) .1
    # ranked: -.1, .05 (entry 4 before 8: stable), .05, .1, .3, nan -> rank r of 6 -> bin r * 3 // 6
    np.testing.assert_array_equal(sb, [[2, 0], [0, 1], [0, 2], [-1, -1], [1, 1]])
    sb5 = core.shear_bins(np.zeros(5, dtype=int), np.arange(10.0).reshape(5, 2), 1, 4)
    np.testing.assert_array_equal(sb5.ravel(), [r * 4 // 10 for r in range(10)])


def test_entry_terms_and_bootstrap_columns_by_hand():
    g_true = np.array([[0.01, -0.02], [0.03, 0.04]])
    e_true = np.array([[0.1, 0.2], [-0.1, 0.0]])
    e = np.array([[[0.12, 0.17]], [[0.5, 0.5]]])  # k = 1
    err = np.array([[0.2], [0.3]])
    good = np.array([[True], [False]])
    counts = np.array([2.0, 1.0])
    t = core.entry_terms(g_true, e_true, e, err, good, counts, sigma_sn=0.28)
    assert t.shape == (11, 1, 2, 2)
    w = 2.0 / (0.2**2 + SIG2)
    y = np.array([0.02, -0.03])
    u = y - g_true[0]
    exp = [np.ones(2), np.full(2, 2.0), np.full(2, w), np.full(2, w * w), w * g_true[0], w * y, w * w * u,
           w * w * u * u, w * w * g_true[0], w * w * g_true[0] * u, w * w * g_true[0] ** 2]
    np.testing.assert_allclose(t[:, 0, 0, :], np.array(exp), rtol=1e-14)
    np.testing.assert_array_equal(t[:, 0, 1, :], 0.0)  # the unusable galaxy
    t1 = core.entry_terms(g_true, e_true, e, err, np.array([[True], [True]]), None, sigma_sn=0.28)
    np.testing.assert_allclose(t1[2, 0, :, 0], 1.0 / (err[:, 0] ** 2 + SIG2), rtol=1e-14)
    assert core.entry_terms(g_true, e_true, e, err, good, np.array([0.0, 1.0]))[0].sum() == 0  # c = 0: unusable
    b = core.bootstrap_columns(e, e_true, err, good, counts, galaxy=np.array([7, 9]), sigma_sn=0.28)
    assert b.shape == (4, 2, 2)
    np.testing.assert_array_equal(b[0], [[14, 15], [18, 19]])
    np.testing.assert_array_equal(b[1], [[2, 2], [1, 1]])
    np.testing.assert_allclose(b[2, 0], w / 2.0, rtol=1e-14)  # per copy: no count
    np.testing.assert_allclose(b[3, 0], w / 2.0 * y, rtol=1e-14)
    np.testing.assert_array_equal(b[2:, 1], 0.0)
    np.testing.assert_array_equal(core.bootstrap_columns(e, e_true, err, good)[0], [[0, 1], [2, 3]])


def test_bin_sums_by_hand():
    label = np.array([[0, 2], [-1, 2], [1, 5]])  # 5: beyond n_bins, left out
    terms = np.arange(2 * 1 * 3 * 2, dtype=float).reshape(2, 1, 3, 2)
    out = core.bin_sums(label, terms, 3)
    assert out.shape == (3, 1, 2)
    # term 0 values by entry: 0 1 / 2 3 / 4 5; term 1: 6 7 / 8 9 / 10 11
    np.testing.assert_array_equal(out[:, 0, :], [[0, 6], [4, 10], [1 + 3, 7 + 9]])


def test_shear_bin_means_and_fit():
    sums = np.zeros((1, 11))
    vals = dict(n_good=4, w=2.0, w2=1.0, wg=0.5, wy=-0.4)
    for k, v in vals.items():
        sums[0, core.TERMS.index(k)] = v
    gt, go, neff, ng = core.shear_bin_means(sums)
    np.testing.assert_allclose([gt[0], go[0], neff[0], ng[0]], [0.25, -0.2, 4.0, 4])
    x = np.linspace(-0.05, 0.05, 5)
    s, c, vs, vc, cov = core.wls_line(x, 1.02 * x + 0.003, np.full(5, 0.01))
    np.testing.assert_allclose([s, c], [1.02, 0.003], rtol=1e-10)
    assert vs > 0 and vc > 0 and abs(cov) < 1e-12
    assert np.isnan(core.wls_line(x[:2], x[:2], np.ones(2))[0])  # fewer than 3 points
    # x off centre (sum w x != 0), unequal errors: the polyfit line and covariance
    x = np.array([0.0, 0.01, 0.03, 0.04, 0.1])
    sig = np.array([0.01, 0.02, 0.01, 0.03, 0.02])
    y = 0.97 * x + 0.01 + np.array([0.002, -0.001, 0.0, 0.003, -0.002])
    p, pcov = np.polyfit(x, y, 1, w=1 / sig, cov="unscaled")
    s, c, vs, vc, cov = core.wls_line(x, y, sig)
    np.testing.assert_allclose([s, c], p, rtol=1e-10)
    np.testing.assert_allclose([[vs, cov], [cov, vc]], pcov, rtol=1e-10)


def test_check_settings():
    core.check_settings("observed", 2, 3)
    core.check_settings("calibrated", 2, 3)
    for args in (("fancy", 2, 3), ("observed", 1, 3), ("observed", 2, 2)):
        with pytest.raises(ConfigError):
            core.check_settings(*args)


def test_cell_with_too_few_usable_galaxies_for_one_method_is_not_fitted():
    """Killed mutant: estimate's `(n_good < nsb) | (n_cell_all < nsb)` -> `&` (tests/MUTATION.md):
    a cell of 30 galaxies, 15 of them usable for the second method, is fitted for the first only."""
    rng = np.random.default_rng(4)
    n = 30
    g, et = rng.normal(0, 0.03, (n, 2)), rng.normal(0, 0.2, (n, 2))
    e = et[:, None, :] + 1.01 * g[:, None, :] + rng.normal(0, 0.05, (n, 2, 2))
    good = np.ones((n, 2), bool)
    good[15:, 1] = False
    out = core.calibrate_arrays(np.zeros(n, int), g, et, e, np.full((n, 2), 0.05), good, 1, n_bootstrap=8)
    assert np.isfinite(out["m"][0, 0]) and np.isnan(out["m"][0, 1]) and np.isnan(out["delta_e"][0, 1])
    np.testing.assert_array_equal(out["n_galaxies"], [[30, 15]])
    np.testing.assert_array_equal(out["n_excluded"], [[0, 15]])
    np.testing.assert_array_equal(out["n_shear_bins_used"], [[20, 0]])
