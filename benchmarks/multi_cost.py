"""Cost of a group fit (docs/decisions.md#multi-object) against K = 1, 2, 3: LM and MCMC timed
apart, for LSST alone, Euclid alone and the joint-pixel fit, on GalSim blends of exponentials
~1" apart at high S/N, with the default FitConfig (its sampler, nwalkers raised to
multi.group_nwalkers, 300 + 200 steps). Prints a table (seconds per group; the best of
``--repeat`` runs) and the walker count. Run: PYTHONPATH=src python benchmarks/multi_cost.py"""

from __future__ import annotations

import argparse
import time

import galsim
import numpy as np

from shapecube.fit.config import FitConfig
from shapecube.fit.mcmc import run_mcmc
from shapecube.fit.multi import group_lm, group_nwalkers, group_stampset, group_start
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
OBJS = [(0.0, 0.0, 0.15, -0.05, 0.45, 40.0), (1.0, 0.15, -0.1, 0.2, 0.5, 50.0),
        (-0.6, 0.8, 0.05, 0.1, 0.4, 30.0)]


def draw(objs, survey, seed):
    N, h = survey.stamp_size, survey.pixel_scale
    im = galsim.ImageD(N, N, scale=h)
    for x, y, g1, g2, hlr, flux in objs:
        gal = galsim.Exponential(half_light_radius=hlr, flux=flux).shear(g1=g1, g2=g2)
        galsim.Convolve(gal, galsim.Gaussian(sigma=survey.psf_sigma)).drawImage(
            im, method="no_pixel", offset=(x / h, y / h), add_to_image=True)
    a = im.array / h**2
    sig = 0.02 * a.max()
    return a + np.random.default_rng(seed).normal(0, sig, a.shape), np.full(a.shape, sig**-2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--sampler", default="emcee")
    args = ap.parse_args()
    cfg = FitConfig(sampler=args.sampler)
    print(f"sampler {cfg.sampler}, {cfg.nburn} + {cfg.nsteps} steps")
    print(f"{'K':>2} {'fit':>9} {'walkers':>7} {'LM s':>8} {'MCMC s':>8} {'MCMC us/eval':>12}")
    for K in (1, 2, 3):
        objs = OBJS[:K]
        stamps = {n: draw(objs, s, 1) for n, s in SURVEYS.items()}
        starts = np.array([o[:2] for o in objs]) + 0.03
        nw = group_nwalkers(cfg.nwalkers, K)
        c = cfg.replace(nwalkers=nw)
        for method, names in (("lsst", ("lsst",)), ("euclid", ("euclid",)), ("jointpix", ("lsst", "euclid"))):
            gs = group_stampset({n: stamps[n][0] for n in names}, {n: stamps[n][1] for n in names},
                                SURVEYS, None, starts, cfg)
            t_lm, t_mc = np.inf, np.inf
            for r in range(args.repeat + 1):  # the first run compiles
                t0 = time.perf_counter()
                p, cov, flags = group_lm(gs, group_start(gs), cfg)
                t1 = time.perf_counter()
                run_mcmc(gs, p, cov, np.random.default_rng(r), c)
                t2 = time.perf_counter()
                if r:
                    t_lm, t_mc = min(t_lm, t1 - t0), min(t_mc, t2 - t1)
            us = 1e6 * t_mc / (nw * (cfg.nburn + cfg.nsteps))
            print(f"{K:>2} {method:>9} {nw:>7} {t_lm:>8.3f} {t_mc:>8.3f} {us:>12.1f}")


if __name__ == "__main__":
    main()
