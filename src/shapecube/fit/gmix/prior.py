"""The fit's prior, defined once (docs/decisions.md#priors): ``Prior``.

    c1, c2 ~ Normal(0, sigma_c) each;  (e1, e2) uniform in the open disk |e| < e_max (= 1);
    T uniform in [0, T_max];  F uniform in [0, F_max];  log prior = -inf outside.

Inside the support log p = -1/2 (c1^2 + c2^2) / sigma_c^2 (up to a constant). The support test
is ``T >= 0 and T <= T_max and F >= 0 and F <= F_max and e1^2 + e2^2 < e_max^2 and c1, c2
finite``: any NaN fails it (every comparison with NaN is false), as does an infinite T, F or
centre. Every consumer takes the prior from a ``Prior``:

* the numba kernels: the packed array ``Prior.packed()`` (``PACKED`` gives the layout) and the
  scalar ``log_prior_nb``, which ``likelihood.logpost_batch`` calls per walker;
* numpy arrays: ``Prior.log_prior`` (vectorised: (n, 6) -> (n,)), which runs the same compiled
  ``log_prior_nb`` over the rows, so it gives the kernels' values and support bit for bit.
  ``log_prior_nb`` is compiled with the kernels' options (``mixture._JIT``), as the prior was
  when it was written inline in ``logpost_batch``, whose results are thus unchanged. Those
  fastmath options allow fused multiply-adds: a plain numpy transcription of the formula
  rounds c1^2 + c2^2 (and e1^2 + e2^2) differently in the last bit, so its values differ by a
  few ulp and its |e| < e_max decision differs within ~1 ulp of the circle (as numpy and the
  kernel did before); hence one compiled function for both;
* the Levenberg-Marquardt fit (``shapecube.fit.lm``): ``project`` (the nearest point of the support,
  with |e| clipped to the LM's own limit just inside the disk, and the distances outside),
  ``lm_residuals`` (the centre prior's residuals c / sigma_c and the penalties on those
  distances) and ``centre_jacobian``.

The centre prior's width of a set of stamps (``Prior.for_stamps``) is half the smallest angular
side over all its stamps, so it does not depend on their order: 3.2" for LSST (32 x 0.2"),
Euclid (64 x 0.1") and the joint fit alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .mixture import _JIT

__all__ = ["F_MAX", "PACKED", "T_MAX", "Prior", "log_prior_batch", "log_prior_nb"]

#: hard prior bounds (docs/decisions.md#priors): T in arcsec^2, F in units of F0
T_MAX = 1e5
F_MAX = 1e7
#: the fields of ``Prior.packed()``, in order (the index of each in the numba kernels' array)
PACKED = ("sigma_c", "T_max", "F_max", "e_max")


#: the columns of ``Prior.packed()``, the prior as the kernels read it
P_SIGMA_C, P_T_MAX, P_F_MAX, P_E_MAX = 0, 1, 2, 3


@njit(**_JIT)
def log_prior_nb(c1, c2, e1, e2, T, F, prior):
    """log prior (up to a constant) of one parameter vector; ``prior``: ``Prior.packed()``."""
    if not (
        T >= 0.0 and T <= prior[P_T_MAX] and F >= 0.0 and F <= prior[P_F_MAX]
        and e1 * e1 + e2 * e2 < prior[P_E_MAX] * prior[P_E_MAX] and math.isfinite(c1) and math.isfinite(c2)
    ):
        return -np.inf
    isc2 = 1.0 / (prior[P_SIGMA_C] * prior[P_SIGMA_C])
    return -0.5 * (c1 * c1 + c2 * c2) * isc2


@njit(**_JIT)
def log_prior_batch(pars, prior, out):
    """out[i] = ``log_prior_nb`` of row i of ``pars`` (n, 6)."""
    for i in range(pars.shape[0]):
        out[i] = log_prior_nb(pars[i, 0], pars[i, 1], pars[i, 2], pars[i, 3], pars[i, 4],
                              pars[i, 5], prior)


@dataclass(frozen=True)
class Prior:
    """The prior of one fit (module docstring). sigma_c in arcsec, T_max in arcsec^2, F_max in
    F0; e_max the radius of the open ellipticity disk (1: the physical limit)."""

    sigma_c: float
    e_max: float = 1.0
    T_max: float = T_MAX
    F_max: float = F_MAX

    def __post_init__(self):
        for name in PACKED:
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Prior.{name} must be a finite number > 0, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not (self.e_max <= 1.0):
            raise ValueError(f"Prior.e_max must be <= 1, got {self.e_max!r}")
        if not (self.sigma_c * self.sigma_c > 0.0):
            raise ValueError(f"Prior.sigma_c too small: {self.sigma_c!r}")
        object.__setattr__(self, "_arr", self.packed())  # for log_prior (not a field)

    @classmethod
    def for_stamps(cls, shapes, pixel_scales, **kw) -> Prior:
        """The prior of a fit to stamps of these ``shapes`` ((ny, nx) each) and pixel scales
        (arcsec): sigma_c = half the smallest angular side over all stamps (order-free)."""
        side = min(min(int(ny), int(nx)) * float(h) for (ny, nx), h in zip(shapes, pixel_scales))
        return cls(0.5 * side, **kw)

    def packed(self) -> np.ndarray:
        """The float64 array the numba kernels take (fields in the order of ``PACKED``)."""
        return np.array([getattr(self, name) for name in PACKED], dtype=np.float64)

    def log_prior(self, pars) -> np.ndarray:
        """(n,) log prior of a (n, 6) (or (6,)) array of (c1, c2, e1, e2, T, F); -inf outside
        the support: ``log_prior_nb`` of each row (module docstring)."""
        pars = np.ascontiguousarray(np.atleast_2d(pars), dtype=np.float64)
        if pars.ndim != 2 or pars.shape[1] != 6:
            raise ValueError(f"pars must have shape (n, 6) or (6,), got {pars.shape}")
        out = np.empty(pars.shape[0])
        log_prior_batch(pars, self._arr, out)
        return out

    # --- the Levenberg-Marquardt fit's view: projection and penalties -----------------------
    def project(self, p, e_lim: float):
        """(q, de, dT, dF) for a finite parameter vector p: q the nearest point of the support
        with |e| clipped to ``e_lim`` (< e_max, so q is strictly inside the open disk), and the
        distances of p outside it in |e|, T and F (0 inside; q = p inside with |e| <= e_lim)."""
        if not (0.0 < e_lim < self.e_max):
            raise ValueError(f"e_lim must be in (0, e_max = {self.e_max}), got {e_lim!r}")
        q = np.array(p, dtype=np.float64)
        emod = math.hypot(q[2], q[3])
        de = 0.0
        if emod > e_lim:
            de = emod - e_lim
            q[2:4] *= e_lim / emod
        dT = max(-q[4], q[4] - self.T_max, 0.0)
        q[4] = min(max(q[4], 0.0), self.T_max)
        dF = max(-q[5], q[5] - self.F_max, 0.0)
        q[5] = min(max(q[5], 0.0), self.F_max)
        return q, de, dT, dF

    def lm_residuals(self, p, e_lim: float, penalty: float, out) -> np.ndarray:
        """The prior's LM residuals of p: writes out[:5] = (c1 / sigma_c, c2 / sigma_c,
        penalty * (de, dT, dF)) at the projection q of p (``project``) and returns q, where the
        caller evaluates the pixel residuals. Their sum of squares is -2 log prior inside the
        support, and grows continuously outside it."""
        q, de, dT, dF = self.project(p, e_lim)
        out[0] = q[0] / self.sigma_c
        out[1] = q[1] / self.sigma_c
        out[2] = penalty * de
        out[3] = penalty * dT
        out[4] = penalty * dF
        return q

    def centre_jacobian(self) -> float:
        """d(c_i / sigma_c) / dc_i, the centre prior's rows of the LM Jacobian."""
        return 1.0 / self.sigma_c
