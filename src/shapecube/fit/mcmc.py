"""The MCMC stage of a fit: walkers around the LM point, emcee (stock emcee's chains bit for bit,
run in numba by ``shapecube.fit.samplers.emcee_numba.run_emcee_stamps``), the numba stretch sampler, or its
delayed-acceptance form (docs/decisions.md#mcmc); the same for a group of K objects (``GroupSet``,
docs/decisions.md#multi-object)."""

from __future__ import annotations

import numpy as np

from shapecube.fit.config import MCMC_LOGL_TOL, FitConfig
from shapecube.fit.gmix.stamps import GroupSet, StampSet

__all__ = ["run_mcmc"]


def _ball_sigma(ss: StampSet | GroupSet, centre):
    """The small ball's sigmas about ``centre``: 6 per object (a group's centre holds 6 K)."""
    h = min(ss.pixel_scales)
    return np.concatenate([[0.1 * h, 0.1 * h, 0.01, 0.01, 0.01 * max(c[4], 0.01 * h * h),
                            0.01 * max(c[5], 1e-12)] for c in np.reshape(centre, (-1, 6))])


def _initial_walkers(ss: StampSet | GroupSet, centre, cov, nwalkers, rng):
    """Walkers ~ Normal(centre, cov) (or a small ball if cov is None), redrawn outside the prior."""
    ndim = np.size(centre)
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


def run_mcmc(ss: StampSet | GroupSet, centre, cov, rng: np.random.Generator, config: FitConfig):
    """MCMC of one StampSet: emcee (``samplers.emcee_numba.run_emcee_stamps``: stock emcee's chains, bit for
    bit, with no Python per step), the numba stretch sampler (``samplers.stretch.stretch_run``) or
    its delayed-acceptance form (``stretch_da_run``). Returns (chain (nsteps,
    nwalkers, 6), acceptance per walker during the sampling phase).

    A ``GroupSet`` (K objects, docs/decisions.md#multi-object): the same samplers on its 6 K
    parameters (``stretch_run_multi``, ``emcee_numba.run_emcee_kernels`` with
    ``redblue_run_multi``; chain (nsteps, nwalkers, 6 K)); "stretch-da" runs as plain "stretch"
    there (its surrogate reads one object's prior; delayed acceptance only saves time, the
    posterior is the same)."""
    group = isinstance(ss, GroupSet)
    ndim = ss.ndim if group else 6
    p0 = _initial_walkers(ss, centre, cov, config.nwalkers, rng)
    if config.sampler in ("stretch", "stretch-da"):
        from shapecube.fit.samplers.stretch import stretch_da_run, stretch_run, stretch_run_multi

        ntot = config.nburn + config.nsteps
        uz, uj, ua = (rng.random((ntot, config.nwalkers)) for _ in range(3))
        chain = np.empty((config.nsteps, config.nwalkers, ndim))
        nacc = np.zeros(config.nwalkers, dtype=np.int64)
        args = (ss.data, ss.wts, ss.geoms, ss.pk, ss.fk, ss.prior_arr, MCMC_LOGL_TOL, chain, nacc)
        if group:
            stretch_run_multi(p0, config.nburn, config.nsteps, config.stretch_a, uz, uj, ua, *args)
        elif config.sampler == "stretch":
            stretch_run(p0, config.nburn, config.nsteps, config.stretch_a, uz, uj, ua, *args)
        else:
            ub = rng.random((ntot, config.nwalkers))
            stretch_da_run(p0, config.nburn, config.nsteps, config.stretch_a, uz, uj, ua, ub, *args)
        return chain, nacc / config.nsteps
    from shapecube.fit.samplers.emcee_numba import run_emcee_kernels, run_emcee_stamps

    seed = rng.integers(0, 2**32, size=8, dtype=np.uint64).astype(np.uint32)
    if group:
        from shapecube.fit.gmix.multi import logpost_multi
        from shapecube.fit.samplers.redblue import redblue_run_multi

        chain, nacc = run_emcee_kernels(logpost_multi, redblue_run_multi, ss.data, ss.wts, ss.geoms,
                                        ss.pk, ss.fk, ss.prior_arr, p0, config.nburn, config.nsteps,
                                        config.stretch_a, seed, MCMC_LOGL_TOL)
    else:
        chain, nacc = run_emcee_stamps(ss, p0, config.nburn, config.nsteps, config.stretch_a, seed,
                                       MCMC_LOGL_TOL)
    acc = nacc / config.nsteps
    return chain, acc


