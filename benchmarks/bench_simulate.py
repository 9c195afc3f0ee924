#!/usr/bin/env python
"""Simulation speed: galaxies per second per core for each survey's stamp.

Draws N galaxies of the embedded COSMOS population (the real mix of sizes and Sersic indices)
and times each survey's stamp drawing + noise separately, on one core.

Usage: python benchmarks/bench_simulate.py [--galaxies 400] [--seed 1]
"""

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from shapecube.sim.drawing import draw_stamp, galaxy_profile
from shapecube.sim.population import draw_population
from shapecube.sim.seeds import galaxy_seed
from shapecube.sim.stamps import SimConfig


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--galaxies", type=int, default=400)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    pop = draw_population(args.galaxies, args.seed)
    cfg = SimConfig()
    e_abs = np.hypot(*pop["e_true"].T)
    print(f"# {args.galaxies} COSMOS galaxies, one core, {platform.processor() or platform.machine()}")
    print(f"{'survey':8s} {'method':6s} {'gal/s':>8s} {'mean ms':>8s} {'p95 ms':>8s} {'max ms':>8s}")
    total = 0.0
    for name in ("lsst", "euclid"):
        s = cfg.survey(name)
        times = []
        for i in range(args.galaxies):
            gal = galaxy_profile(pop["size"][i], pop["sersic_n"][i], e_abs[i], pop["e_lensed"][i], s.electrons(pop["mag"][i]))
            t = time.perf_counter()
            draw_stamp(s, gal, galaxy_seed(args.seed, i, f"noise:{name}"))
            times.append(time.perf_counter() - t)
        t = np.array(times) * 1e3
        total += t.sum()
        print(f"{name:8s} {s.draw_method:6s} {1e3 / t.mean():8.1f} {t.mean():8.2f} {np.percentile(t, 95):8.2f} {t.max():8.2f}")
    print(f"{'both':8s} {'':6s} {1e3 * args.galaxies / total:8.1f} {total / args.galaxies:8.2f}")


if __name__ == "__main__":
    main()
