"""The PSF of a survey as a Gaussian mixture, fitted to its image: ``fit_psf_mixture`` (EM),
returning a ``gmix.PsfMixture`` that ``gmix.StampSet(..., psfs=[...])`` convolves the galaxy
model with (docs/architecture.md, "A new PSF profile").

The fit. The image I_p (surface brightness at the centres x_p of its pixels, package pixel
convention ``gmix.models``; any pixel scale, so an oversampled PSF image works as well) is read
as a set of points x_p with non-negative weights I_p, and the mixture
sum_j w_j N(x; mu_j, Psi_j) is fitted to it by maximising the weighted log-likelihood
L = sum_p I_p ln sum_j w_j N(x_p; mu_j, Psi_j) / sum_p I_p with the EM algorithm (Dempster,
Laird & Rubin 1977, JRSS B 39, 1; for data given as weighted or binned points the E step's
responsibilities are simply weighted by the point's weight, e.g. McLachlan & Krishnan 2008,
"The EM Algorithm and Extensions", section 2.8). Each iteration:

    E step:  r_pj = w_j N(x_p; mu_j, Psi_j) / sum_k w_k N(x_p; mu_k, Psi_k)
             (from log densities, shifted by their maximum over j: no underflow far out);
    M step:  n_j = sum_p I_p r_pj,  w_j = n_j / sum_k n_k,  mu_j = sum_p I_p r_pj x_p / n_j,
             Psi_j = sum_p I_p r_pj (x_p - mu_j)(x_p - mu_j)^T / n_j.

L never decreases (Dempster et al.). The M step keeps the image's weighted moments exactly:
sum_j w_j mu_j is the image's centroid and sum_j w_j (Psi_j + (mu_j - c)(mu_j - c)^T) its
second moments about it, at every iteration, so the mixture's unweighted moments are those of
the image as sampled (to the convergence level); with one Gaussian the first M step lands on
them (the fit is the image's unweighted moments, Bernstein & Jarvis 2002, AJ 123, 583, eq. 2.2,
and converges at the second iteration). Start (deterministic): every Gaussian at the image's
centroid with weight 1/n and covariance s_j times the image's second moments, s_j from 0.3 to
1.6 in geometric steps (n = 1: s = 1), so that the Gaussians differ in size and EM can assign
the core and the wings. Converged when an iteration raised L by less than ``tol`` (nats per
unit flux: scale-free; EM's steps shrink geometrically, and where the mixture is degenerate,
more Gaussians than the image needs, L stops rising while the parameters still drift along
the degenerate directions, which change nothing in the image). EM converges linearly and,
for overlapping concentric Gaussians, slowly: the default tol = 1e-8 stops once the fit has
settled (a few hundred iterations for 3 Gaussians on a Moffat or Kolmogorov image, ~1 ms each
for 64 x 64 pixels); smaller tolerances mostly buy slow drifts along shallow directions.

What the mixture describes: the image as sampled, so a PSF drawn with the pixel response
(GalSim's default ``drawImage``) gives the effective PSF (PSF convolved with the pixel), to be
used with ``pixel_response=False``; one drawn with ``method="no_pixel"`` gives the PSF itself.
The moments are those of the image's finite stamp (a Moffat's wings beyond it are not seen).

Noise: ``fit_psf_mixture`` clips negative pixels to 0 before the fit (EM needs non-negative
weights) and leaves out pixels of zero ``weight`` (if a weight map is given); on a noisy star
the clipped noise is a positive floor the Gaussians must cover, which biases the size up
(benchmarks/RESULTS.md: +35% for Euclid's Airy at S/N 300, 8.4 times the truth for one
Gaussian on LSST's Gaussian PSF). Noisy stars are fitted by ``fit_star_mixture`` instead.

Noisy stars (``fit_star_mixture``, ``FitConfig.psf_s2n``). The star I_p = F m(x_p) + s + n_p
(flux F, unit-flux mixture m, sky s per pixel, noise n_p of mean 0) plus a constant pedestal B
>= -min(I) is a non-negative point weight V_p = I_p + B, and the density fitted to it is the
mixture plus a flat component, sum_j w_j N(x; c, Psi_j) + w_f / A (A the area of the used
pixels): the uniform "noise" component of model-based clustering (Banfield & Raftery 1993,
Biometrics 49, 803; Fraley & Raftery 2002, JASA 97, 611), whose weight here takes
the sky, the pedestal and the noise's mean, so that the Gaussians see the star alone: F = (sum_p
V_p) (sum_j w_j) h^2 and s = w_f sum_p V_p / N_pix - B. The fitted equations sum_p V_p d ln f(x_p)
/ d theta = 0 hold in expectation at the truth whatever B, for a star that is such a mixture
(E V_p is the model's value up to the normalisation), so B moves the result only by noise (it sets the weighting: a larger B is
nearer least squares, and slower to converge); the default is -min(I) plus 3 robust sigmas.
The Gaussians share one centre (a star's PSF is one object; it also removes the freedom of a
Gaussian to wander onto a noise peak): the M step is then two conditional maximisations, the
centre given the covariances and the covariances about it (ECM, Meng & Rubin 1993, Biometrika
80, 267), L never decreasing. Each covariance's eigenvalues are held at or above the variance of
a pixel, h^2 / 12 (a star is pixel-convolved; the constrained M step clips the eigenvalues,
Ingrassia 2004, Stat. Methods Appl. 13, 151): unconstrained, a Gaussian collapsing onto one
bright noise pixel raises L without bound (Hathaway 1985, Ann. Stat. 13, 795). A fit whose star
has a matched-filter S/N sum(m I) / (sigma |m|) below 10 against the residual's robust noise is
flagged ``PSF_FLAG_NO_FLUX`` (pure noise fits to S/N ~ 4).

A PSF that cannot be fitted is flagged (``PSF_FLAG_*`` in ``PsfMixture.flags``),
never replaced: a non-finite or non-2-D image (``PSF_FLAG_BAD_IMAGE``), no positive flux
(``PSF_FLAG_NO_FLUX``), EM not converged within ``maxiter`` (``PSF_FLAG_NOT_CONVERGED``), a
Gaussian whose weight vanished or whose covariance is not positive definite
(``PSF_FLAG_DEGENERATE``). ``StampSet`` refuses a flagged mixture. ``fitter_psf``, the PSF
model of a fit, also flags a mixture fitted on a grid that does not resolve the PSF
(``PSF_FLAG_UNDERSAMPLED``, ``psf_resolved``; ``psf_sampling("auto")`` chooses a grid that does),
one whose quality could not be measured (``PSF_FLAG_UNMEASURED``), and one whose size is off
the true PSF's by more than ``PSF_T_ERR_MAX`` (``PSF_FLAG_WRONG_SIZE``: one Gaussian fitted by EM
to a PSF with wings lands on the image's unweighted variance, 1.97x the adaptive size for LSST's
Kolmogorov PSF and 12.2x for Euclid's Airy, and the galaxies fitted through it had m ~ +1).

One Gaussian (``fitter_psf`` with ngauss = 1) is therefore fitted by least squares instead
(:func:`fit_psf_gaussian`: the adaptive moments, Bernstein & Jarvis 2002 section 3), which
follows the PSF's core; its pixel residual (Kolmogorov 0.12, Airy 0.32, the paper's
pixel-dominated Euclid Gaussian 0.075) is what it leaves out.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numba import njit

from shapecube.fit.gmix.mixture import NPSF_MAX
from shapecube.fit.gmix.models import pixel_coords
from shapecube.fit.gmix.psfmix import PsfMixture

__all__ = [
    "PSF_FLAG_BAD_IMAGE",
    "PSF_FLAG_DEGENERATE",
    "PSF_FLAG_NOT_CONVERGED",
    "PSF_FLAG_NO_FLUX",
    "PSF_FLAG_UNDERSAMPLED",
    "PSF_FLAG_UNMEASURED",
    "PSF_FLAG_WRONG_SIZE",
    "PSF_OVERSAMPLE_MAX",
    "PSF_SAMPLES_PER_SIGMA",
    "PSF_T_ERR_MAX",
    "fit_psf_gaussian",
    "fit_psf_mixture",
    "fit_star_mixture",
    "image_moments",
    "exact_gaussian_psf",
    "fitter_psf",
    "packed_mixture",
    "psf_resolved",
    "psf_sampling",
    "star_image",
]

#: ``PsfMixture.flags`` bits of a failed fit (module docstring)
PSF_FLAG_BAD_IMAGE = 1
PSF_FLAG_NO_FLUX = 2
PSF_FLAG_NOT_CONVERGED = 4
PSF_FLAG_DEGENERATE = 8
#: ``fitter_psf`` only (the PSF model of a fit, the mixture itself may be good): the image fitted
#: was sampled too coarsely to resolve the PSF (fewer than ``PSF_SAMPLES_PER_SIGMA`` samples per
#: sigma of its core, :func:`psf_resolved`), or the model's quality against the true PSF could
#: not be measured (adaptive moments failed on either image)
PSF_FLAG_UNDERSAMPLED = 16
PSF_FLAG_UNMEASURED = 32
#: ``fitter_psf`` only: the model's adaptive size is off the true PSF's by more than
#: ``PSF_T_ERR_MAX``, |(sigma_model / sigma_true)^2 - 1| > PSF_T_ERR_MAX
PSF_FLAG_WRONG_SIZE = 64
#: the largest PSF size error ``fitter_psf`` lets a fit through: 0.5 (a galaxy of the PSF's size
#: gets a multiplicative bias of the order of it). The models measured: 3 Gaussians within 1.5%
#: (Kolmogorov, Airy), one Gaussian on the paper's pixel-dominated 0.06" Euclid PSF -12.3%, one
#: Gaussian on LSST's Kolmogorov +97% and Euclid's Airy +1117% (docs/results/realistic-psf.md)
PSF_T_ERR_MAX = 0.5

#: the PSF image a mixture is fitted to resolves the PSF when the sigma of its core before the
#: pixel, FWHM / (2 sqrt(2 ln 2)), spans at least this many of its samples. Below, EM (and any
#: moment) reads an aliased image: the sampled variance of a Gaussian of sigma s at spacing h is
#: off by ~4 pi^2 (s/h)^2 exp(-2 pi^2 (s/h)^2) of itself (the first alias of its Fourier
#: transform; the pixel's top-hat, convolved into the image, has a slowly falling sinc and does
#: not help): ~1e-7 at 1 sample per sigma, 3e-4 at 0.75, 7% at 0.5. The paper's 0.06" Euclid PSF on
#: 0.1" pixels has 0.25: one Gaussian fitted there has 1.7 times the pixel-convolved PSF's variance
#: (docs/decisions.md#psf-model)
PSF_SAMPLES_PER_SIGMA = 1.0
#: the finest sampling ``psf_sampling("auto")`` chooses (a 64-pixel stamp: 1,024^2 samples)
PSF_OVERSAMPLE_MAX = 16
#: ``psf_sampling("auto")`` samples the smallest PSF of a survey with seeing scatter: its nominal
#: FWHM times exp(-_SCATTER_SIGMAS psf_fwhm_scatter)
_SCATTER_SIGMAS = 4.0

#: the start's covariance scales for n Gaussians span [_S_LO, _S_HI] geometrically
_S_LO, _S_HI = 0.3, 1.6
#: a Gaussian whose weight falls below this, or whose covariance's determinant falls below this
#: fraction of (T/2)^2, is degenerate
_W_MIN = 1e-10
_DET_MIN = 1e-14
#: ``fit_star_mixture``: the default pedestal's margin above -min(I), in robust noise sigmas, and
#: the flat component's least start weight
_PEDESTAL_SIGMAS = 3.0
_WF_START = 0.01
#: ``fit_star_mixture``: a fitted star of matched-filter S/N below this (against the robust noise
#: of the residual) is flagged ``PSF_FLAG_NO_FLUX``: pure noise fits to S/N ~ 4
_STAR_S2N_MIN = 10.0
#: ``fit_star_mixture``: the least eigenvalue of a Gaussian's covariance, in pixels^2 of the image
#: fitted: a pixel's own variance 1/12 (a star is pixel-convolved: each Gaussian of a mixture of
#: the PSF, convolved with the pixel, is at least that wide; noiseless fits of Kolmogorov and Airy
#: x jitter PSFs have no Gaussian below 0.56 pixel in sigma, 0.31 pixel^2)
_VAR_MIN_PIXELS = 1.0 / 12.0


def _robust_sigma(values) -> float:
    """The noise sigma of pixels that are mostly sky: 1.4826 x the median absolute deviation
    from the median (the normal distribution's MAD is 0.6745 sigma)."""
    v = np.asarray(values, dtype=np.float64)
    return float(1.4826 * np.median(np.abs(v - np.median(v))))


def image_moments(image, pixel_scale: float, weight=None):
    """(flux, (cx, cy), (Ixx, Ixy, Iyy)) of an image: flux sum(I) h^2, centroid and unweighted
    second moments about it (arcsec, arcsec^2), over the pixels of ``weight`` > 0 (all if
    None), with no clipping (the brute-force moments of the image as it is)."""
    img = np.asarray(image, dtype=np.float64)
    ny, nx = img.shape
    x = np.broadcast_to(pixel_coords(nx, pixel_scale)[None, :], img.shape)
    y = np.broadcast_to(pixel_coords(ny, pixel_scale)[:, None], img.shape)
    if weight is not None:
        img = np.where(np.asarray(weight) > 0, img, 0.0)
    s = img.sum()
    cx = (img * x).sum() / s
    cy = (img * y).sum() / s
    u, v = x - cx, y - cy
    return (float(s * pixel_scale * pixel_scale), (float(cx), float(cy)),
            (float((img * u * u).sum() / s), float((img * u * v).sum() / s), float((img * v * v).sum() / s)))


def _failed(ngauss, flags, niter=0):
    nan = np.full(ngauss, np.nan)
    return PsfMixture(nan, np.full((ngauss, 2), np.nan), np.full((ngauss, 3), np.nan), math.nan, niter,
                      False, flags)


_EM_CONVERGED, _EM_MAXITER, _EM_DEGENERATE = 0, 1, 2


def _checked_image(image, pixel_scale, weight, who: str):
    """(h, image, used pixels, flags) of a fitter's input: ValueError for a pixel scale <= 0;
    flags ``PSF_FLAG_BAD_IMAGE`` (image and mask then None) for a non-finite or non-2-D image
    or a weight map of another shape or not finite; used = weight > 0 (all if None)."""
    h = float(pixel_scale)
    if not (h > 0 and math.isfinite(h)):
        raise ValueError(f"{who}: pixel_scale must be > 0, got {pixel_scale!r}")
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2 or img.size == 0 or not np.all(np.isfinite(img)):
        return h, None, None, PSF_FLAG_BAD_IMAGE
    if weight is None:
        return h, img, np.ones(img.shape, bool), 0
    wmap = np.asarray(weight, dtype=np.float64)
    if wmap.shape != img.shape or not np.all(np.isfinite(wmap)):
        return h, None, None, PSF_FLAG_BAD_IMAGE
    return h, img, wmap > 0, 0


def _matched_s2n(star, model) -> float:
    """The S/N of a star along its fitted model (matched filter, sum(m I) / (sigma |m|), sigma
    the residual's robust noise; inf for a residual of no noise), not |m| / sigma, which a
    Gaussian collapsed onto one bright noise pixel makes arbitrarily large: pure noise fits to
    S/N ~ 4."""
    star, model = np.ravel(star), np.ravel(model)
    noise = _robust_sigma(star - model)
    return float(model @ star) / (noise * math.sqrt(float(model @ model))) if noise > 0 else math.inf


@njit(cache=True, nogil=True)
def _em_buffers(V, n):
    """The total sum(V) and the E step's work arrays for n Gaussians (``_e_step``)."""
    tot = 0.0
    for p in range(V.size):
        tot += V[p]
    return tot, np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty((n, 6))


@njit(cache=True, nogil=True)
def _e_step(X, Y, V, w, mu, cov, lflat, det_min, w_min, A, B, C, lnorm, lp, acc):
    """One E step of ``_em`` and ``_em_flat``: each Gaussian's precision (A, B, C) and log
    normalisation (lnorm, its weight included) into the given arrays, then one pass over the
    pixels: the responsibilities (log densities shifted by their maximum, the flat component's
    log density ``lflat`` among them; -inf: none) and into ``acc`` (n, 6) the weighted sums of 1,
    x, y, x^2, xy, y^2 per Gaussian. Returns (ok, L, accf): ok False for a determinant <= det_min
    or a weight <= w_min (nothing else computed), L = sum_p V_p ln(sum of densities) (not yet
    divided by the total), accf the flat component's responsibility sum."""
    n = w.size
    for j in range(n):
        det = cov[j, 0] * cov[j, 2] - cov[j, 1] * cov[j, 1]
        if not (det > det_min and w[j] > w_min):
            return False, 0.0, 0.0
        A[j] = cov[j, 2] / det
        B[j] = -cov[j, 1] / det
        C[j] = cov[j, 0] / det
        lnorm[j] = math.log(w[j]) - math.log(2.0 * math.pi * math.sqrt(det))
    flat = lflat > -np.inf
    acc[:, :] = 0.0
    accf = 0.0
    L = 0.0
    for p in range(X.size):
        if V[p] == 0.0:
            continue
        x = X[p]
        y = Y[p]
        mx = lflat
        for j in range(n):
            u = x - mu[j, 0]
            v = y - mu[j, 1]
            lp[j] = lnorm[j] - 0.5 * (A[j] * u * u + 2.0 * B[j] * u * v + C[j] * v * v)
            mx = max(mx, lp[j])
        rf = math.exp(lflat - mx) if flat else 0.0
        sr = rf
        for j in range(n):
            lp[j] = math.exp(lp[j] - mx)
            sr += lp[j]
        L += V[p] * (mx + math.log(sr))
        f = V[p] / sr
        accf += rf * f
        for j in range(n):
            r = lp[j] * f
            acc[j, 0] += r
            acc[j, 1] += r * x
            acc[j, 2] += r * y
            acc[j, 3] += r * x * x
            acc[j, 4] += r * x * y
            acc[j, 5] += r * y * y
    return True, L, accf


@njit(cache=True, nogil=True)
def _em(X, Y, V, w, mu, cov, tol, maxiter, det_min, w_min):
    """EM iterations (module docstring) on the points (X, Y) (arcsec) of weights V >= 0 (the
    clipped image values I_p), from and into w (n,), mu (n, 2), cov (n, 3) (Ixx, Ixy, Iyy), in
    place. One pass over the pixels
    per iteration: the E step's responsibilities (log densities shifted by their maximum over
    the Gaussians) and the M step's weighted sums of 1, x, y, x^2, xy, y^2 per Gaussian (the
    covariance from the raw moments: the points are within a stamp of the origin, so the
    cancellation costs ~eps |mu|^2 / Psi, negligible). Stops when L rose by < tol (the
    parameters of that E step are the fit: those of the iteration before). Returns (status,
    iterations): _EM_CONVERGED, _EM_MAXITER, or _EM_DEGENERATE (a determinant <= det_min, a
    weight <= w_min, a non-finite L)."""
    n = w.size
    tot, A, B, C, lnorm, lp, acc = _em_buffers(V, n)
    L_old = -np.inf
    for it in range(1, maxiter + 1):
        ok, L, _ = _e_step(X, Y, V, w, mu, cov, -np.inf, det_min, w_min, A, B, C, lnorm, lp, acc)
        if not ok:
            return _EM_DEGENERATE, it
        L /= tot
        if not math.isfinite(L):
            return _EM_DEGENERATE, it
        if L - L_old < tol:
            return _EM_CONVERGED, it
        L_old = L
        for j in range(n):
            nj = acc[j, 0]
            if not (nj > 0.0):
                return _EM_DEGENERATE, it
            w[j] = nj / tot
            mx_ = acc[j, 1] / nj
            my_ = acc[j, 2] / nj
            mu[j, 0] = mx_
            mu[j, 1] = my_
            cov[j, 0] = acc[j, 3] / nj - mx_ * mx_
            cov[j, 1] = acc[j, 4] / nj - mx_ * my_
            cov[j, 2] = acc[j, 5] / nj - my_ * my_
    return _EM_MAXITER, maxiter


@njit(cache=True, nogil=True)
def _em_flat(X, Y, V, w, mu, cov, wf, fix_wf, inv_area, var_min, tol, maxiter, det_min, w_min):
    """ECM iterations of concentric Gaussians plus a flat component (``fit_star_mixture``): as
    ``_em``, with the uniform density inv_area (1 / the area of the used pixels, arcsec^-2) of
    weight wf[0] as one more component (its responsibility in the E step, its weight the only
    parameter of its M step; a flat weight that reaches 0 stays 0, a pure mixture), and one
    centre shared by the Gaussians, so the M step is two conditional maximisations (the centre
    given the covariances, then the covariances about it: ECM, Meng & Rubin 1993, Biometrika
    80, 267; L still never decreases). fix_wf: the flat's weight is held at wf[0] (a known sky)
    and the Gaussians' weights share 1 - wf[0] in proportion to their n_j. Each covariance's eigenvalues are held >= var_min
    (arcsec^2): the M step's maximum over that constrained set clips the scatter matrix's
    eigenvalues (Ingrassia 2004, Stat. Methods Appl. 13, 151), which bounds L (a Gaussian
    collapsing onto one noise pixel makes the unconstrained L unbounded, Hathaway 1985, Ann.
    Stat. 13, 795). w, mu (every row the centre), cov, wf are updated in place; the Gaussians'
    and the flat's weights sum to 1. Returns (status, iterations) as ``_em``."""
    n = w.size
    tot, A, B, C, lnorm, lp, acc = _em_buffers(V, n)
    L_old = -np.inf
    for it in range(1, maxiter + 1):
        lflat = math.log(wf[0] * inv_area) if wf[0] > 0.0 else -np.inf
        ok, L, accf = _e_step(X, Y, V, w, mu, cov, lflat, det_min, w_min, A, B, C, lnorm, lp, acc)
        if not ok:
            return _EM_DEGENERATE, it
        L /= tot
        if not math.isfinite(L):
            return _EM_DEGENERATE, it
        if L - L_old < tol:
            return _EM_CONVERGED, it
        L_old = L
        if not fix_wf:
            wf[0] = accf / tot
        ntot = 0.0
        for j in range(n):
            ntot += acc[j, 0]
        # CM step 1, the common centre given the covariances of this E step: the maximum of
        # sum_j sum_p V_p r_pj ln N(x_p; c, Psi_j) over c solves
        # (sum_j n_j Psi_j^-1) c = sum_j n_j Psi_j^-1 xbar_j (xbar_j: component j's weighted mean)
        pxx = 0.0
        pxy = 0.0
        pyy = 0.0
        qx = 0.0
        qy = 0.0
        for j in range(n):
            nj = acc[j, 0]
            if not (nj > 0.0):
                return _EM_DEGENERATE, it
            xb = acc[j, 1] / nj
            yb = acc[j, 2] / nj
            pxx += nj * A[j]
            pxy += nj * B[j]
            pyy += nj * C[j]
            qx += nj * (A[j] * xb + B[j] * yb)
            qy += nj * (B[j] * xb + C[j] * yb)
        dp = pxx * pyy - pxy * pxy
        if not (dp > 0.0):
            return _EM_DEGENERATE, it
        cx = (pyy * qx - pxy * qy) / dp
        cy = (pxx * qy - pxy * qx) / dp
        # CM step 2: weights, and each covariance about that centre
        for j in range(n):
            nj = acc[j, 0]
            w[j] = nj / ntot * (1.0 - wf[0]) if fix_wf else nj / tot
            xb = acc[j, 1] / nj
            yb = acc[j, 2] / nj
            mu[j, 0] = cx
            mu[j, 1] = cy
            sxx = acc[j, 3] / nj - 2.0 * cx * xb + cx * cx
            sxy = acc[j, 4] / nj - cx * yb - cy * xb + cx * cy
            syy = acc[j, 5] / nj - 2.0 * cy * yb + cy * cy
            # eigenvalues m +- r; below var_min: S' = var_min 1 + (max(l1, var_min) - var_min) P1,
            # P1 = (S - l2 1) / (2 r) the projector on the larger eigenvalue's direction
            m = 0.5 * (sxx + syy)
            r = math.sqrt(0.25 * (sxx - syy) ** 2 + sxy * sxy)
            if m - r < var_min:
                l1 = m + r
                if r > 0.0 and l1 > var_min:
                    k = (l1 - var_min) / (2.0 * r)
                    sxx = var_min + k * (sxx - (m - r))
                    syy = var_min + k * (syy - (m - r))
                    sxy = k * sxy
                else:
                    sxx = var_min
                    syy = var_min
                    sxy = 0.0
            cov[j, 0] = sxx
            cov[j, 1] = sxy
            cov[j, 2] = syy
    return _EM_MAXITER, maxiter


def fit_psf_mixture(image, pixel_scale: float, ngauss: int, tol: float = 1e-8, maxiter: int = 5000,
                    weight=None) -> PsfMixture:
    """Fit ``ngauss`` (1 ... NPSF_MAX) Gaussians to a PSF image by EM (module docstring).

    image: 2-D ``[y, x]`` array, surface brightness at pixel centres (any normalisation; the
    mixture is normalised to total weight 1); pixel_scale: the image's pixel scale (arcsec);
    tol, maxiter: convergence (the rise of L in an iteration, nats per unit flux) and the
    iteration limit;
    weight: optional 2-D map, pixels of weight <= 0 left out. Returns a ``PsfMixture`` in
    arcsec (centres relative to the image centre), with ``residual`` = sqrt(sum (I - F m)^2 /
    sum I^2) over the used pixels (m the mixture's image, F the fitted flux sum(I_clipped) h^2),
    ``niter``, ``converged`` and ``flags`` (0, or ``PSF_FLAG_*``: never raises for bad data).
    Raises ValueError for an ngauss outside 1 ... NPSF_MAX or a pixel scale <= 0."""
    ngauss = int(ngauss)
    if not 1 <= ngauss <= NPSF_MAX:
        raise ValueError(f"fit_psf_mixture: ngauss must be in 1 ... {NPSF_MAX}, got {ngauss}")
    h, img, use, bad = _checked_image(image, pixel_scale, weight, "fit_psf_mixture")
    if bad:
        return _failed(ngauss, bad)
    ny, nx = img.shape
    X = np.ascontiguousarray(np.broadcast_to(pixel_coords(nx, h)[None, :], img.shape)[use])
    Y = np.ascontiguousarray(np.broadcast_to(pixel_coords(ny, h)[:, None], img.shape)[use])
    V_all = img[use]
    V = np.clip(V_all, 0.0, None)  # EM's point weights must be >= 0 (module docstring)
    tot = V.sum()
    if not (tot > 0):
        return _failed(ngauss, PSF_FLAG_NO_FLUX)
    # the start: the image's (clipped) moments, n Gaussians of scaled sizes
    cx = (V @ X) / tot
    cy = (V @ Y) / tot
    u, v = X - cx, Y - cy
    ixx, ixy, iyy = (V @ (u * u)) / tot, (V @ (u * v)) / tot, (V @ (v * v)) / tot
    T0 = ixx + iyy
    if not (T0 > 0 and ixx * iyy - ixy * ixy > _DET_MIN * (0.5 * T0) ** 2):
        return _failed(ngauss, PSF_FLAG_DEGENERATE)
    scales = np.ones(1) if ngauss == 1 else np.geomspace(_S_LO, _S_HI, ngauss)
    w = np.full(ngauss, 1.0 / ngauss)
    mu = np.tile([cx, cy], (ngauss, 1))
    cov = np.outer(scales, [ixx, ixy, iyy])
    status, niter = _em(X, Y, V, w, mu, cov, float(tol), int(maxiter), _DET_MIN * (0.5 * T0) ** 2, _W_MIN)
    converged = status == _EM_CONVERGED
    flags = PSF_FLAG_DEGENERATE if status == _EM_DEGENERATE else 0
    det = cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(mu)) and np.all(np.isfinite(w))):
        flags |= PSF_FLAG_DEGENERATE
    elif not np.all((det > _DET_MIN * (0.5 * T0) ** 2) & (cov[:, 0] > 0) & (w > _W_MIN)):
        flags |= PSF_FLAG_DEGENERATE
    if not converged:
        flags |= PSF_FLAG_NOT_CONVERGED
    if flags & PSF_FLAG_DEGENERATE:
        return _failed(ngauss, flags, niter)
    w = w / w.sum()
    psf = PsfMixture(w, mu, cov, math.nan, niter, converged, flags)
    model = tot * h * h * psf.image(img.shape, h)[use]
    resid = float(np.sqrt(np.sum((V_all - model) ** 2) / np.sum(V_all * V_all)))
    return PsfMixture(w, mu, cov, resid, niter, converged, flags)


def fit_psf_gaussian(image, pixel_scale: float, weight=None) -> PsfMixture:
    """One Gaussian fitted to a PSF image by least squares: the (amplitude, centre, covariance)
    minimising sum_p (I_p - A G(x_p; mu, Psi))^2, which is the image's adaptive moments
    (Bernstein & Jarvis 2002, AJ 123, 583, section 3: at the minimum the moments of I weighted
    by G are mu and Psi / 2, the fixed point the adaptive-moment iteration finds), here GalSim's
    HSM ``FindAdaptiveMom`` (Hirata & Seljak 2003, MNRAS 343, 459). EM with one Gaussian
    (:func:`fit_psf_mixture`) lands on the image's UNWEIGHTED moments instead, which a PSF with
    wings inflates (Kolmogorov LSST 1.97x, Airy Euclid 12x the adaptive size) and which depend on
    the stamp's size; the least-squares Gaussian follows the core, as a one-Gaussian PSF fit of
    the field does (the wings it leaves out bias the galaxies' m negative instead).

    image, pixel_scale, weight: as :func:`fit_psf_mixture` (pixels of weight <= 0 left out).
    Returns a one-Gaussian ``PsfMixture`` (weight 1, the centre relative to the image centre,
    arcsec and arcsec^2) with ``residual`` as :func:`fit_psf_mixture`'s (the model scaled to the
    image's flux sum(I) h^2, not to the least-squares amplitude: the mixture convolved with a
    galaxy has unit flux) and ``niter`` HSM's iterations; flags ``PSF_FLAG_BAD_IMAGE``,
    ``PSF_FLAG_NO_FLUX`` (sum <= 0) or ``PSF_FLAG_NOT_CONVERGED`` (HSM failed), never raises for
    bad data."""
    import galsim

    h, img, use, bad = _checked_image(image, pixel_scale, weight, "fit_psf_gaussian")
    if bad:
        return _failed(1, bad)
    tot = float(img[use].sum())
    if not (tot > 0):
        return _failed(1, PSF_FLAG_NO_FLUX)
    gimg = galsim.ImageD(np.ascontiguousarray(img), scale=h)
    wimg = galsim.ImageI(use.astype(np.int32)) if weight is not None else None
    res = gimg.FindAdaptiveMom(weight=wimg, strict=False)
    if res.moments_status != 0 or not (res.moments_sigma > 0):
        return _failed(1, PSF_FLAG_NOT_CONVERGED, int(res.moments_n_iter))
    # covariance: sigma = det(Psi)^(1/4) (HSM's size) times the unit-determinant shear matrix
    a = res.observed_shape.getMatrix() * (res.moments_sigma * h)
    cov = a @ a.T
    centre = gimg.true_center
    mu = [[(res.moments_centroid.x - centre.x) * h, (res.moments_centroid.y - centre.y) * h]]
    psf = PsfMixture(np.ones(1), mu, [[cov[0, 0], cov[0, 1], cov[1, 1]]], math.nan, int(res.moments_n_iter))
    model = tot * h * h * psf.image(img.shape, h)[use]
    return replace(psf, residual=float(np.sqrt(np.sum((img[use] - model) ** 2) / np.sum(img[use] ** 2))))


def fit_star_mixture(image, pixel_scale: float, ngauss: int, tol: float = 1e-8, maxiter: int = 20000,
                     weight=None, pedestal: float | None = None,
                     sky: float | None = None) -> tuple[PsfMixture, float, float]:
    """Fit ``ngauss`` Gaussians plus a flat background to a noisy star image by EM (the module
    docstring's "Noisy stars"). Returns (mixture, flux, sky): the ``PsfMixture`` of the star
    (weights normalised to 1 over the Gaussians; ``residual`` = sqrt(sum (I - s - F m)^2 / sum
    (I - s)^2) over the used pixels, the noise included), the star's fitted flux F (image units
    x arcsec^2, as ``image_moments``'s) and the fitted sky level s (image units per pixel). Flags
    as :func:`fit_psf_mixture` (never raises for bad data: NaN flux and sky then), with
    ``PSF_FLAG_NO_FLUX`` also for an image whose sum is not positive and for a fitted star of
    matched-filter S/N below ``_STAR_S2N_MIN`` (pure noise). maxiter: ECM converges more slowly
    than the noiseless EM (the flat takes most of the pedestalled image: ~1000-2000 iterations
    at S/N 100, a few cases 5000-10000), hence the larger default.

    pedestal: the constant B added to the image so that every point weight is >= 0 (default
    ``_PEDESTAL_SIGMAS`` robust noise sigmas above -min(I); ValueError for a B < max(0,
    -min(I))); the flat component's fitted weight absorbs it with the sky and the noise's mean,
    and the result does not depend on B in expectation. tol: the rise of L per iteration in nats
    per unit of the star's flux (L per unit of the pedestalled image's total, rescaled by
    total / flux, so that the criterion does not scale with B; ECM still converges more slowly
    for a larger B, the flat's share of the image). sky: None (default) fitted; a number, the
    sky known (image units per pixel): the flat's weight held at (B + sky) N_pix / sum V (B at
    least -sky), the Gaussians' flux sum(I - sky) h^2; returned as given."""
    ngauss = int(ngauss)
    if not 1 <= ngauss <= NPSF_MAX:
        raise ValueError(f"fit_star_mixture: ngauss must be in 1 ... {NPSF_MAX}, got {ngauss}")
    h, img, use, bad = _checked_image(image, pixel_scale, weight, "fit_star_mixture")
    if bad:
        return _failed(ngauss, bad), math.nan, math.nan
    if not use.any():
        return _failed(ngauss, PSF_FLAG_NO_FLUX), math.nan, math.nan
    ny, nx = img.shape
    X = np.ascontiguousarray(np.broadcast_to(pixel_coords(nx, h)[None, :], img.shape)[use])
    Y = np.ascontiguousarray(np.broadcast_to(pixel_coords(ny, h)[:, None], img.shape)[use])
    data = img[use]
    npix = data.size
    floor = max(0.0, -float(data.min()))
    if sky is not None:
        sky = float(sky)
        if not math.isfinite(sky):
            raise ValueError(f"fit_star_mixture: a known sky must be finite, got {sky!r}")
        floor = max(floor, -sky)
    if pedestal is None:
        B = floor + _PEDESTAL_SIGMAS * _robust_sigma(data)
    else:
        B = float(pedestal)
        if not (B >= floor and math.isfinite(B)):
            raise ValueError(f"fit_star_mixture: pedestal must be >= max(0, -min(image), -sky) = {floor!r}, "
                             f"got {pedestal!r}")
    V = data + B
    tot = float(V.sum())
    flux_pix = float(data.sum())
    Vc = np.clip(data, 0.0, None)
    totc = float(Vc.sum())
    if not (flux_pix > 0 and totc > 0 and tot > 0):
        return _failed(ngauss, PSF_FLAG_NO_FLUX), math.nan, math.nan
    # the start: the Gaussians from the clipped image's moments (as fit_psf_mixture's start), the
    # flat with the pedestal's share of the total (at least _WF_START: a sky the image shows
    # without negative pixels, B = 0, must be reachable; a weight of 0 stays 0)
    cx = (Vc @ X) / totc
    cy = (Vc @ Y) / totc
    u, v = X - cx, Y - cy
    ixx, ixy, iyy = (Vc @ (u * u)) / totc, (Vc @ (u * v)) / totc, (Vc @ (v * v)) / totc
    T0 = ixx + iyy
    if not (T0 > 0 and ixx * iyy - ixy * ixy > _DET_MIN * (0.5 * T0) ** 2):
        return _failed(ngauss, PSF_FLAG_DEGENERATE), math.nan, math.nan
    scales = np.ones(1) if ngauss == 1 else np.geomspace(_S_LO, _S_HI, ngauss)
    if sky is None:
        wf = np.array([min(max(B * npix / tot, _WF_START), 1.0 - _WF_START)])
    else:
        wf = np.array([(B + sky) * npix / tot])
        if not 0.0 <= wf[0] < 1.0:  # no flux above the known sky
            return _failed(ngauss, PSF_FLAG_NO_FLUX), math.nan, math.nan
    w = np.full(ngauss, (1.0 - wf[0]) / ngauss)
    mu = np.tile([cx, cy], (ngauss, 1))
    cov = np.outer(scales, [ixx, ixy, iyy])
    inv_area = 1.0 / (npix * h * h)
    status, niter = _em_flat(X, Y, V, w, mu, cov, wf, sky is not None, inv_area, _VAR_MIN_PIXELS * h * h,
                             float(tol) * flux_pix / tot, int(maxiter), _DET_MIN * (0.5 * T0) ** 2, _W_MIN)
    converged = status == _EM_CONVERGED
    flags = PSF_FLAG_DEGENERATE if status == _EM_DEGENERATE else 0
    det = cov[:, 0] * cov[:, 2] - cov[:, 1] ** 2
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(mu)) and np.all(np.isfinite(w)) and math.isfinite(wf[0])):
        flags |= PSF_FLAG_DEGENERATE
    elif not np.all((det > _DET_MIN * (0.5 * T0) ** 2) & (cov[:, 0] > 0) & (w > _W_MIN)):
        flags |= PSF_FLAG_DEGENERATE
    if not converged:
        flags |= PSF_FLAG_NOT_CONVERGED
    if flags & PSF_FLAG_DEGENERATE:
        return _failed(ngauss, flags, niter), math.nan, math.nan
    wsum = float(w.sum())
    flux = tot * wsum * h * h
    if sky is None:
        sky = wf[0] * tot / npix - B
    psf = PsfMixture(w / wsum, mu, cov, math.nan, niter, converged, flags)
    star = data - sky
    model = flux * psf.image(img.shape, h)[use]
    # a star not there: flagged, never passed on as a PSF
    if not _matched_s2n(star, model) >= _STAR_S2N_MIN:
        return _failed(ngauss, flags | PSF_FLAG_NO_FLUX, niter), math.nan, math.nan
    resid = float(np.sqrt(np.sum((star - model) ** 2) / np.sum(star * star)))
    return PsfMixture(w / wsum, mu, cov, resid, niter, converged, flags), flux, sky


# --- the PSF each fit convolves with (FitConfig.psf_ngauss, psf_oversample, psf_s2n) -----------

#: per-galaxy PSF record of a fit with a fitted mixture: (flags, residual, T error, e1 error, e2 error)
PSF_QUALITY = ("psf_flags", "psf_residual", "psf_T_err", "psf_e_err")
#: the stored columns of one fitted Gaussian (``psf_model_S``): weight, centre (arcsec), covariance (arcsec^2)
PSF_PARAMS = ("w", "dx", "dy", "Ixx", "Ixy", "Iyy")


def _adaptive(image, h):
    """(sigma, g1, g2) of the adaptive moments of an image (GalSim HSM), NaNs where they fail."""
    import galsim

    res = galsim.ImageD(np.ascontiguousarray(image), scale=h).FindAdaptiveMom(strict=False)
    if res.moments_status != 0:
        return math.nan, math.nan, math.nan
    return res.moments_sigma * h, res.observed_shape.g1, res.observed_shape.g2


def _star_gaussian(star, h) -> PsfMixture:
    """One least-squares Gaussian (:func:`fit_psf_gaussian`) of a noisy star (``star_image``: no
    sky), flagged ``PSF_FLAG_NO_FLUX`` below ``fit_star_mixture``'s S/N floor (the matched-filter
    S/N of the star along the fitted model against the residual's robust noise)."""
    psf = fit_psf_gaussian(star, h)
    if psf.flags:
        return psf
    model = psf.image(star.shape, h)
    model *= float(star.sum()) / float(model.sum())
    return psf if _matched_s2n(star, model) >= _STAR_S2N_MIN else _failed(1, PSF_FLAG_NO_FLUX, psf.niter)


def exact_gaussian_psf(survey, fwhm: float | None = None) -> PsfMixture:
    """The true PSF of a ``psf_profile = "gaussian"`` survey as one Gaussian: of sigma
    ``survey.psf_sigma`` at the nominal size (bit for bit the paper's round PSF), scaled to
    ``fwhm`` otherwise, sheared to (psf_e1, psf_e2): a round Gaussian of sigma s sheared by a
    reduced shear g has T = 2 s^2 (1 + |g|^2) / (1 - |g|^2) and ellipticity g
    (``gmix.models.moments_from_e``)."""
    from shapecube.errors import ConfigError
    from shapecube.fit.gmix.models import moments_from_e
    from shapecube.sim.psf import nominal_psf_fwhm

    if survey.psf_profile != "gaussian":
        raise ConfigError(f"{survey.name}.psf_profile = {survey.psf_profile!r} is not a Gaussian: the fit needs a "
                          f"model of it, set fit.psf_ngauss to 1 ... 5 (Gaussians fitted to its image)")
    nominal = nominal_psf_fwhm(survey)
    sigma = survey.psf_sigma if fwhm is None or float(fwhm) == nominal else survey.psf_sigma * float(fwhm) / nominal
    g1, g2 = float(survey.psf_e1), float(survey.psf_e2)
    if g1 == 0.0 and g2 == 0.0:
        return PsfMixture.gaussian(sigma)
    g2sum = g1 * g1 + g2 * g2
    T = 2.0 * sigma**2 * (1.0 + g2sum) / (1.0 - g2sum)
    ixx, ixy, iyy = (float(v) for v in moments_from_e(g1, g2, T))
    return PsfMixture(np.ones(1), np.zeros((1, 2)), np.array([[ixx, ixy, iyy]]))


def star_image(truth, s2n: float, rng) -> np.ndarray:
    """A noisy star: the PSF image ``truth`` plus Gaussian pixel noise of the sigma that makes
    its matched-filter S/N sqrt(sum truth^2) / sigma equal ``s2n`` (the galaxies' s2n at the
    truth, ``StampSet.s2n``), drawn from ``rng`` (a numpy Generator) as one standard normal
    per pixel, row by row."""
    truth = np.asarray(truth, dtype=np.float64)
    sigma = math.sqrt(float(np.sum(truth * truth))) / float(s2n)
    return truth + sigma * rng.standard_normal(truth.shape)


def _core_sigma(survey, fwhm: float | None) -> float:
    from shapecube.sim.psf import nominal_psf_fwhm
    from shapecube.sim.survey import FWHM_TO_SIGMA

    return (nominal_psf_fwhm(survey) if fwhm is None else float(fwhm)) * FWHM_TO_SIGMA


def psf_sampling(survey, oversample: int | str = "auto") -> int:
    """The oversampling of the PSF image a ``survey``'s mixture is fitted to (samples per stamp
    pixel per axis, ``FitConfig.psf_oversample``): an integer as given, or for "auto" the least
    one at which the survey's smallest PSF is resolved (:func:`psf_resolved`: its core's sigma
    spans ``PSF_SAMPLES_PER_SIGMA`` samples; the nominal FWHM, times exp(-4 psf_fwhm_scatter)
    with seeing scatter), at most ``PSF_OVERSAMPLE_MAX``. The paper's surveys: LSST 1 (0.7",
    0.2" pixels: 1.5 samples per sigma), Euclid 4 (0.06", 0.1" pixels: 0.25 per pixel, 1.02 at 4);
    the Airy x jitter Euclid PSF (0.151") 2."""
    if oversample != "auto":
        if isinstance(oversample, bool) or not isinstance(oversample, (int, np.integer)) or oversample < 1:
            raise ValueError(f"psf_sampling: oversample must be 'auto' or an integer >= 1, got {oversample!r}")
        return int(oversample)
    sigma = _core_sigma(survey, None) * math.exp(-_SCATTER_SIGMAS * float(survey.psf_fwhm_scatter))
    need = math.ceil(PSF_SAMPLES_PER_SIGMA * survey.pixel_scale / sigma - 1e-9)
    return int(min(max(need, 1), PSF_OVERSAMPLE_MAX))


def psf_resolved(survey, fwhm: float | None, oversample: int) -> bool:
    """Whether the PSF of total FWHM ``fwhm`` (None: the nominal), sampled every pixel_scale /
    ``oversample`` arcsec, is resolved: its core's sigma (FWHM / 2.3548) spans at least
    ``PSF_SAMPLES_PER_SIGMA`` samples."""
    return _core_sigma(survey, fwhm) * int(oversample) / survey.pixel_scale >= PSF_SAMPLES_PER_SIGMA * (1 - 1e-9)


def fitter_psf(survey, fwhm: float | None, ngauss: int, oversample: int | str = "auto", s2n: float = 0.0,
               rng=None) -> tuple[PsfMixture, tuple]:
    """The PSF model one fit of a ``survey`` stamp convolves with, and its quality.

    ngauss = 0: :func:`exact_gaussian_psf` (quality NaN, flags 0). ngauss >= 1: the true PSF of
    total FWHM ``fwhm`` (``shapecube.sim.psf.psf_image``: pixel-convolved, sampled every
    pixel_scale / oversample arcsec on a stamp_size * oversample image; ``oversample`` "auto":
    :func:`psf_sampling`'s), fitted by
    :func:`fit_psf_mixture` as it is (``s2n`` = 0) or, ``s2n`` > 0, as a noisy star
    (:func:`star_image` with the numpy Generator ``rng``) by :func:`fit_star_mixture`; ngauss = 1:
    the least-squares Gaussian of either (:func:`fit_psf_gaussian`, the adaptive moments; EM's one
    Gaussian is the unweighted moments, inflated by the wings); fitted on a finer grid than the
    stamps' the mixture describes the pixel-convolved PSF, the one the stamps' model evaluates
    at pixel centres. Quality (``PSF_QUALITY``): flags (0 or ``PSF_FLAG_*``; a flagged PSF is
    returned as it is, never replaced), the relative pixel residual against the true PSF's
    image I (unit sum), sqrt(sum (I - h^2 m)^2 / sum I^2) with m the unit-flux mixture's
    image (for ``s2n`` = 0 the fit's own residual), and the mixture's size
    and ellipticity errors against the true PSF's image, both from adaptive moments (GalSim
    HSM) on the same grid: T_err = (sigma_model / sigma_true)^2 - 1, e_err = g_model - g_true.
    A good mixture is flagged as a PSF model (the mixture and its record kept, the fits through it
    refused) where the grid does not resolve the PSF (``PSF_FLAG_UNDERSAMPLED``,
    :func:`psf_resolved`: an aliased image, whose moments are wrong) or where its size and
    ellipticity errors could not be measured (``PSF_FLAG_UNMEASURED``), or where its size is off
    by more than ``PSF_T_ERR_MAX`` (``PSF_FLAG_WRONG_SIZE``)."""
    from shapecube.sim.psf import psf_image

    if int(ngauss) == 0:
        return exact_gaussian_psf(survey, fwhm), (0, math.nan, math.nan, (math.nan, math.nan))
    oversample = psf_sampling(survey, oversample)
    h = survey.pixel_scale / oversample
    truth = psf_image(survey, fwhm, oversample=oversample)
    if s2n > 0:
        if rng is None:
            raise ValueError("fitter_psf: a star (s2n > 0) needs the numpy Generator rng of its noise")
        star = star_image(truth, s2n, rng)
        psf = fit_star_mixture(star, h, int(ngauss))[0] if int(ngauss) > 1 else _star_gaussian(star, h)
    else:
        psf = fit_psf_mixture(truth, h, int(ngauss)) if int(ngauss) > 1 else fit_psf_gaussian(truth, h)
    resolved = psf_resolved(survey, fwhm, oversample)
    if psf.flags:
        flags = int(psf.flags) | (0 if resolved else PSF_FLAG_UNDERSAMPLED)
        return replace(psf, flags=flags), (flags, psf.residual, math.nan, (math.nan, math.nan))
    model = psf.image(truth.shape, h)
    resid = psf.residual
    if s2n > 0:
        resid = float(np.sqrt(np.sum((truth - h * h * model) ** 2) / np.sum(truth * truth)))
    st, g1t, g2t = _adaptive(truth, h)
    sm, g1m, g2m = _adaptive(model, h)
    t_err, e_err = (sm / st) ** 2 - 1.0, (g1m - g1t, g2m - g2t)
    flags = 0 if resolved else PSF_FLAG_UNDERSAMPLED
    if not all(math.isfinite(v) for v in (t_err, *e_err)):
        flags |= PSF_FLAG_UNMEASURED
    elif abs(t_err) > PSF_T_ERR_MAX:
        flags |= PSF_FLAG_WRONG_SIZE
    if flags:
        psf = replace(psf, flags=flags)
    return psf, (flags, resid, t_err, e_err)


def packed_mixture(psf: PsfMixture, ngauss: int) -> np.ndarray:
    """(ngauss, 6) float64 rows (``PSF_PARAMS``) of a mixture, NaN rows for a failed one."""
    out = np.full((int(ngauss), len(PSF_PARAMS)), np.nan)
    n = min(int(ngauss), psf.ngauss)
    out[:n, 0] = psf.weights[:n]
    out[:n, 1:3] = psf.centres[:n]
    out[:n, 3:6] = psf.covariances[:n]
    return out
