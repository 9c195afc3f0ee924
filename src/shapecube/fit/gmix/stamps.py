"""Packing of one galaxy's stamps (any subset of surveys) for the numba kernels, and the
Python-level model / log-posterior entry points built on them (``StampSet``); a group of K
galaxies fitted at once to the same stamps (``GroupSet``, kernels ``multi``)."""

from __future__ import annotations

import numpy as np

from .likelihood import logpost_batch
from .mixture import G_H, G_J, G_JAC, G_JO, G_PSF, G_X0, G_Y0, NGEOM, PSF_DX, PSF_DY, PSF_IXX, PSF_IYY, PSF_W
from .models import get_model, pixel_coords
from .multi import NPAR, logpost_multi, pack_group_prior, render_multi, residuals_multi
from .prior import Prior
from .psfmix import PsfMixture
from .render import render_flat, residuals_flat

__all__ = ["GroupSet", "StampSet", "model_image"]


class StampSet:
    """The stamps of one fit, packed flat, with geometry, model coefficients and prior.

    images, weights: sequences of 2-D ``[y, x]`` arrays (surface brightness, inverse variance);
    pixel_scales: per stamp (arcsec). The PSF per stamp: either ``psfs``, a sequence of
    ``PsfMixture`` (``shapecube.fit.psf.fit_psf_mixture``'s fits, or ``PsfMixture.gaussian``;
    each ``check``ed: a flagged fit, weights <= 0 or more than NPSF_MAX Gaussians raise
    ValueError), or ``psf_sigmas``, the sigma of a round Gaussian PSF per stamp (arcsec; the
    one-Gaussian mixture), not both. ``pixel_response``: add a top-hat pixel's variance
    h^2 / 12 to each PSF Gaussian's Ixx and Iyy (``models.psf_variance``). The model of stamp s
    is the galaxy convolved with its PSF: ncomp_gal x n_psf Gaussians (``mixture``).
    ``jacobians``: optional, per stamp None (the grid of pixel_scale aligned with the sky, the
    default) or (J, o): the 2 x 2 Jacobian J (arcsec per pixel; sky x = o + J p at pixel
    p = (column - (nx-1)/2, row - (ny-1)/2)) and the sky position o (arcsec) of the stamp's
    centre, for rotated or offset pixel grids (``mixture``, "Registration"); the stamp's
    pixel_scale should then be sqrt|det J| (the prior's width and the LM start read it). A
    rotated stamp's PSF must be given in the sky frame (the convolution is done there before the
    map into pixels): a PSF known in the pixel frame is ``PsfMixture.rotated`` into it.
    ``prior``: a ``Prior``; default
    ``Prior.for_stamps`` (the centre prior's sigma half the smallest angular side over all
    stamps, 3.2" for LSST's and Euclid's 6.4" stamps), or that with sigma ``sigma_c``.
    Attributes ``prior`` (the ``Prior``) and ``prior_arr`` (its packed array, for the kernels),
    ``psfs`` (the ``PsfMixture`` per stamp, without the pixel response) and ``psf_T`` (per
    stamp, the T of the PSF as the kernels convolve with it, pixel response included, about
    the stamp centre: sum_j w_j (Ixx_j + Iyy_j + dx_j^2 + dy_j^2); the second moments of the
    model about the centre are the galaxy's plus these when the galaxy sits at the centre).
    """

    def __init__(self, images, weights, pixel_scales, psf_sigmas=None, model="exp",
                 pixel_response=False, sigma_c=None, prior: Prior | None = None, psfs=None,
                 jacobians=None):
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
        if (psfs is None) == (psf_sigmas is None):
            raise ValueError("StampSet: give psf_sigmas or psfs (one PSF per stamp), exactly one of them")
        if psfs is None:
            psfs = [PsfMixture.gaussian(p) for p in psf_sigmas]
        psfs = list(psfs)
        if not all(isinstance(p, PsfMixture) for p in psfs):
            raise TypeError("StampSet: psfs must be PsfMixture objects")
        if not (len(psfs) == len(shapes) == len(pixel_scales)):
            raise ValueError(f"StampSet: {len(shapes)} images, {len(pixel_scales)} pixel scales and "
                             f"{len(psfs)} PSFs")
        jacobians = [None] * len(shapes) if jacobians is None else list(jacobians)
        if len(jacobians) != len(shapes):
            raise ValueError(f"StampSet: {len(shapes)} images and {len(jacobians)} jacobians")
        self.psfs = psfs
        self.psf_T = []
        for s, (im, wt, h, psf) in enumerate(zip(images, weights, pixel_scales, psfs)):
            ny, nx = shapes[s]
            d = np.asarray(im, dtype=np.float64).ravel()
            w = np.asarray(wt, dtype=np.float64).ravel()
            self.data[offs[s]:offs[s + 1]] = d
            self.wts[offs[s]:offs[s + 1]] = w
            self.geoms[s, :G_PSF] = (  # the columns mixture.G_NY ... G_WCONST, in that order
                ny, nx, offs[s], pixel_coords(nx, h)[0], pixel_coords(ny, h)[0], h,
                psf.ngauss, float(np.sum(w * d * d)),
                float(np.sum(w * np.abs(d))), float(np.sum(w)),
                float(w[0]) if w.size and w[0] > 0 and np.all(w == w[0]) else 0.0,
            )
            # the pixel's variance as models.psf_variance adds it to a round PSF's sigma^2
            rows = psf.packed(float(h) ** 2 / 12.0 if pixel_response else 0.0)
            self.geoms[s, G_PSF:G_JAC] = rows.ravel()  # the PSF's columns end where the Jacobian's begin
            self.geoms[s, G_JAC:] = 0.0
            if jacobians[s] is not None:
                J, o = jacobians[s]
                J = np.asarray(J, dtype=np.float64).reshape(2, 2)
                o = np.asarray(o, dtype=np.float64).reshape(2)
                if not (np.all(np.isfinite(J)) and np.all(np.isfinite(o)) and abs(np.linalg.det(J)) > 0):
                    raise ValueError(f"StampSet: stamp {s}'s Jacobian must be finite and non-singular")
                # the grid columns hold the pixel frame: unit pixels, the stamp centre at 0
                self.geoms[s, G_X0] = -0.5 * (nx - 1)
                self.geoms[s, G_Y0] = -0.5 * (ny - 1)
                self.geoms[s, G_H] = 1.0
                self.geoms[s, G_JAC] = 1.0
                self.geoms[s, G_J:G_J + 4] = J.ravel()
                self.geoms[s, G_JO:G_JO + 2] = o
            self.psf_T.append(float(np.sum(rows[:, PSF_W] * (rows[:, PSF_IXX] + rows[:, PSF_IYY]
                                                            + rows[:, PSF_DX] ** 2 + rows[:, PSF_DY] ** 2))))
        self.sqrtw = np.sqrt(self.wts)
        self.pixel_scales = [float(h) for h in pixel_scales]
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


def model_image(params, shape, pixel_scale, psf_sigma=None, model="exp", pixel_response=False,
                psf: PsfMixture | None = None, jacobian=None):
    """The (fast, numba) model image of one stamp: surface brightness at pixel centres, through
    the round Gaussian PSF of ``psf_sigma`` or the mixture ``psf`` (one of them); ``jacobian``:
    None or (J, o), as ``StampSet``'s."""
    ss = StampSet([np.zeros(shape)], [np.zeros(shape)], [pixel_scale],
                  None if psf_sigma is None else [psf_sigma], model, pixel_response,
                  psfs=None if psf is None else [psf], jacobians=[jacobian])
    return ss.model_images(params)[0]


class GroupSet:
    """The stamps of one group fit (docs/decisions.md#multi-object): a ``StampSet`` (the stamps,
    their PSFs and Jacobians, the single-object ``Prior``) and the K objects' start positions
    ``starts`` ((K, 2) arcsec, (x, y) in the sky frame of the stamps' centres), for the kernels of
    ``multi`` (parameter vectors of 6 K numbers, object k in columns 6k ... 6k + 5).

    The kernels' arguments are under ``StampSet``'s names (``data``, ``wts``, ``geoms``, ``pk``,
    ``fk``, ``prior_arr``: here the packed group prior, ``multi.pack_group_prior``), so the
    samplers take a ``GroupSet`` where they take a ``StampSet``. The prior (``log_prior``) is the
    product over the objects of ``stamps.prior``, object k's centre prior about its start."""

    def __init__(self, stamps: StampSet, starts):
        starts = np.array(starts, dtype=np.float64)
        if starts.ndim != 2 or starts.shape[1] != 2 or starts.shape[0] < 1:
            raise ValueError(f"GroupSet: starts must have shape (K, 2) with K >= 1, got {starts.shape}")
        if not np.all(np.isfinite(starts)):
            raise ValueError("GroupSet: starts must be finite")
        self.stamps = stamps
        self.starts = starts
        self.nobj = starts.shape[0]
        self.ndim = NPAR * self.nobj
        for name in ("data", "wts", "sqrtw", "geoms", "pk", "fk", "shapes", "offsets", "pixel_scales",
                     "psf_T", "prior", "psfs"):
            setattr(self, name, getattr(stamps, name))
        self.prior_arr = pack_group_prior(stamps.prior, starts)
        self._model = np.empty(stamps.npix)

    @property
    def npix(self) -> int:
        return self.stamps.npix

    def _batch(self, pars) -> np.ndarray:
        pars = np.ascontiguousarray(np.atleast_2d(pars), dtype=np.float64)
        if pars.ndim != 2 or pars.shape[1] != self.ndim:
            raise ValueError(f"pars must have shape (n, {self.ndim}) or ({self.ndim},), got {pars.shape}")
        return pars

    def log_posterior(self, pars, tol: float = 0.0) -> np.ndarray:
        """(nw,) log-posterior (up to a constant) of a (nw, 6 K) batch (``multi.logpost_multi``;
        tol as ``StampSet.log_posterior``'s)."""
        pars = self._batch(pars)
        out = np.empty(pars.shape[0])
        logpost_multi(pars, self.data, self.wts, self.geoms, self.pk, self.fk, self.prior_arr,
                      float(tol), out)
        return out

    def log_prior(self, pars) -> np.ndarray:
        """(nw,) log prior of a (nw, 6 K) batch: the sum over the objects of ``Prior.log_prior``
        of each object's block, its centre taken about its start."""
        pars = self._batch(pars)
        out = np.zeros(pars.shape[0])
        for k in range(self.nobj):
            block = pars[:, NPAR * k: NPAR * (k + 1)].copy()
            block[:, :2] -= self.starts[k]
            out += self.prior.log_prior(block)
        return out

    def model_flat(self, par) -> np.ndarray:
        """The model of all stamps (flat, as ``data``) for one group vector (6 K,), or for one
        object's (6,) (its model alone); NaN for an invalid vector."""
        out = np.empty(self.npix)
        if not render_multi(np.ascontiguousarray(par, dtype=np.float64), self.geoms, self.pk, self.fk, out):
            out[:] = np.nan
        return out

    def model_images(self, par) -> list:
        flat = self.model_flat(par)
        return [flat[self.offsets[s]:self.offsets[s + 1]].reshape(self.shapes[s])
                for s in range(len(self.shapes))]

    def residuals(self, par, out=None) -> np.ndarray:
        """sqrt(w) (d - m) over all pixels for a group vector (NaN-filled where invalid)."""
        if out is None:
            out = np.empty(self.npix)
        if not residuals_multi(np.ascontiguousarray(par, dtype=np.float64), self.data, self.sqrtw,
                               self.geoms, self.pk, self.fk, self._model, out):
            out[: self.npix] = np.nan
        return out

    def s2n(self, par) -> np.ndarray:
        """(K,) each object's weighted S/N at the group vector ``par``: ``StampSet.s2n``'s
        sum(d_k m_k w) / sqrt(sum(m_k^2 w)) with m_k the object's own model and d_k the data
        less the models of the others (its neighbours' light removed)."""
        par = np.asarray(par, dtype=np.float64).reshape(self.nobj, NPAR)
        models = [self.model_flat(p) for p in par]
        total = np.sum(models, axis=0)
        out = np.full(self.nobj, np.nan)
        for k, m in enumerate(models):
            den = float(np.sum(m * m * self.wts))
            if den > 0:
                d = self.data - (total - m)
                out[k] = float(np.sum(d * m * self.wts)) / np.sqrt(den)
        return out
