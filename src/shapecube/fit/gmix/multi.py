"""numba kernels of a group fit (docs/decisions.md#multi-object): K galaxies fitted at once to
the same stamps, parameter vector (c1, c2, e1, e2, T, F) per object, 6 K numbers, object k in
columns 6k ... 6k + 5. ``logpost_multi`` (the batched log-posterior, ``likelihood.logpost_batch``'s
signature), ``render_multi`` and ``residuals_multi`` (model images and LM residuals, as
``render.render_flat`` and ``residuals_flat``).

The model of a stamp is the sum over the objects of each one's mixture convolved with the
stamp's PSF, i.e. one mixture of K ncomp_gal n_psf Gaussians, each with its own centre: the
kernels of ``mixture`` and ``likelihood`` already work on such a list (``Comps`` carries a centre
per component), so object k's components are filled by ``mixture._setup`` (and mapped by
``_to_pixel_frame`` where the stamp has a Jacobian) into the slice of ``Comps`` from its first
component on (``_shifted``), and the stamp's chi^2 is one call of the column kernel (row kernel
where it does not apply) over all of them. The truncation (``likelihood._cuts``, tol > 0) counts
K as all of the group's components: its proof (``likelihood`` docstring) uses only that every
component is >= 0 and <= its peak, whatever object it belongs to.

Prior (``pack_group_prior``): the product over the objects of the single-object prior
(``prior.log_prior_nb``), object k's centre prior centred on its start position (x_k, y_k)
rather than on the stamp centre: log p = sum_k log_prior_nb(c1_k - x_k, c2_k - y_k, e1_k, e2_k,
T_k, F_k). The packed array is ``Prior.packed()`` followed by the K start positions
(``P_STARTS``); ``log_prior_nb`` reads only the first ``len(PACKED)`` entries.

For K = 1 and a start at the stamp centre, every kernel here performs the single-object
kernels' operations in their order (c1 - 0.0 is c1), so the results equal theirs (tested).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .likelihood import _col_workspace, _cuts, _stamp_cols, _stamp_cross
from .mixture import (
    _JIT,
    CHI2_CUT,
    G_JAC,
    G_SUM_W,
    G_SUM_WABSD,
    G_SUM_WD2,
    G_WCONST,
    Comps,
    _comps,
    _grid,
    _ncomp_max,
    _setup,
    _to_pixel_frame,
    _workspace,
)
from .prior import PACKED, log_prior_nb
from .render import _render_stamp

__all__ = ["NPAR", "P_STARTS", "logpost_multi", "pack_group_prior", "render_multi", "residuals_multi"]

#: parameters per object
NPAR = 6
#: where the start positions begin in a packed group prior (after ``Prior.packed()``)
P_STARTS = len(PACKED)


def pack_group_prior(prior, starts) -> np.ndarray:
    """The kernels' group prior: ``prior.packed()`` (a ``prior.Prior``) then the K start
    positions ``starts`` ((K, 2) arcsec, (x, y) each), flattened."""
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 2)
    return np.ascontiguousarray(np.concatenate([prior.packed(), starts.ravel()]))


@njit(**_JIT, inline="always")
def _shifted(cm, t0):
    """``Comps`` whose arrays are those of ``cm`` from component t0 on (views: writes go to cm)."""
    return Comps(cm.A[t0:], cm.B[t0:], cm.C[t0:], cm.Syy[t0:], cm.norm[t0:], cm.q[t0:],
                 cm.cx[t0:], cm.cy[t0:])


@njit(**_JIT)
def _setup_group(par, row, nobj, geoms, s, pk, fk, cm):
    """Fill ``cm`` with the convolved components of the nobj objects of ``par[row]`` on stamp s,
    object after object (each in the stamp's pixel frame where it has a Jacobian). Returns the
    number of components, or 0 when some object's parameters give no valid Gaussian."""
    nc = 0
    for k in range(nobj):
        b = NPAR * k
        sub = _shifted(cm, nc)
        n = _setup(par[row, b], par[row, b + 1], par[row, b + 2], par[row, b + 3], par[row, b + 4],
                   par[row, b + 5], geoms, s, pk, fk, sub)
        if n == 0:
            return 0
        if geoms[s, G_JAC] != 0.0:
            _to_pixel_frame(geoms, s, sub, n)
        nc += n
    return nc


@njit(**_JIT)
def logpost_multi(pars, data, wts, geoms, pk, fk, prior, tol, out):
    """out[w] = log prior + log likelihood (up to a constant) of each row of ``pars`` (nw, 6 K):
    ``likelihood.logpost_batch`` for a group (module docstring); ``prior``:
    ``pack_group_prior``'s array (K start positions); tol as there (tol = 0: exact)."""
    nw = pars.shape[0]
    nobj = pars.shape[1] // NPAR
    nst = geoms.shape[0]
    kmax = _ncomp_max(geoms, pk.size * nobj)
    cm = _comps(kmax)
    rw = _workspace(geoms, kmax)
    cw = _col_workspace(geoms, kmax)
    cut = np.full(kmax, CHI2_CUT)
    tol_s = tol / nst
    for iw in range(nw):
        lp = 0.0
        for k in range(nobj):
            b = NPAR * k
            lp += log_prior_nb(pars[iw, b] - prior[P_STARTS + 2 * k],
                               pars[iw, b + 1] - prior[P_STARTS + 2 * k + 1], pars[iw, b + 2],
                               pars[iw, b + 3], pars[iw, b + 4], pars[iw, b + 5], prior)
        if lp == -np.inf:
            out[iw] = -np.inf
            continue
        chi2 = 0.0
        ok = True
        for s in range(nst):
            g = _grid(geoms, s)
            nc = _setup_group(pars, iw, nobj, geoms, s, pk, fk, cm)
            if nc == 0:
                ok = False
                break
            if tol_s > 0.0:
                _cuts(tol_s, geoms[s, G_SUM_WABSD], geoms[s, G_SUM_W], nc, cm.norm, cut)
            cr = _stamp_cols(data, wts, g, cm, nc, cw, cut, geoms[s, G_WCONST])
            if cr != cr:  # column kernel not applicable (very elongated / narrow component)
                cr = _stamp_cross(data, wts, g, cm, nc, rw, cut)
            chi2 += geoms[s, G_SUM_WD2] + cr
        out[iw] = lp - 0.5 * chi2 if ok else -np.inf


@njit(**_JIT)
def render_multi(par, geoms, pk, fk, out):
    """Model images of all stamps for one group parameter vector ``par`` (6 K,) into the flat
    ``out`` (overwritten). Returns False (out undefined) where some object gives no valid
    Gaussian."""
    nobj = par.size // NPAR
    kmax = _ncomp_max(geoms, pk.size * nobj)
    cm = _comps(kmax)
    rw = _workspace(geoms, kmax)
    cut = np.full(kmax, CHI2_CUT)
    p2 = par.reshape(1, par.size)
    out[:] = 0.0
    for s in range(geoms.shape[0]):
        nc = _setup_group(p2, 0, nobj, geoms, s, pk, fk, cm)
        if nc == 0:
            return False
        _render_stamp(out, _grid(geoms, s), cm, nc, rw, cut)
    return True


@njit(**_JIT)
def residuals_multi(par, data, sqrtw, geoms, pk, fk, model, out):
    """out[:npix] = sqrt(w) (d - m) for all stamps and a group vector ``par``; ``model`` is
    scratch of the same size. Returns False where some object gives no valid Gaussian."""
    if not render_multi(par, geoms, pk, fk, model):
        return False
    for n in range(data.size):
        out[n] = sqrtw[n] * (data[n] - model[n])
    return True
