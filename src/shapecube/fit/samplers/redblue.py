"""The numba kernel of the paper's emcee: ``redblue_run``, emcee's ``EnsembleSampler`` with its
default ``StretchMove`` (two red-blue splits), step for step and bit for bit, on
``shapecube.fit.gmix.likelihood.logpost_batch`` (``FitConfig(sampler="emcee")``, called by
``shapecube.fit.samplers.emcee_numba.run_emcee_stamps``; stock emcee is the sampler it
reproduces). ``redblue_run_multi``: the same steps on a group's log-posterior of 6 K
parameters (``gmix.multi``; docs/decisions.md#multi-object).

emcee's per-step Python (its ``sample`` loop, the ``RandomState`` calls, ``State`` objects,
the backend) costs ~0.05 s per run even when trimmed (``LeanEnsembleSampler``, tests/fit/emcee_reference.py). The
random numbers of an emcee run do not depend on the chain (the log-prob draws none), so
``emcee_numba`` draws all of them up front from the run's ``RandomState`` stream, exactly as emcee's
calls would (``emcee_numba.legacy_step_draws``), and this kernel runs the steps: per step, the
walkers are split by the shuffled labels ``inds[step]`` (0: first half, 1: second, each in
ascending walker order, as emcee's boolean masks order them); each half in turn is moved
against the other half's current positions, walker ``idx[i]`` proposing
q_i = c - (c - s_i) z_i with c the partner ``other[jr[step, off + i]]`` (``StretchMove``'s
expression, operation for operation) and accepted when
factor_i + log p(q_i) - log p(s_i) > log u_i (``RedBlueMove.propose``'s test). z, the factors
(ndim - 1) log z and log u are computed by the caller with emcee's own numpy expressions.

Compiled without fastmath: no reassociation and no fused multiply-adds in the proposal or the
accept test, so every float64 operation is the one emcee's numpy code performs (the
log-posterior itself is ``logpost_batch``, the function emcee is handed in the lean path).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from shapecube.fit.gmix.likelihood import logpost_batch
from shapecube.fit.gmix.multi import logpost_multi

__all__ = ["all_finite", "redblue_run", "redblue_run_multi"]


@njit(cache=True, nogil=True)
def all_finite(q):
    """True when every entry of the 2-D array ``q`` is finite (emcee's check of its walkers)."""
    for i in range(q.shape[0]):
        for d in range(q.shape[1]):
            if not math.isfinite(q[i, d]):
                return False
    return True


@njit(cache=True, nogil=True)
def redblue_run(x, lp, nburn, nsteps, inds, jr, zz, factors, logu, data, wts, geoms, pk, fk,
                prior, tol, chain, nacc):
    """``_redblue`` on one galaxy's log-posterior (``likelihood.logpost_batch``)."""
    return _redblue(logpost_batch, x, lp, nburn, nsteps, inds, jr, zz, factors, logu, data, wts,
                    geoms, pk, fk, prior, tol, chain, nacc)


@njit(cache=True, nogil=True)
def redblue_run_multi(x, lp, nburn, nsteps, inds, jr, zz, factors, logu, data, wts, geoms, pk, fk,
                      prior, tol, chain, nacc):
    """``_redblue`` on a group's log-posterior (``gmix.multi.logpost_multi``: x is (nw, 6 K),
    prior the packed group prior)."""
    return _redblue(logpost_multi, x, lp, nburn, nsteps, inds, jr, zz, factors, logu, data, wts,
                    geoms, pk, fk, prior, tol, chain, nacc)


@njit(nogil=True, inline="always")
def _redblue(logpost, x, lp, nburn, nsteps, inds, jr, zz, factors, logu, data, wts, geoms, pk, fk,
             prior, tol, chain, nacc):
    """Run ``nburn`` unstored then ``nsteps`` stored steps from walkers ``x`` (nw, ndim; moved
    in place) with log-posteriors ``lp`` (nw,; updated in place). ``inds``, ``jr``, ``zz``,
    ``factors``, ``logu``: (nburn + nsteps, nw) per-step draws (module docstring; entries
    [0, n0) belong to the first half, [n0, nw) to the second). chain: (nsteps, nw, ndim)
    output; nacc: (nw,) accepted moves in the stored steps. Returns -1 on success, or the step
    at which a proposal had a non-finite coordinate (emcee raises there; nothing after it is
    run). ``logpost``: the jitted log-posterior, called as logpost(q, data, wts, geoms, pk, fk,
    prior, tol, out) (inlined into the kernels that call this, which so stay cacheable)."""
    nw, nd = x.shape
    idx0 = np.empty(nw, np.int64)
    idx1 = np.empty(nw, np.int64)
    qs = (np.empty(((nw + 1) // 2, nd)), np.empty((nw // 2, nd)))  # the halves' sizes are fixed
    news = (np.empty((nw + 1) // 2), np.empty(nw // 2))
    nacc[:] = 0
    for step in range(nburn + nsteps):
        n0 = 0
        n1 = 0
        for i in range(nw):
            if inds[step, i] == 1:
                idx1[n1] = i
                n1 += 1
            else:
                idx0[n0] = i
                n0 += 1
        for half in range(2):
            if half == 0:
                idx = idx0[:n0]
                other = idx1[:n1]
                off = 0
            else:
                idx = idx1[:n1]
                other = idx0[:n0]
                off = n0
            n = idx.size
            q = qs[half]
            new = news[half]
            for i in range(n):
                k = idx[i]
                j = other[jr[step, off + i]]
                z = zz[step, off + i]
                for d in range(nd):
                    c = x[j, d]
                    q[i, d] = c - (c - x[k, d]) * z
            if not all_finite(q):
                return step
            logpost(q, data, wts, geoms, pk, fk, prior, tol, new)
            for i in range(n):
                k = idx[i]
                if factors[step, off + i] + new[i] - lp[k] > logu[step, off + i]:
                    lp[k] = new[i]
                    for d in range(nd):
                        x[k, d] = q[i, d]
                    if step >= nburn:
                        nacc[k] += 1
        if step >= nburn:
            chain[step - nburn] = x
    return -1
