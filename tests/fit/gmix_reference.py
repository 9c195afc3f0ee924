"""The slow, obviously-correct numpy reference the numba kernels of ``shapecube.fit.gmix`` are
tested against: the model image evaluated directly, one exp per pixel per component."""

from __future__ import annotations

import math

import numpy as np

from shapecube.fit.gmix.models import get_model, moments_from_e, pixel_coords


def model_image_reference(params, shape, pixel_scale, psf_var, model="exp"):
    """Direct (one exp per pixel per component) numpy evaluation of the model image: the slow,
    obviously-correct reference for the numba kernels. ``params`` = (c1, c2, e1, e2, T, F)."""
    c1, c2, e1, e2, T, F = (float(v) for v in params)
    ny, nx = shape
    p, f = get_model(model)
    x = pixel_coords(nx, pixel_scale)[None, :] - c1
    y = pixel_coords(ny, pixel_scale)[:, None] - c2
    ixx, ixy, iyy = moments_from_e(e1, e2, T)
    img = np.zeros((ny, nx))
    for pk, fk in zip(p, f):
        sxx = float(ixx) * fk + psf_var
        syy = float(iyy) * fk + psf_var
        sxy = float(ixy) * fk
        det = sxx * syy - sxy * sxy
        chi2 = (syy * x * x - 2.0 * sxy * x * y + sxx * y * y) / det
        img += F * pk / (2.0 * math.pi * math.sqrt(det)) * np.exp(-0.5 * chi2)
    return img
