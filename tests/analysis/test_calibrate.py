"""Calibration on synthetic cubes with known m, c and noise (shapecube.analysis.calibration)."""

import numpy as np
import pytest
import xarray as xr

import shapecube  # noqa: F401  (registers the accessor)
from shapecube.analysis import calibration as cal_mod
from shapecube.analysis import calibration_kernels as core
from shapecube.analysis import grids
from shapecube.errors import ConfigError, CubeError
from shapecube.testing import raise_if_dask_computes, synthetic_cube

MAG_E, SIZE_E = grids.ACCURACY_MAG_EDGES, grids.ACCURACY_SIZE_EDGES
NOISE = {"lsst": 0.30, "euclid": 0.20, "catcomb": 0.15, "jointpix": 0.10}


def _cellwise(table):
    """f(mag, size) -> the value of ``table`` (4 x 6) in each galaxy's accuracy cell."""
    def f(mag, size):
        cell = cal_mod.cell_index(mag, size, MAG_E, SIZE_E)
        return np.where(cell >= 0, np.ravel(table)[np.maximum(cell, 0)], 0.0)
    return f


I, J = np.meshgrid(np.arange(4), np.arange(6), indexing="ij")  # noqa: E741  (mag, size cell indices)
M_TABLE = {d: 0.02 * (I - 1.5) - 0.01 * (J - 2.5) + off
           for d, off in zip(NOISE, (0.05, -0.04, 0.0, 0.01))}
C_TABLE = {d: 0.002 * (J - 2.5) * s for d, s in zip(NOISE, (1, -1, 0.5, 0))}
NOISE_TABLE = {d: n * (1 + 0.1 * I) for d, n in NOISE.items()}


@pytest.fixture(scope="module")
def injected():
    ds = synthetic_cube(
        300_000, seed=3,
        m={d: _cellwise(t) for d, t in M_TABLE.items()},
        c={d: _cellwise(t) for d, t in C_TABLE.items()},
        noise={d: _cellwise(t) for d, t in NOISE_TABLE.items()},
        e_err_scale=0.6, shear_sigma=0.05,
    )
    return ds, cal_mod.calibrate(ds, grid="accuracy")


def _table(tables, cal):
    return xr.DataArray(np.stack([tables[d] for d in cal.method.values], -1),
                        dims=("mag_bin", "size_bin", "method"), coords={"method": cal.method})


def test_schema_and_attrs(injected):
    _, cal = injected
    assert dict(cal.sizes) == {"mag_bin": 4, "size_bin": 6, "method": 4}
    for v in ("m", "m_err", "c", "c_err", "delta_e", "delta_e_direct", "n_galaxies"):
        assert v in cal and cal[v].attrs["units"] and cal[v].attrs["long_name"]
    for v in ("mag_bin_lo", "mag_bin_hi", "size_bin_lo", "size_bin_hi"):
        assert v in cal.coords
    np.testing.assert_allclose(cal.mag_bin_lo, MAG_E[:-1])
    np.testing.assert_allclose(cal.size_bin_hi, SIZE_E[1:])
    assert cal.attrs["grid"] == "accuracy" and cal.attrs["weights"] == "fitter"
    assert cal.attrs["sigma_sn"] == 0.28 and cal.attrs["seed"] == 0


def test_m_c_recovered_within_3_sigma(injected):
    _, cal = injected
    big = cal.n_galaxies >= 1000
    assert int(big.sum()) >= 60
    pull_m = ((cal.m - _table(M_TABLE, cal)) / cal.m_err).where(big)
    pull_c = ((cal.c - _table(C_TABLE, cal)) / cal.c_err).where(big)
    assert float(abs(pull_m).max()) < 3 and float(abs(pull_c).max()) < 3
    # the errors are honest: pulls have unit scatter
    assert 0.7 < float(pull_m.std()) < 1.3 and 0.7 < float(pull_c.std()) < 1.3


def test_delta_e_recovers_injected_noise(injected):
    # the default, residuals="observed", gives std(eta), the injected noise; e_err is
    # mis-scaled by 0.6 in this cube and must not matter.
    _, cal = injected
    big = cal.n_galaxies >= 1000
    truth = _table(NOISE_TABLE, cal)
    direct = (cal.delta_e_direct / truth).where(big)
    assert float(abs(direct - 1).max()) < 0.10  # per cell
    shear_bin = (cal.delta_e / truth).where(big)
    assert abs(float(shear_bin.mean()) - 1) < 0.10  # on average over cells
    # Both estimators agree: the shear-bin one has a relative sampling error of
    # 1/sqrt(2 (n_shear_bins - 2)) = 17% per cell; allow 3 of those per cell and 5% on average.
    ratio = (cal.delta_e / cal.delta_e_direct).where(big)
    assert float(abs(ratio - 1).max()) < 3 / np.sqrt(2 * 18)
    assert abs(float(ratio.mean()) - 1) < 0.05


def test_calibrated_residuals_option(injected):
    ds, obs = injected
    cal = cal_mod.calibrate(ds, grid="accuracy", residuals="calibrated")
    np.testing.assert_allclose(obs.delta_e, cal.delta_e * abs(1 + cal.m), rtol=1e-12)
    np.testing.assert_allclose(obs.delta_e_direct, cal.delta_e_direct * abs(1 + cal.m), rtol=1e-12)
    np.testing.assert_allclose(obs.m, cal.m)
    assert cal.attrs["residuals"] == "calibrated"


def test_robust_weights_roundtrip():
    ds = synthetic_cube(60_000, seed=5, noise=NOISE, e_err_scale=0.3)
    with pytest.warns(UserWarning, match="precision grid 27 x 11"):  # 27 x 11 x 200 <= 60,000: the grid policy's
        prec = cal_mod.calibrate(ds)
    assert dict(prec.sizes) == {"mag_bin": 27, "size_bin": 11, "method": 4}
    with pytest.raises(CubeError, match="'delta_e'"):
        cal_mod.calibrate(ds, grid="accuracy", weights="robust")
    ds2 = cal_mod.with_delta_e(ds, prec)
    assert ds2.delta_e.dims == ("galaxy", "method") and ds2.delta_e.attrs["units"] == "1"
    acc = cal_mod.calibrate(ds2, grid="accuracy", weights="robust")
    assert acc.attrs["weights"] == "robust"
    big = acc.n_galaxies >= 1000
    nz = xr.DataArray([NOISE[d] for d in acc.method.values], dims="method", coords={"method": acc.method})
    assert float(abs((acc.delta_e_direct / nz).where(big) - 1).max()) < 0.1
    # each galaxy carries its precision cell's value
    j = 123
    row = prec.sel(mag_bin=prec.mag_bin[(prec.mag_bin_lo <= ds.mag[j]) & (ds.mag[j] <= prec.mag_bin_hi)],
                   size_bin=prec.size_bin[(prec.size_bin_lo <= ds["size"][j]) & (ds["size"][j] <= prec.size_bin_hi)])
    np.testing.assert_allclose(ds2.delta_e.isel(galaxy=j).values, row.delta_e.values.ravel())


def test_outside_grid_is_nan():
    ds = synthetic_cube(30_000, seed=1)
    acc = cal_mod.calibrate(ds, grid="accuracy")
    out = cal_mod.with_delta_e(ds, acc)
    outside = (ds["size"] < 0.05) | (ds["size"] > 3.0)
    assert bool(outside.any())
    assert bool(np.isnan(out.delta_e.where(outside, drop=True)).all())
    assert acc.attrs["n_galaxies_outside_grid"] == int(outside.sum())


def test_flags_excluded_and_counted():
    ds = synthetic_cube(40_000, seed=2, flag_fraction=0.1)
    cal = cal_mod.calibrate(ds, grid="accuracy")
    inside = int(ds.sizes["galaxy"] - cal.attrs["n_galaxies_outside_grid"])
    tot = (cal.n_galaxies + cal.n_excluded).sum(("mag_bin", "size_bin"))
    np.testing.assert_array_equal(tot, inside)
    flagged = int(((ds.fit_flags != 0) & (ds["size"] >= 0.05) & (ds["size"] <= 3)).sum("galaxy")[0])
    assert int(cal.n_excluded.sum(("mag_bin", "size_bin"))[0]) == flagged
    assert np.isfinite(cal.m.where(cal.n_galaxies > 500)).sum() > 0


def test_dask_equals_memory_and_no_stamps():
    eager = synthetic_cube(30_000, seed=4, noise=NOISE)
    lazy = synthetic_cube(30_000, seed=4, noise=NOISE, chunk=4096, stamps=True)
    assert lazy["e"].chunks is not None
    a = cal_mod.calibrate(eager)
    b = cal_mod.calibrate(lazy)  # the poisoned stamps raise if computed
    xr.testing.assert_identical(a, b)
    # with_delta_e stays lazy
    with raise_if_dask_computes():
        dd = cal_mod.with_delta_e(lazy, b)
    assert dd.delta_e.chunks is not None
    np.testing.assert_array_equal(dd.delta_e.values, cal_mod.with_delta_e(eager, a).delta_e.values)


def test_seeded_bootstrap():
    ds = synthetic_cube(20_000, seed=6)
    a = cal_mod.calibrate(ds, grid="accuracy", seed=11)
    b = cal_mod.calibrate(ds, grid="accuracy", seed=11)
    c = cal_mod.calibrate(ds, grid="accuracy", seed=12)
    xr.testing.assert_identical(a, b)
    assert not np.allclose(a.m_err.values, c.m_err.values, equal_nan=True)
    np.testing.assert_allclose(a.m_err, c.m_err, rtol=0.5)


def _splitmix(x):
    x = np.uint64(x)
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _poisson1_reference(z):
    """Poisson(1) inverse CDF of the 64-bit uniform z / 2^64, in exact integers."""
    from math import exp, factorial

    k, cdf = 0, exp(-1.0)
    while k < 20 and int(z) >= min(int(cdf * 2.0**64), 2**64 - 1):
        k += 1
        cdf += exp(-1.0) / factorial(k)
    return k


def test_replicate_weights_match_reference_and_are_poisson():
    from shapecube.analysis.replicates import replicate_weights

    ids = np.array([0, 1, 7, 12345, 2**40 + 3])
    got = replicate_weights(ids, 4, 42)
    for b in range(4):
        with np.errstate(over="ignore"):
            base = _splitmix(np.uint64(42) * np.uint64(1000003) + np.uint64(b))
        for j, i in enumerate(ids):
            with np.errstate(over="ignore"):
                assert got[j, b] == _poisson1_reference(_splitmix(base + np.uint64(i)))
    many = replicate_weights(np.arange(200_000), 5, 0).astype(float)
    assert abs(many.mean() - 1) < 0.01 and abs(many.var() - 1) < 0.02
    np.testing.assert_allclose(np.bincount(many.astype(int).ravel())[:4] / many.size,
                               [np.exp(-1), np.exp(-1), np.exp(-1) / 2, np.exp(-1) / 6], atol=3e-3)


def test_bootstrap_group_sums_are_weighted_sums_and_chunk_independent():
    from shapecube.analysis.replicates import bootstrap_group_sums, replicate_weights

    rng = np.random.default_rng(0)
    n, q, groups = 500, 3, 7
    lab = rng.integers(-1, groups, n)  # -1: left out
    ids = rng.permutation(10 * n)[:n]
    vals = rng.random((n, q))
    out = bootstrap_group_sums(lab, ids, np.ones(len(ids), dtype=np.int64), vals, groups, 6, 9)
    p = replicate_weights(ids, 6, 9).astype(float)  # (n, B)
    for g in range(groups):
        sel = lab == g
        np.testing.assert_allclose(out[:, 0, g], p[sel].sum(0), rtol=1e-13)
        np.testing.assert_allclose(out[:, 1:, g], p[sel].T @ vals[sel], rtol=1e-12)
    # any split of the entries into chunks adds up to the same sums
    parts = sum(bootstrap_group_sums(lab[s], ids[s], np.ones(len(ids[s]), dtype=np.int64), vals[s], groups, 6, 9)
                for s in (slice(0, 123), slice(123, 400), slice(400, None)))
    np.testing.assert_allclose(parts, out, rtol=1e-12)


def test_wls_line_matches_polyfit():
    rng = np.random.default_rng(1)
    x = rng.normal(size=20)
    sig = rng.uniform(0.5, 2, 20)
    y = 1.3 * x + 0.2 + sig * rng.normal(size=20)
    slope, icpt, vs, vi, cov = core.wls_line(x, y, sig)
    p, pcov = np.polyfit(x, y, 1, w=1 / sig, cov="unscaled")
    np.testing.assert_allclose([slope, icpt], p, rtol=1e-10)
    np.testing.assert_allclose([[vs, cov], [cov, vi]], pcov, rtol=1e-10)


def test_bad_input():
    ds = synthetic_cube(8000, seed=1)
    with pytest.raises(CubeError, match="'e'"):
        cal_mod.calibrate(ds.drop_vars("e"))
    with pytest.raises(CubeError, match="'e_err'"):
        cal_mod.calibrate(ds.drop_vars("e_err"))
    small = ds.isel(galaxy=slice(0, 5000))
    with pytest.raises(CubeError, match="7200"):  # the paper's grid asked for explicitly
        cal_mod.calibrate(small, edges=grids.grid_edges("precision", small.mag.values, small["size"].values))
    with pytest.raises(CubeError, match="needs at least 20.*edges="):
        cal_mod.calibrate(ds.isel(galaxy=slice(0, 10)))
    with pytest.raises(ConfigError, match="grid"):
        cal_mod.calibrate(ds, grid="coarse")
    with pytest.raises(ConfigError, match="weights"):
        cal_mod.calibrate(ds, weights="magic")
    with pytest.raises(ConfigError):
        cal_mod.calibrate(ds, edges=([20, 19], [0.1, 1.0]))


def test_methods_subset_and_edges():
    ds = synthetic_cube(20_000, seed=7)
    cal = cal_mod.calibrate(ds, methods=["jointpix", "lsst"], edges=([20, 22.5, 25.2], [0.05, 0.3, 3.0]))
    assert list(cal.method.values) == ["jointpix", "lsst"]
    assert dict(cal.sizes) == {"mag_bin": 2, "size_bin": 2, "method": 2}
    full = cal_mod.calibrate(ds, edges=([20, 22.5, 25.2], [0.05, 0.3, 3.0]))
    # same entries and bins: the shared-resampling bootstrap gives the same m for a method
    np.testing.assert_allclose(cal.m.sel({"method": "lsst"}), full.m.sel({"method": "lsst"}))


def test_accessor_against_the_reference_estimator():
    """ds.shapecube.calibrate / with_delta_e against an independent reference: the frozen
    estimator of tests/analysis/calibrate_reference.py (given the bootstrap's sigma_g, the one
    input it cannot share: its resampling differs) and a plain numpy lookup of each galaxy's cell."""
    import calibrate_reference as ref  # tests/ is on sys.path (rootdir conftest)

    ds = synthetic_cube(6000, seed=8, flag_fraction=0.05)
    me, se = np.array([20.0, 23.5, 25.2]), np.array([0.05, 0.4, 3.0])
    cal = ds.shapecube.calibrate(edges=(me, se), seed=3)
    cell = grids.cell_index(ds.mag.values, ds["size"].values, me, se)
    e, err, g, et = ds.e.values, ds.e_err.values, ds.g_true.values, ds.e_true.values
    good = np.isfinite(e).all(-1) & np.isfinite(err) & (ds.fit_flags.values == 0) & (cell >= 0)[:, None]
    sb = core.shear_bins(cell, g, 4, 20)
    label = np.where(sb >= 0, cell[:, None] * 20 + sb, -1)
    sums = core.bin_sums(label, core.entry_terms(g, et, e, err, good, None), 80).reshape(4, 20, e.shape[1], -1)
    boot = core.bootstrap_sums(label, core.bootstrap_columns(e, et, err, good, None), 80, 50, 3)
    sigma_g = core.bootstrap_sigma(boot.reshape(50, 4, 20, -1), core.shear_bin_means(sums)[3])
    want = ref.calibrate_arrays(cell, g, et, e, err, good, 4, seed=3, sigma_g=sigma_g)
    for key in ("m", "m_err", "c", "c_err", "delta_e", "delta_e_direct", "n_galaxies"):
        got = cal[key].transpose("mag_bin", "size_bin", "method").values.reshape(4, -1)
        assert np.isfinite(got).all(), key
        np.testing.assert_allclose(got, want[key], rtol=1e-12, atol=1e-14, err_msg=key)
    # each galaxy's delta_e is its cell's; NaN outside the grid
    de = ds.shapecube.with_delta_e(cal)["delta_e"].transpose("galaxy", "method").values
    lookup = np.where((cell >= 0)[:, None], want["delta_e"][np.maximum(cell, 0)], np.nan)
    np.testing.assert_allclose(de, lookup, rtol=1e-12, atol=1e-14)
    assert (cell < 0).any() and np.isnan(de[cell < 0]).all()


def test_small_cube_gets_the_grid_policys_grid_and_says_so():
    """calibrate() on a cube too small for the paper's grids takes the grid policy's
    (grids.grid_policy, as `shapecube report` does), says so in attrs and a warning pointing at
    the caller; >= 200 galaxies per cell (grids.MIN_PER_CELL) decide the shape."""
    ds = synthetic_cube(5000, seed=1)
    with pytest.warns(UserWarning, match="coarse grids for 5,000 galaxies: precision grid 7 x 3") as rec:
        cal = ds.shapecube.calibrate()
    assert all(w.filename == __file__ for w in rec), [w.filename for w in rec]  # the caller, not accessor.py
    assert (cal.sizes["mag_bin"], cal.sizes["size_bin"]) == (7, 3)  # 7 x 3 x 200 <= 5000 < 8 x 3 x 200
    assert cal.attrs["grid"] == "coarse" and cal.attrs["grid_shape"] == "7 x 3"
    assert "72,000" in cal.attrs["grid_note"]
    # 8,000 galaxies: 10 x 4 (40 cells x 200), as the report chooses, not the paper's 30 x 12
    with pytest.warns(UserWarning, match="precision grid 10 x 4"):
        mid = cal_mod.calibrate(synthetic_cube(8000, seed=2))
    assert (mid.sizes["mag_bin"], mid.sizes["size_bin"]) == (10, 4)
    # accuracy: 4 x 6 from 24 x 200 galaxies inside its range, 2 x 2 from 800, one cell below
    inside = lambda c: int((grids.cell_index(c.mag.values, c["size"].values, grids.ACCURACY_MAG_EDGES,  # noqa: E731
                                             grids.ACCURACY_SIZE_EDGES) >= 0).sum())
    small = ds.isel(galaxy=slice(0, 400))
    assert 20 <= inside(small) < 800
    with pytest.warns(UserWarning, match="accuracy grid 1 x 1"):
        acc = cal_mod.calibrate(small, grid="accuracy")
    assert (acc.sizes["mag_bin"], acc.sizes["size_bin"]) == (1, 1)
    assert inside(ds) >= 800
    acc = cal_mod.calibrate(ds, grid="accuracy")
    assert (acc.sizes["mag_bin"], acc.sizes["size_bin"]) == ((4, 6) if inside(ds) >= 4800 else (2, 2))


def test_grid_policy_rule_and_its_limits():
    """The rule by hand: the largest ~30:12 precision grid with >= 200 galaxies per cell; one
    cell down to 20 galaxies (20 shear bins); below that the product is left out, and the note
    says how many galaxies it needs."""
    rng = np.random.default_rng(0)

    def truth(n):
        return rng.uniform(20.5, 25.0, n), 10 ** rng.uniform(np.log10(0.1), np.log10(2.0), n)

    assert grids.grid_policy(*truth(72_000)).labels == {"precision": "precision", "accuracy": "accuracy"}
    assert grids.grid_policy(*truth(72_000)).note == ""
    for n, shape in ((71_999, (29, 12)), (8000, (10, 4)), (400, (2, 1)), (199, (1, 1)), (20, (1, 1))):
        choice = grids.grid_policy(*truth(n))
        assert choice.shape("precision") == shape, n
        n_mag, n_size = shape
        assert n >= 200 * n_mag * n_size or shape == (1, 1), n  # every cell can hold 200
    tiny = grids.grid_policy(*truth(19))
    assert not tiny.available("precision") and not tiny.available("accuracy")
    assert tiny.needs == {"precision": 20, "accuracy": 20}
    assert "needs at least 20 galaxies" in tiny.note and "\n" not in tiny.note
    with pytest.raises(CubeError, match="too few for any precision grid"):
        tiny.edges_of("precision")
    asked = grids.grid_policy(*truth(30), precision_grid=(1, 1))
    assert asked.shape("precision") == (1, 1) and asked.labels["precision"] == "asked"
    assert not grids.grid_policy(*truth(30), precision_grid=(2, 1)).available("precision")  # 40 needed


def test_bootstrap_weight_of_a_counted_entry_is_poisson_of_its_count():
    # an entry counted c times (an outer bootstrap's frequency weight) must resample like c
    # entries: weight ~ Poisson(c) (mean c, variance c), not c x Poisson(1) (variance c^2)
    from shapecube.analysis.replicates import bootstrap_group_sums

    n, B = 20_000, 8
    ids = np.arange(n) * 2
    lab = np.zeros(n, dtype=np.int64)
    vals = np.ones((n, 1))
    for c in (0, 1, 3):
        w = np.stack([bootstrap_group_sums(lab[i:i + 1], ids[i:i + 1], np.array([c]), vals[i:i + 1], 1, B, 5)[:, 0, 0]
                      for i in range(0, n, 10)])
        assert w.mean() == pytest.approx(c, abs=0.05 + 0.02 * c)
        assert w.var() == pytest.approx(c, abs=0.08 + 0.05 * c)
    # count 1 is exactly the plain replicate weight of the entry
    one = bootstrap_group_sums(lab, ids, np.ones(n, dtype=np.int64), vals, 1, B, 5)
    from shapecube.analysis.replicates import replicate_weights

    np.testing.assert_array_equal(one[:, 0, 0], replicate_weights(ids, B, 5).astype(float).sum(0))
