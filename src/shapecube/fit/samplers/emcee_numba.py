"""The paper's MCMC, emcee's ``EnsembleSampler`` with its default ``StretchMove`` (Goodman &
Weare 2010, parallel red-blue version of Foreman-Mackey et al. 2013), run in numba with stock
emcee's chains bit for bit.

An emcee run's random numbers do not depend on its chain, so all of them are drawn
up front from the run's Mersenne-Twister stream, decoded exactly as numpy's legacy
``RandomState`` methods decode it (``legacy_step_draws``: ``random_sample`` for the move
choice, ``shuffle`` of the split labels, ``rand`` and ``randint`` per half; NEP 19 freezes
these legacy streams), z, the log factors and log u are computed with emcee's numpy
expressions on the whole run at once, and the steps themselves run in numba
(``shapecube.fit.samplers.redblue.redblue_run``) with no Python per step (what
``shapecube.fit.mcmc.run_mcmc`` runs for ``sampler="emcee"``). Tested against stock
``emcee.EnsembleSampler`` (``tests/fit/test_ensemble.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from shapecube.fit.samplers.redblue import all_finite

__all__ = ["legacy_step_draws", "run_emcee_kernels", "run_emcee_stamps"]


@njit(cache=True, nogil=True)
def _mask(v):
    """Smallest all-ones bit mask >= v (numpy's ``gen_mask`` / ``random_interval``)."""
    m = v
    m |= m >> 1
    m |= m >> 2
    m |= m >> 4
    m |= m >> 8
    m |= m >> 16
    return m


@njit(cache=True, nogil=True)
def _bounded(raw, pos, hi):
    """numpy's legacy integer in [0, hi] from the words raw[pos:]: masked rejection (word &
    mask, redrawn while > hi; no word at all when hi = 0). Returns (value, next position), the
    position -1 when ``raw`` ran out."""
    if hi == 0:
        return 0, pos
    m = _mask(np.int64(hi))
    while pos < raw.size:
        v = np.int64(raw[pos]) & m
        pos += 1
        if v <= hi:
            return v, pos
    return 0, -1


@njit(cache=True, nogil=True)
def _doubles(raw, pos, out):
    """numpy's legacy doubles in [0, 1) into ``out``, each from two words (a >> 5, b >> 6) as
    (a 2^26 + b) / 2^53. Returns the next position, -1 when ``raw`` is too short."""
    if pos < 0 or pos + 2 * out.size > raw.size:
        return -1
    for i in range(out.size):
        a = raw[pos] >> 5
        b = raw[pos + 1] >> 6
        pos += 2
        out[i] = (a * 67108864.0 + b) / 9007199254740992.0
    return pos


@njit(cache=True, nogil=True)
def _decode_steps(raw, nsteps, nw, inds, r, jr, u):
    """Decode the raw 32-bit Mersenne-Twister outputs ``raw`` (uint64) into the draws of ``nsteps``
    emcee steps (``legacy_step_draws``) as numpy's legacy ``RandomState`` decodes them
    (``_doubles``, ``_bounded``; ``shuffle`` is Fisher-Yates from the end, item i swapped with
    item ``_bounded(i)``). Returns the number of words used, or -1 if ``raw`` is too short."""
    n0 = (nw + 1) // 2
    n1 = nw // 2
    lab = np.empty(nw, np.int64)
    one = np.empty(1)
    pos = 0
    for step in range(nsteps):
        pos = _doubles(raw, pos, one)  # the sampler's choice of the (single) move
        # RedBlueMove: inds = arange(nw) % 2, shuffled
        for i in range(nw):
            lab[i] = i % 2
        for i in range(nw - 1, 0, -1):
            if pos < 0:
                return -1
            v, pos = _bounded(raw, pos, i)
            t = lab[i]
            lab[i] = lab[v]
            lab[v] = t
        inds[step, :] = lab
        # per half: rand(ns) (z), randint(nc, size=ns) (partners), rand(ns) (acceptance)
        for half in range(2):
            lo = 0 if half == 0 else n0
            hi = n0 if half == 0 else nw
            nc = n1 if half == 0 else n0
            pos = _doubles(raw, pos, r[step, lo:hi])
            for i in range(lo, hi):
                if pos < 0:
                    return -1
                jr[step, i], pos = _bounded(raw, pos, nc - 1)
            pos = _doubles(raw, pos, u[step, lo:hi])
        if pos < 0:
            return -1
    return pos


def legacy_step_draws(random_state: np.random.RandomState, nsteps: int, nwalkers: int,
                      advance: bool = True):
    """The random numbers of ``nsteps`` steps of ``emcee.EnsembleSampler`` (one
    ``StretchMove``, two splits) drawn from ``random_state`` exactly as emcee draws them, which
    (``advance``) moves ``random_state`` past them. Returns (inds, r, jr, u), each (nsteps, nwalkers):
    the shuffled split labels; the uniforms of z, the partner indices and the acceptance
    uniforms (entries [0, n0) for the first half, n0 = ceil(nwalkers / 2), then the second)."""
    st = random_state.get_state(legacy=False)
    inds = np.empty((nsteps, nwalkers), np.int64)
    r = np.empty((nsteps, nwalkers))
    jr = np.empty((nsteps, nwalkers), np.int64)
    u = np.empty((nsteps, nwalkers))
    # a step uses ~6.7 words per walker (doubles: 2 words; bounded integers: ~1.3 each)
    words = nsteps * (8 * nwalkers + 32)
    while True:
        bg = np.random.MT19937()
        bg.state = {"bit_generator": "MT19937", "state": st["state"]}
        raw = bg.random_raw(words)  # uint64 holding the 32-bit outputs
        used = _decode_steps(raw, nsteps, nwalkers, inds, r, jr, u)
        if used >= 0:
            break
        words *= 2
    if not advance:
        return inds, r, jr, u
    bg = np.random.MT19937()
    bg.state = {"bit_generator": "MT19937", "state": st["state"]}
    bg.random_raw(used)
    new = bg.state["state"]
    random_state.set_state(("MT19937", new["key"], new["pos"], st["has_gauss"], st["gauss"]))
    return inds, r, jr, u


def run_emcee_stamps(ss, p0, nburn: int, nsteps: int, a: float, seed, tol: float):
    """Stock emcee's ``EnsembleSampler(nwalkers, 6, ss.log_prob_fn(tol), vectorize=True)`` run for
    ``nburn + nsteps`` steps from ``p0`` with ``RandomState(seed)``, the whole run in numba
    (``shapecube.fit.samplers.redblue.redblue_run``): the same chains and acceptance counts, bit
    for bit (module docstring; the stock and lean references it is tested and benchmarked against
    are ``tests/fit/emcee_reference.py``). ``ss``: a ``StampSet``. Raises ValueError where emcee
    would (a non-finite walker or proposal coordinate, a NaN initial log-prob)."""
    from shapecube.fit.gmix.likelihood import logpost_batch
    from shapecube.fit.samplers.redblue import redblue_run

    return run_emcee_kernels(logpost_batch, redblue_run, ss.data, ss.wts, ss.geoms, ss.pk, ss.fk,
                             ss.prior_arr, p0, nburn, nsteps, a, seed, tol)


def run_emcee_kernels(logpost, runner, data, wts, geoms, pk, fk, prior, p0, nburn: int, nsteps: int,
                      a: float, seed, tol: float):
    """``run_emcee_stamps`` for any log-posterior kernel ``logpost`` (``logpost_batch``'s
    signature) and its step kernel ``runner`` (``redblue.redblue_run`` or ``redblue_run_multi``)
    on the packed stamps (data, wts, geoms, pk, fk, prior); p0 (nwalkers, ndim), any ndim."""
    x = np.array(p0, dtype=np.float64, order="C")
    nwalkers, ndim = x.shape
    if not all_finite(x):
        raise ValueError("A parameter value was infinite or NaN")
    lp = np.empty(nwalkers)
    logpost(x, data, wts, geoms, pk, fk, prior, float(tol), lp)
    if np.any(np.isnan(lp)):
        raise ValueError("The initial log_prob was NaN")
    ntot = nburn + nsteps
    inds, r, jr, u = legacy_step_draws(np.random.RandomState(seed), ntot, nwalkers, advance=False)
    a = float(a)
    zz = ((a - 1.0) * r + 1) ** 2.0 / a  # StretchMove.get_proposal, elementwise
    factors = (ndim - 1.0) * np.log(zz)
    logu = np.log(u)
    chain = np.empty((nsteps, nwalkers, ndim))
    nacc = np.zeros(nwalkers, dtype=np.int64)
    bad = runner(x, lp, nburn, nsteps, inds, jr, zz, factors, logu, data, wts, geoms, pk, fk, prior,
                 float(tol), chain, nacc)
    if bad >= 0:
        raise ValueError(f"A parameter value was infinite or NaN (step {bad})")
    return chain, nacc
