"""The galaxy fitted through the PSF model the fitter would have (issue 21 item 2): the exact
Gaussian of the paper's reading, EM mixtures fitted to the PSF image, a PSF that cannot be fitted flagged in the methods that use it, the PSF record in the
cube, and the start from the stamps' adaptive moments. References: GalSim's own profiles and
moments, the analytic moments of Gaussians."""

import galsim
import numpy as np
import pytest

import shapecube as sc
from shapecube.errors import ConfigError
from shapecube.fit import batch
from shapecube.fit.batch import fit_galaxies, moments_start
from shapecube.fit.config import FLAG_LM_AT_BOUND, FLAG_LM_FAILED, FLAG_PSF_FAILED, FitConfig
from shapecube.fit.gmix.models import distortion_from_e
from shapecube.fit.gmix.psfmix import PsfMixture
from shapecube.fit.psf import (
    PSF_FLAG_NOT_CONVERGED,
    PSF_FLAG_WRONG_SIZE,
    exact_gaussian_psf,
    fit_psf_mixture,
    fitter_psf,
    image_moments,
    psf_sampling,
)
from shapecube.schema import METHODS
from shapecube.sim.stamps import SimConfig
from shapecube.sim.survey import EUCLID, LSST

CHEAP = FitConfig(nwalkers=12, nburn=2, nsteps=2, thin=1)
REALISTIC = SimConfig(lsst=LSST.replace(psf_profile="kolmogorov"), euclid=EUCLID.replace(psf_profile="airy"))


def test_exact_gaussian_is_the_round_psf_bit_for_bit_and_galsims_sheared_gaussian():
    exact = exact_gaussian_psf(LSST)
    round_ = PsfMixture.gaussian(LSST.psf_sigma)
    for a in ("weights", "centres", "covariances"):
        np.testing.assert_array_equal(getattr(exact, a), getattr(round_, a))
    # sheared: the covariance of GalSim's sheared Gaussian, from its image's brute-force moments
    survey = LSST.replace(psf_e1=0.05, psf_e2=-0.03)
    mix = exact_gaussian_psf(survey, fwhm=0.8)
    h = 0.01
    img = galsim.Gaussian(fwhm=0.8).shear(g1=0.05, g2=-0.03).drawImage(nx=600, ny=600, scale=h, method="no_pixel")
    _, _, mom = image_moments(img.array, h)
    np.testing.assert_allclose(mix.covariances[0], mom, rtol=0, atol=2e-6 * 0.8**2)


def test_a_non_gaussian_psf_needs_a_fitted_model_before_any_work():
    cube = sc.simulate(4, seed=1, chunk=2, config=REALISTIC)
    with pytest.raises(ConfigError, match=r"lsst\.psf_profile = 'kolmogorov'.*fit\.psf_ngauss"):
        cube.shapecube.fit(config=CHEAP)
    with pytest.raises(ConfigError, match="kolmogorov"):
        exact_gaussian_psf(REALISTIC.lsst)


def test_one_fitted_gaussian_of_a_gaussian_psf_is_the_psf_convolved_with_the_pixel():
    """The pixel-convolved image: T = 2 sigma^2 + 2 h^2 / 12 (a top-hat pixel's variance; the
    least-squares Gaussian of a Gaussian convolved with a pixel of 0.4-0.7 sigma has it to 2e-3)."""
    for survey, oversample in ((LSST, 4), (LSST.replace(psf_fwhm=0.5), 2)):
        mix, (flags, resid, t_err, e_err) = fitter_psf(survey, None, 1, oversample)
        assert flags == 0 and resid < 2e-3
        expected = 2 * survey.psf_sigma**2 + 2 * survey.pixel_scale**2 / 12
        assert mix.T == pytest.approx(expected, rel=2e-3)
        assert abs(t_err) < 2e-3 and np.all(np.abs(e_err) < 1e-6)


def test_three_gaussians_follow_realistic_psfs_far_better_than_one():
    """One Gaussian is the least-squares one (the adaptive moments): its adaptive size is the
    PSF's by construction, the wings it leaves out are in the pixel residual."""
    for survey in (REALISTIC.lsst, REALISTIC.euclid):
        one = fitter_psf(survey, None, 1)[1]
        three = fitter_psf(survey, None, 3)[1]
        assert three[0] == 0 == one[0]
        assert three[1] < 0.05 < 0.1 < one[1] and abs(three[2]) < 0.05 and abs(one[2]) < 1e-3, (survey.name, one, three)


def test_cube_records_the_psf_model_and_seeing_scatter_reaches_it():
    config = SimConfig(lsst=REALISTIC.lsst.replace(psf_fwhm_scatter=0.1), euclid=REALISTIC.euclid)
    cube = sc.simulate(4, seed=3, chunk=2, config=config).shapecube.fit(config=CHEAP.replace(psf_ngauss=3))
    ds = cube.compute()
    for s in ("lsst", "euclid"):
        m = ds[f"psf_model_{s}"]
        assert m.dims == ("galaxy", "psf_gauss", "psf_param") and m.sizes["psf_gauss"] == 3
        assert list(ds["psf_param"].values) == ["w", "dx", "dy", "Ixx", "Ixy", "Iyy"]
        np.testing.assert_allclose(m.sel({"psf_param": "w"}).sum("psf_gauss"), 1.0, rtol=1e-12)
        assert (ds[f"psf_flags_{s}"] == 0).all() and (ds[f"psf_residual_{s}"] < 0.05).all()
        assert ds[f"psf_e_err_{s}"].dims == ("galaxy", "component")
        for v in ("psf_model", "psf_flags", "psf_residual", "psf_T_err", "psf_e_err"):
            assert "units" in ds[f"{v}_{s}"].attrs and s.upper() in ds[f"{v}_{s}"].attrs["long_name"]
    # LSST's seeing varies per galaxy: the fitted mixture's T follows FWHM^2
    w, ixx, iyy = (ds["psf_model_lsst"].sel({"psf_param": p}) for p in ("w", "Ixx", "Iyy"))
    T = (w * (ixx + iyy)).sum("psf_gauss").values
    fwhm = ds["psf_fwhm_lsst"].values
    assert np.ptp(fwhm) > 0.02
    assert np.corrcoef(T, fwhm**2)[0, 1] > 0.99
    # Euclid's PSF is the same for every galaxy: one fit, the same numbers
    assert np.ptp(ds["psf_model_euclid"].values, axis=0).max() == 0


def _one_galaxy(survey_names=("lsst", "euclid"), seed=5):
    cube = sc.simulate(1, seed=seed, chunk=1).compute()
    images = {s: cube[f"image_{s}"].values for s in survey_names}
    weights = {s: cube[f"weight_{s}"].values for s in survey_names}
    return cube, images, weights


def test_a_psf_that_cannot_be_fitted_flags_the_methods_that_use_it(monkeypatch):
    cube, images, weights = _one_galaxy()
    real = batch.galaxy_psfs

    def lsst_fails(*args, **kw):
        out = real(*args, **kw)
        bad = PsfMixture(np.full(2, np.nan), np.full((2, 2), np.nan), np.full((2, 3), np.nan), np.nan, 5000, False,
                         PSF_FLAG_NOT_CONVERGED)
        return {**out, "lsst": (bad, (PSF_FLAG_NOT_CONVERGED, np.nan, np.nan, (np.nan, np.nan)))}

    monkeypatch.setattr(batch, "galaxy_psfs", lsst_fails)
    res = fit_galaxies(images, weights, cube.e_lensed.values, np.array([0]), 1, config=CHEAP.replace(psf_ngauss=2))
    flags = dict(zip(METHODS, res["fit_flags"][0]))
    assert all(flags[m] & FLAG_PSF_FAILED for m in ("lsst", "catcomb", "jointpix")), flags
    assert flags["euclid"] & FLAG_PSF_FAILED == 0 and np.all(np.isfinite(res["e"][0, METHODS.index("euclid")]))
    assert np.all(np.isnan(res["e"][0, METHODS.index("jointpix")]))
    assert res["psf_flags_lsst"][0] == PSF_FLAG_NOT_CONVERGED and res["psf_flags_euclid"][0] == 0
    assert np.all(np.isnan(res["psf_model_lsst"][0]))


def test_moments_start_is_the_convolved_shape_of_gaussians():
    """For a Gaussian galaxy and a round Gaussian PSF, adaptive moments are exact: the observed
    shape is that of the covariance Sigma_gal + sigma_psf^2 I."""
    e1, e2, sig_g, sig_p, h, n = 0.3, -0.2, 0.5, 0.3, 0.1, 64
    gal = galsim.Gaussian(sigma=sig_g).shear(g1=e1, g2=e2)
    img = galsim.Convolve(gal, galsim.Gaussian(sigma=sig_p)).drawImage(nx=n, ny=n, scale=h, method="no_pixel").array
    survey = EUCLID.replace(stamp_size=n, pixel_scale=h)
    got = moments_start({"euclid": img}, {"euclid": survey})
    # the galaxy's covariance (area-preserving shear of a circle of sigma_g), plus the PSF's
    d1, d2 = distortion_from_e(e1, e2)
    g2 = e1 * e1 + e2 * e2
    T = 2 * sig_g**2 * (1 + g2) / (1 - g2)
    ixx, ixy, iyy = T / 2 * (1 + d1) + sig_p**2, T / 2 * d2, T / 2 * (1 - d1) + sig_p**2
    chi = np.array([ixx - iyy, 2 * ixy]) / (ixx + iyy)
    expected = chi / (1 + np.sqrt(1 - chi @ chi))
    np.testing.assert_allclose(got, expected, atol=1e-4)
    assert 0 < got[0] < e1 and e2 < got[1] < 0


def test_moments_start_reaches_the_same_lm_optimum_as_the_true_start():
    cube, images, weights = _one_galaxy(seed=11)
    truth = fit_galaxies(images, weights, cube.e_lensed.values, np.array([0]), 1, config=CHEAP)
    moments = fit_galaxies(images, weights, np.zeros((1, 2)), np.array([0]), 1, config=CHEAP.replace(start="moments"))
    lm_bits = FLAG_LM_FAILED | FLAG_LM_AT_BOUND  # the chains here are too short to be judged
    good = ((truth["fit_flags"][0] & lm_bits) == 0) & ((moments["fit_flags"][0] & lm_bits) == 0)
    assert good[[METHODS.index(m) for m in ("lsst", "euclid", "jointpix")]].all()
    np.testing.assert_allclose(moments["e_lm"][0][good], truth["e_lm"][0][good], atol=1e-4)
    with pytest.raises(ConfigError, match="start"):
        FitConfig(start="guess")


def test_psf_images_only_on_request_and_equal_to_the_drawn_psf():
    from shapecube.sim.psf import psf_image

    config = CHEAP.replace(psf_ngauss=2, psf_oversample=2)
    plain = sc.simulate(2, seed=4, chunk=2, config=REALISTIC).shapecube.fit(config=config)
    assert not [v for v in plain.data_vars if v.startswith("psf_image")]
    ds = sc.simulate(2, seed=4, chunk=2, config=REALISTIC).shapecube.fit(config=config.replace(psf_images=True))
    ds = ds.compute()
    for s in ("lsst", "euclid"):
        im = ds[f"psf_image_{s}"]
        side = REALISTIC.survey(s).stamp_size * 2
        assert im.dims == ("galaxy", f"psf_{s}_y", f"psf_{s}_x") and im.shape == (2, side, side)
        assert ds[f"psf_{s}_x"].attrs["units"] == "arcsec"
        np.testing.assert_allclose(np.diff(ds[f"psf_{s}_x"].values), REALISTIC.survey(s).pixel_scale / 2)
        expected = psf_image(REALISTIC.survey(s), float(ds[f"psf_fwhm_{s}"][0]), oversample=2)
        np.testing.assert_array_equal(im.values[0], expected.astype(np.float32))
    with pytest.raises(ConfigError, match="psf_ngauss"):
        FitConfig(psf_images=True)


# --- the PSF fit's sampling (the paper's 0.06" Euclid PSF is 0.25 pixel in sigma) ----------------

def _sampled_variance(sigma, h, phase=0.5, n=4001):
    """Brute force: the variance per axis of a Gaussian of sigma ``sigma`` read at points spaced
    ``h`` apart, ``phase`` * h off its centre (0.5: between two samples, as on an even stamp)."""
    x = (np.arange(n) - n // 2 + phase) * h
    w = np.exp(-0.5 * (x / sigma) ** 2)
    c = (w @ x) / w.sum()
    return float(w @ (x - c) ** 2 / w.sum())


def test_one_sample_per_sigma_reads_a_gaussians_variance_and_a_quarter_does_not():
    """``PSF_SAMPLES_PER_SIGMA``'s reason, against brute-force sums: a Gaussian read at 1 sample
    per sigma keeps its variance to 1e-6; at 0.5 it is off by > 1%; at the paper's Euclid 0.25, x2.5."""
    from shapecube.fit.psf import PSF_SAMPLES_PER_SIGMA

    assert PSF_SAMPLES_PER_SIGMA == 1.0
    assert abs(_sampled_variance(1.0, 1.0) - 1.0) < 1e-6
    assert abs(_sampled_variance(0.75, 1.0) / 0.75**2 - 1.0) < 1e-3
    assert abs(_sampled_variance(0.5, 1.0) / 0.25 - 1.0) > 1e-2
    assert _sampled_variance(0.25, 1.0) / 0.25**2 > 2.5


def test_auto_sampling_resolves_each_surveys_psf():
    from shapecube.fit.psf import psf_resolved, psf_sampling

    airy = EUCLID.replace(psf_profile="airy")
    assert FitConfig().psf_oversample == "auto"
    assert psf_sampling(LSST) == 1  # 0.7" on 0.2": 1.49 samples per sigma
    assert psf_sampling(EUCLID) == 4  # 0.06" on 0.1": 0.255 per pixel, 1.02 at 4
    assert psf_sampling(airy) == 2  # 0.151": 0.64 per pixel
    assert psf_sampling(EUCLID, 3) == 3
    for survey in (LSST, EUCLID, airy, REALISTIC.lsst):
        over = psf_sampling(survey)
        assert psf_resolved(survey, None, over) and (over == 1 or not psf_resolved(survey, None, over - 1))
    # seeing scatter: the sampling resolves the 4-sigma-best seeing
    sharp = LSST.replace(psf_fwhm=0.4, psf_fwhm_scatter=0.2)
    over = psf_sampling(sharp)
    assert psf_resolved(sharp, 0.4 * np.exp(-0.8), over) and not psf_resolved(sharp, 0.4 * np.exp(-0.8), over - 1)


def test_the_papers_euclid_psf_is_fitted_with_its_pixel_convolved_variance():
    """The wrong answer of session 11: at the native 0.1" sampling one Gaussian fitted to the
    paper's 0.06" Euclid PSF had 1.7x the variance of PSF (x) pixel (sigma^2 + h^2 / 12, analytic),
    unflagged, its quality NaN. By default (oversample "auto") it has that variance and measured errors."""
    from shapecube.sim.psf import psf_image

    expected = EUCLID.psf_sigma**2 + EUCLID.pixel_scale**2 / 12
    over = psf_sampling(EUCLID)
    assert fit_psf_mixture(psf_image(EUCLID, None, oversample=over), EUCLID.pixel_scale / over, 1).T / 2 == \
        pytest.approx(expected, rel=1e-3)  # the image EM reads: EM's one Gaussian is its variance
    mix, (flags, resid, t_err, e_err) = fitter_psf(EUCLID, None, 3)
    assert flags == 0 and mix.flags == 0
    assert mix.T / 2 == pytest.approx(expected, rel=1e-3)
    assert np.isfinite(t_err) and np.all(np.abs(e_err) < 1e-6)
    # one Gaussian is the least-squares one: the adaptive size (12% above that variance: the
    # pixel's top-hat dominates), measured, unflagged
    mix, (flags, resid, t_err, e_err) = fitter_psf(EUCLID, None, 1)
    assert flags == 0 and abs(t_err) < 1e-3 and mix.T / 2 == pytest.approx(expected / 0.8766, rel=2e-3)


def test_a_psf_fitted_on_a_grid_that_does_not_resolve_it_is_flagged_never_used():
    from shapecube.fit.psf import PSF_FLAG_UNDERSAMPLED, PSF_FLAG_UNMEASURED

    mix, (flags, _, t_err, _) = fitter_psf(EUCLID, None, 3, 1)
    assert flags == PSF_FLAG_UNDERSAMPLED | PSF_FLAG_UNMEASURED == mix.flags  # and its quality NaN
    assert np.isnan(t_err)
    mix, (flags, _, t_err, _) = fitter_psf(EUCLID, None, 1, 1)  # HSM fails there: the grid said too
    assert flags == PSF_FLAG_UNDERSAMPLED | PSF_FLAG_NOT_CONVERGED == mix.flags and np.isnan(t_err)
    assert fitter_psf(EUCLID, None, 1, 2)[1][0] == PSF_FLAG_UNDERSAMPLED  # 0.51 samples per sigma
    # the galaxy fits through it: refused in the methods that use Euclid, LSST's untouched
    cube, images, weights = _one_galaxy()
    res = fit_galaxies(images, weights, cube.e_lensed.values, np.array([0]), 1,
                       config=CHEAP.replace(psf_ngauss=1, psf_oversample=2))
    flags = dict(zip(METHODS, res["fit_flags"][0]))
    assert all(flags[m] & FLAG_PSF_FAILED for m in ("euclid", "catcomb", "jointpix")), flags
    assert flags["lsst"] & FLAG_PSF_FAILED == 0
    assert res["psf_flags_euclid"][0] == PSF_FLAG_UNDERSAMPLED and res["psf_flags_lsst"][0] == 0
    # and a run asked for it is refused before any work, naming the setting and what would do
    with pytest.raises(ConfigError, match=r"fit\.psf_oversample = 2 samples the euclid PSF.*auto.*take 4"):
        sc.simulate(2, seed=1, chunk=2).shapecube.fit(config=CHEAP.replace(psf_ngauss=1, psf_oversample=2))



def test_a_psf_model_of_the_wrong_size_is_flagged_never_used(monkeypatch):
    """One Gaussian fitted by EM to a PSF with wings is the image's unweighted variance: for
    LSST's Kolmogorov 1.97x the adaptive size, for Euclid's Airy 12x; recorded unflagged, the
    galaxies fitted through it had m ~ +1 (docs/results/realistic-psf.md, both-1g). Reference:
    the PSF image's unweighted moments (numpy) against GalSim's adaptive moments of it. The
    package's one Gaussian is least squares now (the next test); the flag is tested on that EM
    model, put back in its place."""
    from shapecube.fit import psf as psf_module
    from shapecube.fit.psf import PSF_T_ERR_MAX
    from shapecube.sim.psf import psf_image

    monkeypatch.setattr(psf_module, "fit_psf_gaussian", lambda image, h: fit_psf_mixture(image, h, 1))
    batch._noiseless_psf.cache_clear()
    monkeypatch.setattr(batch, "_noiseless_psf", batch._noiseless_psf.__wrapped__)  # no cached model

    surveys = {"lsst": LSST.replace(psf_profile="kolmogorov"), "euclid": EUCLID.replace(psf_profile="airy")}
    for name, survey in surveys.items():
        h = survey.pixel_scale / psf_sampling(survey)
        truth = psf_image(survey, None, oversample=psf_sampling(survey))
        _, _, (ixx, _, iyy) = image_moments(truth, h)
        sigma_true = galsim.Image(truth, scale=h).FindAdaptiveMom().moments_sigma * h
        expected = 0.5 * (ixx + iyy) / sigma_true**2 - 1  # one Gaussian = the unweighted moments
        mix, (flags, resid, t_err, e_err) = fitter_psf(survey, None, 1)
        assert t_err == pytest.approx(expected, rel=0.02) and t_err > PSF_T_ERR_MAX, (name, t_err, expected)
        assert flags == PSF_FLAG_WRONG_SIZE == mix.flags  # the model and its record kept, flagged
        assert fitter_psf(survey, None, 3)[1][0] == 0  # three Gaussians follow it (|T_err| < 2%)
    # the paper's Gaussian PSFs with one Gaussian stay usable (Euclid's pixel-dominated one: -12%)
    assert fitter_psf(EUCLID, None, 1)[1][0] == 0 and fitter_psf(LSST, None, 1)[1][0] == 0
    # the galaxy fits through a flagged model: refused in the methods that use it, never replaced
    cube, images, weights = _one_galaxy()
    res = fit_galaxies(images, weights, cube.e_lensed.values, np.array([0]), 1,
                       config=CHEAP.replace(psf_ngauss=1), surveys={"lsst": LSST, "euclid": surveys["euclid"]})
    flags = dict(zip(METHODS, res["fit_flags"][0]))
    assert all(flags[m] & FLAG_PSF_FAILED for m in ("euclid", "catcomb", "jointpix")), flags
    assert flags["lsst"] & FLAG_PSF_FAILED == 0
    assert res["psf_flags_euclid"][0] == PSF_FLAG_WRONG_SIZE and res["psf_flags_lsst"][0] == 0

def _least_squares_gaussian(image, h, use=None):
    """Brute force: the elliptical Gaussian A exp(-d^T Psi^-1 d / 2) minimising the pixels' sum
    of squares, by scipy (Psi = L L^T through its Cholesky factor), started from the image's
    unweighted moments; returns (centre, (Ixx, Ixy, Iyy))."""
    from scipy.optimize import least_squares

    from shapecube.fit.gmix.models import pixel_coords

    ny, nx = image.shape
    x, y = pixel_coords(nx, h)[None, :], pixel_coords(ny, h)[:, None]
    use = np.ones(image.shape, bool) if use is None else use

    def resid(p):
        amp, cx, cy, a, b, c = p
        cov = np.array([[a * a, a * b], [a * b, b * b + c * c]])
        ci = np.linalg.inv(cov)
        dx, dy = x - cx, y - cy
        q = ci[0, 0] * dx * dx + 2 * ci[0, 1] * dx * dy + ci[1, 1] * dy * dy
        return (image - amp * np.exp(-0.5 * q))[use]

    _, _, (ixx, ixy, iyy) = image_moments(image, h)
    chol = np.linalg.cholesky(0.5 * np.array([[ixx, ixy], [ixy, iyy]]))
    p = least_squares(resid, [image.max(), 0, 0, chol[0, 0], chol[1, 0], chol[1, 1]],
                      xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    a, b, c = p[3:]
    return p[1:3], np.array([a * a, a * b, b * b + c * c])


def test_one_gaussian_is_the_least_squares_gaussian_not_the_unweighted_moments():
    """fitter_psf's one Gaussian (fit_psf_gaussian: GalSim's adaptive moments) against a brute-force
    least-squares fit (scipy) of the same image; EM's one Gaussian (the unweighted moments) is far
    from it wherever the PSF has wings. Also off-centre, with a weight map, and bad input flagged."""
    from shapecube.fit.psf import PSF_FLAG_BAD_IMAGE, PSF_FLAG_NO_FLUX, fit_psf_gaussian
    from shapecube.sim.psf import psf_image

    cases = {"kolmogorov": (REALISTIC.lsst.replace(psf_e1=0.05), 1.8),
             "airy": (REALISTIC.euclid.replace(psf_e1=0.05), 10.0),
             "sheared gaussian": (LSST.replace(psf_e1=0.05, psf_e2=-0.03), None)}
    for name, (survey, em_ratio) in cases.items():
        over = psf_sampling(survey)
        h = survey.pixel_scale / over
        image = psf_image(survey, None, oversample=over)
        centre, cov = _least_squares_gaussian(image, h)
        mix = fit_psf_gaussian(image, h)
        assert mix.flags == 0 and mix.ngauss == 1 and mix.weights[0] == 1
        np.testing.assert_allclose(mix.covariances[0], cov, rtol=0, atol=1e-5 * cov[0], err_msg=name)
        np.testing.assert_allclose(mix.centres[0], centre, atol=1e-6 * survey.pixel_scale, err_msg=name)
        assert fitter_psf(survey, None, 1)[0].T == mix.T  # what the fits convolve with
        em = fit_psf_mixture(image, h, 1)
        if em_ratio is not None:
            assert em.T / mix.T > em_ratio, name
        # the residual against the unit-flux model scaled to the image's flux, as EM's
        model = image.sum() * h * h * mix.image(image.shape, h)
        assert mix.residual == pytest.approx(np.sqrt(np.sum((image - model) ** 2) / np.sum(image**2)), rel=1e-9)
    # off-centre (galsim's own centroid convention against the package's), a weight map leaving a
    # corner out (the brute force on the same pixels)
    image = galsim.Gaussian(sigma=0.35).shear(g1=0.1, g2=0.05).shift(0.13, -0.21).drawImage(
        nx=32, ny=32, scale=0.2, method="no_pixel").array
    use = np.ones(image.shape, bool)
    use[:6, :6] = False
    image_cut = np.where(use, image, 1.0)  # garbage where the weight is 0
    mix = fit_psf_gaussian(image_cut, 0.2, weight=use.astype(float))
    centre, cov = _least_squares_gaussian(image, 0.2, use)
    np.testing.assert_allclose(mix.centres[0], centre, atol=2e-6)
    np.testing.assert_allclose(mix.centres[0], [0.13, -0.21], atol=1e-5)
    np.testing.assert_allclose(mix.covariances[0], cov, atol=2e-6)
    assert fit_psf_gaussian(np.full((8, 8), np.nan), 0.2).flags == PSF_FLAG_BAD_IMAGE
    assert fit_psf_gaussian(-image, 0.2).flags == PSF_FLAG_NO_FLUX
    with pytest.raises(ValueError, match="pixel_scale"):
        fit_psf_gaussian(image, 0.0)


def test_an_oversampled_psf_image_does_not_ring():
    """GalSim's default k range rings around the 0.06" PSF's pixel edges (-1.6e-5 of the peak
    everywhere), which EM, clipping to 0, read as +9.5% variance at oversample 3-4."""
    from shapecube.sim.psf import psf_image

    for over in (3, 4):
        im = psf_image(EUCLID, None, oversample=over)
        assert im.min() > -1e-7 * im.max()
        mix = fit_psf_mixture(im, EUCLID.pixel_scale / over, 1)
        assert mix.T / 2 == pytest.approx(EUCLID.psf_sigma**2 + EUCLID.pixel_scale**2 / 12, rel=1e-3)


def test_psf_oversample_is_auto_or_a_whole_number():
    from shapecube import settings

    assert settings.resolve(settings.parse_set(["fit.psf_oversample=3"]))[1].psf_oversample == 3
    assert settings.resolve(settings.parse_set(["fit.psf_oversample=auto"]))[1].psf_oversample == "auto"
    for bad in ("fine", "0", "2.5"):
        with pytest.raises(ConfigError, match="psf_oversample"):
            settings.resolve(settings.parse_set([f"fit.psf_oversample={bad}"]))
    for bad in (True, 0, 2.5, "Auto"):
        with pytest.raises(ConfigError, match="psf_oversample"):
            FitConfig(psf_oversample=bad)
