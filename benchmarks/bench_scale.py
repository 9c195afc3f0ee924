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


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--galaxies", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--walkers", type=int, default=50)
    ap.add_argument("--burn", type=int, default=300)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--memory-sizes", type=int, nargs=2, default=[1024, 8192])
    ap.add_argument("--memory-chunk", type=int, default=128)
    args = ap.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    tmp = Path(tempfile.mkdtemp(prefix="shapecube-bench-"))
    chain = ["--walkers", str(args.walkers), "--burn", str(args.burn), "--steps", str(args.steps)]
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
        from shapecube.cube import store_status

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
