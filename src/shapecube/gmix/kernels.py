"""numba kernels: Gaussian-mixture model images, residuals and batched log-posteriors.

Stamps are passed packed: all pixels of all stamps of one fit in one flat float64 array
(``data``, ``wts``), and one row of ``geoms`` per stamp:

    geoms[s] = (ny, nx, offset, x0, y0, h, psf_var, sum_w_d2)

(x0, y0) the sky position (arcsec) of pixel (0, 0), h the pixel scale, psf_var the per-axis PSF
variance added to each component, sum_w_d2 = sum(w d^2) of the stamp (precomputed once).

Speed (see benchmarks/RESULTS.md):
* no exp per pixel: along a pixel row a Gaussian is a geometric recurrence,
  g_{j+1} = g_j r_j, r_{j+1} = r_j q with q = exp(-A h^2) — two multiplies per pixel and
  component, plus two exps per row and component to start it;
* each component is evaluated only over the pixels of each row where its value exceeds
  exp(-CHI2_CUT / 2) = 1e-16 of its own peak (ranges computed analytically from the row's
  conditional Gaussian, so no underflow/overflow in the recurrence). The model value ignored
  at any pixel is < 1e-16 of the sum of the component peaks, i.e. at the float64 rounding
  level of the model itself; the chi^2 is written as sum(w d^2) + sum_{model>0} w m (m - 2 d),
  so pixels where the model is negligible cost nothing;
* one kernel call evaluates a whole batch of parameter vectors (all emcee walkers of a
  half-step), priors included, so Python is entered once per half-step;
* single-threaded (``nogil``): parallelism is over galaxies.
fastmath omits 'nnan'/'ninf' so the prior's NaN/inf checks stay valid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["CHI2_CUT", "logpost_batch", "render_flat", "residuals_flat", "NGEOM"]

#: components are evaluated where chi^2 < CHI2_CUT, i.e. value > exp(-CHI2_CUT/2) ~ 1e-16 peak
CHI2_CUT = 73.7
NGEOM = 8

_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}
_JIT = dict(fastmath=_FM, cache=True, nogil=True)
_TWO_PI = 2.0 * math.pi


@njit(**_JIT)
def _setup(e1, e2, T, F, psf_var, h, pk, fk, A, B, C, Syy, norm, q):
    """Per-component inverse-covariance terms (quadratic form A dx^2 + 2B dx dy + C dy^2),
    marginal y variance, normalisation (F p_k / (2 pi sqrt det)) and row ratio factor q.
    Returns False when the parameters give no valid Gaussian."""
    esq = e1 * e1 + e2 * e2
    if not (esq < 1.0):
        return False
    fac = 2.0 / (1.0 + esq)
    d1 = fac * e1
    d2 = fac * e2
    for k in range(pk.size):
        half = 0.5 * T * fk[k]
        sxx = half * (1.0 + d1) + psf_var
        syy = half * (1.0 - d1) + psf_var
        sxy = half * d2
        det = sxx * syy - sxy * sxy
        if not (det > 0.0):
            return False
        idet = 1.0 / det
        A[k] = syy * idet
        B[k] = -sxy * idet
        C[k] = sxx * idet
        Syy[k] = syy
        norm[k] = F * pk[k] / (_TWO_PI * math.sqrt(det))
        q[k] = math.exp(-A[k] * h * h)
    return True


@njit(**_JIT)
def _row_range(k, dy, dy2, c1, x0, h, nx, A, B, Syy):
    """First and last pixel of a row where component k exceeds the cut (jlo > jhi: none)."""
    my = dy2 / Syy[k]  # min over x of the quadratic form on this row
    if my >= CHI2_CUT:
        return 1, 0
    Ak = A[k]
    hw = math.sqrt((CHI2_CUT - my) / Ak)
    xc = c1 - B[k] * dy / Ak
    flo = math.ceil((xc - hw - x0) / h)
    fhi = math.floor((xc + hw - x0) / h)
    if flo < 0.0:
        flo = 0.0
    if fhi > nx - 1.0:
        fhi = nx - 1.0
    if flo > fhi:
        return 1, 0
    return int(flo), int(fhi)


@njit(**_JIT)
def _accumulate_row(k, jlo, dy, dy2, c1, x0, h, A, B, C, norm, q, buf, jhi):
    """buf[jlo..jhi] += component k on this row, by the geometric recurrence."""
    Ak = A[k]
    Bk = B[k]
    dx = x0 + jlo * h - c1
    val = norm[k] * math.exp(-0.5 * (Ak * dx * dx + 2.0 * Bk * dx * dy + C[k] * dy2))
    r = math.exp(-0.5 * (Ak * (2.0 * dx * h + h * h) + 2.0 * Bk * h * dy))
    qk = q[k]
    for j in range(jlo, jhi + 1):
        buf[j] += val
        val *= r
        r *= qk


@njit(**_JIT)
def _stamp_cross(c1, c2, data, wts, off, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, norm, q, buf):
    """sum over the stamp of w m (m - 2 d) (chi^2 minus sum w d^2)."""
    acc = 0.0
    for i in range(ny):
        dy = y0 + i * h - c2
        dy2 = dy * dy
        ulo = nx
        uhi = -1
        for k in range(ncomp):
            jlo, jhi = _row_range(k, dy, dy2, c1, x0, h, nx, A, B, Syy)
            if jlo > jhi:
                continue
            _accumulate_row(k, jlo, dy, dy2, c1, x0, h, A, B, C, norm, q, buf, jhi)
            if jlo < ulo:
                ulo = jlo
            if jhi > uhi:
                uhi = jhi
        base = off + i * nx
        for j in range(ulo, uhi + 1):
            m = buf[j]
            acc += wts[base + j] * m * (m - 2.0 * data[base + j])
            buf[j] = 0.0
    return acc


@njit(**_JIT)
def _render_stamp(c1, c2, out, off, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, norm, q):
    """out[off + i*nx + j] += model (out must be zeroed by the caller)."""
    for i in range(ny):
        dy = y0 + i * h - c2
        dy2 = dy * dy
        row = out[off + i * nx: off + (i + 1) * nx]
        for k in range(ncomp):
            jlo, jhi = _row_range(k, dy, dy2, c1, x0, h, nx, A, B, Syy)
            if jlo > jhi:
                continue
            _accumulate_row(k, jlo, dy, dy2, c1, x0, h, A, B, C, norm, q, row, jhi)


@njit(**_JIT)
def logpost_batch(pars, data, wts, geoms, pk, fk, prior, out):
    """out[w] = log prior + log likelihood (up to a constant) for each row of ``pars`` (nw, 6).

    prior = (sigma_c, T_max, F_max): c1, c2 ~ Normal(0, sigma_c); (e1, e2) uniform in the open
    unit disk; T uniform in [0, T_max]; F uniform in [0, F_max]; outside: -inf.
    Likelihood: -0.5 sum_stamps sum_pixels w (d - m)^2.
    """
    nw = pars.shape[0]
    nst = geoms.shape[0]
    ncomp = pk.size
    A = np.empty(ncomp)
    B = np.empty(ncomp)
    C = np.empty(ncomp)
    Syy = np.empty(ncomp)
    norm = np.empty(ncomp)
    q = np.empty(ncomp)
    maxnx = 1
    for s in range(nst):
        if geoms[s, 1] > maxnx:
            maxnx = int(geoms[s, 1])
    buf = np.zeros(maxnx)
    isc2 = 1.0 / (prior[0] * prior[0])
    tmax = prior[1]
    fmax = prior[2]
    for iw in range(nw):
        c1 = pars[iw, 0]
        c2 = pars[iw, 1]
        e1 = pars[iw, 2]
        e2 = pars[iw, 3]
        T = pars[iw, 4]
        F = pars[iw, 5]
        if not (
            T >= 0.0 and T <= tmax and F >= 0.0 and F <= fmax
            and e1 * e1 + e2 * e2 < 1.0 and math.isfinite(c1) and math.isfinite(c2)
        ):
            out[iw] = -np.inf
            continue
        lp = -0.5 * (c1 * c1 + c2 * c2) * isc2
        chi2 = 0.0
        ok = True
        for s in range(nst):
            ny = int(geoms[s, 0])
            nx = int(geoms[s, 1])
            off = int(geoms[s, 2])
            h = geoms[s, 5]
            if not _setup(e1, e2, T, F, geoms[s, 6], h, pk, fk, A, B, C, Syy, norm, q):
                ok = False
                break
            chi2 += geoms[s, 7] + _stamp_cross(
                c1, c2, data, wts, off, ny, nx, geoms[s, 3], geoms[s, 4], h,
                ncomp, A, B, C, Syy, norm, q, buf,
            )
        out[iw] = lp - 0.5 * chi2 if ok else -np.inf


@njit(**_JIT)
def render_flat(par, geoms, pk, fk, out):
    """Model images of all stamps for one parameter vector into the flat ``out`` (overwritten).
    Returns False (out undefined) for parameters giving no valid Gaussian."""
    ncomp = pk.size
    A = np.empty(ncomp)
    B = np.empty(ncomp)
    C = np.empty(ncomp)
    Syy = np.empty(ncomp)
    norm = np.empty(ncomp)
    q = np.empty(ncomp)
    out[:] = 0.0
    for s in range(geoms.shape[0]):
        h = geoms[s, 5]
        if not _setup(par[2], par[3], par[4], par[5], geoms[s, 6], h, pk, fk, A, B, C, Syy, norm, q):
            return False
        _render_stamp(
            par[0], par[1], out, int(geoms[s, 2]), int(geoms[s, 0]), int(geoms[s, 1]),
            geoms[s, 3], geoms[s, 4], h, ncomp, A, B, C, Syy, norm, q,
        )
    return True


@njit(**_JIT)
def residuals_flat(par, data, sqrtw, geoms, pk, fk, model, out):
    """out[:npix] = sqrt(w) (d - m) for all stamps; ``model`` is scratch of the same size.
    Returns False for parameters giving no valid Gaussian."""
    if not render_flat(par, geoms, pk, fk, model):
        return False
    for n in range(data.size):
        out[n] = sqrtw[n] * (data[n] - model[n])
    return True
