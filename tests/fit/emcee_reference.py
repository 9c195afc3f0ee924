"""Reference runs of emcee for the tests and benchmarks: stock ``emcee.EnsembleSampler`` and
``LeanEnsembleSampler``. shapecube's fits run
``shapecube.fit.samplers.emcee_numba.run_emcee_stamps``; these are what it is checked and timed
against.

``LeanEnsembleSampler`` is emcee's ``EnsembleSampler`` with its default ``StretchMove``. That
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

"""

from __future__ import annotations

import emcee
import numpy as np
from numba import njit

from shapecube.fit.samplers.redblue import all_finite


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
    """emcee run as ``shapecube.fit.mcmc.run_mcmc`` does it: the sampler's RandomState seeded with ``seed``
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


def run_emcee_stamps_reference(ss, p0, nburn: int, nsteps: int, a: float, seed, tol: float, lean: bool = True):
    """What ``run_emcee_stamps`` computes, run by emcee's own loop: ``LeanEnsembleSampler``
    (lean) or stock ``emcee.EnsembleSampler`` on ``ss.log_prob_fn(tol)``."""
    return run_emcee(ss.log_prob_fn(tol), p0, nburn, nsteps, a, seed, lean=lean)
