"""numba kernels, part 4: ``stretch_run``, the affine-invariant ensemble sampler (Goodman & Weare
stretch move) run entirely in numba on ``likelihood.logpost_batch`` (``FitConfig(sampler=
"stretch")``, docs/decisions.md#mcmc)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .likelihood import logpost_batch
from .mixture import _JIT

__all__ = ["stretch_run"]


@njit(**_JIT)
def stretch_run(p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior, tol, chain,
                nacc):
    """Affine-invariant ensemble sampling with the stretch move of Goodman & Weare (2010,
    CAMCoS 5, 65), parallel red-blue version (their section 5; the move emcee uses by default),
    written from the paper, entirely in numba (no Python per step).

    Per step, each half of the ensemble (walkers [0, n/2), then [n/2, n)) is moved against the
    other's current positions: for walker k, partner j uniform in the other half,
    z = ((a - 1) u + 1)^2 / a (density ~ 1/sqrt(z) on [1/a, a]), proposal y = x_j + z (x_k - x_j),
    accepted when log U < (ndim - 1) log z + log p(y) - log p(x_k).
    uz, uj, ua: (nburn + nsteps, nw) uniforms in [0, 1) for z, partner and acceptance (drawn by
    the caller from the galaxy's Generator). chain: (nsteps, nw, ndim) output; nacc: (nw,)
    accepted moves during the nsteps sampling steps."""
    nw, nd = p0.shape
    half = nw // 2
    x = p0.copy()
    lp = np.empty(nw)
    logpost_batch(x, data, wts, geoms, pk, fk, prior, tol, lp)
    prop = np.empty((half, nd))
    lpp = np.empty(half)
    zs = np.empty(half)
    nacc[:] = 0
    for step in range(nburn + nsteps):
        for s in range(2):
            first = s * half
            other = (1 - s) * half
            for m in range(half):
                k = first + m
                j = other + min(int(uj[step, k] * half), half - 1)
                u = uz[step, k]
                z = ((a - 1.0) * u + 1.0) ** 2 / a
                zs[m] = z
                for d in range(nd):
                    prop[m, d] = x[j, d] + z * (x[k, d] - x[j, d])
            logpost_batch(prop, data, wts, geoms, pk, fk, prior, tol, lpp)
            for m in range(half):
                k = first + m
                dl = (nd - 1.0) * math.log(zs[m]) + lpp[m] - lp[k]
                if lpp[m] > -np.inf and math.log(max(ua[step, k], 1e-300)) < dl:
                    for d in range(nd):
                        x[k, d] = prop[m, d]
                    lp[k] = lpp[m]
                    if step >= nburn:
                        nacc[k] += 1
        if step >= nburn:
            chain[step - nburn] = x
