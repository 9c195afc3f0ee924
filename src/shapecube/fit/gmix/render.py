"""numba kernels: the model images and the LM's residuals of one parameter vector
(exact mode, row kernel of ``mixture``): ``render_flat`` (all stamps' model images into one flat
array), ``residuals_flat`` (sqrt(w) (d - m)), and ``_render_stamp`` (one stamp)."""

from __future__ import annotations

import numpy as np
from numba import njit

from .mixture import (
    _JIT,
    CHI2_CUT,
    G_JAC,
    _accumulate_row,
    _comps,
    _grid,
    _ncomp_max,
    _prepass,
    _setup,
    _to_pixel_frame,
    _workspace,
)

__all__ = ["render_flat", "residuals_flat"]


@njit(**_JIT)
def _render_stamp(out, g, cm, ncomp, rw, cut):
    """out[off + i*nx + j] += model of the first ``ncomp`` components of ``cm``
    (``mixture.Comps``) on the stamp ``g`` (``mixture.Grid``; out must be zeroed by the caller;
    scratch ``rw``: ``mixture.RowWork``)."""
    _prepass(g, cm, ncomp, rw, cut)
    off, ny, nx = g.off, g.ny, g.nx
    norm, q = cm.norm, cm.q
    jlo, jhi, ex = rw.jlo, rw.jhi, rw.ex
    for i in range(ny):
        row = out[off + i * nx: off + (i + 1) * nx]
        for k in range(ncomp):
            t = k * ny + i
            if jlo[t] > jhi[t]:
                continue
            _accumulate_row(row, jlo[t], jhi[t], norm[k] * ex[2 * t], ex[2 * t + 1], q[k])


@njit(**_JIT)
def render_flat(par, geoms, pk, fk, out):
    """Model images of all stamps for one parameter vector into the flat ``out`` (overwritten).
    Returns False (out undefined) for parameters giving no valid Gaussian."""
    kmax = _ncomp_max(geoms, pk.size)
    cm = _comps(kmax)
    rw = _workspace(geoms, kmax)
    cut = np.full(kmax, CHI2_CUT)
    out[:] = 0.0
    for s in range(geoms.shape[0]):
        nc = _setup(par[0], par[1], par[2], par[3], par[4], par[5], geoms, s, pk, fk, cm)
        if nc == 0:
            return False
        if geoms[s, G_JAC] != 0.0:
            _to_pixel_frame(geoms, s, cm, nc)
        _render_stamp(out, _grid(geoms, s), cm, nc, rw, cut)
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
