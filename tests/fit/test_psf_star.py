"""PSF models fitted to noisy stars (``FitConfig.psf_s2n``; ``shapecube.fit.psf.fit_star_mixture``,
issue 21 item 2): a star drawn from a known Gaussian mixture plus a known sky plus noise gives back
the mixture's moments, the flux and the sky within their statistical errors (brute force over noise
realisations), exactly without noise; the pedestal does not matter; psf_s2n = 0 leaves the
noiseless path as it was; a galaxy's star is the same whatever the chunking; a star that is not
there is flagged, never replaced."""

import math

import numpy as np
import pytest

import shapecube as sc
from shapecube import settings
from shapecube.errors import ConfigError
from shapecube.fit import batch
from shapecube.fit.config import FitConfig
from shapecube.fit.gmix.psfmix import PsfMixture
from shapecube.fit.psf import (
    PSF_FLAG_BAD_IMAGE,
    PSF_FLAG_DEGENERATE,
    PSF_FLAG_NO_FLUX,
    fit_psf_gaussian,
    fit_psf_mixture,
    fit_star_mixture,
    fitter_psf,
    star_image,
)
from shapecube.sim.psf import psf_image
from shapecube.sim.seeds import galaxy_rng
from shapecube.sim.survey import LSST

CHEAP = FitConfig(nwalkers=12, nburn=2, nsteps=2, thin=1)
#: a known star: two concentric elliptical Gaussians off the stamp's centre, on LSST's 32 x 32 grid
H, N = 0.2, 32
TRUE = PsfMixture([0.6, 0.4], [[0.03, -0.02], [0.03, -0.02]], [[0.05, 0.01, 0.04], [0.20, 0.03, 0.15]])
FLUX, SKY = 1.0, 0.002


def _star(s2n=None, rng=None):
    clean = FLUX * TRUE.image((N, N), H)  # surface brightness: flux = sum * H^2
    img = clean + SKY
    if s2n is not None:
        img = img + math.sqrt(float(np.sum(clean * clean))) / s2n * rng.standard_normal(img.shape)
    return img


def _summary(mix, flux, sky):
    return np.array([mix.T, mix.e1, mix.e2, flux, sky])


TRUTH = np.array([TRUE.T, TRUE.e1, TRUE.e2, FLUX, SKY])


def test_known_mixture_flux_and_sky_come_back_without_noise_as_from_the_noiseless_em():
    mix, flux, sky = fit_star_mixture(_star(), H, 2, tol=1e-13)
    assert mix.flags == 0 and mix.converged
    np.testing.assert_allclose(_summary(mix, flux, sky), TRUTH, rtol=2e-5, atol=1e-8)
    np.testing.assert_allclose(mix.centres, TRUE.centres, atol=1e-6)
    # the noiseless EM (no flat) on the sky-free image lands on the same mixture
    plain = fit_psf_mixture(FLUX * TRUE.image((N, N), H), H, 2, tol=1e-13)
    np.testing.assert_allclose([mix.T, mix.e1, mix.e2], [plain.T, plain.e1, plain.e2], rtol=2e-5, atol=1e-7)
    # and a star of very high S/N through fitter_psf is the noiseless model of a Gaussian PSF
    star = fitter_psf(LSST, None, 1, s2n=1e7, rng=np.random.default_rng(1))
    plain = fitter_psf(LSST, None, 1)
    assert star[1][0] == 0 and star[0].T == pytest.approx(plain[0].T, rel=1e-4)
    assert star[1][2] == pytest.approx(plain[1][2], abs=1e-4) and np.all(np.abs(star[1][3]) < 1e-6)


@pytest.fixture(scope="module")
def noisy_fits():
    """40 noisy stars of S/N 300, each fitted with the default pedestal and one 5 noise sigmas higher."""
    rng = np.random.default_rng(2024)
    sigma = math.sqrt(float(np.sum((FLUX * TRUE.image((N, N), H)) ** 2))) / 300
    a, b = [], []
    for _ in range(40):
        img = _star(300, rng)
        m, f, s = fit_star_mixture(img, H, 2, tol=1e-10)
        assert m.flags == 0
        a.append(_summary(m, f, s))
        m, f, s = fit_star_mixture(img, H, 2, tol=1e-10, pedestal=max(0.0, -img.min()) + 8 * sigma)
        assert m.flags == 0
        b.append(_summary(m, f, s))
    return np.array(a), np.array(b)


def test_noisy_star_recovers_moments_flux_and_sky_within_their_statistical_errors(noisy_fits):
    est = noisy_fits[0]
    sd = est.std(axis=0, ddof=1)
    # the scatter is the noise's: small and nonzero (S/N 300)
    assert np.all(sd > 0) and sd[0] < 0.05 * TRUE.T and np.all(sd[1:3] < 0.02) and sd[3] < 0.05 * FLUX
    # no bias beyond 4 standard errors of the mean
    se = sd / math.sqrt(len(est))
    assert np.all(np.abs(est.mean(axis=0) - TRUTH) < 4 * se), (est.mean(axis=0) - TRUTH) / se
    # the sky is measured to a fraction of the noise per pixel
    sigma = math.sqrt(float(np.sum((FLUX * TRUE.image((N, N), H)) ** 2))) / 300
    assert sd[4] < 0.2 * sigma


def test_the_pedestal_moves_the_answer_only_by_noise(noisy_fits):
    # noiseless: the same answer to the convergence level
    img = _star()
    one = fit_star_mixture(img, H, 2, tol=1e-13, pedestal=0.0)
    two = fit_star_mixture(img, H, 2, tol=1e-13, pedestal=0.05)
    np.testing.assert_allclose(_summary(*one), _summary(*two), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(_summary(*one), TRUTH, rtol=2e-5, atol=1e-8)
    # noisy: the paired difference averages to zero and is small beside the scatter
    a, b = noisy_fits
    d = b - a
    sd = a.std(axis=0, ddof=1)
    assert np.all(np.abs(d.mean(axis=0)) < 4 * d.std(axis=0, ddof=1) / math.sqrt(len(d)) + 1e-12)
    assert np.all(d.std(axis=0) < 0.5 * sd), d.std(axis=0) / sd
    with pytest.raises(ValueError, match="pedestal"):
        fit_star_mixture(img - 1.0, H, 2, pedestal=0.5)  # below -min(I): a negative point weight


def test_a_known_sky_is_kept_and_the_flux_is_the_sum_above_it():
    img = _star()
    mix, flux, sky = fit_star_mixture(img, H, 2, tol=1e-13, sky=SKY)
    assert sky == SKY and flux == pytest.approx(float(np.sum(img - SKY)) * H * H, rel=1e-12)
    np.testing.assert_allclose([mix.T, mix.e1, mix.e2], TRUTH[:3], rtol=2e-5, atol=1e-7)


def test_psf_s2n_zero_is_the_noiseless_path_bit_for_bit():
    assert FitConfig().psf_s2n == 0.0 and FitConfig(psf_s2n=0) == FitConfig()
    survey = LSST.replace(psf_profile="kolmogorov")
    rng = np.random.default_rng(7)
    state = rng.bit_generator.state
    mix, quality = fitter_psf(survey, None, 2, s2n=0.0, rng=rng)
    assert rng.bit_generator.state == state  # no star drawn
    plain = fit_psf_mixture(psf_image(survey, None), survey.pixel_scale, 2)
    for a in ("weights", "centres", "covariances"):
        np.testing.assert_array_equal(getattr(mix, a), getattr(plain, a))
    assert quality[1] == plain.residual
    # through the batch: one cached model for every galaxy, as before
    surveys = {"lsst": survey, "euclid": sc.EUCLID}
    cfg = CHEAP.replace(psf_ngauss=2, psf_s2n=0.0)
    one = batch.galaxy_psfs(surveys, None, 0, 3, 1, cfg)
    two = batch.galaxy_psfs(surveys, None, 0, 4, 1, cfg)
    assert one["lsst"] is two["lsst"] and one["euclid"] is two["euclid"]


def test_a_galaxys_star_is_its_own_whatever_the_chunking_and_the_store_records_it():
    config = CHEAP.replace(psf_ngauss=1, psf_s2n=300.0, psf_images=True)
    runs = [sc.simulate(4, seed=6, chunk=c).shapecube.fit(config=config).compute() for c in (1, 4)]
    for s, survey in (("lsst", sc.LSST), ("euclid", sc.EUCLID)):
        for v in (f"psf_model_{s}", f"psf_image_{s}", f"psf_T_err_{s}", f"psf_e_err_{s}"):
            np.testing.assert_array_equal(runs[0][v].values, runs[1][v].values, err_msg=v)
        ds = runs[0]
        assert (ds[f"psf_flags_{s}"] == 0).all()
        stars = ds[f"psf_image_{s}"].values
        for g in range(4):
            # the stored star is the true PSF plus the noise of the galaxy's own stream
            # (on the grid that resolves the survey's PSF: LSST's own, Euclid's 0.06" oversampled 4x)
            over = {"lsst": 1, "euclid": 4}[s]
            expected = star_image(psf_image(survey, None, oversample=over), 300.0,
                                  galaxy_rng(6, g, batch.star_stream(s)))
            np.testing.assert_array_equal(stars[g], expected.astype(np.float32))
            mix = fit_psf_gaussian(expected, survey.pixel_scale / over)  # one Gaussian: least squares
            np.testing.assert_array_equal(ds[f"psf_model_{s}"].values[g, 0, 3:], mix.covariances[0])
        # each galaxy its own star: the models differ
        assert np.ptp(ds[f"psf_model_{s}"].values[:, 0, 3]) > 0
    # LSST's errors scatter about 0 at this S/N; Euclid's are measured (its 0.06" PSF resolved)
    assert np.all(np.abs(runs[0]["psf_T_err_lsst"].values) < 0.05)
    assert np.all(np.isfinite(runs[0]["psf_T_err_euclid"].values))
    # the run's settings record the star's S/N (and the store says it: settings from its attrs)
    fit = settings.from_attrs(runs[0].attrs)[1]
    assert fit.psf_s2n == 300.0
    assert settings.resolve(settings.parse_set(["fit.psf_ngauss=3", "fit.psf_s2n=100"]))[1].psf_s2n == 100.0


def test_star_image_has_the_matched_filter_s2n_asked_for():
    truth = psf_image(LSST, None)
    star = star_image(truth, 200.0, np.random.default_rng(3))
    sigma = math.sqrt(float(np.sum(truth * truth))) / 200.0
    assert np.std(star - truth) == pytest.approx(sigma, rel=0.1)  # 1024 pixels: 2% scatter
    assert abs(float(np.mean(star - truth))) < 4 * sigma / N


@pytest.mark.parametrize("kw, match", [
    ({"psf_s2n": 100.0}, "psf_ngauss >= 1"),
    ({"psf_ngauss": 3, "psf_s2n": -1.0}, "psf_s2n"),
    ({"psf_ngauss": 3, "psf_s2n": math.nan}, "psf_s2n"),
    ({"psf_ngauss": 3, "psf_s2n": math.inf}, "psf_s2n"),
])
def test_config_refuses_a_star_without_a_mixture_and_a_bad_s2n(kw, match):
    with pytest.raises(ConfigError, match=match):
        FitConfig(**kw)


def test_a_star_that_is_not_there_is_flagged_never_replaced():
    rng = np.random.default_rng(9)
    for _ in range(12):
        mix, flux, sky = fit_star_mixture(rng.standard_normal((N, N)), H, 3)
        assert mix.flags & (PSF_FLAG_NO_FLUX | PSF_FLAG_DEGENERATE), mix
        assert np.all(np.isnan(mix.weights)) and math.isnan(flux) and math.isnan(sky)
    img = _star(300, rng)
    img[3, 5] = np.nan
    assert fit_star_mixture(img, H, 2)[0].flags == PSF_FLAG_BAD_IMAGE
    # a star of S/N 3 through the fitter's path: flagged in its quality, no exception, no model
    mix, (flags, resid, t_err, e_err) = fitter_psf(LSST, None, 1, s2n=3.0, rng=np.random.default_rng(4))
    assert flags == mix.flags != 0 and math.isnan(t_err) and np.all(np.isnan(mix.weights))
    with pytest.raises(ValueError, match="rng"):
        fitter_psf(LSST, None, 1, s2n=100.0)


def test_one_gaussian_star_of_pure_noise_is_flagged_and_a_real_star_is_not():
    """The one-Gaussian (least-squares) star fit keeps fit_star_mixture's S/N floor."""
    from shapecube.fit.psf import _star_gaussian

    h = LSST.pixel_scale
    truth = psf_image(LSST, None)
    rng = np.random.default_rng(11)
    noise = [rng.standard_normal(truth.shape) for _ in range(60)]
    assert all(_star_gaussian(n, h).flags != 0 for n in noise)
    # pure noise that the least-squares fit alone takes for a star (HSM converges, the sum > 0):
    # the S/N floor is what flags it
    fooled = [n for n in noise if fit_psf_gaussian(n, h).flags == 0]
    assert fooled and all(_star_gaussian(n, h).flags == PSF_FLAG_NO_FLUX for n in fooled)
    star = star_image(truth, 100.0, rng)
    mix = _star_gaussian(star, h)
    assert mix.flags == 0 and mix.T == pytest.approx(fit_psf_gaussian(truth, h).T, rel=0.05)
