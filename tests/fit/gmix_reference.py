"""The slow, obviously-correct numpy reference the numba kernels of ``shapecube.fit.gmix`` are
tested against: the model image evaluated directly, one exp per pixel per component."""

from __future__ import annotations

import math

import numpy as np

from shapecube.fit.gmix.models import get_model, moments_from_e, pixel_coords


def model_image_reference(params, shape, pixel_scale, psf_var=0.0, model="exp", psf=None, jacobian=None):
    """Direct (one exp per pixel per component) numpy evaluation of the model image: the slow,
    obviously-correct reference for the numba kernels. ``params`` = (c1, c2, e1, e2, T, F).
    The PSF: the round Gaussian of per-axis variance ``psf_var``, or ``psf``, a mixture given as
    rows (w, dx, dy, Ixx, Ixy, Iyy) (e.g. from a ``PsfMixture``'s weights, centres and
    covariances): the image is the sum over galaxy components k and PSF Gaussians j of the
    Gaussian of flux F p_k w_j, centre c + d_j and covariance Sigma_k + Psi_j. ``jacobian``:
    None, or (J, o): pixel (i, j) is at sky o + J (j - (nx-1)/2, i - (ny-1)/2)."""
    c1, c2, e1, e2, T, F = (float(v) for v in params)
    if psf is None:
        psf = [(1.0, 0.0, 0.0, psf_var, 0.0, psf_var)]
    ny, nx = shape
    p, f = get_model(model)
    ixx, ixy, iyy = moments_from_e(e1, e2, T)
    img = np.zeros((ny, nx))
    if jacobian is None:
        X = pixel_coords(nx, pixel_scale)[None, :]
        Y = pixel_coords(ny, pixel_scale)[:, None]
    else:
        J, o = np.asarray(jacobian[0], dtype=np.float64), jacobian[1]
        pu = (np.arange(nx) - 0.5 * (nx - 1))[None, :]
        pv = (np.arange(ny) - 0.5 * (ny - 1))[:, None]
        X = o[0] + J[0, 0] * pu + J[0, 1] * pv
        Y = o[1] + J[1, 0] * pu + J[1, 1] * pv
    for w, dx, dy, pxx, pxy, pyy in psf:
        x = X - c1 - dx
        y = Y - c2 - dy
        for pk, fk in zip(p, f):
            sxx = float(ixx) * fk + pxx
            syy = float(iyy) * fk + pyy
            sxy = float(ixy) * fk + pxy
            det = sxx * syy - sxy * sxy
            chi2 = (syy * x * x - 2.0 * sxy * x * y + sxx * y * y) / det
            img += F * pk * w / (2.0 * math.pi * math.sqrt(det)) * np.exp(-0.5 * chi2)
    return img


def psf_rows(psf):
    """A ``PsfMixture`` as the reference's rows (w, dx, dy, Ixx, Ixy, Iyy)."""
    return [(w, d[0], d[1], c[0], c[1], c[2]) for w, d, c in zip(psf.weights, psf.centres, psf.covariances)]
