"""Benchmark: precision calibration of 2^20 galaxies x 4 methods x 50 bootstraps.

Runs ``shapecube.analysis.calibration.calibrate`` on a synthetic cube (a) in memory and (b) lazily from a
Zarr v3 store holding only the variables calibration reads, and prints wall time and peak
memory (tracemalloc: numpy allocations of the call; ru_maxrss: the process high-water mark).

``--compare``: instead, the numbers of the estimator before the groupby/flox rewrite
(tests/calibrate_reference.py) against today's on the same cube: given the same bootstrap
errors (exact up to rounding), and the two bootstraps' sigma_g, m_err, c_err, m side by side.

    /work/venv/bin/python benchmarks/bench_calibrate.py [--galaxies N] [--chunk C] [--compare]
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

from shapecube.analysis import calibration as calibrate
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
    ap.add_argument("--compare", action="store_true", help="old vs new estimator on the cube (no timings)")
    args = ap.parse_args()
    noise = {"lsst": 0.3, "euclid": 0.2, "catcomb": 0.15, "jointpix": 0.1}
    ds = synthetic_cube(args.galaxies, seed=1, noise=noise, m={"lsst": 0.02, "euclid": -0.01,
                                                                "catcomb": 0.0, "jointpix": 0.005})
    if args.compare:
        return compare(ds, args.bootstrap)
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


def compare(ds, n_bootstrap):
    """Old estimator (tests/calibrate_reference.py) vs new (calibrate_core), precision grid."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import calibrate_reference as ref

    from shapecube.analysis import calibration_kernels as core
    from shapecube.analysis import grids

    me, se = calibrate.grid_edges("precision", ds.mag.values, ds["size"].values)
    cell = grids.cell_index(ds.mag.values, ds["size"].values, me, se)
    e, err = ds.e.values, ds.e_err.values
    good = np.isfinite(e).all(-1) & np.isfinite(err) & (ds.fit_flags.values == 0) & (cell >= 0)[:, None]
    args = (cell, ds.g_true.values, ds.e_true.values, e, err, good, 360)
    nsb = 20
    new = core.calibrate_arrays(*args, n_bootstrap=n_bootstrap)
    # the new bootstrap's sigma_g through the named steps, for the old code
    sb = core.shear_bins(cell, args[1], 360, nsb)
    label = np.where(sb >= 0, cell[:, None] * nsb + sb, -1)
    sums = core.bin_sums(label, core.entry_terms(*args[1:6]), 360 * nsb).reshape(360, nsb, e.shape[1], -1)
    boot = core.bootstrap_sums(label, core.bootstrap_columns(e, args[2], err, good), 360 * nsb, n_bootstrap, 0)
    sg_new = core.bootstrap_sigma(boot.reshape(n_bootstrap, 360, nsb, -1), core.shear_bin_means(sums)[3])
    same = ref.calibrate_arrays(*args, n_bootstrap=n_bootstrap, sigma_g=sg_new)
    old = ref.calibrate_arrays(*args, n_bootstrap=n_bootstrap)
    print(f"galaxies {ds.sizes['galaxy']}, precision grid 30 x 12, 4 methods, {n_bootstrap} bootstraps")
    print("given the same sigma_g: max |new - old| / |old| (NaN patterns and counts identical:",
          all(np.array_equal(np.isnan(new[k]), np.isnan(same[k])) for k in new),
          all(np.array_equal(new[k], same[k]) for k in ("n_galaxies", "n_excluded", "n_shear_bins_used")), ")")
    for key in ("m", "m_err", "c", "c_err", "mc_cov", "delta_e", "delta_e_direct"):
        a, b = new[key], same[key]
        f = np.isfinite(b)
        print(f"  {key:<15} {np.max(np.abs(a[f] - b[f]) / np.abs(b[f])):.1e}  (max abs {np.max(np.abs(a[f] - b[f])):.1e})")
    r = (sg_new / old["sigma_g"]).ravel()
    r = r[np.isfinite(r)]
    print(f"sigma_g new / old over {r.size} shear bins: mean {r.mean():.4f}, median {np.median(r):.4f}, "
          f"std {r.std():.4f} (expected ~{np.sqrt(2 / (2 * (n_bootstrap - 1))):.3f} from two {n_bootstrap}-replicate "
          "estimates)")
    for key in ("m_err", "c_err"):
        q = (new[key] / old[key]).ravel()
        q = q[np.isfinite(q)]
        print(f"{key} new / old over {q.size} cells: mean {q.mean():.4f}, std {q.std():.4f}")
    for key in ("m", "c", "delta_e"):
        d = ((new[key] - old[key]) / (old[f"{key}_err"] if key != "delta_e" else old[key])).ravel()
        d = d[np.isfinite(d)]
        unit = "its error" if key != "delta_e" else "delta_e"
        print(f"{key} new - old in units of {unit}: rms {np.sqrt(np.mean(d**2)):.3f}, max {np.max(np.abs(d)):.3f}")


if __name__ == "__main__":
    main()
