"""The Levenberg-Marquardt stage of a fit: the start point, the residuals (the prior's part, its
projection onto the hard prior and penalty, from ``gmix.prior.Prior``), the central-difference
Jacobian, ``lm_fit`` (docs/decisions.md#levenberg-marquardt)."""

from __future__ import annotations

import logging
import math

import numpy as np

from shapecube.fit.config import (
    E_MAX_LM,
    E_MAX_START,
    FLAG_BAD_INPUT,
    FLAG_LM_AT_BOUND,
    FLAG_LM_COV_BAD,
    FLAG_LM_FAILED,
    LM_PENALTY,
    T_START_FLOOR_PIXELS,
    T_START_MAX,
    FitConfig,
    _default_surveys,
    make_stampset,
    stamp_ok,
)
from shapecube.fit.gmix.models import pixel_coords
from shapecube.fit.gmix.prior import Prior
from shapecube.fit.gmix.stamps import StampSet

__all__ = ["lm_fit", "log_posterior", "start_point"]

log = logging.getLogger("shapecube.fit")


def start_point(ss: StampSet, e_start) -> np.ndarray:
    """The LM start (docs/decisions.md#start-point), see the module docstring."""
    e = np.asarray(e_start, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(e)):
        e = np.zeros(2)
    emod = math.hypot(e[0], e[1])
    if emod > E_MAX_START:
        e = e * (E_MAX_START / emod)
    Fs, Ts, floors = [], [], []
    for s, (ny, nx) in enumerate(ss.shapes):
        h = ss.pixel_scales[s]
        sl = slice(ss.offsets[s], ss.offsets[s + 1])
        d = ss.data[sl].reshape(ny, nx)
        w = ss.wts[sl].reshape(ny, nx)
        area = h * h
        flux = float(d.sum()) * area
        with np.errstate(divide="ignore"):
            var = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
        fnoise = area * math.sqrt(float(var.sum()))
        x, y = pixel_coords(nx, h), pixel_coords(ny, h)
        tsum = float(d.sum())
        r2 = x[None, :] ** 2 + y[:, None] ** 2
        t_obs = float((d * r2).sum()) / tsum if tsum > 0 else np.nan
        psf_T = ss.psf_T[s]  # the PSF's T about the stamp centre (a mixture PSF: its moments)
        T = t_obs - psf_T
        if not np.isfinite(T):
            T = psf_T
        Fs.append(max(flux, fnoise, 1e-12))
        Ts.append(T)
        floors.append(T_START_FLOOR_PIXELS * area)
    T = min(max(float(np.mean(Ts)), max(floors)), T_START_MAX)
    return np.array([0.0, 0.0, e[0], e[1], T, float(np.mean(Fs))])


def _project(p, prior: Prior):
    """The LM's projection of p onto the hard-prior support (|e| <= E_MAX_LM, T, F in
    [0, max]) and the distances outside (e, T, F): ``prior.project``."""
    return prior.project(p, E_MAX_LM)


def _lm_residuals(ss: StampSet):
    npix = ss.npix
    prior = ss.prior
    out = np.empty(npix + 5)
    tail = out[npix:]

    def fun(p):
        if not np.all(np.isfinite(p)):
            out[:] = 1e100
            return out.copy()
        q = prior.lm_residuals(p, E_MAX_LM, LM_PENALTY, tail)
        ss.residuals(q, out)
        if not np.all(np.isfinite(out[:npix])):
            out[:npix] = 1e100
        return out.copy()

    return fun


def _jacobian(ss: StampSet, p):
    """Central-difference Jacobian of [sqrt(w)(d - m), c / sigma_c] at p (inside the support)."""
    npix = ss.npix
    steps = np.array([1e-5, 1e-5, 1e-6, 1e-6, 1e-6 * max(p[4], 1e-3), 1e-6 * max(p[5], 1e-12)])
    J = np.zeros((npix + 2, 6))
    for k in range(6):
        pp = p.copy()
        pm = p.copy()
        pp[k] += steps[k]
        pm[k] -= steps[k]
        if k == 4 and pm[4] < 0:  # one-sided at the T = 0 boundary
            pm[4] = p[4]
        if k in (2, 3):
            for v in (pp, pm):  # stay inside the disk
                emod = math.hypot(v[2], v[3])
                if emod >= ss.prior.e_max:
                    v[2:4] *= ss.prior.e_max * (1 - 1e-12) / emod
        J[:npix, k] = (ss.residuals(pp) - ss.residuals(pm)) / (pp[k] - pm[k])
    J[npix, 0] = ss.prior.centre_jacobian()
    J[npix + 1, 1] = ss.prior.centre_jacobian()
    return J


def _lm_on_stampset(ss: StampSet, guess, config: FitConfig):
    """(params, cov, flags) of the LM fit of one StampSet from ``guess``."""
    from scipy.optimize import least_squares

    flags = 0
    fun = _lm_residuals(ss)
    try:
        res = least_squares(fun, guess, method="lm", x_scale="jac", ftol=config.lm_ftol,
                            xtol=config.lm_xtol, gtol=1e-12, max_nfev=config.lm_max_nfev)
        x = res.x
        ok = bool(res.status > 0) and bool(np.all(np.isfinite(x))) and bool(np.isfinite(res.cost))
        ok = ok and res.cost < 1e90
    except Exception as exc:  # noqa: BLE001 - a failed fit is flagged, never kills the batch
        log.warning("LM raised %r", exc)
        ok = False
        x = np.asarray(guess, dtype=np.float64)
    if not ok:
        return np.full(6, np.nan), np.full((6, 6), np.nan), FLAG_LM_FAILED
    q, de, dT, dF = _project(x, ss.prior)
    if de > 0 or dT > 0 or dF > 0:
        flags |= FLAG_LM_AT_BOUND
    e_max = ss.prior.e_max
    if math.hypot(q[2], q[3]) >= e_max - 1e-9:  # keep the point strictly inside the disk
        q[2:4] *= e_max * (1.0 - 1e-6) / math.hypot(q[2], q[3])
    cov = np.full((6, 6), np.nan)
    try:
        J = _jacobian(ss, q)
        H = J.T @ J
        cov = np.linalg.inv(H)
        cov = 0.5 * (cov + cov.T)
        np.linalg.cholesky(cov)
        if not np.all(np.isfinite(cov)):
            raise np.linalg.LinAlgError("non-finite covariance")
    except (np.linalg.LinAlgError, ValueError):
        flags |= FLAG_LM_COV_BAD
        cov = np.full((6, 6), np.nan)
    return q, cov, flags


def lm_fit(images: dict, weights: dict, surveys: dict | None = None, e_start=(0.0, 0.0),
           config: FitConfig | None = None):
    """LM fit of ONE galaxy with any subset of surveys (``images``/``weights``: {name: 2-D}).
    Returns (params (6,), cov (6, 6), flags); NaN params and FLAG_LM_FAILED on failure,
    FLAG_BAD_INPUT (and NaN) for unusable stamps."""
    config = config or FitConfig()
    surveys = _default_surveys(surveys)
    if not all(stamp_ok(images[n], weights[n]) for n in images):
        return np.full(6, np.nan), np.full((6, 6), np.nan), FLAG_BAD_INPUT
    ss = make_stampset(images, weights, surveys, config)
    return _lm_on_stampset(ss, start_point(ss, e_start), config)


def log_posterior(params_batch, images: dict, weights: dict, surveys: dict | None = None,
                  config: FitConfig | None = None) -> np.ndarray:
    """(nw,) log-posterior (up to a constant; -inf outside the prior) of a (nw, 6) batch for one
    galaxy's stamps (any subset of surveys; joint when several)."""
    config = config or FitConfig()
    ss = make_stampset(images, weights, _default_surveys(surveys), config)
    return ss.log_posterior(params_batch)


