"""The lean and the numba emcee samplers give stock emcee's exact chains (bit-identical) for a
given seed."""

import numpy as np
import pytest
from emcee_reference import run_emcee  # tests/fit/, beside this file

from shapecube.fit.config import MCMC_LOGL_TOL, FitConfig, make_stampset
from shapecube.fit.gmix.stamps import model_image
from shapecube.sim.survey import EUCLID, LSST


def _toy_log_prob(x):
    """A correlated Gaussian with a hard wall (-inf region: rejected proposals)."""
    y = x.copy()
    y[:, 1] -= 0.8 * x[:, 0]
    lp = -0.5 * np.sum(y * y, axis=1)
    return np.where(x[:, 2] > 1.0, -np.inf, lp)


def _same(lp, p0, nburn, nsteps, a, seed):
    ref = run_emcee(lp, p0, nburn, nsteps, a, seed, lean=False)
    new = run_emcee(lp, p0, nburn, nsteps, a, seed, lean=True)
    assert np.array_equal(ref[0], new[0])
    assert np.array_equal(ref[1], new[1])
    return new


@pytest.mark.parametrize("nwalkers,a", [(12, 2.0), (20, 1.7)])
def test_lean_emcee_bit_identical_toy(nwalkers, a):
    rng = np.random.default_rng(nwalkers)
    p0 = 0.3 * rng.standard_normal((nwalkers, 6))
    seed = rng.integers(0, 2**32, size=8, dtype=np.uint64).astype(np.uint32)
    chain, nacc = _same(_toy_log_prob, p0, 15, 10, a, seed)
    assert chain.shape == (10, nwalkers, 6)
    assert 0 < nacc.sum() < 10 * nwalkers  # some accepted, some rejected
    assert np.all(chain[..., 2] <= 1.0)


def _real_stampset(names, noise=0.1):
    surveys = {"lsst": LSST, "euclid": EUCLID}
    rng = np.random.default_rng(3)
    truth = np.array([0.01, -0.02, 0.25, -0.15, 0.35, 2.0])
    ims, wts = {}, {}
    for n in names:
        s = surveys[n]
        m = model_image(truth, (s.stamp_size,) * 2, s.pixel_scale, s.psf_sigma)
        ims[n] = m + rng.normal(0.0, noise * m.max(), m.shape)
        wts[n] = np.full(m.shape, (noise * m.max()) ** -2)
    return make_stampset(ims, wts, surveys, FitConfig()), truth, rng


@pytest.mark.parametrize("names", [("lsst",), ("lsst", "euclid")])
def test_lean_emcee_bit_identical_real_stamp(names):
    """The MCMC log-prob of fit.run_mcmc on a noisy stamp (single and joint)."""
    ss, truth, rng = _real_stampset(names)
    p0 = truth + rng.standard_normal((16, 6)) * [0.01, 0.01, 0.02, 0.02, 0.02, 0.05]
    seed = np.arange(8, dtype=np.uint32) + 11
    chain, nacc = _same(ss.log_prob_fn(MCMC_LOGL_TOL), p0, 10, 8, 2.0, seed)
    assert nacc.sum() > 0


def test_legacy_step_draws_are_randomstates_own_draws():
    """The decoded stream equals the RandomState calls emcee's StretchMove makes, in order, and
    leaves the RandomState where those calls would (including a rejection-heavy partner range)."""
    from shapecube.fit.samplers.emcee_numba import legacy_step_draws

    for nw in (50, 12, 34):  # 17 partners: mask 31, many rejections
        seed = np.arange(8, dtype=np.uint32) + nw
        rs, ref = np.random.RandomState(seed), np.random.RandomState(seed)
        inds, r, jr, u = legacy_step_draws(rs, 40, nw)
        h = nw // 2
        for step in range(40):
            ref.random_sample()  # the sampler's choice of the move
            lab = np.arange(nw) % 2
            ref.shuffle(lab)
            assert np.array_equal(lab, inds[step])
            for sl in (slice(0, h), slice(h, nw)):
                assert np.array_equal(ref.rand(h), r[step, sl])
                assert np.array_equal(ref.randint(h, size=(h,)), jr[step, sl])
                assert np.array_equal(ref.rand(h), u[step, sl])
        assert np.array_equal(rs.rand(5), ref.rand(5))


def test_legacy_step_draws_grows_a_short_buffer():
    from shapecube.fit.samplers.emcee_numba import _decode_steps

    raw = np.random.default_rng(0).integers(0, 2**32, size=100, dtype=np.uint64)
    out = [np.empty((3, 12), np.int64), np.empty((3, 12)), np.empty((3, 12), np.int64), np.empty((3, 12))]
    assert _decode_steps(raw, 3, 12, *out) == -1  # 3 steps need > 100 words: caller redraws


@pytest.mark.parametrize("names,nw", [(("lsst",), 50), (("lsst", "euclid"), 16), (("euclid",), 12)])
def test_numba_emcee_bit_identical_to_stock_emcee(names, nw):
    """run_emcee_stamps (all steps in numba) gives stock emcee.EnsembleSampler's chains and
    acceptance counts on the MCMC log-prob of fit.run_mcmc, burn-in and sampling."""
    from shapecube.fit.samplers.emcee_numba import run_emcee_stamps

    ss, truth, rng = _real_stampset(names)
    p0 = truth + rng.standard_normal((nw, 6)) * [0.01, 0.01, 0.02, 0.02, 0.02, 0.05]
    seed = np.arange(8, dtype=np.uint32) + 5
    ref = run_emcee(ss.log_prob_fn(MCMC_LOGL_TOL), p0, 30, 20, 2.0, seed, lean=False)
    new = run_emcee_stamps(ss, p0, 30, 20, 2.0, seed, MCMC_LOGL_TOL)
    assert np.array_equal(ref[0], new[0])
    assert np.array_equal(ref[1], new[1])
    assert 0 < new[1].sum() < 20 * nw
    # a wide start (many -inf proposals outside the prior) and another a
    p1 = truth + rng.standard_normal((nw, 6)) * [0.5, 0.5, 0.4, 0.4, 0.1, 0.5]
    p1[:, 4] = np.abs(p1[:, 4])
    p1[:, 2:4] *= 0.9 / np.maximum(0.9, np.hypot(p1[:, 2], p1[:, 3]))[:, None]
    ref = run_emcee(ss.log_prob_fn(MCMC_LOGL_TOL), p1, 5, 10, 1.7, seed, lean=False)
    new = run_emcee_stamps(ss, p1, 5, 10, 1.7, seed, MCMC_LOGL_TOL)
    assert np.array_equal(ref[0], new[0]) and np.array_equal(ref[1], new[1])


def test_numba_emcee_raises_where_emcee_raises():
    from shapecube.fit.samplers.emcee_numba import run_emcee_stamps

    ss, truth, rng = _real_stampset(("lsst",))
    p0 = truth + rng.standard_normal((12, 6)) * 0.01
    p0[3, 0] = np.nan
    with pytest.raises(ValueError, match="infinite or NaN"):
        run_emcee_stamps(ss, p0, 2, 2, 2.0, np.arange(8, dtype=np.uint32), MCMC_LOGL_TOL)
