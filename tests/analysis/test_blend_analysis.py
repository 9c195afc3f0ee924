"""shapecube.analysis.blends: the per-bin m, c, delta_e against a brute-force least-squares fit,
the recovery of a known model, the paired reference, nearest neighbours against a brute-force
minimum-image search, detection fractions against counts, and the refusals."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from shapecube.analysis.blends import bin_statistics, blending, detection_fractions, nearest_neighbour
from shapecube.errors import ConfigError, CubeError
from shapecube.schema import encode_setting

METHODS = ["lsst", "euclid", "catcomb", "jointpix"]


def _cube(n=4000, scene="pairs", per=2, seed=1, m=(0.0, 0.0, 0.0, 0.0), c=(0.0, 0.0), sigma=(0.3, 0.2, 0.15, 0.12),
          side=10.0, shared_noise=None):
    """A synthetic fitted cube of n galaxies in scenes of ``per``: e - e_true = (1 + m) g + c + N(0, sigma)."""
    rng = np.random.default_rng(seed)
    g = rng.normal(0, 0.05, (n, 2))
    e_true = rng.normal(0, 0.25, (n, 2))
    pos = rng.uniform(-side / 2, side / 2, (n, 2))
    flux, source_id = rng.uniform(1, 10, n), rng.integers(0, 10**6, n)
    eta = rng.normal(0, 1, (n, 2)) if shared_noise is None else shared_noise
    e = np.stack([e_true + (1 + m[j]) * g + np.asarray(c) + sigma[j] * eta for j in range(4)], axis=1)
    ds = xr.Dataset(
        {"e": (("galaxy", "method", "component"), e), "e_true": (("galaxy", "component"), e_true),
         "g_true": (("galaxy", "component"), g), "fit_flags": (("galaxy", "method"), np.zeros((n, 4), np.int32)),
         "scene": ("galaxy", np.arange(n) // per), "scene_role": ("galaxy", np.arange(n) % per),
         "position": (("galaxy", "component"), pos), "psf_fwhm_lsst": ("galaxy", np.full(n, 0.7)),
         "flux": ("galaxy", flux), "source_id": ("galaxy", source_id)},
        coords={"galaxy": np.arange(n), "method": METHODS, "component": [1, 2]},
        attrs={"simulation_config": encode_setting({"scene": scene}), "scene_tile_side": side, "seed": seed},
    )
    return ds


def _lstsq(d, g):
    """Brute force: stack both components, regress d on [g, 1_k=1, 1_k=2] with numpy's lstsq."""
    n = len(d)
    a = np.zeros((2 * n, 3))
    a[:n, 0], a[n:, 0] = g[:, 0], g[:, 1]
    a[:n, 1], a[n:, 2] = 1, 1
    y = np.concatenate([d[:, 0], d[:, 1]])
    coef, res, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    return coef[0] - 1, coef[1:], np.sqrt(resid @ resid / (2 * n - 3))


def test_bin_statistics_equals_brute_force_least_squares():
    rng = np.random.default_rng(4)
    n = 500
    g = rng.normal(0, 0.05, (n, 2))
    d = 1.03 * g + [0.01, -0.02] + rng.normal(0, 0.2, (n, 2))
    usable = rng.random(n) > 0.1
    draws = rng.multinomial(n, np.full(n, 1 / n), size=3).astype(float)
    r = bin_statistics(d, g, usable, draws)
    m, c, de = _lstsq(d[usable], g[usable])
    assert r["m"] == pytest.approx(m, rel=1e-10) and np.allclose(r["c"], c, rtol=1e-10)
    assert r["delta_e"] == pytest.approx(de, rel=1e-10)
    # a replicate is the weighted fit: the same as the brute force on the rows repeated by their counts
    rows = np.repeat(np.arange(n), draws[1].astype(int))
    rows = rows[usable[rows]]
    m1, c1, de1 = _lstsq(d[rows], g[rows])
    assert r["m_rep"][1] == pytest.approx(m1, rel=1e-9) and np.allclose(r["c_rep"][1], c1, rtol=1e-9)
    assert r["delta_e_rep"][1] == pytest.approx(de1, rel=1e-9)


def test_known_model_recovered_within_bootstrap_errors():
    m, c, sigma = (0.05, -0.03, 0.0, 0.02), (2e-3, -1e-3), (0.3, 0.2, 0.15, 0.12)
    ds = _cube(n=20000, m=m, c=c, sigma=sigma)
    out = blending(ds, by="separation", edges=[0, 1e3], n_bootstrap=200)
    assert out["delta_e"].dims == ("bin", "method") and out["c"].dims == ("bin", "method", "component")
    for j, meth in enumerate(METHODS):
        row = out.sel({"method": meth}).isel(bin=0)
        assert abs(float(row["m"]) - m[j]) < 4 * float(row["m_err"])
        assert np.all(np.abs(row["c"].values - c) < 4 * row["c_err"].values)
        assert abs(float(row["delta_e"]) - sigma[j]) < 4 * float(row["delta_e_err"])
        # the bootstrap error of an rms of 2n normal residuals: sigma / sqrt(4 n)
        assert float(row["delta_e_err"]) == pytest.approx(sigma[j] / np.sqrt(4 * 20000), rel=0.25)
    gain = float(out["jointpix_gain"][0])
    assert abs(gain - (0.15 - 0.12) / 0.12) < 4 * float(out["jointpix_gain_err"][0])
    assert out["delta_e"].attrs["units"] == "1" and out["bin"].attrs["units"] == "LSST PSF FWHM"


def test_reference_gives_a_paired_inflation():
    base = _cube(n=6000, seed=2)
    noise = np.random.default_rng(9).normal(0, 1, (6000, 2))
    blended = _cube(n=6000, seed=2, sigma=(0.36, 0.24, 0.18, 0.144), shared_noise=noise)  # 1.2x
    iso = _cube(n=6000, seed=2, shared_noise=noise)
    out = blending(blended, edges=[0, 1e3], reference=iso, n_bootstrap=100)
    infl = out["inflation"].isel(bin=0).values
    assert np.allclose(infl, 1.2, rtol=1e-10)  # the same noise: exactly the ratio of the sigmas
    assert np.all(out["inflation_err"].values < 1e-8)  # paired: the ratio does not scatter
    assert np.allclose(out["jointpix_gain"].values, out["jointpix_gain_ref"].values)
    assert np.array_equal(base["source_id"].values, iso["source_id"].values)
    other = _cube(n=6000, seed=3)
    with pytest.raises(CubeError, match="same galaxies"):
        blending(blended, reference=other)


def test_flagged_fits_are_excluded_and_counted():
    ds = _cube(n=3000)
    flags = ds["fit_flags"].values.copy()
    flags[:100, 3] = 1 << 10
    ds["fit_flags"] = (("galaxy", "method"), flags)
    e = ds["e"].values.copy()
    e[:100, 3] = 5.0  # garbage that must not enter
    ds["e"] = (("galaxy", "method", "component"), e)
    out = blending(ds, edges=[0, 1e3], n_bootstrap=10).isel(bin=0)
    assert int(out["n_excluded"].sel({"method": "jointpix"})) == 100
    assert int(out["n_galaxies"].sel({"method": "jointpix"})) == 2900
    assert int(out["n_galaxies"].sel({"method": "lsst"})) == 3000
    assert float(out["delta_e"].sel({"method": "jointpix"})) < 0.2


def _brute_neighbours(scene, pos, side):
    n = len(scene)
    idx, dist = np.full(n, -1), np.full(n, np.inf)
    for i in range(n):
        for j in range(n):
            if i == j or scene[i] != scene[j]:
                continue
            best = np.inf
            for sx in (-1, 0, 1) if side else (0,):
                for sy in (-1, 0, 1) if side else (0,):
                    best = min(best, np.hypot(*(pos[j] + (sx * (side or 0), sy * (side or 0)) - pos[i])))
            if best < dist[i]:
                idx[i], dist[i] = j, best
    return idx, dist


@pytest.mark.parametrize("side", [None, 10.0])
def test_nearest_neighbour_against_brute_force(side):
    rng = np.random.default_rng(5)
    scene = rng.permutation(np.repeat(np.arange(7), 5))  # scenes in any row order
    scene[0] = 99  # a galaxy alone in its scene
    pos = rng.uniform(-5, 5, (scene.size, 2))
    idx, dist = nearest_neighbour(scene, pos, side)
    bidx, bdist = _brute_neighbours(scene, pos, side)
    assert np.array_equal(idx, bidx) and np.allclose(dist, bdist)
    assert idx[0] == -1 and dist[0] == np.inf


def test_flux_ratio_and_separation_axes():
    ds = _cube(n=400, scene="pairs")
    out = blending(ds, by="flux_ratio", n_bootstrap=5)
    f = ds["flux"].values
    ratio = np.where(np.arange(400) % 2 == 0, np.roll(f, -1) / f, np.roll(f, 1) / f)
    counts = np.histogram(ratio, bins=np.r_[out["bin_lo"].values, out["bin_hi"].values[-1]])[0]
    assert np.array_equal(out["n_galaxies"].sel({"method": "lsst"}).values, counts)
    sep = blending(ds, by="separation", edges=[0, 2, 4, 100], n_bootstrap=5)
    d = np.hypot(*(ds["position"].values[0::2] - ds["position"].values[1::2]).T) / 0.7
    assert int(sep["n_galaxies"].sel({"method": "lsst"}).sum()) == 400
    assert int(sep["n_galaxies"].sel({"method": "lsst"}).isel(bin=0)) == 2 * int((d < 2).sum())


def test_detection_fractions_count_outcomes():
    ds = _cube(n=1000)
    rng = np.random.default_rng(3)
    for cat in ("lsst", "euclid", "joint"):
        ds[f"detection_{cat}"] = ("galaxy", rng.choice([0, 1, 2], 1000, p=[0.8, 0.15, 0.05]).astype(np.int8))
    fr = detection_fractions(ds)
    for cat in ("lsst", "euclid", "joint"):
        v = ds[f"detection_{cat}"].values
        assert float(fr[f"fraction_blended_{cat}"]) == (v == 1).mean()
        assert float(fr[f"fraction_undetected_{cat}"]) == (v == 2).mean()
    binned = blending(ds, edges=[0, 3, 1e3], n_bootstrap=5)
    assert binned["fraction_blended_joint"].dims == ("bin",)


def test_refusals():
    ds = _cube(n=100)
    with pytest.raises(ConfigError, match="edges"):
        blending(ds, by="separation", edges=[1, 0.5])
    with pytest.raises(ConfigError, match="edges are needed"):
        blending(ds, by="flux")
    with pytest.raises(CubeError, match="cannot bin by"):
        blending(ds, by="nonsense", edges=[0, 1])
    with pytest.raises(CubeError, match="no scenes"):
        blending(ds.drop_vars(["scene"]), by="separation")
    with pytest.raises(CubeError, match="not in this cube"):
        blending(ds, methods=["lsst", "hsc"])
    with pytest.raises(ConfigError, match="n_bootstrap"):
        blending(ds, n_bootstrap=1)


def test_on_a_fitted_pairs_cube_against_its_isolated_twin():
    """The same seed and galaxy count, isolated and in pairs: the same galaxies (the reference
    check passes on real cubes), and the accessor equals the function."""
    from shapecube.fit.config import FitConfig
    from shapecube.fit.cube import fit_cube
    from shapecube.sim.stamps import SimConfig, simulate

    tiny = dict(nwalkers=12, nburn=30, nsteps=30, thin=1, sampler="stretch")  # long enough for unflagged fits
    pairs = fit_cube(simulate(8, seed=3, chunk=4, config=SimConfig(scene="pairs", pair_separation=[0.5, 1.5])),
                     FitConfig(deblend="multi", **tiny)).compute()
    iso = fit_cube(simulate(8, seed=3, chunk=4), FitConfig(**tiny)).compute()
    out = pairs.shapecube.blending(edges=[0, 10], reference=iso, n_bootstrap=5)
    same = blending(pairs, edges=[0, 10], reference=iso, n_bootstrap=5)
    xr.testing.assert_identical(out, same)
    flagged = int((pairs["fit_flags"].sel({"method": "jointpix"}) != 0).sum())
    assert int(out["n_excluded"].sel({"method": "jointpix"}).sum()) == flagged
    assert int(out["n_galaxies"].sel({"method": "jointpix"}).sum()) <= 8 - flagged
    assert np.isfinite(out["inflation"].sel({"method": "lsst"})).all()
    primaries = blending(pairs, edges=[0, 10], roles=(0,), n_bootstrap=5)
    assert int(primaries["n_galaxies"].sel({"method": "lsst"}).sum()) <= 4


def test_mad_precision_is_blind_to_a_few_catastrophic_fits():
    n = 20000
    clean = _cube(n=n, seed=6)
    rng = np.random.default_rng(8)
    e = clean["e"].values.copy()
    bad = rng.random(n) < 0.03  # 3% of fits off by ~0.5: a swapped neighbour's shape
    e[bad] += rng.normal(0, 0.5, (bad.sum(), 4, 2))
    dirty = clean.copy()
    dirty["e"] = (("galaxy", "method", "component"), e)
    out = blending(dirty, edges=[0, 1e3], reference=clean, n_bootstrap=50).isel(bin=0)
    # brute force of the MAD about the least-squares line, both components pooled
    d = e[:, 3] - clean["e_true"].values
    m, c, _ = _lstsq(d, clean["g_true"].values)
    eta = (d - (1 + m) * clean["g_true"].values - c).ravel()
    assert float(out["delta_e_mad"].sel({"method": "jointpix"})) == pytest.approx(
        1.4826 * np.median(np.abs(eta - np.median(eta))), rel=1e-10)
    rms, mad = out["inflation"].sel({"method": "jointpix"}), out["inflation_mad"].sel({"method": "jointpix"})
    # the outliers drive the rms: sqrt(0.12^2 + 0.03 x 0.5^2) / 0.12 expected
    assert float(rms) == pytest.approx(np.sqrt(0.12**2 + 0.03 * 0.25) / 0.12, abs=0.05)
    assert abs(float(mad) - 1) < 0.05  # the MAD barely moves
