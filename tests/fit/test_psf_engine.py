"""The galaxy model through a Gaussian-mixture PSF (``gmix.PsfMixture`` in ``StampSet``): model
images against brute-force numpy and GalSim, log-posteriors against brute force, the truncation
bound, the round PSF as a one-Gaussian mixture, refusals."""

import math

import galsim
import numpy as np
import pytest
from gmix_reference import model_image_reference, psf_rows  # tests/fit/
from test_gmix import TIGHT, galsim_mixture  # tests/fit/

from shapecube.fit.gmix import PsfMixture, StampSet, model_image
from shapecube.fit.lm import start_point
from shapecube.sim.survey import EUCLID, LSST

#: a 3-Gaussian, elliptical, offset PSF (arcsec, arcsec^2): core, ring, wing
PSF3 = PsfMixture(
    weights=[0.5, 0.35, 0.15],
    centres=[(0.01, -0.005), (-0.02, 0.01), (0.03, 0.02)],
    covariances=[(0.02, 0.004, 0.015), (0.06, -0.01, 0.08), (0.25, 0.05, 0.2)],
)


def galsim_psf(psf):
    """A ``PsfMixture`` as a sum of GalSim Gaussians: a unit Gaussian transformed by the
    Cholesky factor L of each covariance (L L^T = Psi), weighted and shifted (GalSim's
    ``transform`` keeps surface brightness: the flux is w / det L before it)."""
    parts = []
    for w, (dx, dy), (ixx, ixy, iyy) in zip(psf.weights, psf.centres, psf.covariances):
        L = np.linalg.cholesky([[ixx, ixy], [ixy, iyy]])
        g = galsim.Gaussian(sigma=1.0, flux=w / (L[0, 0] * L[1, 1]), gsparams=TIGHT)
        parts.append(g.transform(L[0, 0], L[0, 1], L[1, 0], L[1, 1]).shift(dx, dy))
    return galsim.Add(parts)


def test_psf_mixture_moments():
    """Centroid, moments, T and e of a mixture against their definitions; the round Gaussian."""
    w = PSF3.weights
    c = w @ PSF3.centres
    d = PSF3.centres - c
    ixx = w @ (PSF3.covariances[:, 0] + d[:, 0] ** 2)
    iyy = w @ (PSF3.covariances[:, 2] + d[:, 1] ** 2)
    ixy = w @ (PSF3.covariances[:, 1] + d[:, 0] * d[:, 1])
    assert np.allclose(PSF3.centroid, c, rtol=0, atol=1e-15)
    assert np.allclose(PSF3.moments(), (ixx, ixy, iyy), rtol=1e-14)
    assert PSF3.T == pytest.approx(ixx + iyy, rel=1e-14)
    e1, e2 = PSF3.e
    dist = 2 * np.array([e1, e2]) / (1 + e1 * e1 + e2 * e2)  # back to the distortion
    assert dist == pytest.approx([(ixx - iyy) / (ixx + iyy), 2 * ixy / (ixx + iyy)], rel=1e-12)
    g = PsfMixture.gaussian(0.3)
    assert g.T == pytest.approx(0.18) and g.e == (0.0, 0.0) and g.ngauss == 1


@pytest.mark.parametrize("survey", [LSST, EUCLID], ids=["lsst", "euclid"])
@pytest.mark.parametrize("params", [
    (0.0, 0.0, 0.0, 0.0, 0.3, 1.0),
    (0.05, -0.07, 0.25, -0.4, 0.5, 7.0),
    (-0.13, 0.02, -0.6, 0.1, 0.02, 2.0),
])
def test_model_through_mixture_psf(survey, params):
    """The model image through PSF3 equals the brute-force sum over galaxy x PSF components
    (1e-12 of the peak) and GalSim's Convolve of the two mixtures drawn without pixel (1e-6)."""
    shape = (survey.stamp_size,) * 2
    mine = model_image(params, shape, survey.pixel_scale, psf=PSF3)
    slow = model_image_reference(params, shape, survey.pixel_scale, psf=psf_rows(PSF3))
    assert np.max(np.abs(mine - slow)) <= 1e-12 * slow.max()
    obj = galsim.Convolve(galsim_mixture(params), galsim_psf(PSF3), gsparams=TIGHT)
    ref = obj.drawImage(nx=shape[1], ny=shape[0], scale=survey.pixel_scale, method="no_pixel",
                        dtype=np.float64).array / survey.pixel_scale**2
    assert np.max(np.abs(mine - ref)) <= 1e-6 * ref.max()


def test_pixel_response_with_mixture():
    """pixel_response adds h^2/12 to each PSF Gaussian's Ixx and Iyy."""
    h = 0.2
    par = (0.02, 0.01, 0.2, 0.1, 0.3, 1.0)
    a = model_image(par, (32, 32), h, psf=PSF3, pixel_response=True)
    rows = [(w, dx, dy, ixx + h * h / 12, ixy, iyy + h * h / 12) for w, dx, dy, ixx, ixy, iyy in psf_rows(PSF3)]
    b = model_image_reference(par, (32, 32), h, psf=rows)
    assert np.max(np.abs(a - b)) <= 1e-12 * b.max()


def noisy_stamps(rng, surveys, truth, psfs, one_weight=False):
    """Noisy stamps of ``truth`` through ``psfs`` (one per survey), weights varying per pixel
    with 5% masked, or of one weight."""
    out = []
    for s, psf in zip(surveys, psfs):
        n = s.stamp_size
        m = model_image_reference(truth, (n, n), s.pixel_scale, psf=psf_rows(psf))
        sig = m.max() / 10
        d = m + rng.normal(0, sig, m.shape)
        if one_weight:
            w = np.full(m.shape, sig**-2.0)
        else:
            w = rng.uniform(0.5, 1.5, m.shape) / sig**2
            w[rng.random(m.shape) < 0.05] = 0.0
        out.append((d, w, s.pixel_scale, psf))
    return out


def stampset(stamps):
    return StampSet([s[0] for s in stamps], [s[1] for s in stamps], [s[2] for s in stamps],
                    psfs=[s[3] for s in stamps])


def random_pars(rng, nw):
    pars = np.column_stack([
        rng.normal(0, 0.3, nw), rng.normal(0, 0.3, nw), rng.uniform(-0.7, 0.7, nw),
        rng.uniform(-0.7, 0.7, nw), np.exp(rng.uniform(np.log(1e-3), np.log(5.0), nw)),
        np.exp(rng.uniform(np.log(1e-2), np.log(100.0), nw)),
    ])
    pars[:10, 2] = 0.0
    pars[:10, 3] = 0.97  # |rho| > RHO_MAX for the galaxy's narrow components: the row kernel
    pars[10:15, 0] = 4.0  # centre outside the stamps
    return pars


PSF_LSST = PsfMixture([0.6, 0.4], [(0.0, 0.0), (0.02, -0.01)], [(0.05, 0.005, 0.045), (0.2, -0.02, 0.22)])


@pytest.mark.parametrize("fit", ["lsst", "euclid", "joint"])
def test_logpost_through_mixture_equals_brute_force(fit):
    """log_posterior (exact, both kernels) through mixture PSFs equals the brute-force
    -1/2 sum w (d - m)^2 + centre prior, per stamp PSFs of different numbers of Gaussians."""
    surveys, psfs = {"lsst": ([LSST], [PSF3]), "euclid": ([EUCLID], [PSF3]),
                     "joint": ([LSST, EUCLID], [PSF_LSST, PSF3])}[fit]
    rng = np.random.default_rng(4)
    truth = np.array([0.03, -0.02, 0.2, 0.1, 0.25, 3.0])
    stamps = noisy_stamps(rng, surveys, truth, psfs)
    ss = stampset(stamps)
    pars = np.vstack([truth + rng.normal(0, 1, (15, 6)) * [0.1, 0.1, 0.2, 0.2, 0.1, 0.5], random_pars(rng, 25)])
    pars[:, 4] = np.abs(pars[:, 4])
    pars[:, 5] = np.abs(pars[:, 5])
    got = ss.log_posterior(pars)
    ref = np.empty(len(pars))
    for i, p in enumerate(pars):
        ref[i] = -0.5 * (p[0] ** 2 + p[1] ** 2) / ss.prior.sigma_c**2
        for d, w, h, psf in stamps:
            m = model_image_reference(p, d.shape, h, psf=psf_rows(psf))
            ref[i] -= 0.5 * np.sum(w * (d - m) ** 2)
    fin = np.isfinite(ref)
    assert fin.sum() >= 35 and np.array_equal(np.isfinite(got), fin)
    assert np.allclose(got[fin], ref[fin], rtol=1e-11, atol=1e-8)
    # the residuals (row kernel) agree as well
    r = ss.residuals(truth)
    full = np.concatenate([(np.sqrt(w) * (d - model_image_reference(truth, d.shape, h, psf=psf_rows(psf)))).ravel()
                           for d, w, h, psf in stamps])
    assert np.max(np.abs(r - full)) <= 1e-12 * np.max(np.abs(full))


@pytest.mark.parametrize("fit", ["lsst", "euclid", "joint"])
@pytest.mark.parametrize("tol", [1e-6, 1e-3, 1e-1])
@pytest.mark.parametrize("one_weight", [False, True], ids=["pixel-weights", "one-weight"])
def test_truncated_loglike_within_bound_mixture_psf(fit, tol, one_weight):
    """The truncation bound (gmix.likelihood docstring: K = ncomp_gal x n_psf convolved
    components, M their summed peaks) holds through a 3-Gaussian elliptical, offset PSF on noisy
    stamps with masked pixels or of one weight, for random (also narrow, elongated, off-centre,
    faint) parameters, and it truncates."""
    surveys, psfs = {"lsst": ([LSST], [PSF3]), "euclid": ([EUCLID], [PSF3]),
                     "joint": ([LSST, EUCLID], [PSF_LSST, PSF3])}[fit]
    rng = np.random.default_rng(12)
    truth = np.array([0.03, -0.02, 0.2, 0.1, 0.25, 3.0])
    ss = stampset(noisy_stamps(rng, surveys, truth, psfs, one_weight))
    pars = random_pars(rng, 300)
    exact = ss.log_posterior(pars)
    trunc = ss.log_posterior(pars, tol=tol)
    fin = np.isfinite(exact)
    assert np.array_equal(fin, np.isfinite(trunc))
    d = np.abs(trunc[fin] - exact[fin])
    assert np.all(d <= tol)
    assert np.any(d > 0)
    assert np.array_equal(ss.log_prob_fn(tol)(pars[fin]), trunc[fin])


def test_round_psf_as_mixture_is_bit_identical():
    """psf_sigmas and the one-Gaussian mixtures they stand for give the same numbers bit for bit
    (log-posteriors exact and truncated, model images), with and without the pixel response."""
    rng = np.random.default_rng(8)
    truth = np.array([0.03, -0.02, 0.2, 0.1, 0.25, 3.0])
    ims = [rng.normal(0, 1, (32, 32)), rng.normal(0, 1, (64, 64))]
    wts = [np.ones((32, 32)), rng.uniform(0.5, 1, (64, 64))]
    hs = [0.2, 0.1]
    pars = truth + rng.normal(0, 1, (40, 6)) * [0.1, 0.1, 0.2, 0.2, 0.1, 0.5]
    for pr in (False, True):
        a = StampSet(ims, wts, hs, [0.3, 0.08], pixel_response=pr)
        b = StampSet(ims, wts, hs, psfs=[PsfMixture.gaussian(0.3), PsfMixture.gaussian(0.08)], pixel_response=pr)
        assert np.array_equal(a.geoms, b.geoms)
        for tol in (0.0, 1e-3):
            assert np.array_equal(a.log_posterior(pars, tol), b.log_posterior(pars, tol))
        assert a.psf_T == pytest.approx([2 * (0.09 + pr * 0.04 / 12), 2 * (0.0064 + pr * 0.01 / 12)], rel=1e-15)


def test_lm_start_subtracts_mixture_T():
    """The LM start's T is the stamp's second moment about the centre minus the PSF's T about
    the centre (sum_j w_j (T_j + |d_j|^2)); for a noiseless, finely sampled stamp of a galaxy at
    the centre that recovers the galaxy's T."""
    truth = (0.0, 0.0, 0.0, 0.0, 0.5, 10.0)
    n, h = 200, 0.05
    img = model_image(truth, (n, n), h, psf=PSF3)
    ss = StampSet([img], [np.ones((n, n))], [h], psfs=[PSF3])
    w, d, c = PSF3.weights, PSF3.centres, PSF3.covariances
    assert ss.psf_T[0] == pytest.approx(float(w @ (c[:, 0] + c[:, 2] + (d**2).sum(axis=1))), rel=1e-14)
    assert start_point(ss, (0.0, 0.0))[4] == pytest.approx(0.5, rel=1e-3)


def test_refusals():
    im = [np.zeros((8, 8))]
    with pytest.raises(ValueError, match="exactly one"):
        StampSet(im, im, [0.2])
    with pytest.raises(ValueError, match="exactly one"):
        StampSet(im, im, [0.2], [0.3], psfs=[PSF3])
    with pytest.raises(ValueError, match="> 0"):
        StampSet(im, im, [0.2], psfs=[PsfMixture([1.2, -0.2], [(0, 0), (0, 0)], [(0.1, 0, 0.1), (0.2, 0, 0.2)])])
    with pytest.raises(ValueError, match="sum to 1"):
        StampSet(im, im, [0.2], psfs=[PsfMixture([0.5, 0.4], [(0, 0), (0, 0)], [(0.1, 0, 0.1), (0.2, 0, 0.2)])])
    with pytest.raises(ValueError, match="semi-definite"):
        StampSet(im, im, [0.2], psfs=[PsfMixture([1.0], [(0, 0)], [(0.1, 0.2, 0.1)])])
    with pytest.raises(ValueError, match="flagged"):
        StampSet(im, im, [0.2], psfs=[PsfMixture([1.0], [(0, 0)], [(0.1, 0, 0.1)], flags=4)])
    with pytest.raises(ValueError, match="1 to 5"):
        StampSet(im, im, [0.2], psfs=[PsfMixture(np.full(6, 1 / 6), np.zeros((6, 2)), np.tile([0.1, 0, 0.1], (6, 1)))])
    with pytest.raises(ValueError, match="PSFs"):
        StampSet(im, im, [0.2], psfs=[PSF3, PSF3])
    assert math.isnan(PSF3.residual) and PSF3.converged and PSF3.flags == 0


def rotation_jacobian(h, theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[h * c, -h * s], [h * s, h * c]])


@pytest.mark.parametrize("psf", [None, PSF3], ids=["round", "mixture"])
def test_jacobian_stamps(psf):
    """A per-stamp Jacobian: J = h I, o = 0 gives the plain stamp (to rounding); a rotated,
    sheared, offset grid gives the brute-force model at the pixels' sky positions (1e-12 of the
    peak), and its log-posterior (column and row kernels) the brute-force one."""
    psf = PsfMixture.gaussian(0.3) if psf is None else psf
    par = (0.05, -0.03, 0.3, -0.2, 0.4, 5.0)
    plain = model_image(par, (32, 32), 0.2, psf=psf)
    ident = model_image(par, (32, 32), 0.2, psf=psf, jacobian=(0.2 * np.eye(2), (0.0, 0.0)))
    assert np.max(np.abs(plain - ident)) <= 1e-13 * plain.max()
    jac = (rotation_jacobian(0.2, 0.4) @ np.array([[1.02, 0.03], [0.0, 0.98]]), np.array([0.07, -0.04]))
    mine = model_image(par, (32, 30), 0.2, psf=psf, jacobian=jac)
    ref = model_image_reference(par, (32, 30), 0.2, psf=psf_rows(psf), jacobian=jac)
    assert np.max(np.abs(mine - ref)) <= 1e-12 * ref.max()
    rng = np.random.default_rng(9)
    d = ref + rng.normal(0, ref.max() / 10, ref.shape)
    w = np.full(ref.shape, (ref.max() / 10) ** -2)
    ss = StampSet([d], [w], [0.2], psfs=[psf], jacobians=[jac])
    pars = np.array(par) + rng.normal(0, 1, (30, 6)) * [0.1, 0.1, 0.2, 0.2, 0.1, 0.5]
    pars[:5, 2:4] = (0.0, 0.97)  # the row kernel
    got = ss.log_posterior(pars)
    for p, g in zip(pars, got):
        if not np.isfinite(g):
            continue
        m = model_image_reference(p, d.shape, 0.2, psf=psf_rows(psf), jacobian=jac)
        lp = -0.5 * (p[0] ** 2 + p[1] ** 2) / ss.prior.sigma_c**2 - 0.5 * np.sum(w * (d - m) ** 2)
        assert g == pytest.approx(lp, rel=1e-11, abs=1e-8)
    assert np.all(np.abs(ss.log_posterior(pars, tol=1e-3)[np.isfinite(got)] - got[np.isfinite(got)]) <= 1e-3)
    with pytest.raises(ValueError, match="non-singular"):
        StampSet([d], [w], [0.2], psfs=[psf], jacobians=[(np.zeros((2, 2)), (0, 0))])
