"""shapecube's own MCMC sampler in numba: the affine-invariant ensemble sampler (Goodman & Weare stretch move)
run entirely in numba on ``likelihood.logpost_batch``: ``stretch_run`` (``FitConfig(sampler=
"stretch")``) and its delayed-acceptance form ``stretch_da_run`` (``sampler="stretch-da"``);
docs/decisions.md#mcmc. ``stretch_run_multi``: the same moves (``_stretch_moves``) on a group's
log-posterior of 6 K parameters (``gmix.multi``; docs/decisions.md#multi-object)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from shapecube.fit.gmix.likelihood import logpost_batch
from shapecube.fit.gmix.mixture import _JIT
from shapecube.fit.gmix.multi import logpost_multi
from shapecube.fit.gmix.prior import log_prior_nb

__all__ = ["DA_INFLATE", "DA_NU", "DA_REFIT", "stretch_da_run", "stretch_run", "stretch_run_multi"]

#: delayed acceptance's surrogate (``stretch_da_run``): a Student-t density with DA_NU degrees
#: of freedom and scale matrix DA_INFLATE times the ensemble's covariance (so its own covariance
#: is DA_NU / (DA_NU - 2) x DA_INFLATE ~ 2.2 times the ensemble's), refitted to the walkers of
#: DA_REFIT burn-in steps at a time (measured choices, benchmarks/RESULTS.md)
DA_NU = 5.0
DA_INFLATE = 1.3
DA_REFIT = 50


@njit(**_JIT, inline="always")
def _propose(x, k, j, z, prop, m):
    """prop[m] = x_j + z (x_k - x_j): the stretch move's proposal for walker k, partner j."""
    for d in range(x.shape[1]):
        prop[m, d] = x[j, d] + z * (x[k, d] - x[j, d])


@njit(**_JIT)
def stretch_run(p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior, tol, chain,
                nacc):
    """``_stretch_moves`` on one galaxy's log-posterior (``likelihood.logpost_batch``)."""
    _stretch_moves(logpost_batch, p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior,
                   tol, chain, nacc)


@njit(**_JIT)
def stretch_run_multi(p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior, tol,
                      chain, nacc):
    """``_stretch_moves`` on a group's log-posterior (``gmix.multi.logpost_multi``: p0 is
    (nw, 6 K), prior the packed group prior)."""
    _stretch_moves(logpost_multi, p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior,
                   tol, chain, nacc)


@njit(**_JIT, inline="always")
def _stretch_moves(logpost, p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior, tol,
                   chain, nacc):
    """Affine-invariant ensemble sampling with the stretch move of Goodman & Weare (2010,
    CAMCoS 5, 65), parallel red-blue version (their section 5; the move emcee uses by default),
    written from the paper, entirely in numba (no Python per step).

    Per step, each half of the ensemble (walkers [0, n/2), then [n/2, n)) is moved against the
    other's current positions: for walker k, partner j uniform in the other half,
    z = ((a - 1) u + 1)^2 / a (density ~ 1/sqrt(z) on [1/a, a]), proposal y = x_j + z (x_k - x_j),
    accepted when log U < (ndim - 1) log z + log p(y) - log p(x_k).
    uz, uj, ua: (nburn + nsteps, nw) uniforms in [0, 1) for z, partner and acceptance (drawn by
    the caller from the galaxy's Generator). chain: (nsteps, nw, ndim) output; nacc: (nw,)
    accepted moves during the nsteps sampling steps. ``logpost``: the jitted log-posterior,
    called as logpost(x, data, wts, geoms, pk, fk, prior, tol, out) on a batch x (n, ndim), any
    ndim (the kernels that call this inline it, so they stay cacheable: a function argument of a
    compiled, not inlined, kernel would not be)."""
    nw, nd = p0.shape
    half = nw // 2
    x = p0.copy()
    lp = np.empty(nw)
    logpost(x, data, wts, geoms, pk, fk, prior, tol, lp)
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
                _propose(x, k, j, z, prop, m)
            logpost(prop, data, wts, geoms, pk, fk, prior, tol, lpp)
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


@njit(**_JIT)
def _accumulate(x, ref, s1, s2):
    """s1 += sum_k (x_k - ref), s2 += sum_k (x_k - ref)(x_k - ref)^T over the walkers x."""
    nw, nd = x.shape
    for k in range(nw):
        for a in range(nd):
            da = x[k, a] - ref[a]
            s1[a] += da
            for b in range(a + 1):
                s2[a, b] += da * (x[k, b] - ref[b])


@njit(**_JIT)
def _surrogate_fit(ref, s1, s2, n, mu, W):
    """mu: the mean of the n accumulated points (sums about ref); W: the inverse of the Cholesky
    factor L of DA_INFLATE times their covariance, the surrogate's scale matrix (lower
    triangular; Q = |W (x - mu)|^2). False (W unusable) where the covariance is not positive definite beyond
    rounding (a pivot <= 1e-10 of its parameter's mean square about ref)."""
    nd = mu.size
    for a in range(nd):
        mu[a] = ref[a] + s1[a] / n
    L = np.zeros((nd, nd))
    for a in range(nd):
        for b in range(a + 1):
            v = DA_INFLATE * (s2[a, b] / n - (s1[a] / n) * (s1[b] / n))
            for c in range(b):
                v -= L[a, c] * L[b, c]
            if a == b:  # a Schur complement at the rounding level of the variance: degenerate
                if not (v > 1e-10 * DA_INFLATE * s2[a, a] / n):
                    return False
                L[a, a] = math.sqrt(v)
            else:
                L[a, b] = v / L[b, b]
    W[:, :] = 0.0
    for b in range(nd):  # W = L^-1, column by column (forward substitution of L w = e_b)
        W[b, b] = 1.0 / L[b, b]
        for a in range(b + 1, nd):
            v = 0.0
            for c in range(b, a):
                v -= L[a, c] * W[c, b]
            W[a, b] = v / L[a, a]
    return True


@njit(**_JIT, inline="always")
def _surrogate(X, i, mu, W, ok, prior, r):
    """log of the surrogate density at x = X[i] (up to a constant): -inf outside the prior's support;
    inside, the Student-t log density -(nu + d)/2 log(1 + Q/nu), Q = |W (x - mu)|^2 (0 where
    the fit was unusable: the surrogate is then flat on the support). r: scratch (d,)."""
    if log_prior_nb(X[i, 0], X[i, 1], X[i, 2], X[i, 3], X[i, 4], X[i, 5], prior) == -np.inf:
        return -np.inf
    if not ok:
        return 0.0
    nd = mu.size
    for a in range(nd):
        r[a] = X[i, a] - mu[a]
    q = 0.0
    for a in range(nd):  # independent rows: no division, no chain through r
        v = 0.0
        for c in range(a + 1):
            v += W[a, c] * r[c]
        q += v * v
    return -0.5 * (DA_NU + nd) * math.log1p(q / DA_NU)


@njit(**_JIT)
def stretch_da_run(p0, nburn, nsteps, a, uz, uj, ua, ub, data, wts, geoms, pk, fk, prior, tol,
                   chain, nacc):
    """``stretch_run`` with delayed acceptance (Christen & Fox 2005, J. Comput. Graph. Stat.
    14, 795): the same proposals, screened first by a cheap surrogate density s so that the
    log-posterior p is computed only for proposals that pass. Walker k's proposal y (from x_k)
    passes stage 1 when log U1 < (ndim - 1) log z + log s(y) - log s(x_k), and is accepted when
    log U2 < [log p(y) - log s(y)] - [log p(x_k) - log s(x_k)]. The product of the two
    acceptance probabilities satisfies detailed balance with respect to p for any fixed s > 0
    on p's support, so the chain's stationary distribution is the posterior's (tested on a
    target with known moments). Every accepted move still needs p(y): at the stretch move's
    ~50% acceptance at most half of the evaluations can go.

    s: a Student-t density (DA_NU degrees of freedom) with the ensemble's mean and scale matrix
    DA_INFLATE times its covariance, fitted to the starting walkers and refitted to the walkers
    of each DA_REFIT burn-in steps, counted back from the end of the burn-in (so the last fit,
    used for all sampling steps, always sees min(DA_REFIT, nburn) steps); fixed during the
    sampling steps, so those are a fixed Markov kernel. Flat on the prior's support where a
    fit is unusable (covariance not positive definite). The acceptance (nacc) counts moves
    accepted at both stages: below the plain sampler's (0.48 against 0.51 on real galaxies).

    uz, uj, ua as for ``stretch_run``, ub: (nburn + nsteps, nw) uniforms for stage 2; ua is
    stage 1's. Returns the number of log-posterior evaluations (nw for the start included)."""
    nw, nd = p0.shape
    half = nw // 2
    x = p0.copy()
    lp = np.empty(nw)
    logpost_batch(x, data, wts, geoms, pk, fk, prior, tol, lp)
    nevals = nw
    mu = np.empty(nd)
    W = np.zeros((nd, nd))
    r = np.empty(nd)
    ref = x[0].copy()
    s1 = np.zeros(nd)
    s2 = np.zeros((nd, nd))
    _accumulate(x, ref, s1, s2)
    ok = _surrogate_fit(ref, s1, s2, nw, mu, W)
    ls = np.empty(nw)
    for k in range(nw):
        ls[k] = _surrogate(x, k, mu, W, ok, prior, r)
    npts = 0
    s1[:] = 0.0
    s2[:, :] = 0.0
    prop = np.empty((half, nd))
    lpp = np.empty(half)
    lsp = np.empty(half)
    idx = np.empty(half, np.int64)
    nacc[:] = 0
    for step in range(nburn + nsteps):
        for s in range(2):
            first = s * half
            other = (1 - s) * half
            n2 = 0
            for m in range(half):
                k = first + m
                j = other + min(int(uj[step, k] * half), half - 1)
                u = uz[step, k]
                z = ((a - 1.0) * u + 1.0) ** 2 / a
                _propose(x, k, j, z, prop, n2)
                sy = _surrogate(prop, n2, mu, W, ok, prior, r)
                if sy == -np.inf:
                    continue
                d1 = (nd - 1.0) * math.log(z) + sy - ls[k]
                if math.log(max(ua[step, k], 1e-300)) < d1:
                    lsp[n2] = sy
                    idx[n2] = k
                    n2 += 1
            if n2 == 0:
                continue
            logpost_batch(prop[:n2], data, wts, geoms, pk, fk, prior, tol, lpp[:n2])
            nevals += n2
            for m in range(n2):
                k = idx[m]
                cur = lp[k] - ls[k] if ls[k] > -np.inf else -np.inf  # a start outside s
                d2 = (lpp[m] - lsp[m]) - cur
                if lpp[m] > -np.inf and math.log(max(ub[step, k], 1e-300)) < d2:
                    for d in range(nd):
                        x[k, d] = prop[m, d]
                    lp[k] = lpp[m]
                    ls[k] = lsp[m]
                    if step >= nburn:
                        nacc[k] += 1
        if step < nburn:
            if npts == 0:
                ref[:] = x[0]
            _accumulate(x, ref, s1, s2)
            npts += nw
            if (nburn - 1 - step) % DA_REFIT == 0:  # ends at the burn-in's last step
                ok = _surrogate_fit(ref, s1, s2, npts, mu, W)
                for k in range(nw):
                    ls[k] = _surrogate(x, k, mu, W, ok, prior, r)
                npts = 0
                s1[:] = 0.0
                s2[:, :] = 0.0
        else:
            chain[step - nburn] = x
    return nevals
