"""The numba stretch samplers (``gmix.stretch``) sample the right distribution: both compiled,
from their own source, against a cheap target with known moments in place of the stamps'
log-posterior (a "banana": a non-Gaussian target on which a Gaussian-like surrogate is wrong,
so delayed acceptance is correct only if its second stage is)."""

from __future__ import annotations

import functools
import types

import numpy as np
import pytest
from numba import njit

from shapecube.fit.gmix.mixture import _JIT
from shapecube.fit.gmix.prior import Prior, log_prior_nb
from shapecube.fit.samplers import stretch

S1, S2, B, M2 = 0.15, 0.05, 3.0, 0.05  # e1 ~ N(0, S1^2); e2 = M2 + B (e1^2 - S1^2) + N(0, S2^2)
TRUTH = {"mean_e1": 0.0, "mean_e2": M2, "var_e1": S1**2, "var_e2": S2**2 + 2 * B**2 * S1**4,
         "cov_e1sq_e2": 2 * B * S1**4, "mean_T": 0.5, "var_F": 25.0}


@njit
def _banana_batch(pars, data, wts, geoms, pk, fk, prior, tol, out):
    """Drop-in for ``logpost_batch``: -inf outside the prior's support, else the banana in
    (e1, e2) times Gaussians in c1, c2 (sd 0.02), T (0.5 +- 0.05) and F (100 +- 5)."""
    for i in range(pars.shape[0]):
        c1, c2, e1, e2, T, F = pars[i]
        if log_prior_nb(c1, c2, e1, e2, T, F, prior) == -np.inf:
            out[i] = -np.inf
            continue
        u = (e2 - M2 - B * (e1 * e1 - S1 * S1)) / S2
        out[i] = -0.5 * ((c1 / 0.02) ** 2 + (c2 / 0.02) ** 2 + (e1 / S1) ** 2 + u * u
                         + ((T - 0.5) / 0.05) ** 2 + ((F - 100.0) / 5.0) ** 2)


@functools.cache
def _on_banana(name):
    """The kernel ``stretch.<name>`` compiled from its own source with the banana in place of
    logpost_batch (once per kernel)."""
    py = getattr(stretch, name).py_func
    g = dict(py.__globals__, logpost_batch=_banana_batch)
    fn = types.FunctionType(py.__code__, g, py.__name__, py.__defaults__, py.__closure__)
    return njit(**{**_JIT, "cache": False})(fn)


def _stats(chain):
    f = chain.reshape(-1, 6)
    e1, e2 = f[:, 2], f[:, 3]
    return {"mean_e1": e1.mean(), "mean_e2": e2.mean(), "var_e1": e1.var(), "var_e2": e2.var(),
            "cov_e1sq_e2": np.cov(e1 * e1, e2)[0, 1], "mean_T": f[:, 4].mean(), "var_F": f[:, 5].var()}


def _run(name, seed, nw=50, nburn=1000, nsteps=6000, outside=0):
    """One run of ``stretch.<name>`` on the banana from walkers about its centre (the first
    ``outside`` of them at |e| > 1, outside the prior's support): (chain, accepted moves per
    walker, log-density evaluations)."""
    rng = np.random.default_rng(seed)
    p0 = np.column_stack([rng.normal(0, 0.02, nw), rng.normal(0, 0.02, nw), rng.normal(0, 0.05, nw),
                          rng.normal(M2, 0.05, nw), rng.normal(0.5, 0.05, nw), rng.normal(100, 5, nw)])
    if outside:
        p0[:outside, 2:4] = rng.uniform(0.75, 0.9, (outside, 2))
    u = [rng.random((nburn + nsteps, nw)) for _ in range(4)]
    chain = np.empty((nsteps, nw, 6))
    nacc = np.zeros(nw, np.int64)
    tail = (np.zeros(1), np.zeros(1), np.zeros((1, 11)), np.ones(1), np.ones(1),
            Prior(sigma_c=3.2).packed(), 0.0, chain, nacc)
    kern = _on_banana(name)
    if name == "stretch_run":
        kern(p0, nburn, nsteps, 2.0, u[0], u[1], u[2], *tail)
        return chain, nacc, nw * (nburn + nsteps + 1)
    return chain, nacc, kern(p0, nburn, nsteps, 2.0, u[0], u[1], u[2], u[3], *tail)


@pytest.mark.parametrize("name", ["stretch_run", "stretch_da_run"])
def test_sampler_moments_on_a_banana(name):
    """Mean of 4 independent runs of 50 walkers x (1,000 + 6,000) steps against the target's
    moments. Tolerances ~4.5 standard errors of that mean (measured from the scatter of 8
    runs: 0.0026 / 0.0015 / 0.0004 / 0.0004 / 0.00014 / 0.0005 / 0.2 for the seven statistics, the
    larger of the two samplers). Broken copies of the delayed-acceptance kernel fail it (checked
    by hand): without the second stage (it then samples the surrogate: 6-13x the variances of
    e1 and e2, cov(e1^2, e2) between -0.0008 and +0.0015 instead of 3.0e-3), without or with a
    doubled z^(d-1), with the walker's surrogate value not updated on a move, with stage 1's
    uniform reused in stage 2."""
    runs = [_run(name, seed) for seed in (1, 2, 3, 4)]
    got = {k: np.mean([_stats(c)[k] for c, _, _ in runs]) for k in TRUTH}
    tol = {"mean_e1": 0.012, "mean_e2": 0.0065, "var_e1": 0.0018, "var_e2": 0.0019,
           "cov_e1sq_e2": 0.0006, "mean_T": 0.0025, "var_F": 1.0}
    for k in TRUTH:
        assert abs(got[k] - TRUTH[k]) < tol[k], (k, got[k], TRUTH[k])
    acc = np.mean([a.mean() / 6000 for _, a, _ in runs])
    frac = np.mean([f / (50 * 7000) for _, _, f in runs])
    assert 0.2 < acc < 0.7
    if name == "stretch_da_run":  # the screen removes evaluations, but no fewer than the accepted moves
        assert acc <= frac < 0.9


@njit
def _sur(X, i, mu, W, ok, prior):
    return stretch._surrogate(X, i, mu, W, ok, prior, np.empty(6))


def test_surrogate_fit_and_its_flat_fallback():
    """The surrogate's mean and whitening matrix W (the inverse Cholesky factor) are those of the
    accumulated points (numpy's mean and covariance, times DA_INFLATE); a degenerate set (one parameter constant) is
    reported unusable, and the surrogate is then flat on the prior's support and -inf outside."""
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.normal(0, 0.02, 200), rng.normal(0, 0.02, 200), rng.normal(0.1, 0.1, 200),
                           rng.normal(0, 0.1, 200), rng.normal(0.5, 0.05, 200), rng.normal(100, 5, 200)])
    ref = pts[7].copy()
    s1, s2 = np.zeros(6), np.zeros((6, 6))
    stretch._accumulate(pts[:120], ref, s1, s2)
    stretch._accumulate(pts[120:], ref, s1, s2)
    mu, W = np.empty(6), np.zeros((6, 6))
    assert stretch._surrogate_fit(ref, s1, s2, 200, mu, W)
    np.testing.assert_allclose(mu, pts.mean(axis=0), rtol=1e-12, atol=1e-14)
    cov = stretch.DA_INFLATE * np.cov(pts.T, bias=True)
    assert np.array_equal(W, np.tril(W))
    np.testing.assert_allclose(np.linalg.inv(W.T @ W), cov, rtol=1e-9)
    prior = Prior(sigma_c=3.2).packed()
    x = pts[3]
    q = (x - mu) @ np.linalg.solve(cov, x - mu)
    want = -0.5 * (stretch.DA_NU + 6) * np.log1p(q / stretch.DA_NU)
    assert _sur(pts, 3, mu, W, True, prior) == pytest.approx(want, rel=1e-12)
    flat = pts.copy()
    flat[:, 4] = 0.5  # T constant: covariance singular
    s1[:], s2[:] = 0.0, 0.0
    stretch._accumulate(flat, ref, s1, s2)
    assert not stretch._surrogate_fit(ref, s1, s2, 200, mu, W)
    assert _sur(flat, 0, mu, W, False, prior) == 0.0
    outside = flat[0].copy()
    outside[2:4] = 0.8  # |e| > 1
    assert _sur(outside[None], 0, mu, W, False, prior) == -np.inf


def test_da_walkers_starting_outside_the_support():
    """Delayed acceptance with five walkers that start at |e| > 1, outside the prior's support
    (log p = log s = -inf there, so any proposal inside the support must be taken, as the plain
    sampler does): the chains are in the support and the banana's (e1, e2) moments come out
    (2 runs of 50 x (500 + 4,000) steps; tolerances ~1.5x those of the test above). (The flat
    surrogate of a degenerate ensemble is tested above on its own: a sampler run cannot reach
    it validly, since walkers on a hyperplane never leave it and the stretch move's z^(d-1)
    assumes they span all d dimensions.)"""
    got = []
    for seed in (5, 6):
        chain, nacc, nevals = _run("stretch_da_run", seed, nburn=500, nsteps=4000, outside=5)
        assert np.all(np.hypot(chain[..., 2], chain[..., 3]) < 1)
        assert nacc.sum() <= nevals <= 50 * (500 + 4000 + 1)
        got.append(_stats(chain))
    for k, tol in (("mean_e1", 0.018), ("mean_e2", 0.01), ("var_e1", 0.0027), ("var_e2", 0.0029),
                   ("cov_e1sq_e2", 0.0009)):
        v = np.mean([g[k] for g in got])
        assert abs(v - TRUTH[k]) < tol, (k, v, TRUTH[k])
