"""Packing of one galaxy's stamps (any subset of surveys) for the numba kernels, and the
Python-level model / log-posterior entry points built on them."""

from __future__ import annotations

import numpy as np

from .likelihood import logpost_batch
from .mixture import NGEOM
from .models import get_model, pixel_coords, psf_variance
from .prior import Prior
from .render import render_flat, residuals_flat

__all__ = ["StampSet", "model_image"]


class StampSet:
    """The stamps of one fit, packed flat, with geometry, model coefficients and prior.

    images, weights: sequences of 2-D ``[y, x]`` arrays (surface brightness, inverse variance);
    pixel_scales, psf_sigmas: per stamp (arcsec). ``prior``: a ``Prior``; default
    ``Prior.for_stamps`` (the centre prior's sigma half the smallest angular side over all
    stamps, 3.2" for LSST's and Euclid's 6.4" stamps), or that with sigma ``sigma_c``.
    Attributes ``prior`` (the ``Prior``) and ``prior_arr`` (its packed array, for the kernels).
    """

    def __init__(self, images, weights, pixel_scales, psf_sigmas, model="exp",
                 pixel_response=False, sigma_c=None, prior: Prior | None = None):
        self.pk, self.fk = get_model(model)
        self.model = model
        shapes = [np.shape(im) for im in images]
        npix = [int(np.prod(s)) for s in shapes]
        offs = np.concatenate([[0], np.cumsum(npix)]).astype(np.int64)
        self.shapes = shapes
        self.offsets = offs
        self.data = np.empty(offs[-1])
        self.wts = np.empty(offs[-1])
        self.geoms = np.empty((len(shapes), NGEOM))
        for s, (im, wt, h, ps) in enumerate(zip(images, weights, pixel_scales, psf_sigmas)):
            ny, nx = shapes[s]
            d = np.asarray(im, dtype=np.float64).ravel()
            w = np.asarray(wt, dtype=np.float64).ravel()
            self.data[offs[s]:offs[s + 1]] = d
            self.wts[offs[s]:offs[s + 1]] = w
            self.geoms[s] = (  # the columns mixture.G_NY ... G_WCONST, in that order
                ny, nx, offs[s], pixel_coords(nx, h)[0], pixel_coords(ny, h)[0], h,
                psf_variance(ps, h, pixel_response), float(np.sum(w * d * d)),
                float(np.sum(w * np.abs(d))), float(np.sum(w)),
                float(w[0]) if w.size and w[0] > 0 and np.all(w == w[0]) else 0.0,
            )
        self.sqrtw = np.sqrt(self.wts)
        self.pixel_scales = [float(h) for h in pixel_scales]
        self.psf_sigmas = [float(p) for p in psf_sigmas]
        if prior is None:
            prior = Prior.for_stamps(shapes, self.pixel_scales) if sigma_c is None else Prior(sigma_c)
        elif sigma_c is not None:
            raise ValueError("give prior or sigma_c, not both")
        self.prior = prior
        self.prior_arr = prior.packed()
        self._model = np.empty(offs[-1])

    @property
    def npix(self) -> int:
        return int(self.offsets[-1])

    def log_posterior(self, pars, tol: float = 0.0) -> np.ndarray:
        """(nw,) log-posterior (up to a constant) of a (nw, 6) batch of parameter vectors.

        tol = 0: the exact model (each component to 1e-16 of its peak). tol > 0: components
        truncated where below a noise-scaled level, such that the log-likelihood (summed over
        the stamps) differs from the tol = 0 one by at most tol (proof: ``likelihood`` docstring)."""
        pars = np.ascontiguousarray(np.atleast_2d(pars), dtype=np.float64)
        out = np.empty(pars.shape[0])
        logpost_batch(pars, self.data, self.wts, self.geoms, self.pk, self.fk, self.prior_arr,
                      float(tol), out)
        return out

    def log_prob_fn(self, tol: float = 0.0):
        """The thin vectorised log-probability handed to emcee: f(x (nw, 6)) -> (nw,), equal to
        ``log_posterior(x, tol)`` with the attribute look-ups and checks hoisted out (emcee
        passes fresh C-contiguous float64 arrays)."""
        data, wts, geoms, pk, fk, prior = self.data, self.wts, self.geoms, self.pk, self.fk, self.prior_arr
        tol = float(tol)
        empty = np.empty
        asc = np.ascontiguousarray

        def log_prob(x):
            x = asc(x, dtype=np.float64)
            out = empty(x.shape[0])
            logpost_batch(x, data, wts, geoms, pk, fk, prior, tol, out)
            return out

        return log_prob

    def log_prior(self, pars) -> np.ndarray:
        """(nw,) log prior of a (nw, 6) batch: ``Prior.log_prior``."""
        return self.prior.log_prior(pars)

    def model_flat(self, par) -> np.ndarray:
        out = np.empty(self.npix)
        if not render_flat(np.asarray(par, dtype=np.float64), self.geoms, self.pk, self.fk, out):
            out[:] = np.nan
        return out

    def model_images(self, par) -> list:
        flat = self.model_flat(par)
        return [flat[self.offsets[s]:self.offsets[s + 1]].reshape(self.shapes[s])
                for s in range(len(self.shapes))]

    def residuals(self, par, out=None) -> np.ndarray:
        """sqrt(w) (d - m) over all pixels (NaN-filled for an invalid parameter vector)."""
        if out is None:
            out = np.empty(self.npix)
        if not residuals_flat(np.asarray(par, dtype=np.float64), self.data, self.sqrtw,
                              self.geoms, self.pk, self.fk, self._model, out):
            out[: self.npix] = np.nan
        return out

    def s2n(self, par) -> float:
        """ngmix-style weighted S/N: sum(d m w) / sqrt(sum(m^2 w)) at ``par``."""
        m = self.model_flat(par)
        den = float(np.sum(m * m * self.wts))
        if not (den > 0):
            return np.nan
        return float(np.sum(self.data * m * self.wts)) / np.sqrt(den)


def model_image(params, shape, pixel_scale, psf_sigma, model="exp", pixel_response=False):
    """The (fast, numba) model image of one stamp: surface brightness at pixel centres."""
    ss = StampSet([np.zeros(shape)], [np.zeros(shape)], [pixel_scale], [psf_sigma], model,
                  pixel_response)
    return ss.model_images(params)[0]
