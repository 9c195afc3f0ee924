"""Gaussian-mixture galaxy models and their geometry.

Model "exp": the exponential profile as a fixed mixture of 6 concentric, co-elliptical Gaussians,
Hogg & Lang (2013, PASP 125, 719), Table 1 (exp, M = 6). The published amplitudes and variances
are normalised here (docs/decisions.md#model) such that sum(p) = 1 and sum(p f) = 1, so that component k
has flux F p_k and second moment T_k = T f_k, and T is the total second moment of the mixture.
Model "gauss": a single Gaussian (for tests).

Geometry (package conventions): stamps are ``[y, x]`` arrays; pixel ``(i, j)`` of an N x N stamp
is centred at x = (j - (N-1)/2) * scale, y = (i - (N-1)/2) * scale (arcsec). A component of
second moment T_k and ellipticity e (reduced-shear type, |e| = (a-b)/(a+b)) has the covariance

    Sigma_k = (T_k / 2) * [[1 + d1, d2], [d2, 1 - d1]],   d = 2 e / (1 + |e|^2),

d being the distortion-type ellipticity (a^2-b^2)/(a^2+b^2) in the direction of e: for an
ellipse of axes a (along x) and b, Ixx : Iyy = a^2 : b^2 and (Ixx-Iyy)/(Ixx+Iyy) =
(a^2-b^2)/(a^2+b^2) = 2|e|/(1+|e|^2). The PSF (a circular Gaussian of variance s^2 per axis)
is convolved analytically: Sigma_k + s^2 I. The image value at a pixel centre is the surface
brightness F * sum_k p_k N(x; c, Sigma_k + s^2 I) (N normalised per arcsec^2). A PSF that is a
mixture of Gaussians (weights w_j, offsets d_j, covariances Psi_j; ``psfmix.PsfMixture``) gives
F * sum_k sum_j p_k w_j N(x; c + d_j, Sigma_k + Psi_j) (``mixture``).
"""

from __future__ import annotations

import numpy as np

from shapecube.schema import pixel_centres

__all__ = [
    "EXP_F",
    "EXP_P",
    "MODELS",
    "distortion_from_e",
    "get_model",
    "mixture_T_over_rhalf2",
    "moments_from_e",
    "pixel_coords",
    "psf_variance",
]

#: Hogg & Lang (2013) Table 1, "exp" M = 6, normalised as in docs/decisions.md#model: amplitudes p_k.
EXP_P = np.array([0.000616012, 0.00794614, 0.0532805, 0.217974, 0.454967, 0.265216])
#: ... and the fractions f_k of the total second moment T carried by component k.
EXP_F = np.array([0.00246712, 0.0181474, 0.0794406, 0.271377, 0.797823, 2.16233])

MODELS = {
    "exp": (EXP_P, EXP_F),
    "gauss": (np.array([1.0]), np.array([1.0])),
}


def get_model(name: str) -> tuple[np.ndarray, np.ndarray]:
    """(p, f) of the named mixture, renormalised exactly so that sum(p) = 1 and sum(p f) = 1
    (the published 6-digit numbers satisfy this to ~1e-6)."""
    try:
        p, f = MODELS[name]
    except KeyError:
        from shapecube.errors import ConfigError

        raise ConfigError(f"model must be one of {sorted(MODELS)}, got {name!r}") from None
    p = np.asarray(p, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)
    p = p / p.sum()
    f = f / (p * f).sum()
    return np.ascontiguousarray(p), np.ascontiguousarray(f)


def mixture_T_over_rhalf2(name: str = "exp") -> float:
    """T / r_half^2 of the (circular, unconvolved) mixture, found numerically (2.0854 for exp)."""
    from scipy.optimize import brentq

    p, f = get_model(name)

    def enclosed(r):  # fraction of flux inside radius r for T = 1: each comp has sigma^2 = f/2
        return float(np.sum(p * (1.0 - np.exp(-(r**2) / f)))) - 0.5

    rh = brentq(enclosed, 1e-6, 100.0, xtol=1e-14)
    return 1.0 / rh**2


def distortion_from_e(e1, e2):
    """Distortion-type ellipticity d = 2 e / (1 + |e|^2) (same direction as e)."""
    e1 = np.asarray(e1, dtype=np.float64)
    e2 = np.asarray(e2, dtype=np.float64)
    fac = 2.0 / (1.0 + e1 * e1 + e2 * e2)
    return fac * e1, fac * e2


def moments_from_e(e1, e2, T):
    """Second moments (Ixx, Ixy, Iyy) of a profile with total T = Ixx + Iyy and ellipticity e."""
    d1, d2 = distortion_from_e(e1, e2)
    half = 0.5 * np.asarray(T, dtype=np.float64)
    return half * (1.0 + d1), half * d2, half * (1.0 - d1)


def pixel_coords(n: int, pixel_scale: float) -> np.ndarray:
    """Sky coordinate (arcsec) of pixel centres 0..n-1 along one axis (true centre at 0): the
    cube's stamp coordinates (``shapecube.schema.pixel_centres``)."""
    return pixel_centres(n, pixel_scale)


def psf_variance(psf_sigma: float, pixel_scale: float, pixel_response: bool = False) -> float:
    """Per-axis variance (arcsec^2) of the Gaussian convolved with the model: the PSF's sigma^2,
    plus pixel_scale^2 / 12 (a top-hat pixel's variance) when ``pixel_response``."""
    var = float(psf_sigma) ** 2
    if pixel_response:
        var += float(pixel_scale) ** 2 / 12.0
    return var


