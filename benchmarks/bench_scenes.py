#!/usr/bin/env python
"""Cost of blended scenes: seconds per galaxy and per scene to draw both surveys' stamps.

The same N galaxies of the embedded COSMOS population (one seed) are drawn isolated (the
paper's stamps; also with ``weight_includes_source``, whose noiseless Euclid FFT drawings are
what a scene adds), as pairs and as field tiles, on one core (dask's synchronous scheduler),
truth included. Every scene draws each galaxy noiseless by FFT in both surveys (for the
blendedness and, by FFT, the LSST-like noise) and photon-shoots the Euclid-like ones.

Usage: python benchmarks/bench_scenes.py [--galaxies 96] [--seed 1] [--repeat 1]
"""

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import dask

from shapecube.sim.scenes import n_per_scene
from shapecube.sim.stamps import SimConfig, simulate

CONFIGS = {
    "isolated": SimConfig(),
    "isolated, weight_includes_source": SimConfig(weight_includes_source=True),
    "pairs (0.2-3\")": SimConfig(scene="pairs"),
    "field (8 per tile, 9.84/arcmin^2)": SimConfig(scene="field"),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--galaxies", type=int, default=96, help="a multiple of 8 (the field's galaxies per tile)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    print(f"# {args.galaxies} COSMOS galaxies (seed {args.seed}), both surveys, one core, "
          f"{platform.processor() or platform.machine()}")
    print(f"{'scene':36s} {'s/galaxy':>9s} {'s/scene':>8s} {'x isolated':>10s}")
    base = None
    with dask.config.set(scheduler="synchronous"):
        for label, config in CONFIGS.items():
            best = float("inf")
            for _ in range(args.repeat):
                t = time.perf_counter()
                simulate(args.galaxies, seed=args.seed, chunk=args.galaxies, config=config).compute()
                best = min(best, time.perf_counter() - t)
            per = best / args.galaxies
            base = base or per
            print(f"{label:36s} {per:9.4f} {per * n_per_scene(config):8.3f} {per / base:10.1f}", flush=True)


if __name__ == "__main__":
    main()
