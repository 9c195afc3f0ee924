import json

import galsim
import numpy as np
import pytest
import xarray as xr

import shapecube as sc
from shapecube.sim.drawing import draw_stamp, galaxy_profile
from shapecube.sim.stamps import SimConfig, _stamp_block, simulate


@pytest.fixture(scope="module")
def small_cube():
    return simulate(24, seed=11, chunk=8).compute()


def _profile(survey, mag=22.0, size=0.4, n=1.0, e=(0.2, -0.1)):
    return galaxy_profile(size, n, float(np.hypot(*e)), np.array(e), survey.electrons(mag))


@pytest.mark.parametrize("n,size", [(1.0, 0.3), (0.5, 0.6), (4.0, 0.2)])
def test_noiseless_flux_same_in_both_surveys(n, size):
    mag = 22.3
    totals = []
    for s in (sc.LSST, sc.EUCLID):
        _, noiseless = draw_stamp(s, _profile(s, mag, size, n), seed=None)
        totals.append(noiseless.sum() / s.electrons_per_flux_unit * s.pixel_area)
    F = 10 ** (-0.4 * (mag - 24))
    assert totals[0] == pytest.approx(totals[1], rel=0.01)
    assert totals[1] == pytest.approx(F, rel=0.01)


def test_lsst_noise_matches_weights():
    s = sc.LSST
    resid = []
    for seed in range(20):
        noisy, noiseless = draw_stamp(s, _profile(s, 24.0), seed=seed + 1, method="fft")
        resid.append((noisy - noiseless) / s.electrons_per_flux_unit)
    resid = np.array(resid)
    w = s.electrons_per_flux_unit**2 / s.sky_electrons  # the default (sky-only) weight
    chi2 = np.mean(w * resid**2)
    # the source adds < 1% variance at m = 24 against this sky; 20 x 1024 pixels -> 1% scatter
    assert chi2 == pytest.approx(1.0, abs=0.04)
    assert abs(resid.mean()) < 4 * resid.std() / np.sqrt(resid.size)


@pytest.mark.parametrize("n,size", [(1.0, 0.3), (4.0, 0.25)])
def test_euclid_photon_shooting_matches_reference(n, size):
    """Photon-shot Euclid stamps average to an accurate FFT reference drawing (tight GalSim
    accuracy settings) and their scatter is Poisson of source + sky."""
    s = sc.EUCLID
    gal = _profile(s, 21.5, size, n)
    accurate = galsim.GSParams(folding_threshold=1e-4, maxk_threshold=1e-4, maximum_fft_size=16384)
    ref = galsim.Convolve(gal, galsim.Gaussian(sigma=s.psf_sigma), gsparams=accurate).drawImage(
        nx=64, ny=64, scale=s.pixel_scale).array
    k = 60
    stack = np.array([draw_stamp(s, gal, seed=100 + i)[0] for i in range(k)])
    var = ref.clip(0) + s.sky_electrons
    pull = (stack.mean(0) - ref) / np.sqrt(var / k)
    assert abs(pull.mean()) < 0.05 and pull.std() == pytest.approx(1.0, abs=0.05)
    assert stack.mean(0).sum() == pytest.approx(ref.sum(), rel=0.005)


def test_concentrated_profiles_are_bounded():
    # n = 6, hlr 2": FFT would be seconds and GBs for Euclid; photon shooting stays cheap
    gal = _profile(sc.EUCLID, 20.5, 2.0, 6.0, (0.1, 0.0))
    noisy, _ = draw_stamp(sc.EUCLID, gal, seed=3)
    assert noisy.shape == (64, 64) and np.isfinite(noisy).all()


def test_cube_schema(small_cube):
    ds = small_cube
    assert ds.sizes["lsst_y"] == 32 and ds.sizes["euclid_x"] == 64
    for name, var in ds.variables.items():
        assert "units" in var.attrs and "long_name" in var.attrs, name
    assert ds.image_lsst.dtype == np.float32
    cfg = SimConfig.from_dict(json.loads(ds.attrs["simulation_config"]))
    assert cfg.euclid == sc.EUCLID and ds.attrs["seed"] == 11
    # galaxies are centred and the total flux is F (bright ones, noise-limited)
    F = (ds.image_euclid.sum(("euclid_y", "euclid_x")) * sc.EUCLID.pixel_area).values
    bright = ds.mag.values < 23
    np.testing.assert_allclose(F[bright], ds.flux.values[bright], rtol=0.15)


def test_lazy_and_reproducible(small_cube):
    lazy = simulate(24, seed=11, chunk=8)
    assert lazy.image_lsst.chunks[0] == (8, 8, 8)
    xr.testing.assert_identical(simulate(24, seed=11, chunk=8).compute(), small_cube)
    # other chunking, same galaxies
    np.testing.assert_array_equal(simulate(24, seed=11, chunk=5).image_euclid.values, small_cube.image_euclid.values)
    # one chunk recomputed alone equals the same chunk of the full run, bit for bit
    block = lazy.isel(galaxy=slice(8, 16))[["mag", "size", "sersic_n", "e_true", "e_lensed"]].compute()
    alone = _stamp_block(block, 11, lazy.attrs["simulation_config"])
    for v in ("image_lsst", "weight_lsst", "image_euclid", "weight_euclid"):
        np.testing.assert_array_equal(alone[v].values, small_cube[v].values[8:16])
    other = simulate(24, seed=12, chunk=8).image_lsst.values
    assert not np.array_equal(other, small_cube.image_lsst.values)


def test_source_variance_option():
    cfg = SimConfig(weight_includes_source=True)
    ds = simulate(4, seed=1, chunk=4, config=cfg).compute()
    base = simulate(4, seed=1, chunk=4).compute()
    np.testing.assert_array_equal(ds.image_lsst.values, base.image_lsst.values)
    assert (ds.weight_lsst.values <= base.weight_lsst.values).all()
    assert (ds.weight_lsst.values < base.weight_lsst.values).any()


@pytest.mark.parametrize("kw,match", [({"n_galaxies": 0}, "n_galaxies"), ({"n_galaxies": -5}, "n_galaxies"),
                                      ({"chunk": 0}, "chunk"), ({"seed": -1}, "seed")])
def test_bad_arguments(kw, match):
    args = {"n_galaxies": 4, "seed": 1, "chunk": 2} | kw
    with pytest.raises(sc.ConfigError, match=match):
        simulate(**args)


def test_missing_catalogue_refused(tmp_path):
    with pytest.raises(sc.CatalogueError, match="does not exist"):
        simulate(4, config=SimConfig(catalogue=str(tmp_path / "missing.fits")))


def _moments_T(image: np.ndarray) -> float:
    """Unweighted second-moment size Ixx + Iyy (pixels^2) of a noiseless image, by brute force."""
    y, x = np.indices(image.shape, dtype=float)
    f = image.sum()
    xc, yc = (image * x).sum() / f, (image * y).sum() / f
    return float((image * ((x - xc) ** 2 + (y - yc) ** 2)).sum() / f)


def test_size_convention_scales_the_area_by_one_over_q():
    # an exponential's second moments scale with hlr^2; the area-preserving shear keeps the ratio,
    # so major_axis / circularised = 1 / q exactly (up to the drawing's truncation)
    e_abs = 0.5
    q = (1 - e_abs) / (1 + e_abs)
    e = (0.3, 0.4)  # |e| = 0.5
    kw = dict(nx=300, ny=300, scale=0.01, method="no_pixel")
    circ = galaxy_profile(0.1, 1.0, e_abs, e, 1.0).drawImage(**kw).array
    major = galaxy_profile(0.1, 1.0, e_abs, e, 1.0, size_convention="major_axis").drawImage(**kw).array
    assert _moments_T(major) / _moments_T(circ) == pytest.approx(1 / q, rel=0.01)
    # round galaxies: the two conventions are the same profile
    a = galaxy_profile(0.3, 1.0, 0.0, (0.0, 0.0), 1.0).drawImage(**kw).array
    b = galaxy_profile(0.3, 1.0, 0.0, (0.0, 0.0), 1.0, size_convention="major_axis").drawImage(**kw).array
    np.testing.assert_array_equal(a, b)
    with pytest.raises(sc.ConfigError, match="size_convention"):
        galaxy_profile(0.3, 1.0, 0.0, (0.0, 0.0), 1.0, size_convention="minor")
    with pytest.raises(sc.ConfigError, match="size_convention"):
        SimConfig(size_convention="circular")
