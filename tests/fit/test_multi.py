"""Group (multi-object) fits, ``shapecube.fit.multi`` on the kernels of ``gmix.multi``: K = 1 is
the single-object engine; the K = 2 likelihood against a brute-force numpy render; a GalSim pair
~1" apart recovered as well as each galaxy alone, where a single-object fit of the blend is
biased; the joint-pixel errors; the ensemble sampler on known 12- and 18-dimensional Gaussians;
the group flags."""

from __future__ import annotations

import galsim
import numpy as np
import pytest
from numba import njit

from shapecube.fit.config import (
    FLAG_BAD_INPUT,
    FLAG_CENTRE_WANDERED,
    FLAG_GROUP_FAILED,
    FLAG_GROUP_TOO_LARGE,
    FitConfig,
    make_stampset,
    wcs_jacobian,
)
from shapecube.fit.gmix.models import get_model, moments_from_e
from shapecube.fit.gmix.psfmix import PsfMixture
from shapecube.fit.gmix.stamps import GroupSet
from shapecube.fit.lm import _lm_on_stampset, lm_fit, start_point
from shapecube.fit.mcmc import run_mcmc
from shapecube.fit.multi import K_MAX, fit_group, group_lm, group_stampset, group_start
from shapecube.fit.samplers import stretch
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
#: (x, y, g1, g2, hlr, flux): A at the stamp centre, B 1" away (LSST: 5 pixels)
PAIR = [(0.0, 0.0, 0.15, -0.05, 0.45, 40.0), (1.0, 0.15, -0.1, 0.2, 0.5, 50.0)]


def _draw(objs, survey):
    """GalSim: the sum of exponentials (reduced shear g) convolved with the survey's Gaussian PSF,
    surface brightness at the pixel centres (the engine's convention)."""
    N, h = survey.stamp_size, survey.pixel_scale
    im = galsim.ImageD(N, N, scale=h)
    for x, y, g1, g2, hlr, flux in objs:
        gal = galsim.Exponential(half_light_radius=hlr, flux=flux).shear(g1=g1, g2=g2)
        galsim.Convolve(gal, galsim.Gaussian(sigma=survey.psf_sigma)).drawImage(
            im, method="no_pixel", offset=(x / h, y / h), add_to_image=True)
    return im.array / h**2


def _weights(image, frac=0.01):
    """One weight per stamp: noise sigma = frac x the peak (a high S/N stamp)."""
    return np.full(image.shape, (frac * image.max()) ** -2)


def _noisy(image, w, seed):
    return image + np.random.default_rng(seed).normal(0.0, w[0, 0] ** -0.5, image.shape)


@pytest.fixture(scope="module")
def pair():
    ims = {n: _draw(PAIR, s) for n, s in SURVEYS.items()}
    return ims, {n: _weights(ims[n]) for n in ims}


def test_one_object_is_the_single_object_engine():
    """K = 1 from the stamp centre: the log-posterior (exact and truncated, with a rotated
    Euclid frame), the LM start and optimum and the MCMC chain equal the single-object engine's."""
    obj = [(0.05, -0.03, 0.2, 0.1, 0.5, 30.0)]
    ims = {n: _draw(obj, s) for n, s in SURVEYS.items()}
    wts = {n: _weights(ims[n], 0.05) for n in ims}
    ims = {n: _noisy(ims[n], wts[n], i) for i, n in enumerate(ims)}
    cfg = FitConfig(nwalkers=20, nburn=10, nsteps=10, thin=2, sampler="stretch")
    jac = {"lsst": wcs_jacobian(LSST.pixel_scale, 0.0, (0.0, 0.0)),
           "euclid": wcs_jacobian(EUCLID.pixel_scale, 0.3, (0.02, -0.01))}
    ss = make_stampset(ims, wts, SURVEYS, cfg, wcs={"lsst": (0.0, (0.0, 0.0)), "euclid": (0.3, (0.02, -0.01))})
    gs = group_stampset(ims, wts, SURVEYS, {"euclid": PsfMixture.gaussian(EUCLID.psf_sigma).rotated(0.3)},
                        [[0.0, 0.0]], cfg, jacobians=jac)
    pars = np.array([0.05, -0.03, 0.1, 0.05, 0.4, 30.0]) + np.random.default_rng(3).normal(0, 0.02, (16, 6))
    for tol in (0.0, 1e-3):
        np.testing.assert_allclose(gs.log_posterior(pars, tol), ss.log_posterior(pars, tol), rtol=1e-12)
    np.testing.assert_array_equal(gs.log_prior(pars), ss.log_prior(pars))

    ss = make_stampset(ims, wts, SURVEYS, cfg)  # aligned frames: the LM start reads the same grid
    gs = GroupSet(ss, [[0.0, 0.0]])
    np.testing.assert_allclose(group_start(gs), start_point(ss, (0.0, 0.0)), rtol=1e-12)
    p1, c1, f1 = _lm_on_stampset(ss, start_point(ss, (0.0, 0.0)), cfg)
    pk, ck, fk = group_lm(gs, group_start(gs), cfg)
    np.testing.assert_allclose(pk, p1, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ck, c1, rtol=1e-9)
    assert fk[0] == f1 == 0
    ch1, a1 = run_mcmc(ss, p1, c1, np.random.default_rng(7), cfg)
    chk, ak = run_mcmc(gs, pk, ck, np.random.default_rng(7), cfg)
    np.testing.assert_allclose(chk, ch1, rtol=1e-12)
    np.testing.assert_array_equal(ak, a1)


def _brute_loglike(pars, starts, images, weights, scales, psfs, sigma_c):
    """-chi^2/2 + the centre priors, by direct evaluation of every (object, component, PSF
    Gaussian) normal density at every pixel centre (numpy, no recurrences, no truncation)."""
    pk, fk = get_model("exp")
    total = 0.0
    for im, w, h, psf in zip(images, weights, scales, psfs):
        n = im.shape[0]
        c = (np.arange(n) - 0.5 * (n - 1)) * h
        X, Y = np.meshgrid(c, c)
        model = np.zeros_like(im)
        for c1, c2, e1, e2, T, F in pars.reshape(-1, 6):
            for p, f in zip(pk, fk):
                ixx, ixy, iyy = moments_from_e(e1, e2, T * f)
                for wj, (dx, dy), (pxx, pxy, pyy) in zip(psf.weights, psf.centres, psf.covariances):
                    S = np.array([[ixx + pxx, ixy + pxy], [ixy + pxy, iyy + pyy]])
                    Si = np.linalg.inv(S)
                    u, v = X - c1 - dx, Y - c2 - dy
                    q = Si[0, 0] * u * u + 2 * Si[0, 1] * u * v + Si[1, 1] * v * v
                    model += F * p * wj * np.exp(-0.5 * q) / (2 * np.pi * np.sqrt(np.linalg.det(S)))
        total += -0.5 * np.sum(w * (im - model) ** 2)
    d = pars.reshape(-1, 6)[:, :2] - starts
    return total - 0.5 * np.sum(d * d) / sigma_c**2


def test_two_object_likelihood_against_brute_force(pair):
    """K = 2 on LSST and Euclid stamps with a 2-Gaussian, offset, elliptical PSF: the exact
    log-posterior equals the numpy render's."""
    ims, wts = pair
    psf = PsfMixture(np.array([0.7, 0.3]), np.array([[0.01, -0.005], [-0.02, 0.01]]),
                     np.array([[0.02, 0.003, 0.025], [0.08, -0.01, 0.07]]))
    starts = np.array([[0.02, -0.01], [0.95, 0.2]])
    gs = group_stampset(ims, wts, SURVEYS, {"lsst": psf, "euclid": psf}, starts, FitConfig())
    rng = np.random.default_rng(5)
    for _ in range(3):
        par = np.array([0.01, 0.0, 0.1, -0.05, 0.3, 40.0, 1.0, 0.15, -0.1, 0.2, 0.4, 50.0])
        par = par + rng.normal(0, 0.03, 12)
        ref = _brute_loglike(par, starts, [ims["lsst"], ims["euclid"]], [wts["lsst"], wts["euclid"]],
                             [LSST.pixel_scale, EUCLID.pixel_scale], [psf, psf], gs.prior.sigma_c)
        assert gs.log_posterior(par)[0] == pytest.approx(ref, rel=1e-10)


def _e_lm(ims, wts, starts, names=("lsst",)):
    gs = group_stampset({n: ims[n] for n in names}, {n: wts[n] for n in names}, SURVEYS, None, starts,
                        FitConfig())
    p, cov, flags = group_lm(gs, group_start(gs), FitConfig())
    assert np.all(flags == 0)
    return p.reshape(-1, 6), cov


def test_pair_recovered_where_ignoring_the_neighbour_is_biased(pair):
    """Noiseless GalSim pair 1" apart (LSST): the K = 2 LM recovers both objects' e to within
    0.002 of what the single-object fit reaches on each galaxy drawn alone (both limited by the
    6-Gaussian approximation of the exponential only), while the single-object fit of A on the
    blended stamp is off by > 0.02."""
    ims, wts = pair
    p, _ = _e_lm(ims, wts, np.array([[0.05, 0.05], [0.9, 0.1]]))  # starts off by ~0.07"
    for k, obj in enumerate(PAIR):
        alone = {"lsst": _draw([(0.0, 0.0, *obj[2:])], LSST)}
        e_alone = lm_fit(alone, {"lsst": _weights(alone["lsst"])}, SURVEYS)[0][2:4]
        err_alone = np.hypot(*(e_alone - obj[2:4]))
        err_group = np.hypot(*(p[k, 2:4] - obj[2:4]))
        assert err_alone < 0.01
        assert err_group < err_alone + 0.002, (k, err_group, err_alone)
        np.testing.assert_allclose(p[k, :2], obj[:2], atol=0.01)
    e_blind = lm_fit({"lsst": ims["lsst"]}, {"lsst": wts["lsst"]}, SURVEYS)[0][2:4]
    assert np.hypot(*(e_blind - PAIR[0][2:4])) > 0.02


def test_joint_pixel_errors_smaller_than_either_survey(pair):
    """The joint-pixel K = 2 fit's LM errors on each object's e are below LSST's and Euclid's."""
    ims, _ = pair
    wts = {"lsst": _weights(ims["lsst"], 0.05), "euclid": _weights(ims["euclid"], 0.1)}
    starts = np.array([o[:2] for o in PAIR])
    err = {}
    for names in (("lsst",), ("euclid",), ("lsst", "euclid")):
        _, cov = _e_lm(ims, wts, starts, names)
        err[names] = np.sqrt(np.diag(cov)).reshape(-1, 6)[:, 2:4]
    assert np.all(err[("lsst", "euclid")] < err[("lsst",)])
    assert np.all(err[("lsst", "euclid")] < err[("euclid",)])


def test_pair_posterior_against_truth_and_fisher(pair):
    """K = 2 (12 dimensions) MCMC on the noiseless LSST pair with the weights of noise at 5% of
    the peak: the posterior mean of each e within 3 posterior sigma of the truth (plus the model
    approximation's 0.005), and its std within 20% of the LM (Fisher) errors."""
    ims, _ = pair
    wts = {"lsst": _weights(ims["lsst"], 0.05)}
    starts = np.array([o[:2] for o in PAIR])
    gs = group_stampset({"lsst": ims["lsst"]}, wts, SURVEYS, None, starts, FitConfig())
    p, cov, _ = group_lm(gs, group_start(gs), FitConfig())
    cfg = FitConfig(nwalkers=36, nburn=100, nsteps=400, thin=1, sampler="stretch")
    chain, acc = run_mcmc(gs, p, cov, np.random.default_rng(11), cfg)
    flat = chain.reshape(-1, 12)
    fisher = np.sqrt(np.diag(cov))
    for k, obj in enumerate(PAIR):
        for i in (2, 3):
            j = 6 * k + i
            sd = flat[:, j].std()
            assert abs(flat[:, j].mean() - obj[i]) < 3 * sd + 0.005
            assert sd == pytest.approx(fisher[j], rel=0.2)
    assert 0.2 < acc.mean() < 0.6


@njit
def _gauss_batch(pars, data, wts, geoms, pk, fk, prior, tol, out):
    """logpost_batch's signature: a correlated Gaussian, mean ``data``, precision ``wts``
    (ndim x ndim, flattened)."""
    nd = data.size
    for i in range(pars.shape[0]):
        q = 0.0
        for a in range(nd):
            for b in range(nd):
                q += (pars[i, a] - data[a]) * wts[a * nd + b] * (pars[i, b] - data[b])
        out[i] = -0.5 * q


@njit
def _stretch_on_gauss(p0, nburn, nsteps, a, uz, uj, ua, mean, prec, chain, nacc):
    stretch._stretch_moves(_gauss_batch, p0, nburn, nsteps, a, uz, uj, ua, mean, prec, np.zeros((1, 1)),
                           np.ones(1), np.ones(1), np.zeros(1), 0.0, chain, nacc)


@pytest.mark.parametrize("ndim", [12, 18])
def test_sampler_on_a_correlated_gaussian(ndim):
    """The group fits' stretch moves (``stretch._stretch_moves``, 3 walkers per dimension) on a
    Gaussian of known mean and covariance (scales 1e-3 ... 10, random correlations): mean within
    0.15 sigma, variances within 15% and correlations within 0.1 in every dimension. Measured
    (4 seeds of 4000 steps): acceptance 0.38 (12-d) and 0.32 (18-d), integrated autocorrelation
    time of the ensemble mean 70-200 steps, so 3 x ndim walkers x 10,000 steps hold ~2,000-5,000
    independent samples: the tolerances are >= 5 Monte Carlo standard errors (the largest of
    12-18 dimensions, measured ~2.5)."""
    rng = np.random.default_rng(ndim)
    A = rng.normal(size=(ndim, ndim))
    M = A @ A.T + 0.5 * np.eye(ndim)
    corr = M / np.sqrt(np.outer(np.diag(M), np.diag(M)))
    sig = np.logspace(-3, 1, ndim)
    cov = corr * np.outer(sig, sig)
    mean = rng.normal(size=ndim) * sig
    nw, nburn, nsteps = 3 * ndim, 1000, 10000
    p0 = mean + rng.normal(size=(nw, ndim)) * sig * 0.1
    u = [rng.random((nburn + nsteps, nw)) for _ in range(3)]
    chain = np.empty((nsteps, nw, ndim))
    nacc = np.zeros(nw, np.int64)
    _stretch_on_gauss(p0, nburn, nsteps, 2.0, *u, mean, np.linalg.inv(cov).ravel(), chain, nacc)
    flat = chain.reshape(-1, ndim)
    assert np.all(np.abs(flat.mean(axis=0) - mean) < 0.15 * sig)
    c = np.cov(flat.T)
    np.testing.assert_allclose(np.diag(c), sig**2, rtol=0.15)
    np.testing.assert_allclose(c / np.outer(np.sqrt(np.diag(c)), np.sqrt(np.diag(c))), corr, atol=0.1)


def test_group_flags(pair):
    """K > K_MAX: every object flagged GROUP_TOO_LARGE, none dropped, NaN; a non-finite LSST
    pixel: lsst and jointpix (and catcomb) flagged BAD_INPUT | GROUP_FAILED, euclid fitted; an
    object started 0.8" from its galaxy (> WANDER_MAX), which the fit finds: CENTRE_WANDERED."""
    ims, wts = pair
    cfg = FitConfig(nwalkers=12, nburn=2, nsteps=2, thin=1, sampler="stretch")
    starts = np.array([[0.0, 0.0], [1.0, 0.15], [-1.0, 1.0], [1.0, -1.0]])[: K_MAX + 1]
    res = fit_group(ims, wts, SURVEYS, None, starts, cfg)
    for m in ("lsst", "euclid", "jointpix", "catcomb"):
        assert len(res[m]) == K_MAX + 1
        assert all(o["fit_flags"] & FLAG_GROUP_TOO_LARGE and np.all(np.isnan(o["e"])) for o in res[m])
    bad = dict(ims, lsst=ims["lsst"].copy())
    bad["lsst"][3, 4] = np.nan
    res = fit_group(bad, wts, SURVEYS, None, [o[:2] for o in PAIR], cfg)
    for m in ("lsst", "jointpix", "catcomb"):
        assert all(o["fit_flags"] & FLAG_BAD_INPUT and o["fit_flags"] & FLAG_GROUP_FAILED for o in res[m])
    assert all(np.all(np.isfinite(o["e"])) and not o["fit_flags"] & FLAG_GROUP_FAILED for o in res["euclid"])
    res = fit_group(ims, wts, SURVEYS, None, [[0.0, 0.0], [1.8, 0.15]], cfg)  # B's start 0.8" off
    for m in ("lsst", "euclid", "jointpix", "catcomb"):
        assert not res[m][0]["fit_flags"] & FLAG_CENTRE_WANDERED
        assert res[m][1]["fit_flags"] & FLAG_CENTRE_WANDERED
