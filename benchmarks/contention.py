"""What a busy second core does to each likelihood kernel (issue 21 item 7 under load; not a test).

    NUMBA_NUM_THREADS=1 python benchmarks/contention.py --ngmix-path /tmp/ngmix-src [--n 4]
        [--rounds 5] [--seconds 0.15]

Why: on 2-core machines with both cores busy, shapecube's mixture-PSF fits slowed 1.36x and
ngmix's 1.17x (benchmarks/RESULTS.md, "Both ratios on an AMD EPYC Zen 5"), so the mixture /
Gaussian ratio goal of item 7 was met one script at a time and missed under load. This script
measures the log-posterior kernels themselves, one at a time on CPU 0, while CPU 1 runs one of
these loads (a process pinned there, started before and idle, sleeping, between its turns):

* none: CPU 1 idle;
* spin: a scalar integer loop (no memory, no floating point): slows CPU 0 only if the two
  logical CPUs share one physical core (SMT siblings: shared issue and execution ports);
* fp: vectorised fused multiply-adds on 4 KiB (L1-resident): shared vector units;
* l2: sums over 1 MiB (L2-resident): a shared L2 (Zen's L2 is per core, so SMT siblings again);
* stream: sums over 512 MiB: memory bandwidth and the shared L3;
* each of the four kernels below, on its own copy of the same stamps: what the earlier parallel
  run did (there the second core ran mostly ngmix, ~35x slower than shapecube per galaxy).

Kernels (the same walker points for both codes; ngmix nowhere copied, run from its source as in
``compare_ngmix.py``): shapecube ``logpost_batch`` (25 walkers per call, truncated as the MCMC
runs it, called from numba) and ngmix ``FitModel.calc_lnprob`` (one point per call, as its emcee
calls it), on ``--n`` galaxies x (LSST, Euclid, joint) fits, with the paper's round Gaussian PSFs
("Gaussian") and with the 3-Gaussian mixtures of the Kolmogorov LSST / Airy Euclid PSFs
("mixture"). Per round and load, every kernel is timed for ~``--seconds`` of process CPU time
with CPU 1 idle and then again beside the load (this VM's speed drifts over minutes, so each
slow-down is a ratio of two timings taken ~1 s apart); ``--rounds`` rounds, the loads' order
reversed every other round. Tables: the median (range) over rounds of the slow-downs, and the
ratios the way item 7 counts them, R = ngmix / shapecube per evaluation and R(mixture) /
R(Gaussian), idle and beside each load.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/
from machine import cpu_model  # noqa: E402

from shapecube.fit.gmix.likelihood import logpost_batch  # noqa: E402

KERNELS = ("shapecube Gaussian", "shapecube mixture", "ngmix Gaussian", "ngmix mixture")
SYNTHETIC = ("spin", "fp", "l2", "stream")
NWALK = 25


# --- synthetic loads (each runs ~1-10 ms per call, then the worker checks its flag) ---------------
@njit(cache=False)
def _spin(x, n):
    for _ in range(n):
        x = x * np.uint64(6364136223846793005) + np.uint64(1442695040888963407)
        x ^= x >> np.uint64(29)
    return x


@njit(cache=False, fastmath=True)
def _fp(a, n):
    for _ in range(n):
        for i in range(a.size):
            a[i] = a[i] * 0.999 + 0.001
    return a[0]


@njit(cache=False, fastmath=True)
def _sum(a, n):
    s = 0.0
    for _ in range(n):
        for i in range(a.size):
            s += a[i]
    return s


def _synthetic(kind):
    if kind == "spin":
        x = np.uint64(1)
        return lambda: _spin(x, 2_000_000)
    if kind == "fp":
        a = np.ones(512)
        return lambda: _fp(a, 4000)
    if kind == "l2":
        a = np.ones(1 << 17)
        return lambda: _sum(a, 20)
    if kind == "stream":
        a = np.ones(1 << 26)
        return lambda: _sum(a, 1)
    raise ValueError(kind)


# --- the kernels ---------------------------------------------------------------------------------
@njit
def _sc_loop(reps, x, data, wts, geoms, pk, fk, prior, tol, out):
    for _ in range(reps):
        logpost_batch(x, data, wts, geoms, pk, fk, prior, tol, out)


def build_kernels(ngmix_path, n, seed, which=KERNELS, split=False):
    """{kernel: (call, evaluations per call)}: one call evaluates every case (galaxy x fit) once;
    ``split``: {kernel: (list of calls, one per case, None)} instead."""
    from compare_ngmix import FITS as FITS_G
    from compare_ngmix import SURVEYS as SURVEYS_G
    from compare_ngmix import choose_galaxies as gals_gauss
    from compare_ngmix import import_ngmix, ngmix_fitmodel, ngmix_obslist, ngmix_prior, sc_to_ng
    from compare_ngmix_psf import SURVEYS as SURVEYS_M
    from compare_ngmix_psf import choose_galaxies as gals_mix
    from compare_ngmix_psf import ngmix_obslist_psf

    from shapecube.fit.config import MCMC_LOGL_TOL, FitConfig, make_stampset
    from shapecube.fit.lm import _lm_on_stampset, start_point
    from shapecube.fit.psf import fit_psf_mixture
    from shapecube.sim.psf import psf_image

    ngmix = import_ngmix(ngmix_path) if any(k.startswith("ngmix") for k in which) else None
    prior = ngmix_prior(ngmix) if ngmix else None
    out = {}
    for flavour in ("Gaussian", "mixture"):
        if not any(k.endswith(flavour) for k in which):
            continue
        if flavour == "Gaussian":
            # the same galaxies as the mixture stamps (compare_ngmix_psf.choose_galaxies: a pool of 32)
            gals, surveys, cfg, psfs = gals_gauss(n, seed, pool=32), SURVEYS_G, FitConfig(), None
        else:
            psfs = {s: fit_psf_mixture(psf_image(sv), sv.pixel_scale, 3) for s, sv in SURVEYS_M.items()}
            gals, surveys, cfg = gals_mix(n, seed), SURVEYS_M, FitConfig(psf_ngauss=3)
        sc_cases, ng_cases = [], []
        for g in gals:
            for names in FITS_G.values():
                ims = {s: g["images"][s] for s in names}
                wts = {s: g["weights"][s] for s in names}
                ss = make_stampset(ims, wts, surveys, cfg, psfs=psfs)
                p, c, _ = _lm_on_stampset(ss, start_point(ss, g["e_lensed"]), cfg)
                try:
                    x = p + np.random.default_rng(g["index"]).standard_normal((NWALK, 6)) @ np.linalg.cholesky(c).T
                except (np.linalg.LinAlgError, ValueError):
                    continue
                sc_cases.append((x, ss.data, ss.wts, ss.geoms, ss.pk, ss.fk, ss.prior_arr, MCMC_LOGL_TOL,
                                 np.empty(NWALK)))
                if ngmix is not None:
                    obs = (ngmix_obslist(ngmix, ims, wts, names) if psfs is None
                           else ngmix_obslist_psf(ngmix, ims, wts, names, psfs))
                    ng_cases.append((ngmix_fitmodel(ngmix, obs, p, prior), sc_to_ng(x)))

        def sc_call(cases=sc_cases):
            for a in cases:
                _sc_loop(1, *a)

        def ng_call(cases=ng_cases):
            for fm, pts in cases:
                for q in pts:
                    fm.calc_lnprob(q)

        if split:
            if f"shapecube {flavour}" in which:
                out[f"shapecube {flavour}"] = ([lambda a=a: sc_call([a]) for a in sc_cases], None)
            if ngmix is not None and f"ngmix {flavour}" in which:
                out[f"ngmix {flavour}"] = ([lambda a=a: ng_call([a]) for a in ng_cases], None)
            continue
        if f"shapecube {flavour}" in which:
            out[f"shapecube {flavour}"] = (sc_call, NWALK * len(sc_cases))
        if ngmix is not None and f"ngmix {flavour}" in which:
            out[f"ngmix {flavour}"] = (ng_call, NWALK * len(ng_cases))
    if not split:
        for call, _ in out.values():
            call()  # compile / warm
    return out


# --- the load worker -----------------------------------------------------------------------------
def worker(kind, ngmix_path, n, seed, active, busy, ready):
    """Runs ``kind`` on CPU 1 while ``active`` is 1 (``busy`` = 1 meanwhile), sleeps while it is 0,
    returns at -1. Kernel loads run one case per call, so that they stop within ~10 ms."""
    os.sched_setaffinity(0, {1})
    if kind in SYNTHETIC:
        calls = [_synthetic(kind)]
    else:
        calls = build_kernels(ngmix_path, n, seed, which=(kind,), split=True)[kind][0]
    for c in calls:
        c()
    ready.set()
    while True:
        if active.value == 1:
            busy.value = 1
            for c in calls:
                c()
        elif active.value < 0:
            return
        else:
            busy.value = 0
            time.sleep(0.002)


def measure(call, nev, seconds):
    """Microseconds per evaluation over repeated calls until ~``seconds`` of process CPU time."""
    t0 = time.process_time()
    reps = 0
    while True:
        call()
        reps += 1
        t = time.process_time() - t0
        if t >= seconds:
            return t / (reps * nev) * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ngmix-path", default=os.environ.get("NGMIX_PATH"))
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--seed", type=int, default=20190101)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=0.15)
    args = ap.parse_args(argv)
    if os.cpu_count() < 2:
        sys.exit("contention.py needs two logical CPUs")
    os.sched_setaffinity(0, {0})
    kernels = build_kernels(args.ngmix_path, args.n, args.seed)
    ctx = mp.get_context("spawn")
    loads = list(SYNTHETIC) + list(kernels)
    flags, busy, procs = {}, {}, {}
    for kind in loads:
        flags[kind], busy[kind] = ctx.Value("i", 0), ctx.Value("i", 0)
        ready = ctx.Event()
        procs[kind] = ctx.Process(target=worker, args=(kind, args.ngmix_path, args.n, args.seed, flags[kind],
                                                       busy[kind], ready), daemon=True)
        procs[kind].start()
        if not ready.wait(900):
            sys.exit(f"load {kind!r} did not start")

    def switch(kind, on):
        flags[kind].value = int(on)
        while busy[kind].value != int(on):
            time.sleep(0.001)
        time.sleep(0.05)

    # per round and load: every kernel with CPU 1 idle, then every kernel beside the load, so that
    # each slow-down is a ratio of two timings ~1 s apart (this VM's speed drifts over minutes)
    t = {(k, c, r): None for k in kernels for c in loads for r in ("idle", "loaded")}
    t = {key: [] for key in t}
    load0 = os.getloadavg()[0]
    try:
        for r in range(args.rounds):
            for c in loads if r % 2 == 0 else loads[::-1]:
                for k, (call, nev) in kernels.items():
                    t[k, c, "idle"].append(measure(call, nev, args.seconds))
                switch(c, True)
                for k, (call, nev) in kernels.items():
                    t[k, c, "loaded"].append(measure(call, nev, args.seconds))
                switch(c, False)
            print(f"  round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)
    finally:
        for kind in loads:
            flags[kind].value = -1
        for p in procs.values():
            p.join(5)
    ev = {k: kernels[k][1] for k in kernels}
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, load average {load0:.2f} -> "
          f"{os.getloadavg()[0]:.2f} (the loads themselves); kernels on CPU 0, loads on CPU 1; "
          f"{args.n} galaxies x 3 fits x {NWALK} walker points (evaluations per pass: "
          + ", ".join(f"{k} {v}" for k, v in ev.items()) + f"); {args.rounds} rounds of ~{args.seconds} s CPU each\n")
    idle_all = {k: np.concatenate([t[k, c, "idle"] for c in loads]) for k in kernels}
    print("CPU 1 idle, all measurements: " + "; ".join(
        f"{k} {np.median(v):.2f} µs / eval ({np.min(v):.2f}-{np.max(v):.2f})" for k, v in idle_all.items()) + "\n")
    print("Slow-down beside each load: median over rounds of (time beside the load) / (time with CPU 1 idle just "
          "before), and in brackets the rounds' range\n")
    print("| load on CPU 1 | " + " | ".join(kernels) + " |")
    print("| --- |" + " --- |" * len(kernels))
    for c in loads:
        cells = []
        for k in kernels:
            q = np.array(t[k, c, "loaded"]) / np.array(t[k, c, "idle"])
            cells.append(f"{np.median(q):.3f} ({q.min():.2f}-{q.max():.2f})")
        print(f"| {c} | " + " | ".join(cells) + " |")
    if len(kernels) == 4:
        print("\nItem 7's count under each load: R = ngmix / shapecube per evaluation in the same round and "
              "condition, R(mixture) / R(Gaussian): median over rounds (range)\n")
        print("| load on CPU 1 | R Gaussian | R mixture | R mixture / R Gaussian |")
        print("| --- | --- | --- | --- |")
        rows = [("none (idle, all rounds)", "idle", loads)] + [(c, "loaded", [c]) for c in loads]
        for label, state, cs in rows:
            tt = {k: np.concatenate([t[k, c, state] for c in cs]) for k in kernels}
            rg = tt["ngmix Gaussian"] / tt["shapecube Gaussian"]
            rm = tt["ngmix mixture"] / tt["shapecube mixture"]
            q = rm / rg
            print(f"| {label} | {np.median(rg):.1f} | {np.median(rm):.1f} | {np.median(q):.3f} "
                  f"({q.min():.2f}-{q.max():.2f}) |")


if __name__ == "__main__":
    main()
