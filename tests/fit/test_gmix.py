"""The Gaussian-mixture models and numba kernels against GalSim and brute-force numpy."""

import math

import galsim  # a hard dependency: a failed import fails the suite
import numpy as np
import pytest
from gmix_reference import model_image_reference  # tests/fit/

from shapecube.fit.gmix.mixture import CHI2_CUT
from shapecube.fit.gmix.models import (
    EXP_F,
    EXP_P,
    get_model,
    mixture_T_over_rhalf2,
    moments_from_e,
    pixel_coords,
    psf_variance,
)
from shapecube.fit.gmix.stamps import StampSet, model_image
from shapecube.sim.survey import EUCLID, LSST

TIGHT = galsim.GSParams(kvalue_accuracy=1e-12, folding_threshold=1e-7, maxk_threshold=1e-12,
                        xvalue_accuracy=1e-12, maximum_fft_size=16384)


def galsim_gaussian(T, e1, e2, flux, c1=0.0, c2=0.0):
    """GalSim's sheared Gaussian of total second moment T: shear preserves area, so a Gaussian
    of sigma s sheared by g has a^2 = s^2 (1+g)/(1-g), b^2 = s^2 (1-g)/(1+g) and
    T = a^2 + b^2 = 2 s^2 (1 + g^2) / (1 - g^2)."""
    g2 = e1 * e1 + e2 * e2
    s = math.sqrt(0.5 * T * (1 - g2) / (1 + g2))
    return galsim.Gaussian(sigma=s, flux=flux, gsparams=TIGHT).shear(g1=e1, g2=e2).shift(c1, c2)


def galsim_mixture(params, model="exp"):
    c1, c2, e1, e2, T, F = params
    p, f = get_model(model)
    return galsim.Add([galsim_gaussian(T * fk, e1, e2, F * pk, c1, c2) for pk, fk in zip(p, f)])


def galsim_draw(obj, survey, psf_sigma=None):
    psf_sigma = survey.psf_sigma if psf_sigma is None else psf_sigma
    if psf_sigma > 0:
        obj = galsim.Convolve(obj, galsim.Gaussian(sigma=psf_sigma, gsparams=TIGHT), gsparams=TIGHT)
    n = survey.stamp_size
    im = obj.drawImage(nx=n, ny=n, scale=survey.pixel_scale, method="no_pixel")
    return im.array / survey.pixel_area


def test_mixture_coefficients():
    p, f = get_model("exp")
    assert p.sum() == pytest.approx(1.0, abs=1e-14)
    assert (p * f).sum() == pytest.approx(1.0, abs=1e-14)
    # the published (6-digit) numbers are normalised to 1e-6
    assert EXP_P.sum() == pytest.approx(1.0, abs=1e-6)
    assert (EXP_P * EXP_F).sum() == pytest.approx(1.0, abs=1e-6)
    # T / r_half^2 of the 6-Gaussian mixture (a true exponential has 2.130)
    assert 2.05 < mixture_T_over_rhalf2("exp") < 2.13
    assert mixture_T_over_rhalf2("gauss") == pytest.approx(1.0 / math.log(2.0), rel=1e-10)


def test_pixel_coords_convention():
    x = pixel_coords(32, 0.2)
    assert x[0] == pytest.approx(-3.1) and x[-1] == pytest.approx(3.1)
    assert x[15] == pytest.approx(-0.1) and x[16] == pytest.approx(0.1)


@pytest.mark.parametrize("e1,e2", [(0.0, 0.0), (0.3, 0.0), (0.0, 0.3), (-0.2, 0.45), (0.7, -0.5)])
def test_single_gaussian_equals_galsim_shear(e1, e2):
    s = 0.4
    gal = galsim.Gaussian(sigma=s, flux=3.0).shear(g1=e1, g2=e2)
    ref = galsim_draw(gal, LSST, psf_sigma=0.0)
    g2 = e1 * e1 + e2 * e2
    T = 2 * s * s * (1 + g2) / (1 - g2)
    mine = model_image((0, 0, e1, e2, T, 3.0), ref.shape, LSST.pixel_scale, 0.0, model="gauss")
    assert np.max(np.abs(mine - ref)) <= 1e-6 * ref.max()
    # the moments of this profile: T = Ixx + Iyy, (Ixx - Iyy)/T = distortion
    ixx, ixy, iyy = moments_from_e(e1, e2, T)
    assert ixx + iyy == pytest.approx(T)
    assert (ixx - iyy) / T == pytest.approx(2 * e1 / (1 + g2))


@pytest.mark.parametrize("survey", [LSST, EUCLID], ids=["lsst", "euclid"])
@pytest.mark.parametrize("params", [
    (0.0, 0.0, 0.0, 0.0, 0.3, 1.0),
    (0.05, -0.07, 0.25, -0.4, 0.5, 7.0),
    (-0.13, 0.02, -0.6, 0.1, 0.02, 2.0),
    (0.3, 0.2, 0.1, 0.2, 3.0, 40.0),
])
def test_exp_mixture_equals_galsim(survey, params):
    """Sum of sheared, shifted GalSim Gaussians convolved with the PSF Gaussian (FFT with tight
    GSParams), no pixel, / pixel area, equals our model image."""
    ref = galsim_draw(galsim_mixture(params), survey)
    mine = model_image(params, ref.shape, survey.pixel_scale, survey.psf_sigma)
    assert np.max(np.abs(mine - ref)) <= 1e-6 * ref.max()
    # and the numpy reference renderer
    slow = model_image_reference(params, ref.shape, survey.pixel_scale, survey.psf_sigma**2)
    assert np.max(np.abs(mine - slow)) <= 1e-13 * slow.max()


def test_pixel_response_option_adds_variance():
    assert psf_variance(0.3, 0.2, False) == pytest.approx(0.09)
    assert psf_variance(0.3, 0.2, True) == pytest.approx(0.09 + 0.04 / 12)
    par = (0.0, 0.0, 0.2, 0.1, 0.3, 1.0)
    a = model_image(par, (32, 32), 0.2, 0.3, pixel_response=True)
    b = model_image_reference(par, (32, 32), 0.2, 0.09 + 0.04 / 12)
    assert np.allclose(a, b, rtol=0, atol=1e-13 * b.max())


def test_convolution_moments_add():
    """Finely sampled model: measured second moments = galaxy moments + PSF variance."""
    par = (0.0, 0.0, 0.3, -0.2, 0.4, 1.0)
    psf_sigma = 0.25
    n, h = 1200, 0.01
    img = model_image(par, (n, n), h, psf_sigma)
    x = pixel_coords(n, h)
    X, Y = np.meshgrid(x, x)
    flux = img.sum() * h * h
    assert flux == pytest.approx(1.0, rel=1e-9)
    ixx = (img * X * X).sum() * h * h / flux
    iyy = (img * Y * Y).sum() * h * h / flux
    ixy = (img * X * Y).sum() * h * h / flux
    gxx, gxy, gyy = moments_from_e(par[2], par[3], par[4])
    assert ixx == pytest.approx(gxx + psf_sigma**2, rel=1e-8)
    assert iyy == pytest.approx(gyy + psf_sigma**2, rel=1e-8)
    assert ixy == pytest.approx(gxy, rel=1e-8)


def brute_force_logpost(pars, stamps, sigma_c):
    """numpy reference: full exp evaluation, -0.5 sum w (d-m)^2 + Gaussian centre prior."""
    out = []
    for p in pars:
        c1, c2, e1, e2, T, F = p
        if not (e1 * e1 + e2 * e2 < 1 and 0 <= T <= 1e5 and 0 <= F <= 1e7 and np.isfinite(c1)):
            out.append(-np.inf)
            continue
        lp = -0.5 * (c1 * c1 + c2 * c2) / sigma_c**2
        for d, w, h, ps in stamps:
            m = model_image_reference(p, d.shape, h, ps**2)
            lp += -0.5 * np.sum(w * (d - m) ** 2)
        out.append(lp)
    return np.array(out)


def stampset_of(stamps):
    """A StampSet of ``random_stamps``' (data, weight, psf, pixel) tuples."""
    return StampSet(*(list(col) for col in zip(*stamps)))


def random_stamps(rng, surveys, truth, one_weight=False):
    """Noisy stamps of ``truth``; weights vary per pixel with some masked (0), or, with
    ``one_weight``, are the stamp's one inverse noise variance (the simulation's default)."""
    stamps = []
    for s in surveys:
        n = s.stamp_size
        m = model_image_reference(truth, (n, n), s.pixel_scale, s.psf_sigma**2)
        sig = m.max() / 10
        d = m + rng.normal(0, sig, m.shape)
        if one_weight:
            w = np.full(m.shape, sig**-2.0)
        else:
            w = rng.uniform(0.5, 1.5, m.shape) / sig**2
            w[rng.random(m.shape) < 0.05] = 0.0  # some masked pixels
        stamps.append((d, w, s.pixel_scale, s.psf_sigma))
    return stamps


@pytest.mark.parametrize("surveys", [[LSST], [EUCLID], [LSST, EUCLID]], ids=["lsst", "euclid", "joint"])
@pytest.mark.parametrize("one_weight", [False, True], ids=["pixel-weights", "one-weight"])
def test_batched_logpost_equals_brute_force(surveys, one_weight):
    rng = np.random.default_rng(3)
    truth = np.array([0.03, -0.02, 0.2, 0.1, 0.25, 3.0])
    stamps = random_stamps(rng, surveys, truth, one_weight)
    ss = stampset_of(stamps)
    nw = 50
    pars = truth + rng.normal(0, 1, (nw, 6)) * np.array([0.1, 0.1, 0.2, 0.2, 0.1, 0.5])
    pars[0, 4] = 0.0  # T = 0 (point source) is inside the prior
    pars[1, 2:4] = (0.8, 0.59)  # |e| just inside
    pars[2, 2:4] = (0.8, 0.61)  # |e| just outside
    pars[3, 4] = -1e-3
    pars[4, 5] = -1.0
    pars[5, 0] = np.nan
    pars[6, 0] = 2.5  # far off-centre: cut ranges clamp at the stamp edge
    got = ss.log_posterior(pars)
    ref = brute_force_logpost(pars, stamps, ss.prior.sigma_c)
    assert np.array_equal(np.isfinite(got), np.isfinite(ref))
    assert not np.isfinite(got[[2, 3, 4, 5]]).any()
    fin = np.isfinite(ref)
    assert np.allclose(got[fin], ref[fin], rtol=1e-11, atol=1e-8)
    # single evaluations equal batched ones exactly
    for k in (0, 1, 7, 20):
        assert ss.log_posterior(pars[k:k + 1])[0] == got[k]


def test_row_cut_is_negligible():
    """The CHI2_CUT ranges drop < 1e-16 of each component's peak; with the rounding of the
    row recurrence (~n_pixels * eps relative) the model equals the exact one to 1e-13 of the
    peak, also for narrow, very elliptical and off-centre components."""
    assert math.exp(-0.5 * CHI2_CUT) < 1.1e-16
    for par in [(0.0, 0.0, 0.9, 0.0, 0.002, 1.0), (0.01, 0.02, -0.5, 0.7, 0.01, 1.0),
                (1.0, -2.0, 0.3, 0.3, 0.05, 1.0)]:
        a = model_image(par, (64, 64), 0.1, 0.0255)
        b = model_image_reference(par, (64, 64), 0.1, 0.0255**2)
        assert np.max(np.abs(a - b)) < 1e-13 * b.max()


def test_residuals_and_s2n():
    rng = np.random.default_rng(5)
    truth = np.array([0.0, 0.0, 0.1, 0.1, 0.3, 2.0])
    stamps = random_stamps(rng, [LSST], truth)
    d, w, h, ps = stamps[0]
    ss = StampSet([d], [w], [h], [ps])
    m = model_image_reference(truth, d.shape, h, ps**2)
    r = ss.residuals(truth)
    assert np.allclose(r, (np.sqrt(w) * (d - m)).ravel(), rtol=0, atol=1e-12 * np.abs(r).max())
    s2n = ss.s2n(truth)
    assert s2n == pytest.approx(np.sum(d * m * w) / np.sqrt(np.sum(m * m * w)), rel=1e-12)


@pytest.mark.parametrize("name", ["vexp", "vexp_fma"])
def test_vexp_accuracy(name):
    import shapecube.fit.gmix.mixture as mx

    x = np.concatenate([np.linspace(-745, 710, 20001), np.random.default_rng(0).uniform(-50, 50, 5000)])
    y = x.copy()
    getattr(mx, name)(y, np.empty(x.size, np.int64), x.size)
    ref = np.exp(np.clip(x, -700, 700))
    assert np.all(np.abs(y / ref - 1) < 5e-16 * 4)


@pytest.mark.parametrize("surveys", [[LSST], [EUCLID], [LSST, EUCLID]], ids=["lsst", "euclid", "joint"])
@pytest.mark.parametrize("tol", [1e-6, 1e-3, 1e-1])
@pytest.mark.parametrize("one_weight", [False, True], ids=["pixel-weights", "one-weight"])
def test_truncated_loglike_within_bound(surveys, tol, one_weight):
    """log_posterior(tol) differs from the exact one by <= tol (the proven bound of the
    noise-scaled truncation, gmix.likelihood docstring), for random parameters (incl. very elongated,
    narrow, off-centre and faint ones) on noisy stamps with masked pixels or of one weight; and
    it does truncate (not identical for all)."""
    rng = np.random.default_rng(11)
    truth = np.array([0.03, -0.02, 0.2, 0.1, 0.25, 3.0])
    stamps = random_stamps(rng, surveys, truth, one_weight)
    ss = stampset_of(stamps)
    nw = 400
    pars = np.column_stack([
        rng.normal(0, 0.3, nw), rng.normal(0, 0.3, nw), rng.uniform(-0.7, 0.7, nw),
        rng.uniform(-0.7, 0.7, nw), np.exp(rng.uniform(np.log(1e-3), np.log(5.0), nw)),
        np.exp(rng.uniform(np.log(1e-2), np.log(100.0), nw)),
    ])
    pars[:20, 2] = 0.0
    pars[:20, 3] = 0.97  # |rho| > RHO_MAX: row kernel
    pars[20:30, 0] = 4.0  # centre outside the stamps
    exact = ss.log_posterior(pars)
    trunc = ss.log_posterior(pars, tol=tol)
    fin = np.isfinite(exact)
    assert np.array_equal(fin, np.isfinite(trunc))
    d = np.abs(trunc[fin] - exact[fin])
    assert np.all(d <= tol)
    assert np.any(d > 0)
    # the emcee entry point equals log_posterior(tol) bit for bit
    assert np.array_equal(ss.log_prob_fn(tol)(pars[fin]), trunc[fin])


@pytest.mark.parametrize("one_weight", [False, True], ids=["pixel-weights", "one-weight"])
def test_column_kernel_equals_row_kernel(one_weight):
    """The column-recurrence kernel (default) and the row kernel (fallback) agree to rounding,
    with per-pixel weights and with one weight per stamp (the column kernel's weight-free
    reduction), and the per-pixel path agrees on a one-weight stamp too."""
    from shapecube.fit.gmix.likelihood import _col_workspace, _stamp_cols, _stamp_cross
    from shapecube.fit.gmix.mixture import CHI2_CUT, G_WCONST, _comps, _grid, _setup, _workspace

    rng = np.random.default_rng(2)
    truth = np.array([0.0, 0.0, 0.3, -0.2, 0.4, 5.0])
    d, w, h, ps = random_stamps(rng, [EUCLID], truth)[0]
    if one_weight:
        w = np.full_like(w, w.max())
    ss = StampSet([d], [w], [h], [ps])
    wconst = ss.geoms[0, G_WCONST]
    assert (wconst == w.max()) if one_weight else (wconst == 0.0 and np.ptp(w) > 0)
    g = _grid(ss.geoms, 0)
    assert g.off == 0 and (g.ny, g.nx) == d.shape and g.h == h
    nc = ss.pk.size
    cm = _comps(nc)
    rw = _workspace(ss.geoms, nc)
    cw = _col_workspace(ss.geoms, nc)
    cut = np.full(nc, CHI2_CUT)
    nfall = 0
    for par in truth + rng.normal(0, 1, (30, 6)) * np.array([0.3, 0.3, 0.2, 0.2, 0.2, 1.0]):
        par[4] = abs(par[4])
        assert _setup(*par, ss.geoms, 0, ss.pk, ss.fk, cm) == nc
        a, a0 = (_stamp_cols(ss.data, ss.wts, g, cm, nc, cw, cut, wc) for wc in (wconst, 0.0))
        b = _stamp_cross(ss.data, ss.wts, g, cm, nc, rw, cut)
        assert not cw.mbuf.any()  # the model buffer is left zeroed
        if np.isnan(a):  # not applicable (|rho| > RHO_MAX): the row kernel is used instead
            nfall += 1
            continue
        assert a == pytest.approx(b, rel=1e-12, abs=1e-9)
        assert a0 == pytest.approx(b, rel=1e-12, abs=1e-9)
    assert nfall < 10
