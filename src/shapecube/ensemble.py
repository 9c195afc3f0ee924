"""emcee's ensemble sampler with its per-step Python overhead cut, giving emcee's exact chains.

The MCMC of the paper is emcee's ``EnsembleSampler`` with its default ``StretchMove``
(Goodman & Weare 2010, parallel red-blue version of Foreman-Mackey et al. 2013). Here that
sampler is kept — emcee's own ``sample`` loop, its ``State``, backend and random stream — and
only the parts of each step that cost Python time without changing any number are replaced:

* ``VectorStretchMove.propose``: the red-blue half-steps of ``RedBlueMove.propose`` with the
  per-walker accept loop vectorised. The loop draws one ``rand()`` per walker of the half, in
  walker order, and accepts when ``factor + logp_new - logp_old > log(u)``; here the same
  uniforms are drawn as one ``rand(n)`` (numpy's legacy ``RandomState`` fills it with the same
  sequence of doubles) and compared with the same float64 operations in the same order.
* ``LeanEnsembleSampler.compute_log_prob``: a vectorised log-prob returning an (n,) float
  array is used as is (emcee converts each value with ``_scalar`` in a Python loop and checks
  the parameters for inf/NaN: kept, as one call each);
* the per-step ``random_state`` snapshot (``RandomState.get_state()``, a copy of the 624-word
  Mersenne-Twister state that emcee stores only to resume from a ``State``) is not taken;
* the per-step choice of the move (``RandomState.choice(moves, p=weights)``) with a single
  move consumes one double of the stream, exactly as ``choice`` does, and returns it.

Hence for the same seed, starting walkers and log-prob function the chains, log-probs and
acceptance counts are bit-identical to stock emcee's (tested: ``tests/test_ensemble.py``).
Only the vectorised, blob-free case used by ``fit.run_mcmc`` is supported.
"""

from __future__ import annotations

import emcee
import numpy as np

__all__ = ["LeanEnsembleSampler", "VectorStretchMove", "run_emcee"]


class VectorStretchMove(emcee.moves.StretchMove):
    """emcee's ``StretchMove`` with the red-blue accept loop vectorised (same draws, same
    arithmetic: identical results)."""

    def propose(self, model, state):
        nwalkers, ndim = state.coords.shape
        if nwalkers < 2 * ndim and not self.live_dangerously:
            raise RuntimeError("It is unadvisable to use a red-blue move with fewer walkers than "
                               "twice the number of dimensions.")
        self.setup(state.coords)
        accepted = np.zeros(nwalkers, dtype=bool)
        inds = np.arange(nwalkers) % self.nsplits
        if self.randomize_split:
            model.random.shuffle(inds)
        for split in range(self.nsplits):
            in_split = inds == split
            sets = [state.coords[inds == j] for j in range(self.nsplits)]
            q, factors = self.get_proposal(sets[split], sets[:split] + sets[split + 1:], model.random)
            new_log_probs, new_blobs = model.compute_log_prob_fn(q)
            u = model.random.rand(q.shape[0])
            accepted[in_split] = factors + new_log_probs - state.log_prob[in_split] > np.log(u)
            new_state = emcee.State(q, log_prob=new_log_probs, blobs=new_blobs)
            state = self.update(state, new_state, accepted, in_split)
        return state, accepted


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
        if not np.isfinite(coords).all():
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
