"""The lean emcee sampler gives stock emcee's exact chains (bit-identical) for a given seed."""

import numpy as np
import pytest

from shapecube.ensemble import run_emcee
from shapecube.fit import MCMC_LOGL_TOL, FitConfig, make_stampset
from shapecube.gmix import model_image
from shapecube.survey import EUCLID, LSST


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


@pytest.mark.parametrize("names", [("lsst",), ("lsst", "euclid")])
def test_lean_emcee_bit_identical_real_stamp(names):
    """The MCMC log-prob of fit.run_mcmc on a noisy stamp (single and joint)."""
    surveys = {"lsst": LSST, "euclid": EUCLID}
    rng = np.random.default_rng(3)
    truth = np.array([0.01, -0.02, 0.25, -0.15, 0.35, 2.0])
    ims, wts = {}, {}
    for n in names:
        s = surveys[n]
        m = model_image(truth, (s.stamp_size,) * 2, s.pixel_scale, s.psf_sigma)
        ims[n] = m + rng.normal(0.0, 0.1 * m.max(), m.shape)
        wts[n] = np.full(m.shape, (0.1 * m.max()) ** -2)
    ss = make_stampset(ims, wts, surveys, FitConfig())
    p0 = truth + rng.standard_normal((16, 6)) * [0.01, 0.01, 0.02, 0.02, 0.02, 0.05]
    seed = np.arange(8, dtype=np.uint32) + 11
    chain, nacc = _same(ss.log_prob_fn(MCMC_LOGL_TOL), p0, 10, 8, 2.0, seed)
    assert nacc.sum() > 0
