"""The PSF of a stamp as a mixture of Gaussians: ``PsfMixture``, what ``stamps.StampSet`` packs
into the kernels' ``geoms`` rows (``mixture``: columns from ``G_PSF``) and what
``shapecube.fit.psf.fit_psf_mixture`` returns.

A mixture of n Gaussians (1 <= n <= ``mixture.NPSF_MAX``) with weights w_j (> 0, sum 1), centre
offsets d_j = (dx_j, dy_j) (arcsec, from the stamp's centre of the galaxy) and covariances
Psi_j = [[Ixx_j, Ixy_j], [Ixy_j, Iyy_j]] (arcsec^2, positive semi-definite; a zero covariance
is a point, the PSF of a no-PSF model). Its moments (flux-normalised):

    centroid  dbar = sum_j w_j d_j,
    second moments about dbar  I = sum_j w_j (Psi_j + d_j d_j^T) - dbar dbar^T,

T = Ixx + Iyy, and (e1, e2) the package's reduced-shear-type ellipticity of those moments
(``models``): the distortion chi = (Ixx - Iyy, 2 Ixy) / T and e = chi / (1 + sqrt(1 - |chi|^2))
(the inverse of ``models.distortion_from_e``; Bernstein & Jarvis 2002, AJ 123, 583, eq. 2.6-2.12
for the two ellipticity definitions). For a round Gaussian of sigma s: T = 2 s^2, e = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .mixture import NPSF_MAX, PSF_DX, PSF_DY, PSF_IXX, PSF_IXY, PSF_IYY, PSF_NCOL, PSF_W
from .models import pixel_coords

__all__ = ["PsfMixture"]


@dataclass(frozen=True, eq=False)
class PsfMixture:
    """A PSF as a mixture of Gaussians (module docstring), with the quality of its fit.

    weights: (n,); centres: (n, 2) offsets (dx, dy) in arcsec; covariances: (n, 3) (Ixx, Ixy,
    Iyy) in arcsec^2. From ``shapecube.fit.psf.fit_psf_mixture``: ``residual`` (relative
    pixel residual sqrt(sum (img - model)^2 / sum img^2)), ``niter`` (EM iterations),
    ``converged`` and ``flags`` (``shapecube.fit.psf.PSF_FLAG_*``; 0: a usable fit). A
    mixture given directly (``PsfMixture.gaussian``, or by hand) has residual NaN, niter 0,
    converged True, flags 0. The arrays are stored as read-only float64 copies."""

    weights: np.ndarray
    centres: np.ndarray
    covariances: np.ndarray
    residual: float = math.nan
    niter: int = 0
    converged: bool = True
    flags: int = 0

    def __post_init__(self):
        w = np.array(self.weights, dtype=np.float64).reshape(-1)
        n = w.size
        c = np.array(self.centres, dtype=np.float64).reshape(n, 2)
        v = np.array(self.covariances, dtype=np.float64).reshape(n, 3)
        for name, a in (("weights", w), ("centres", c), ("covariances", v)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @classmethod
    def gaussian(cls, sigma: float, centre=(0.0, 0.0)) -> PsfMixture:
        """The round Gaussian PSF of per-axis sigma (arcsec): one Gaussian of weight 1."""
        s2 = float(sigma) ** 2
        return cls(np.ones(1), np.asarray(centre, dtype=np.float64).reshape(1, 2), np.array([[s2, 0.0, s2]]))

    @property
    def ngauss(self) -> int:
        return int(self.weights.size)

    @property
    def centroid(self) -> np.ndarray:
        """(2,) the flux-weighted centre sum_j w_j d_j / sum_j w_j (arcsec)."""
        return (self.weights @ self.centres) / self.weights.sum()

    def moments(self) -> tuple[float, float, float]:
        """(Ixx, Ixy, Iyy) of the (flux-normalised) mixture about its centroid, arcsec^2."""
        w = self.weights / self.weights.sum()
        d = self.centres - self.centroid
        ixx = float(w @ (self.covariances[:, 0] + d[:, 0] * d[:, 0]))
        ixy = float(w @ (self.covariances[:, 1] + d[:, 0] * d[:, 1]))
        iyy = float(w @ (self.covariances[:, 2] + d[:, 1] * d[:, 1]))
        return ixx, ixy, iyy

    @property
    def T(self) -> float:
        ixx, _, iyy = self.moments()
        return ixx + iyy

    @property
    def e(self) -> tuple[float, float]:
        """(e1, e2): the reduced-shear-type ellipticity of ``moments`` (module docstring)."""
        ixx, ixy, iyy = self.moments()
        T = ixx + iyy
        if not (T > 0):
            return math.nan, math.nan
        c1, c2 = (ixx - iyy) / T, 2.0 * ixy / T
        fac = 1.0 / (1.0 + math.sqrt(max(1.0 - c1 * c1 - c2 * c2, 0.0)))
        return c1 * fac, c2 * fac

    @property
    def e1(self) -> float:
        return self.e[0]

    @property
    def e2(self) -> float:
        return self.e[1]

    def check(self) -> None:
        """Raise ValueError unless the kernels can use this mixture: not flagged by its fit,
        1 <= n <= NPSF_MAX, all finite, weights > 0 summing to 1 (to 1e-9; the truncation
        bound of ``likelihood`` needs positive weights), covariances positive semi-definite."""
        if self.flags:
            raise ValueError(f"PSF mixture is flagged (flags={self.flags}): its fit failed, "
                             "refusing to use it")
        if not 1 <= self.ngauss <= NPSF_MAX:
            raise ValueError(f"a PSF mixture needs 1 to {NPSF_MAX} Gaussians, got {self.ngauss}")
        if not (np.all(np.isfinite(self.weights)) and np.all(np.isfinite(self.centres))
                and np.all(np.isfinite(self.covariances))):
            raise ValueError("PSF mixture has non-finite weights, centres or covariances")
        if not np.all(self.weights > 0):
            raise ValueError(f"PSF mixture weights must be > 0 (the truncation bound assumes "
                             f"non-negative components), got {self.weights.tolist()}")
        if abs(float(self.weights.sum()) - 1.0) > 1e-9:
            raise ValueError(f"PSF mixture weights must sum to 1, got {float(self.weights.sum())!r}")
        ixx, ixy, iyy = self.covariances.T
        if not np.all((ixx >= 0) & (iyy >= 0) & (ixx * iyy - ixy * ixy >= 0)):
            raise ValueError("PSF mixture covariances must be positive semi-definite")

    def rotated(self, theta: float) -> PsfMixture:
        """The mixture rotated counter-clockwise by ``theta`` (radians) about the stamp centre:
        each centre d -> R d and covariance Psi -> R Psi R^T, R = [[cos, -sin], [sin, cos]];
        weights and fit quality kept. For a PSF fixed in a detector frame whose grid is rotated
        by theta against the sky: ``rotated(theta)`` is that PSF in the sky frame, what a stamp
        with a Jacobian needs (``stamps.StampSet``, ``mixture`` "Registration")."""
        c, s = math.cos(theta), math.sin(theta)
        R = np.array([[c, -s], [s, c]])
        cov = np.empty_like(self.covariances)
        for j, (ixx, ixy, iyy) in enumerate(self.covariances):
            m = R @ np.array([[ixx, ixy], [ixy, iyy]]) @ R.T
            cov[j] = (m[0, 0], 0.5 * (m[0, 1] + m[1, 0]), m[1, 1])
        return PsfMixture(self.weights, self.centres @ R.T, cov, self.residual, self.niter, self.converged,
                          self.flags)

    def packed(self, extra_var: float = 0.0) -> np.ndarray:
        """(NPSF_MAX, PSF_NCOL) rows (w, dx, dy, Ixx, Ixy, Iyy) for ``mixture``'s geoms (rows
        beyond ngauss zero), ``extra_var`` (arcsec^2, e.g. a pixel's h^2 / 12) added to each
        Gaussian's Ixx and Iyy. ``check``s the mixture first."""
        self.check()
        out = np.zeros((NPSF_MAX, PSF_NCOL))
        n = self.ngauss
        out[:n, PSF_W] = self.weights
        out[:n, PSF_DX] = self.centres[:, 0]
        out[:n, PSF_DY] = self.centres[:, 1]
        out[:n, PSF_IXX] = self.covariances[:, 0] + extra_var
        out[:n, PSF_IXY] = self.covariances[:, 1]
        out[:n, PSF_IYY] = self.covariances[:, 2] + extra_var
        return out

    def image(self, shape, pixel_scale: float, centre=(0.0, 0.0)) -> np.ndarray:
        """The mixture's surface brightness (per arcsec^2, total flux 1) at the pixel centres of
        a ``shape`` = (ny, nx) stamp of ``pixel_scale`` (package convention, ``models``),
        shifted by ``centre``: one exp per pixel and Gaussian (numpy; for residuals and tests).
        A Gaussian of zero covariance has no value at pixel centres and is refused."""
        ny, nx = shape
        x = pixel_coords(nx, pixel_scale)[None, :]
        y = pixel_coords(ny, pixel_scale)[:, None]
        img = np.zeros((ny, nx))
        for w, (dx, dy), (sxx, sxy, syy) in zip(self.weights, self.centres, self.covariances):
            det = sxx * syy - sxy * sxy
            if not (det > 0):
                raise ValueError("PsfMixture.image: a Gaussian of singular covariance")
            u = x - (centre[0] + dx)
            v = y - (centre[1] + dy)
            chi2 = (syy * u * u - 2.0 * sxy * u * v + sxx * v * v) / det
            img += w / (2.0 * math.pi * math.sqrt(det)) * np.exp(-0.5 * chi2)
        return img
