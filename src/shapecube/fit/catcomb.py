"""Catalogue combination (paper 2.2; docs/decisions.md#catalogue-combination): the LSST and
Euclid estimates of a galaxy combined with inverse-variance weights."""

from __future__ import annotations

import numpy as np


def catcomb(e_l, e_err_l, s2n_l, e_e, e_err_e, s2n_e):
    """Catalogue combination (docs/decisions.md#catalogue-combination), array-friendly: e (..., 2), e_err (...), s2n (...).
    Returns (e, e_err, s2n)."""
    e_l = np.asarray(e_l, dtype=np.float64)
    e_e = np.asarray(e_e, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        wl = np.asarray(e_err_l, dtype=np.float64) ** -2
        we = np.asarray(e_err_e, dtype=np.float64) ** -2
        e = (wl[..., None] * e_l + we[..., None] * e_e) / (wl + we)[..., None]
        err = (wl + we) ** -0.5
    s2n = np.hypot(np.asarray(s2n_l, dtype=np.float64), np.asarray(s2n_e, dtype=np.float64))
    return e, err, s2n
