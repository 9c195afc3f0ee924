"""The MCMC stage of a fit: walkers around the LM point, emcee (stock emcee's chains bit for bit,
run in numba by ``shapecube.fit.samplers.emcee_numba.run_emcee_stamps``), the numba stretch sampler, or its
delayed-acceptance form (docs/decisions.md#mcmc)."""

from __future__ import annotations

import numpy as np

from shapecube.fit.config import MCMC_LOGL_TOL, FitConfig
from shapecube.fit.gmix.stamps import StampSet

__all__ = ["run_mcmc"]


def _ball_sigma(ss: StampSet, centre):
    h = min(ss.pixel_scales)
    return np.array([0.1 * h, 0.1 * h, 0.01, 0.01, 0.01 * max(centre[4], 0.01 * h * h),
                     0.01 * max(centre[5], 1e-12)])


def _initial_walkers(ss: StampSet, centre, cov, nwalkers, rng):
    """Walkers ~ Normal(centre, cov) (or a small ball if cov is None), redrawn outside the prior."""
    ndim = 6
    L = None
    if cov is not None:
        try:
            L = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            L = None
    if L is None:
        L = np.diag(_ball_sigma(ss, centre))
    p0 = centre + rng.standard_normal((nwalkers, ndim)) @ L.T
    bad = ~np.isfinite(ss.log_prior(p0))
    for _ in range(100):
        if not bad.any():
            break
        p0[bad] = centre + rng.standard_normal((int(bad.sum()), ndim)) @ L.T
        bad = ~np.isfinite(ss.log_prior(p0))
    if bad.any():  # fall back to a small ball
        Lb = np.diag(_ball_sigma(ss, centre))
        for _ in range(1000):
            p0[bad] = centre + rng.standard_normal((int(bad.sum()), ndim)) @ Lb.T
            bad = ~np.isfinite(ss.log_prior(p0))
            if not bad.any():
                break
    return p0


def run_mcmc(ss: StampSet, centre, cov, rng: np.random.Generator, config: FitConfig):
    """MCMC of one StampSet: emcee (``samplers.emcee_numba.run_emcee_stamps``: stock emcee's chains, bit for
    bit, with no Python per step), the numba stretch sampler (``samplers.stretch.stretch_run``) or
    its delayed-acceptance form (``stretch_da_run``). Returns (chain (nsteps,
    nwalkers, 6), acceptance per walker during the sampling phase)."""
    p0 = _initial_walkers(ss, centre, cov, config.nwalkers, rng)
    if config.sampler in ("stretch", "stretch-da"):
        from shapecube.fit.samplers.stretch import stretch_da_run, stretch_run

        ntot = config.nburn + config.nsteps
        uz, uj, ua = (rng.random((ntot, config.nwalkers)) for _ in range(3))
        chain = np.empty((config.nsteps, config.nwalkers, 6))
        nacc = np.zeros(config.nwalkers, dtype=np.int64)
        args = (ss.data, ss.wts, ss.geoms, ss.pk, ss.fk, ss.prior_arr, MCMC_LOGL_TOL, chain, nacc)
        if config.sampler == "stretch":
            stretch_run(p0, config.nburn, config.nsteps, config.stretch_a, uz, uj, ua, *args)
        else:
            ub = rng.random((ntot, config.nwalkers))
            stretch_da_run(p0, config.nburn, config.nsteps, config.stretch_a, uz, uj, ua, ub, *args)
        return chain, nacc / config.nsteps
    from shapecube.fit.samplers.emcee_numba import run_emcee_stamps

    seed = rng.integers(0, 2**32, size=8, dtype=np.uint64).astype(np.uint32)
    chain, nacc = run_emcee_stamps(ss, p0, config.nburn, config.nsteps, config.stretch_a, seed,
                                   MCMC_LOGL_TOL)
    acc = nacc / config.nsteps
    return chain, acc


