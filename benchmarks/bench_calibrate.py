"""Benchmark: precision calibration of 2^20 galaxies x 4 methods x 50 bootstraps.

Runs ``shapecube.calibrate.calibrate`` on a synthetic cube (a) in memory and (b) lazily from a
Zarr v3 store holding only the variables calibration reads, and prints wall time and peak
memory (tracemalloc: numpy allocations of the call; ru_maxrss: the process high-water mark).

    /work/venv/bin/python benchmarks/bench_calibrate.py [--galaxies N] [--chunk C]
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
import warnings
from pathlib import Path

import numpy as np
import xarray as xr
from machine import cpu_model  # benchmarks/machine.py

from shapecube import calibrate
from shapecube.testing import synthetic_cube

NEEDED = ["mag", "size", "g_true", "e_true", "e", "e_err", "fit_flags"]


def measure(fn, repeat=2):
    """(result, first-call seconds, best seconds, tracemalloc peak GiB of a separate call)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, times[0], min(times), peak / 2**30


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--galaxies", type=int, default=1 << 20)
    ap.add_argument("--chunk", type=int, default=65536)
    ap.add_argument("--bootstrap", type=int, default=50)
    args = ap.parse_args()
    noise = {"lsst": 0.3, "euclid": 0.2, "catcomb": 0.15, "jointpix": 0.1}
    ds = synthetic_cube(args.galaxies, seed=1, noise=noise, m={"lsst": 0.02, "euclid": -0.01,
                                                                "catcomb": 0.0, "jointpix": 0.005})
    # warm the numba kernel (compile or load from cache) outside the timings
    calibrate.calibrate(ds.isel(galaxy=slice(0, 20000)), grid="accuracy", n_bootstrap=2)

    rows = []
    cal_mem, first, best, peak = measure(lambda: calibrate.calibrate(ds, n_bootstrap=args.bootstrap))
    rows.append(("in memory", first, best, peak))
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "cube.zarr"
        with warnings.catch_warnings():  # zarr v3: fixed-length strings, consolidated metadata
            warnings.simplefilter("ignore")
            ds[NEEDED].chunk({"galaxy": args.chunk}).to_zarr(store, zarr_format=3, mode="w")
        lazy = xr.open_zarr(store)
        cal_lazy, first, best, peak = measure(lambda: calibrate.calibrate(lazy, n_bootstrap=args.bootstrap))
        rows.append((f"lazy from Zarr v3 (chunk {args.chunk})", first, best, peak))
    same = bool(xr.Dataset.identical(cal_mem.drop_attrs(), cal_lazy.drop_attrs()))
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20

    print(f"machine: {cpu_model()}, {__import__('os').cpu_count()} cores")
    print(f"galaxies {args.galaxies}, precision grid 30 x 12, 4 methods, {args.bootstrap} bootstraps")
    print(f"{'case':<36} {'first (s)':>9} {'best (s)':>9} {'peak traced (GiB)':>18}")
    for name, t1, t, p in rows:
        print(f"{name:<36} {t1:>9.2f} {t:>9.2f} {p:>18.2f}")
    print(f"process max RSS (GiB): {maxrss:.2f}; lazy result identical to in-memory: {same}")
    print(f"finite cells: {int(np.isfinite(cal_mem.m).sum())} of {cal_mem.m.size}")


if __name__ == "__main__":
    main()
