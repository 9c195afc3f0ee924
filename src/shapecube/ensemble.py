"""emcee's ensemble sampler with its per-step Python overhead cut, giving emcee's exact chains.

The MCMC of the paper is emcee's ``EnsembleSampler`` with its default ``StretchMove``
(Goodman & Weare 2010, parallel red-blue version of Foreman-Mackey et al. 2013). Here that
sampler is kept — emcee's own ``sample`` loop, its ``State``, backend and random stream — and
only the parts of each step that cost Python time without changing any number are replaced:

* ``VectorStretchMove.propose``: the red-blue half-steps of ``RedBlueMove.propose`` and
  ``StretchMove.get_proposal`` (two halves): the same random draws from the sampler's
  ``RandomState`` in the same order (shuffle of the split, then per half ``rand`` for z,
  ``randint`` for the partners, ``rand`` for the acceptances; all drawn at the start of the
  step, which changes nothing as the log-prob consumes no random numbers), z, the log factors
  and log(u) with the same elementwise numpy expressions (for both halves at once); the proposal arithmetic c - (c - s) z and the per-walker
  accept loop (accept when factor + logp_new - logp_old > log(u)) as small numba loops doing
  the same float64 operations in the same order (no fastmath). The loop's one ``rand()`` per
  walker is drawn as one ``rand(n)``: numpy's legacy ``RandomState`` fills it with the same
  sequence of doubles. Walkers are addressed by index arrays (no boolean masks, no
  intermediate ``State`` per half-step; blobs unsupported; other than two splits: emcee's).
* ``LeanEnsembleSampler.compute_log_prob``: a vectorised log-prob returning an (n,) float
  array is used as is (emcee converts each value with ``_scalar`` in a Python loop and checks
  the parameters for inf/NaN: kept, as one call each);
* the per-step ``random_state`` snapshot (``RandomState.get_state()``, a copy of the 624-word
  Mersenne-Twister state that emcee stores only to resume from a ``State``) is not taken;
* the per-step choice of the move (``RandomState.choice(moves, p=weights)``) with a single
  move consumes one double of the stream, exactly as ``choice`` does, and returns it.

Hence for the same seed, starting walkers and log-prob function the chains, log-probs and
acceptance counts are bit-identical to stock emcee's (tested: ``tests/test_ensemble.py``).
Only the vectorised, blob-free case is supported.

``run_emcee_stamps`` (what ``fit.run_mcmc`` runs for ``sampler="emcee"``) goes one step
further: an emcee run's random numbers do not depend on its chain, so all of them are drawn
up front from the run's Mersenne-Twister stream, decoded exactly as numpy's legacy
``RandomState`` methods decode it (``legacy_step_draws``: ``random_sample`` for the move
choice, ``shuffle`` of the split labels, ``rand`` and ``randint`` per half; NEP 19 freezes
these legacy streams), z, the log factors and log u are computed with emcee's numpy
expressions on the whole run at once, and the steps themselves run in numba
(``gmix.redblue.redblue_run``) with no Python per step: again stock emcee's chains bit for
bit (tested against ``emcee.EnsembleSampler``).
"""

from __future__ import annotations

import emcee
import numpy as np
from numba import njit

from .gmix.redblue import all_finite

__all__ = ["LeanEnsembleSampler", "VectorStretchMove", "legacy_step_draws", "run_emcee",
           "run_emcee_stamps"]


class VectorStretchMove(emcee.moves.StretchMove):
    """emcee's ``StretchMove`` with the red-blue accept loop vectorised (same draws, same
    arithmetic: identical results)."""

    def propose(self, model, state):
        nwalkers, ndim = state.coords.shape
        if nwalkers < 2 * ndim and not self.live_dangerously:
            raise RuntimeError("It is unadvisable to use a red-blue move with fewer walkers than "
                               "twice the number of dimensions.")
        if self.nsplits != 2:
            return super().propose(model, state)
        self.setup(state.coords)
        random = model.random
        a = self.a
        inds = np.arange(nwalkers) % 2
        if self.randomize_split:
            random.shuffle(inds)
        idx0, idx1 = _halves(inds)
        n0, n1 = idx0.size, idx1.size
        # every draw of the step, in the order RedBlueMove / StretchMove make them (the
        # log-prob consumes none): per half rand (z), randint (partners), rand (acceptance)
        r0 = random.rand(n0)
        j0 = random.randint(n1, size=(n0,))
        u0 = random.rand(n0)
        r1 = random.rand(n1)
        j1 = random.randint(n0, size=(n1,))
        u1 = random.rand(n1)
        # StretchMove's z and log factors, elementwise the same numpy operations
        zz = ((a - 1.0) * np.concatenate((r0, r1)) + 1) ** 2.0 / a
        factors = (ndim - 1.0) * np.log(zz)
        accepted = np.zeros(nwalkers, dtype=bool)
        coords, log_prob = state.coords, state.log_prob
        q = np.empty((max(n0, n1), ndim))
        for idx, other, rint, u, z, f in ((idx0, idx1, j0, u0, zz[:n0], factors[:n0]),
                                          (idx1, idx0, j1, u1, zz[n0:], factors[n0:])):
            qs = q[: idx.size]
            _stretch_proposal(coords, idx, other, rint, z, qs)
            new_log_probs, _ = model.compute_log_prob_fn(qs)
            _accept(coords, log_prob, idx, qs, f, new_log_probs, np.log(u), accepted)
        return state, accepted


@njit(cache=True, nogil=True)
def _halves(inds):
    """Walker indices of split 0 and split 1 (ascending, as emcee's boolean masks order them)."""
    n1 = 0
    for i in range(inds.size):
        n1 += inds[i] == 1
    idx0 = np.empty(inds.size - n1, np.int64)
    idx1 = np.empty(n1, np.int64)
    a = 0
    b = 0
    for i in range(inds.size):
        if inds[i] == 1:
            idx1[b] = i
            b += 1
        else:
            idx0[a] = i
            a += 1
    return idx0, idx1


@njit(cache=True, nogil=True)
def _stretch_proposal(coords, idx, other, rint, zz, q):
    """q[i] = c_r - (c_r - s_i) z_i with s_i = coords[idx[i]], c_r = coords[other[rint[i]]]:
    StretchMove's proposal, operation for operation (no fastmath: no reassociation or FMA)."""
    for i in range(idx.size):
        k = idx[i]
        j = other[rint[i]]
        z = zz[i]
        for d in range(coords.shape[1]):
            c = coords[j, d]
            q[i, d] = c - (c - coords[k, d]) * z


@njit(cache=True, nogil=True)
def _accept(coords, log_prob, idx, q, factors, new_log_probs, logu, accepted):
    """RedBlueMove's accept loop: walker idx[i] moves to q[i] when
    factor + new log-prob - old log-prob > log(u) (the same float64 operations in the same
    order)."""
    for i in range(idx.size):
        k = idx[i]
        if factors[i] + new_log_probs[i] - log_prob[k] > logu[i]:
            accepted[k] = True
            log_prob[k] = new_log_probs[i]
            for d in range(coords.shape[1]):
                coords[k, d] = q[i, d]


class _OneMoveRandom:
    """A numpy ``RandomState`` whose ``choice`` of a single move draws the one double that
    ``RandomState.choice(a, p=p)`` draws and returns a[0]; everything else is delegated."""

    def __init__(self, rs: np.random.RandomState):
        self._rs = rs
        self.shuffle = rs.shuffle
        self.rand = rs.rand
        self.randint = rs.randint
        self.random_sample = rs.random_sample

    def choice(self, a, p=None):
        if len(a) == 1:
            self._rs.random_sample()
            return a[0]
        return self._rs.choice(a, p=p)

    def __getattr__(self, name):
        return getattr(self._rs, name)


class LeanEnsembleSampler(emcee.EnsembleSampler):
    """``emcee.EnsembleSampler`` (vectorised log-prob, no blobs, one move) without the per-step
    random-state snapshot and per-walker ``_scalar`` conversion; see the module docstring."""

    def __init__(self, nwalkers, ndim, log_prob_fn, a=2.0):
        super().__init__(nwalkers, ndim, log_prob_fn, vectorize=True, moves=VectorStretchMove(a=a))
        self._random = _OneMoveRandom(self._random)

    @property
    def random_state(self):
        """None: the per-step snapshot is not taken (``rng_state()`` gives the live state)."""
        return None

    @random_state.setter
    def random_state(self, state):
        try:
            self._random.set_state(state)
        except Exception:  # noqa: BLE001 - emcee's own setter is silent on failure too
            pass

    def rng_state(self):
        return self._random.get_state()

    def compute_log_prob(self, coords):
        if not all_finite(np.ascontiguousarray(coords)):
            raise ValueError("A parameter value was infinite or NaN")
        return np.asarray(self.log_prob_fn(coords), dtype=np.float64), None


def run_emcee(log_prob_fn, p0, nburn: int, nsteps: int, a: float, seed, lean: bool = True):
    """emcee run as ``fit.run_mcmc`` does it: the sampler's RandomState seeded with ``seed``
    (a uint32 array), ``nburn`` unstored steps, then ``nsteps`` stored ones. Returns (chain
    (nsteps, nwalkers, ndim), accepted moves per walker in the stored steps). ``lean=False``
    runs stock ``emcee.EnsembleSampler`` (the reference the lean one is tested against)."""
    nwalkers, ndim = p0.shape
    if lean:
        sampler = LeanEnsembleSampler(nwalkers, ndim, log_prob_fn, a=a)
    else:
        sampler = emcee.EnsembleSampler(nwalkers, ndim, log_prob_fn, vectorize=True,
                                        moves=emcee.moves.StretchMove(a=a))
    sampler.random_state = np.random.RandomState(seed).get_state()
    state = p0
    if nburn > 0:
        state = sampler.run_mcmc(p0, nburn, store=False, skip_initial_state_check=True)
    acc0 = sampler.backend.accepted.copy()
    sampler.run_mcmc(state, nsteps, store=True, skip_initial_state_check=True)
    return sampler.get_chain(), sampler.backend.accepted - acc0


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


ENGINES = ("numba", "lean", "stock")


def run_emcee_stamps(ss, p0, nburn: int, nsteps: int, a: float, seed, tol: float,
                     engine: str = "numba"):
    """``run_emcee(ss.log_prob_fn(tol), p0, nburn, nsteps, a, seed)`` with the whole run in
    numba (``gmix.redblue.redblue_run``): the same chains and acceptance counts, bit for bit
    (module docstring). ``ss``: a ``gmix.StampSet``. Raises ValueError where emcee would (a
    non-finite walker or proposal coordinate, a NaN initial log-prob). ``engine``: "numba"
    (this), "lean" (``LeanEnsembleSampler``) or "stock" (``emcee.EnsembleSampler``), the
    references it is tested and benchmarked against."""
    if engine != "numba":
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        return run_emcee(ss.log_prob_fn(tol), p0, nburn, nsteps, a, seed, lean=engine == "lean")
    from .gmix.likelihood import logpost_batch
    from .gmix.redblue import redblue_run

    x = np.array(p0, dtype=np.float64, order="C")
    nwalkers, ndim = x.shape
    if not all_finite(x):
        raise ValueError("A parameter value was infinite or NaN")
    lp = np.empty(nwalkers)
    logpost_batch(x, ss.data, ss.wts, ss.geoms, ss.pk, ss.fk, ss.prior_arr, float(tol), lp)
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
    bad = redblue_run(x, lp, nburn, nsteps, inds, jr, zz, factors, logu, ss.data, ss.wts,
                      ss.geoms, ss.pk, ss.fk, ss.prior_arr, float(tol), chain, nacc)
    if bad >= 0:
        raise ValueError(f"A parameter value was infinite or NaN (step {bad})")
    return chain, nacc
