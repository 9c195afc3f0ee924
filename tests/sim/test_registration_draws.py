"""Each survey's frame registered on the sky with its own sub-pixel offset and pixel-grid rotation
(issue 21 item 3, docs/decisions.md#registration): the stamps against GalSim's own drawing of the
galaxy rotated and shifted by hand, the draws' streams and ranges, the error of the fitter's offset,
the settings. The defaults' bit-identity is tests/store/test_store_digests.py."""

import math

import galsim
import numpy as np
import pytest
from scipy import stats

from shapecube import settings
from shapecube.errors import ConfigError
from shapecube.schema import WCS_VARIABLES
from shapecube.sim.drawing import draw_stamp, galaxy_profile
from shapecube.sim.psf import galsim_psf
from shapecube.sim.stamps import SimConfig, simulate, wcs_truth
from shapecube.sim.survey import EUCLID, LSST

RANDOM = SimConfig(registration="random")


@pytest.mark.parametrize("survey", [LSST, EUCLID], ids=["lsst", "euclid"])
def test_an_offset_stamp_is_galsims_profile_shifted_in_arcsec(survey):
    """draw_stamp's offset (pixels, drawImage's) against the profile shifted by hand in arcsec."""
    h = survey.pixel_scale
    gal = galsim.Sersic(n=1.5, half_light_radius=0.5, flux=1e4).shear(g1=0.2, g2=-0.1).rotate(-1.1 * galsim.radians)
    off = np.array([0.31, -0.42])
    got, _ = draw_stamp(survey, gal, None, offset=off)
    by_hand = galsim.Convolve(gal.shift(off[0] * h, off[1] * h), galsim_psf(survey))
    ref = by_hand.drawImage(nx=survey.stamp_size, ny=survey.stamp_size, scale=h, method="auto").array
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6 * ref.max())
    unshifted, _ = draw_stamp(survey, gal, None)
    assert np.abs(unshifted - ref).max() > 0.05 * ref.max()


def test_the_moments_of_a_rotated_offset_stamp_are_the_rotated_shape_at_the_offset():
    """A Gaussian galaxy of shape g through a round PSF, in a frame rotated by theta: adaptive
    moments of the stamp find the centroid at the offset and the shape g exp(-2 i theta)."""
    survey = EUCLID.replace(stamp_size=96)
    h = survey.pixel_scale
    g = 0.3 * np.exp(2j * 0.4)
    theta, off = 2.2, np.array([0.27, -0.38])
    gal = galsim.Gaussian(sigma=0.4, flux=1e4).shear(g1=g.real, g2=g.imag)
    img, _ = draw_stamp(survey, gal.rotate(-theta * galsim.radians), None, offset=off)
    res = galsim.ImageD(img, scale=h).FindAdaptiveMom()
    centre = np.array([res.moments_centroid.x, res.moments_centroid.y]) - (1 + 0.5 * (survey.stamp_size - 1))
    np.testing.assert_allclose(centre, off, atol=1e-3)
    # the PSF-convolved shape: the galaxy's covariance plus the round PSF's
    T = 2 * 0.4**2 * (1 + abs(g) ** 2) / (1 - abs(g) ** 2)
    d = 2 * g / (1 + abs(g) ** 2) * np.exp(-2j * theta)
    ixx, ixy, iyy = T / 2 * (1 + d.real) + survey.psf_sigma**2, T / 2 * d.imag, T / 2 * (1 - d.real) + survey.psf_sigma**2
    chi = complex(ixx - iyy, 2 * ixy) / (ixx + iyy)
    expected = chi / (1 + math.sqrt(1 - abs(chi) ** 2))
    assert abs(complex(res.observed_shape.g1, res.observed_shape.g2) - expected) < 2e-3


def test_cube_stamps_are_the_galaxy_rotated_and_shifted_in_each_frame():
    """The cube's noisy stamps against GalSim's drawing by hand from the recorded truth (the galaxy
    rotated by -theta, shifted in arcsec, the PSF unrotated): chi^2 per pixel ~ 1, while the aligned
    drawing of the same galaxy is far off."""
    cube = simulate(8, seed=4, chunk=4, config=RANDOM).compute()
    k = int(np.argmin(cube.mag.values))  # the brightest: the misregistered model is far off
    e_abs = float(np.hypot(*cube.e_true.values[k]))
    for name, survey in (("lsst", LSST), ("euclid", EUCLID)):
        h = survey.pixel_scale
        gal = galaxy_profile(cube["size"].values[k], cube.sersic_n.values[k], e_abs, cube.e_lensed.values[k],
                             float(cube.flux.values[k]))  # F0: the stamps' unit
        theta = float(cube[f"wcs_rotation_{name}"].values[k])
        dx, dy = cube[f"wcs_offset_{name}"].values[k]
        psf = galsim_psf(survey, float(cube[f"psf_fwhm_{name}"].values[k]))
        n = survey.stamp_size

        def chi2(profile):
            m = galsim.Convolve(profile, psf).drawImage(nx=n, ny=n, scale=h, method="auto").array / h**2
            d, w = cube[f"image_{name}"].values[k], cube[f"weight_{name}"].values[k]
            return float(np.mean(w * (d - m) ** 2))

        good = chi2(gal.rotate(-theta * galsim.radians).shift(dx, dy))
        aligned = chi2(gal)
        assert 0.7 < good < 1.5, (name, good)
        assert aligned > 2 * good, (name, good, aligned)


def test_draws_are_reproducible_per_galaxy_and_uniform_in_their_ranges():
    big = wcs_truth(RANDOM, 9, 3000)
    small = wcs_truth(RANDOM, 9, 50)
    for key in small:
        np.testing.assert_array_equal(big[key][:50], small[key])  # per galaxy, not per run
    assert not np.array_equal(wcs_truth(RANDOM, 10, 50)["wcs_rotation_lsst"], small["wcs_rotation_lsst"])
    for name, survey in (("lsst", LSST), ("euclid", EUCLID)):
        px = big[f"wcs_offset_{name}"] / survey.pixel_scale
        theta = big[f"wcs_rotation_{name}"]
        assert px.min() >= -0.5 and px.max() < 0.5 and theta.min() >= 0 and theta.max() < 2 * math.pi
        for sample, lo, width in ((px[:, 0], -0.5, 1.0), (px[:, 1], -0.5, 1.0), (theta, 0.0, 2 * math.pi)):
            assert stats.kstest(sample, "uniform", args=(lo, width)).pvalue > 1e-3
        assert abs(np.corrcoef(px[:, 0], px[:, 1])[0, 1]) < 0.1
        np.testing.assert_array_equal(big[f"wcs_assumed_offset_{name}"], big[f"wcs_offset_{name}"])  # no error
    assert abs(np.corrcoef(big["wcs_rotation_lsst"], big["wcs_rotation_euclid"])[0, 1]) < 0.1


def test_registration_error_is_a_gaussian_of_the_stated_rms_on_its_own_stream():
    cfg = SimConfig(registration="random", registration_error=0.05)
    got = wcs_truth(cfg, 9, 3000)
    ref = wcs_truth(RANDOM, 9, 3000)
    for name in ("lsst", "euclid"):
        np.testing.assert_array_equal(got[f"wcs_offset_{name}"], ref[f"wcs_offset_{name}"])  # its own stream
        err = got[f"wcs_assumed_offset_{name}"] - got[f"wcs_offset_{name}"]
        assert abs(err.std() / 0.05 - 1) < 0.05 and abs(err.mean()) < 0.005
        assert stats.kstest(err.ravel() / 0.05, "norm").pvalue > 1e-3
    # aligned frames with an error: the true offset and rotation 0, the fitter's offset off by the error
    aligned = wcs_truth(SimConfig(registration_error=0.05), 9, 3000)
    assert not np.any(aligned["wcs_offset_lsst"]) and not np.any(aligned["wcs_rotation_euclid"])
    np.testing.assert_allclose(aligned["wcs_assumed_offset_lsst"], got["wcs_assumed_offset_lsst"]
                               - got["wcs_offset_lsst"], rtol=0, atol=1e-15)


def test_a_registration_keeps_the_population_and_psf_draws_and_records_its_truth():
    aligned = simulate(4, seed=2, chunk=2)
    moved = simulate(4, seed=2, chunk=2, config=RANDOM)
    assert not any(v in aligned for v in WCS_VARIABLES)  # aligned runs record nothing new
    for v in ("mag", "e_lensed", "psf_fwhm_lsst", "psf_e_euclid"):
        np.testing.assert_array_equal(aligned[v].values, moved[v].values)
    assert set(WCS_VARIABLES) <= set(moved.variables)
    assert moved["wcs_offset_lsst"].dims == ("galaxy", "component") and moved["wcs_offset_lsst"].attrs["units"] == "arcsec"
    assert moved["wcs_rotation_euclid"].dims == ("galaxy",) and moved["wcs_rotation_euclid"].attrs["units"] == "rad"
    assert not np.array_equal(aligned.image_lsst.values, moved.image_lsst.values)


def test_settings_are_validated_naming_the_key():
    assert {"sim.registration", "sim.registration_error"} <= set(settings.keys())
    assert settings.UNITS["registration_error"] == "arcsec rms per axis"
    with pytest.raises(ConfigError, match="registration"):
        SimConfig(registration="jittered")
    for bad in (-0.01, math.nan, math.inf, True, "0.1"):
        with pytest.raises(ConfigError, match="registration_error"):
            SimConfig(registration_error=bad)
    cfg = SimConfig.from_dict(SimConfig(registration="random", registration_error=0.02).to_dict())
    assert cfg.registration == "random" and cfg.registration_error == 0.02 and cfg.registered
    assert not SimConfig().registered
