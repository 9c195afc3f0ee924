#!/usr/bin/env python
"""End-to-end scale benchmark: simulate + three fits + catcomb + write, through `shapecube run`.

Prints, as Markdown tables:
1. galaxies per hour on a LocalCluster of 1 and 2 single-threaded worker processes at the given
   chain settings, and the parallel efficiency rate(2) / (2 rate(1));
2. bytes stored per galaxy;
3. peak memory (max RSS of the largest process: the CLI or a worker) at two cube sizes at reduced
   chain settings: it must stay flat, since chunks stream through the workers;
4. what the paper's 1,048,576 galaxies would cost in core-hours at the measured rate.

Usage: python benchmarks/bench_scale.py [--galaxies 64] [--walkers 50 --burn 300 --steps 200]
                                        [--memory-sizes 1024 8192]
       python benchmarks/bench_scale.py --cpu-per-galaxy 64 [--ref-src DIR]
         end-to-end CPU seconds per galaxy (simulate + three fits + catcomb + Zarr writes), one
         single-threaded process (``--scheduler synchronous``), for each sampler: CPU of an
         N-galaxy run minus that of a 2-galaxy run (imports, numba cache loads), / (N - 2);
         with --ref-src (a ``src`` directory of another shapecube version, e.g. from
         ``git archive <commit> src``) the same runs of that version are interleaved (A/B in
         one session), and the 2^20-galaxy cost in core-hours is printed for each;
         --samplers (default emcee,stretch,stretch-da).
"""

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run(args_list, store):
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-m", "shapecube.cli", "run", *args_list, "--store", str(store),
                           "--no-progress"], capture_output=True, text=True)
    wall = time.time() - t0
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    return wall


def store_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def peak_rss_of(cmd) -> float:
    """Max RSS (GiB) of the largest process of a command's tree, in a fresh interpreter."""
    code = ("import resource, subprocess, sys, json\n"
            f"subprocess.run({cmd!r}, check=True, capture_output=True)\n"
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 2**20


def cpu_of(args_list, store, src=None):
    """Children CPU seconds (user + sys) of one synchronous ``shapecube run``."""
    import resource

    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    if src:
        env["PYTHONPATH"] = src
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run([sys.executable, "-m", "shapecube.cli", "run", *args_list, "--store", str(store),
                           "--scheduler", "synchronous", "--no-progress"], capture_output=True, text=True, env=env)
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    return (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _has_sampler(src, sampler):
    """Whether the shapecube in ``src`` (None: this tree) knows ``sampler``."""
    return src is None or f'"{sampler}"' in (Path(src) / "shapecube" / "fitconfig.py").read_text()


def cpu_per_galaxy(n, ref_src, chain, repeats=2, samplers=("emcee", "stretch", "stretch-da")):
    sys.path.insert(0, str(Path(__file__).parent))
    from machine import cpu_model

    tmp = Path(tempfile.mkdtemp(prefix="shapecube-cpu-"))
    versions = {"this tree": None} if not ref_src else {"reference": ref_src, "this tree": None}
    for label, src in versions.items():  # warm numba's on-disk caches of each version
        for sampler in [x for x in samplers if _has_sampler(src, x)]:
            cpu_of(["--galaxies", "2", "--chunk", "2", "--walkers", "12", "--burn", "2", "--steps", "2",
                    "--sampler", sampler], tmp / f"warm-{label[0]}-{sampler}.zarr", src)
    res = {}
    k = 0
    for _ in range(repeats):
        for sampler in samplers:
            for label, src in versions.items():
                if not _has_sampler(src, sampler):
                    continue
                base = ["--chunk", str(n), *chain, "--sampler", sampler]
                small = cpu_of(["--galaxies", "2", *base], tmp / f"s{k}.zarr", src)
                big = cpu_of(["--galaxies", str(n), *base], tmp / f"b{k}.zarr", src)
                k += 1
                res.setdefault((label, sampler), []).append((big - small) / (n - 2))
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs; end to end, one process, CPU s per galaxy "
          f"({n} - 2 galaxies, {repeats} repeats, interleaved)\n")
    print("| version | sampler | core-s / galaxy (repeats) | 2^20 galaxies (core-hours) |")
    print("| --- | --- | --- | --- |")
    for (label, sampler), v in res.items():
        print(f"| {label} | {sampler} | {' / '.join(f'{x:.3f}' for x in v)} | {np.mean(v) * 2**20 / 3600:,.0f} |")
    shutil.rmtree(tmp, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--galaxies", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--walkers", type=int, default=50)
    ap.add_argument("--burn", type=int, default=300)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--memory-sizes", type=int, nargs=2, default=[1024, 8192])
    ap.add_argument("--memory-chunk", type=int, default=128)
    ap.add_argument("--cpu-per-galaxy", type=int, default=0)
    ap.add_argument("--ref-src", default=None)
    ap.add_argument("--samplers", default="emcee,stretch,stretch-da",
                    help="with --cpu-per-galaxy: comma-separated samplers (those a --ref-src lacks are skipped there)")
    args = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    chain = ["--walkers", str(args.walkers), "--burn", str(args.burn), "--steps", str(args.steps)]
    if args.cpu_per_galaxy:
        cpu_per_galaxy(args.cpu_per_galaxy, args.ref_src, chain, samplers=tuple(args.samplers.split(",")))
        return
    tmp = Path(tempfile.mkdtemp(prefix="shapecube-bench-"))
    print(f"# shapecube end-to-end scale benchmark, {platform.node()} ({os.cpu_count()} cores)\n")
    # warm numba's on-disk cache so no run pays the compilation
    run(["--galaxies", "2", "--chunk", "2", "--walkers", "12", "--burn", "2", "--steps", "2",
         "--scheduler", "synchronous"], tmp / "warm.zarr")
    rates = {}
    print(f"## Throughput: {args.galaxies} galaxies, chunk {args.chunk}, {args.walkers} walkers x "
          f"({args.burn} + {args.steps}) steps\n")
    print("| workers | wall (s) | galaxies / hour | s / galaxy / worker | worker-only rate (gal / core-hour) |")
    print("| --- | --- | --- | --- | --- |")
    for workers in (1, 2):
        store = tmp / f"w{workers}.zarr"
        wall = run(["--galaxies", str(args.galaxies), "--chunk", str(args.chunk), *chain, "--scheduler", "local",
                    "--workers", str(workers)], store)
        from shapecube.store.group import store_status

        st = store_status(store)
        rates[workers] = 3600 * args.galaxies / wall
        print(f"| {workers} | {wall:.1f} | {rates[workers]:,.0f} | {wall * workers / args.galaxies:.3f} | "
              f"{st['galaxies_per_core_hour']:,.0f} |")
    wall = run(["--galaxies", str(args.galaxies), "--chunk", str(args.chunk), *chain, "--scheduler", "threads"],
               tmp / "threads.zarr")
    print(f"| 1 process x {os.cpu_count()} threads | {wall:.1f} | {3600 * args.galaxies / wall:,.0f} | "
          f"{wall * os.cpu_count() / args.galaxies:.3f} | |")
    eff = rates[2] / (2 * rates[1])
    print(f"\nparallel efficiency on 2 workers: {eff:.1%}\n")
    nbytes = store_bytes(tmp / "w2.zarr") / args.galaxies
    print(f"## Storage: {nbytes / 1024:.1f} KiB per galaxy (both stamps, weights, truth, fits; compressed)\n")
    print("## Peak memory (reduced chains: 12 walkers x (10 + 10) steps)\n")
    print("| galaxies | chunk | max RSS of largest process (GiB) | wall (s) |")
    print("| --- | --- | --- | --- |")
    for n in args.memory_sizes:
        store = tmp / f"mem{n}.zarr"
        cmd = [sys.executable, "-m", "shapecube.cli", "run", "--galaxies", str(n), "--chunk", str(args.memory_chunk),
               "--walkers", "12", "--burn", "10", "--steps", "10", "--scheduler", "local", "--workers", "2",
               "--store", str(store), "--no-progress"]
        t0 = time.time()
        rss = peak_rss_of(cmd)
        print(f"| {n} | {args.memory_chunk} | {rss:.2f} | {time.time() - t0:.0f} |")
    core_hours = 1_048_576 / (rates[1])
    print(f"\n## The paper's run\n\n1,048,576 galaxies at the measured 1-worker rate: {core_hours:,.0f} core-hours "
          f"({core_hours / 2 / eff:,.0f} h on this 2-core machine).")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
