"""The PSF mixture fitter (``shapecube.fit.psf.fit_psf_mixture``, EM) against GalSim's profiles
and brute-force numpy moments; its flags."""

import math

import galsim
import numpy as np
import pytest

from shapecube.fit.gmix import StampSet
from shapecube.fit.gmix.models import pixel_coords
from shapecube.fit.psf import (
    PSF_FLAG_BAD_IMAGE,
    PSF_FLAG_DEGENERATE,
    PSF_FLAG_NO_FLUX,
    PSF_FLAG_NOT_CONVERGED,
    fit_psf_mixture,
    image_moments,
)


def draw(prof, n, h):
    """Surface brightness at pixel centres (no pixel convolution), float64."""
    return prof.drawImage(nx=n, ny=n, scale=h, method="no_pixel", dtype=np.float64).array / h**2


def brute_moments(img, h):
    """numpy brute force: centroid and second moments of the pixel values about it."""
    ny, nx = img.shape
    x = pixel_coords(nx, h)[None, :] + 0 * img
    y = pixel_coords(ny, h)[:, None] + 0 * img
    s = img.sum()
    cx, cy = (img * x).sum() / s, (img * y).sum() / s
    return cx, cy, ((img * (x - cx) ** 2).sum() / s, (img * (x - cx) * (y - cy)).sum() / s,
                    (img * (y - cy) ** 2).sum() / s)


@pytest.mark.parametrize("g1,g2,shift", [(0.0, 0.0, (0.0, 0.0)), (0.12, -0.07, (0.03, -0.02)),
                                          (-0.25, 0.2, (0.0, 0.05))])
def test_one_gaussian_recovers_galsim_parameters(g1, g2, shift):
    """An elliptical, shifted GalSim Gaussian drawn without pixel: the 1-Gaussian fit recovers
    sigma (through T = 2 s^2 (1 + g^2) / (1 - g^2)), e = g and the centre to 1e-4, and the
    residual is tiny."""
    s = 0.3
    prof = galsim.Gaussian(sigma=s, flux=2.5).shear(g1=g1, g2=g2).shift(*shift)
    psf = fit_psf_mixture(draw(prof, 128, 0.05), 0.05, 1)  # 6.4": no moment lost at the edge
    assert psf.flags == 0 and psf.converged
    gg = g1 * g1 + g2 * g2
    T = 2 * s * s * (1 + gg) / (1 - gg)
    assert psf.T == pytest.approx(T, rel=1e-4)
    sigma = math.sqrt(0.5 * psf.T * (1 - psf.e1**2 - psf.e2**2) / (1 + psf.e1**2 + psf.e2**2))
    assert sigma == pytest.approx(s, rel=1e-4)
    assert psf.e1 == pytest.approx(g1, abs=1e-4) and psf.e2 == pytest.approx(g2, abs=1e-4)
    assert psf.centroid == pytest.approx(shift, abs=1e-4 * s)
    assert psf.residual < 1e-5
    assert psf.weights.tolist() == [1.0]


PROFILES = {
    "moffat": galsim.Moffat(beta=2.5, fwhm=0.7).shear(g1=0.05, g2=0.02),
    "kolmogorov": galsim.Kolmogorov(fwhm=0.7).shear(g1=-0.03, g2=0.04),
}


@pytest.mark.parametrize("name", list(PROFILES))
def test_three_gaussians_fit_much_better(name):
    """Moffat (beta 2.5) and Kolmogorov, FWHM 0.7", 64 x 64 at 0.05": three Gaussians fit
    far better than one (measured relative residual, default tol: Moffat 0.28 -> 0.016,
    Kolmogorov 0.21 -> 0.006); the mixture's unweighted moments equal the image's (numpy brute
    force) to 1e-3 (EM keeps them: far better in fact); two Gaussians lie in between."""
    h = 0.05
    img = draw(PROFILES[name], 64, h)
    fits = {n: fit_psf_mixture(img, h, n) for n in (1, 2, 3)}
    for n, p in fits.items():
        assert p.flags == 0 and p.converged, (n, p.flags)
    r1, r2, r3 = (fits[n].residual for n in (1, 2, 3))
    assert r1 > 0.2 and r3 < 0.02 and r3 < r2 < r1
    assert r3 < 0.1 * r1
    cx, cy, mom = brute_moments(img, h)
    p = fits[3]
    assert p.moments() == pytest.approx(mom, rel=1e-3, abs=1e-3 * mom[0])
    assert p.centroid == pytest.approx((cx, cy), abs=1e-3 * math.sqrt(mom[0]))
    assert image_moments(img, h)[2] == pytest.approx(mom, rel=1e-12, abs=1e-15)
    # the fit's model image: the mixture at the image's flux
    model = img.sum() * h * h * p.image(img.shape, h)
    assert np.sqrt(np.sum((img - model) ** 2) / np.sum(img**2)) == pytest.approx(r3, rel=1e-9)
    assert p.weights.sum() == pytest.approx(1.0, abs=1e-12) and np.all(p.weights > 0)
    StampSet([img], [np.ones_like(img)], [h], psfs=[p])  # usable by the engine


def test_oversampled_image():
    """The same PSF drawn at 0.05" and 0.025" (oversampled): the same mixture moments."""
    prof = PROFILES["kolmogorov"]
    a = fit_psf_mixture(draw(prof, 64, 0.05), 0.05, 2)
    b = fit_psf_mixture(draw(prof, 128, 0.025), 0.025, 2)
    assert a.flags == 0 and b.flags == 0
    assert a.moments() == pytest.approx(b.moments(), rel=2e-3)


def test_noisy_star():
    """A noisy star (negative pixels clipped, a masked pixel) still fits, close to the
    noiseless fit, unflagged."""
    h = 0.05
    img = draw(PROFILES["moffat"], 64, h)
    rng = np.random.default_rng(3)
    noisy = img + rng.normal(0, 1e-3 * img.max(), img.shape)
    assert (noisy < 0).any()
    wt = np.ones_like(img)
    wt[10, 12] = 0.0
    ref = fit_psf_mixture(img, h, 3)
    p = fit_psf_mixture(noisy, h, 3, weight=wt)
    assert p.flags == 0 and p.converged
    assert p.T == pytest.approx(ref.T, rel=0.05)
    assert abs(p.e1 - ref.e1) < 0.01 and abs(p.e2 - ref.e2) < 0.01


def test_flags_on_bad_inputs():
    h = 0.05
    img = draw(galsim.Gaussian(sigma=0.3), 32, h)
    bad = img.copy()
    bad[3, 4] = np.nan
    assert fit_psf_mixture(bad, h, 2).flags == PSF_FLAG_BAD_IMAGE
    assert fit_psf_mixture(np.zeros((32, 32)), h, 2).flags == PSF_FLAG_NO_FLUX
    assert fit_psf_mixture(-img, h, 1).flags == PSF_FLAG_NO_FLUX
    assert fit_psf_mixture(img[0], h, 1).flags == PSF_FLAG_BAD_IMAGE
    assert fit_psf_mixture(img, h, 1, weight=np.ones((3, 3))).flags == PSF_FLAG_BAD_IMAGE
    delta = np.zeros((32, 32))
    delta[16, 16] = 1.0  # a point: singular covariance
    assert fit_psf_mixture(delta, h, 1).flags & PSF_FLAG_DEGENERATE
    moffat = draw(PROFILES["moffat"], 48, h)
    p = fit_psf_mixture(moffat, h, 3, maxiter=5)
    assert p.flags == PSF_FLAG_NOT_CONVERGED and not p.converged and p.niter == 5
    for q in (p, fit_psf_mixture(bad, h, 2)):  # a flagged fit is refused, never used
        assert q.flags
        with pytest.raises(ValueError, match="flagged"):
            StampSet([moffat], [np.ones_like(moffat)], [h], psfs=[q])
    assert np.all(np.isnan(fit_psf_mixture(bad, h, 2).weights))
    with pytest.raises(ValueError, match="ngauss"):
        fit_psf_mixture(img, h, 6)
    with pytest.raises(ValueError, match="pixel_scale"):
        fit_psf_mixture(img, 0.0, 1)
