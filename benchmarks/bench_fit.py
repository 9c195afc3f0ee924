"""Benchmark of the fitting engine (not a test): likelihood evaluation, LM, emcee, per galaxy.

Run single-threaded:  NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 python benchmarks/bench_fit.py
Options: --quick (fewer repetitions), --galaxies N (galaxies in the per-galaxy timing),
--float32-budget N: the rounding budget single precision would have (see ``float32_budget``);
--real N: instead, N galaxies of the real COSMOS mix (``shapecube.sim.stamps``), each fitted in
turn with stock emcee, shapecube's LeanEnsembleSampler, its numba emcee (the default) and the
stretch sampler (interleaved per galaxy, CPU time): per-galaxy cost and a check that the three
emcee runs are bit-identical.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np
from machine import cpu_model, timeit  # benchmarks/machine.py

from shapecube.fit.batch import fit_galaxies, fit_one
from shapecube.fit.config import MCMC_LOGL_TOL, FitConfig, make_stampset
from shapecube.fit.gmix.stamps import model_image
from shapecube.fit.lm import _lm_on_stampset, start_point
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
FIT_SURVEYS = {"lsst": ["lsst"], "euclid": ["euclid"], "jointpix": ["lsst", "euclid"]}


def make_galaxy(truth, rng, snr=20.0):
    ims, wts = {}, {}
    for name, s in SURVEYS.items():
        m = model_image(truth, (s.stamp_size,) * 2, s.pixel_scale, s.psf_sigma)
        sig = m.max() / snr
        ims[name] = m + rng.normal(0, sig, m.shape)
        wts[name] = np.full(m.shape, sig**-2)
    return ims, wts


def emcee_overhead(cfg):
    """CPU seconds of one emcee run at ``cfg``'s settings with a trivial vectorised log-prob."""
    import emcee

    def lp(x):
        return -0.5 * np.sum(x * x, axis=1)

    def run():
        s = emcee.EnsembleSampler(cfg.nwalkers, 6, lp, vectorize=True)
        s.run_mcmc(np.random.default_rng(0).standard_normal((cfg.nwalkers, 6)),
                   cfg.nburn + cfg.nsteps, skip_initial_state_check=True)

    return timeit(run, 1, 3)


def real_mix(n, seed=20190101, save=None):
    """Per-galaxy CPU seconds on ``n`` galaxies of the real mix: stock / lean / numba emcee and
    stretch, interleaved per galaxy; the emcee outputs must be bit-identical."""
    from emcee_engines import emcee_engine  # benchmarks/

    import shapecube as sc

    cube = sc.simulate(n, seed=seed, chunk=n).compute()
    images = {s: cube[f"image_{s}"].values.astype(np.float64) for s in SURVEYS}
    weights = {s: cube[f"weight_{s}"].values.astype(np.float64) for s in SURVEYS}
    e0 = cube["e_lensed"].values.astype(np.float64)
    idx = np.arange(n)
    cfg = FitConfig()
    codes = {"emcee (stock EnsembleSampler)": (cfg, "stock"), "emcee (LeanEnsembleSampler)": (cfg, "lean"),
             "emcee (numba, default)": (cfg, "numba"), "stretch": (cfg.replace(sampler="stretch"), "numba"),
             "stretch-da": (cfg.replace(sampler="stretch-da"), "numba")}
    one = {k: v[:1] for k, v in images.items()}, {k: v[:1] for k, v in weights.items()}
    fit_galaxies(*one, e0[:1], idx[:1], 7, cfg.replace(nburn=2, nsteps=2, thin=1, nwalkers=12))
    for smp in ("stretch", "stretch-da"):
        fit_galaxies(*one, e0[:1], idx[:1], 7, cfg.replace(nburn=2, nsteps=2, thin=1, nwalkers=12, sampler=smp))
    t = {k: np.zeros(n) for k in codes}
    out = {k: [] for k in codes}
    for g in range(n):
        sl = slice(g, g + 1)
        for code, (c, engine) in codes.items():
            with emcee_engine(engine):
                t0 = time.process_time()
                out[code].append(fit_galaxies({k: v[sl] for k, v in images.items()},
                                              {k: v[sl] for k, v in weights.items()}, e0[sl], idx[sl], 7, c))
                t[code][g] = time.process_time() - t0
    emc = [out[k] for k in list(codes)[:3]]
    same = all(np.array_equal(x[key], y[key], equal_nan=True)
               for other in emc[1:] for x, y in zip(emc[0], other) for key in x)
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs; {n} galaxies of the real mix (seed {seed}), "
          f"3 fits + catcomb each, paper settings, CPU time per galaxy")
    print("| sampler | mean s / galaxy | median | min-max |")
    print("| --- | --- | --- | --- |")
    for code, v in t.items():
        print(f"| {code} | {v.mean():.3f} | {np.median(v):.3f} | {v.min():.3f}-{v.max():.3f} |")
    st, le, nb = (t[k] for k in list(codes)[:3])
    print(f"stock / lean emcee: {st.sum() / le.sum():.2f} (per-galaxy ratios {np.min(st / le):.2f}-"
          f"{np.max(st / le):.2f}); stock / numba emcee: {st.sum() / nb.sum():.2f} ({np.min(st / nb):.2f}-"
          f"{np.max(st / nb):.2f}); lean / numba emcee: {le.sum() / nb.sum():.2f}; stock emcee / stretch: "
          f"{st.sum() / t['stretch'].sum():.2f}; stretch / stretch-da: {t['stretch'].sum() / t['stretch-da'].sum():.2f} "
          f"({np.min(t['stretch'] / t['stretch-da']):.2f}-{np.max(t['stretch'] / t['stretch-da']):.2f})")
    print(f"stock, lean and numba emcee outputs bit-identical on all {n} galaxies: {same}")
    if save:
        np.savez(save, **{f"{code.split()[0]}_{k}": np.concatenate([r[k] for r in out[code]])
                          for code in list(codes)[2:] for k in out[code][0]})


STATS = ("e1", "e2", "T", "F", "sd_e1", "sd_e2", "e_err")


def _stats(o):
    """A fit's posterior means of e1, e2, T, F, posterior sds of e1, e2, and Delta_e (STATS);
    and the posterior sds of e1, e2, T, F."""
    ch = o["chain"].reshape(-1, 6)
    return (np.array([o["e"][0], o["e"][1], o["T"], o["F"], ch[:, 2].std(), ch[:, 3].std(), o["e_err"]]),
            ch[:, 2:6].std(axis=0))


def sampler_runs(n, repeats, samplers, seed=20190101, long=None):
    """``repeats`` MCMC runs per sampler (LM + paper settings, streams ``FitConfig(repeat=r)``,
    interleaved) of each of the three fits of ``n`` real-mix galaxies. Returns {(fit, sampler):
    [(repeats, len(STATS)) per galaxy]}, the CPU seconds and the acceptances per sampler, and
    with ``long`` = (burn-in, steps) one emcee run that long per galaxy and fit: {fit: [(its
    STATS, its posterior sds of e1, e2, T, F) per galaxy]}."""
    import shapecube as sc

    cube = sc.simulate(n, seed=seed, chunk=n).compute()
    e0 = cube["e_lensed"].values.astype(np.float64)
    cfg = FitConfig()
    for smp in samplers:  # compile / load the cache
        fit_one({"lsst": cube["image_lsst"].values[0].astype(np.float64)},
                {"lsst": cube["weight_lsst"].values[0].astype(np.float64)}, e0[0], 0, 7, "lsst",
                cfg.replace(nburn=2, nsteps=2, thin=1, nwalkers=12, sampler=smp), SURVEYS)
    vals = {(f, smp): [] for f in FIT_SURVEYS for smp in samplers}
    acc = {(f, smp): [] for f in FIT_SURVEYS for smp in samplers}
    cpu = dict.fromkeys(samplers, 0.0)
    refs = {f: [] for f in FIT_SURVEYS}
    for g in range(n):
        for f, names in FIT_SURVEYS.items():
            ims = {s: cube[f"image_{s}"].values[g].astype(np.float64) for s in names}
            wts = {s: cube[f"weight_{s}"].values[g].astype(np.float64) for s in names}
            if long:
                refs[f].append(_stats(fit_one(ims, wts, e0[g], g, 7, f, cfg.replace(
                    nburn=long[0], nsteps=long[1], repeat=99), SURVEYS, return_chain=True)))
            rows = {smp: [] for smp in samplers}
            for r in range(repeats):
                for smp in samplers:
                    t0 = time.process_time()
                    o = fit_one(ims, wts, e0[g], g, 7, f, cfg.replace(sampler=smp, repeat=r + 1), SURVEYS,
                                return_chain=True)
                    cpu[smp] += time.process_time() - t0
                    rows[smp].append(_stats(o)[0])
                    acc[(f, smp)].append(o["acceptance"])
            for smp in samplers:
                vals[(f, smp)].append(np.array(rows[smp]))
    return vals, cpu, acc, refs


def da_check(n, repeats, seed=20190101, samplers=("stretch", "stretch-da")):
    """Two samplers (default: delayed acceptance, ``sampler="stretch-da"``, against the stretch
    sampler) on ``n`` galaxies of the real mix, three fits each, ``sampler_runs``. Per quantity
    q (STATS) and fit, z = (mean_2 - mean_1) / (pooled run-to-run std x sqrt(2 / R)), Student-t
    with 2R - 2 dof if both runs scatter about the same value (as ``compare_ngmix.py`` (c)); the
    run-to-run std ratio measures the Monte Carlo error per run, the CPU ratio the cost."""
    vals, cpu, acc, _ = sampler_runs(n, repeats, samplers, seed)
    s0, s1 = samplers
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs; {n} galaxies of the real mix (seed {seed}), "
          f"3 fits each, {repeats} runs per sampler (LM + MCMC, paper settings), interleaved")
    print(f"CPU per galaxy (3 fits, LM included): {s0} {cpu[s0] / n / repeats:.3f} s, {s1} "
          f"{cpu[s1] / n / repeats:.3f} s: {cpu[s0] / cpu[s1]:.2f}x; z and std ratio: {s1} against {s0}\n")
    print(f"| fit | acceptance {s0} / {s1} | " + " | ".join(f"{q}: rms z, std ratio" for q in STATS) + " |")
    print("|" + " --- |" * (2 + len(STATS)))
    allz = []
    worst_rows = []
    for f in FIT_SURVEYS:
        a = np.array(vals[(f, s1)])  # (n, R, q)
        b = np.array(vals[(f, s0)])
        ok = np.all(np.isfinite(a), axis=(1, 2)) & np.all(np.isfinite(b), axis=(1, 2))
        a, b = a[ok], b[ok]
        sa, sb = a.std(axis=1, ddof=1), b.std(axis=1, ddof=1)
        pooled = np.sqrt(0.5 * (sa**2 + sb**2))
        z = (a.mean(axis=1) - b.mean(axis=1)) / (pooled * np.sqrt(2.0 / repeats))
        allz.append(z.ravel())
        cells = [f"{np.sqrt(np.mean(z[:, i] ** 2)):.2f}, {np.median(sa[:, i] / sb[:, i]):.2f}"
                 for i in range(len(STATS))]
        worst = np.unravel_index(np.argmax(np.abs(z)), z.shape)
        worst_rows.append(f"{f}: galaxy {np.flatnonzero(ok)[worst[0]]} {STATS[worst[1]]} z = {z[worst]:+.2f}; "
                          f"{s1} {np.round(a[worst[0], :, worst[1]], 5)} {s0} {np.round(b[worst[0], :, worst[1]], 5)}")
        print(f"| {f} ({ok.sum()}) | {np.mean(acc[(f, s0)]):.3f} / {np.mean(acc[(f, s1)]):.3f} | "
              + " | ".join(cells) + " |")
    allz = np.concatenate(allz)
    dof = 2 * repeats - 2
    print(f"\nall {allz.size} z: mean {allz.mean():+.3f}, rms {np.sqrt(np.mean(allz**2)):.3f} (Student-t with {dof} "
          f"dof: {np.sqrt(dof / (dof - 2)) if dof > 2 else float('inf'):.2f}), max |z| {np.max(np.abs(allz)):.2f}; "
          f"std ratio: median over galaxies of the run-to-run std, {s1} / {s0} (1: the same Monte Carlo error "
          f"per run; the std of {repeats} runs scatters by ~{1 / np.sqrt(2 * (repeats - 1)):.0%})")
    print("largest |z| per fit: " + "; ".join(worst_rows))


def accuracy(n, repeats, samplers, seed=20190101, long=(3000, 2000)):
    """Error against a long chain, per sampler (``sampler_runs``): one emcee run of ``long`` =
    (burn-in, sampling) steps per galaxy and fit is the reference. Error of a run: (x - x_ref) /
    sd_ref for the posterior means of e1, e2, T, F (sd_ref the reference chain's posterior sd),
    x / x_ref - 1 for the posterior sds of e1, e2 and Delta_e. Printed: the rms over galaxies
    and runs (bias and chain noise together, what a user's single run carries) and the CPU per
    galaxy: a sampler that is cheaper at the same rms error is better; one whose runs only
    scatter more is not."""
    vals, cpu, _, refs = sampler_runs(n, repeats, samplers, seed, long)
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs; {n} galaxies of the real mix (seed {seed}), "
          f"3 fits each; reference: one emcee run of {long[0]} + {long[1]} steps; {repeats} runs per sampler at "
          f"the paper's settings, interleaved")
    print("CPU per galaxy (3 fits, LM included): " + ", ".join(f"{smp} {cpu[smp] / n / repeats:.3f} s" for smp in samplers))
    print("\n| fit | sampler | " + " | ".join(f"rms err {q}" for q in STATS) + " |")
    print("|" + " --- |" * (2 + len(STATS)))
    for f in FIT_SURVEYS:
        for smp in samplers:
            e = np.concatenate([np.hstack([(x[:, :4] - ref[:4]) / sd, x[:, 4:] / ref[4:] - 1])
                                for x, (ref, sd) in zip(vals[(f, smp)], refs[f])])
            e = e[np.all(np.isfinite(e), axis=1)]
            print(f"| {f} | {smp} | " + " | ".join(f"{v:.3f}" for v in np.sqrt(np.mean(e**2, axis=0))) + " |")
    print("\n(e1, e2, T, F: in units of the reference's posterior sd; sd_e1, sd_e2, e_err: relative.)")


def float32_budget(n, seed=20190101, tol=0.5 * MCMC_LOGL_TOL):
    """How many float32 roundings of the model a rigorous |Delta log L| <= tol allows, at the LM
    point of each fit of ``n`` real-mix galaxies. With a model error |m' - m| <= eta m per pixel,
    |Delta log L| <= eta sum w m |m - d| + eta^2 / 2 sum w m^2 <~ eta B, B = sum w m (|m - d| + m);
    eta = k u (u = 2^-24, k roundings on the path to the pixel's value) then needs
    k <= tol / (B u). The column recurrence of ``gmix.likelihood`` takes ~4 roundings per row step
    (k ~ 4 rows from the centre row + ~10), the row recurrence ~2 per pixel step."""
    import shapecube as sc

    cube = sc.simulate(n, seed=seed, chunk=n).compute()
    u = 2.0**-24
    ks = {m: [] for m in ("lsst", "euclid", "jointpix")}
    cfg = FitConfig()
    for g in range(n):
        for method, names in (("lsst", ["lsst"]), ("euclid", ["euclid"]), ("jointpix", ["lsst", "euclid"])):
            ims = {s: cube[f"image_{s}"].values[g].astype(np.float64) for s in names}
            wts = {s: cube[f"weight_{s}"].values[g].astype(np.float64) for s in names}
            ss = make_stampset(ims, wts, SURVEYS, cfg)
            p, _, fl = _lm_on_stampset(ss, start_point(ss, cube["e_lensed"].values[g]), cfg)
            if not np.all(np.isfinite(p)):
                continue
            m = ss.model_flat(p)
            B = float(np.sum(ss.wts * m * (np.abs(m - ss.data) + m)))
            ks[method].append(tol / (B * u))
    print(f"float32 budget (tol {tol:g} for rounding, u = 2^-24): allowed roundings k = tol / (B u) at the LM "
          f"point, {n} real-mix galaxies")
    print("| fit | min k | 10% | median | 90% | fraction with k >= 60 (LSST column recurrence) / >= 120 (Euclid) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for method, v in ks.items():
        v = np.array(v)
        need = 120 if method != "lsst" else 60
        print(f"| {method} | {v.min():.0f} | {np.quantile(v, 0.1):.0f} | {np.median(v):.0f} | "
              f"{np.quantile(v, 0.9):.0f} | {np.mean(v >= need):.2f} |")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--galaxies", type=int, default=10)
    ap.add_argument("--real", type=int, default=0)
    ap.add_argument("--save", default=None, help="with --real: npz of the (numba) emcee, stretch, stretch-da outputs")
    ap.add_argument("--da-check", type=int, default=0, metavar="N",
                    help="stretch-da against stretch on N real-mix galaxies, --repeats runs each: z-scores")
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--accuracy", type=int, default=0, metavar="N",
                    help="error of each of --samplers against a long emcee chain, N real-mix galaxies")
    ap.add_argument("--samplers", default="stretch,stretch-da", help="with --da-check: the two samplers compared")
    ap.add_argument("--float32-budget", type=int, default=0)
    args = ap.parse_args()
    if args.float32_budget:
        float32_budget(args.float32_budget)
        return
    if args.real:
        real_mix(args.real, save=args.save)
        return
    if args.accuracy:
        accuracy(args.accuracy, args.repeats, tuple(args.samplers.split(",")))
        return
    if args.da_check:
        da_check(args.da_check, args.repeats, samplers=tuple(args.samplers.split(",")))
        return
    rng = np.random.default_rng(0)
    truth = np.array([0.02, -0.03, 0.2, -0.1, 0.3, 2.0])
    ims, wts = make_galaxy(truth, rng)
    cfg = FitConfig()
    sets = {
        "LSST 32x32": ["lsst"],
        "Euclid 64x64": ["euclid"],
        "joint": ["lsst", "euclid"],
    }
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores (CPU times); NUMBA_NUM_THREADS="
          f"{os.environ['NUMBA_NUM_THREADS']}; galaxy T=0.3 arcsec^2 (hlr~0.38\"), e=(0.2,-0.1)")
    print()
    print(f"{'stamps':<14}{'us/eval single':>16}{'us/eval b=25':>14}{'us/eval b=50':>14}"
          f"{'MCMC b=25':>11}{'ms/LM':>8}{'s/emcee':>9}{'s/stretch':>11}")
    print("(us/eval: the exact log_posterior; 'MCMC b=25': the truncated log-prob emcee calls,"
          f" tol = {MCMC_LOGL_TOL:g})")
    nrep = 200 if args.quick else 1000
    for label, names in sets.items():
        ss = make_stampset({n: ims[n] for n in names}, {n: wts[n] for n in names}, SURVEYS, cfg)
        guess = start_point(ss, truth[2:4])
        p, cov, fl = _lm_on_stampset(ss, guess, cfg)
        walkers = p + rng.standard_normal((50, 6)) @ np.linalg.cholesky(cov).T
        w1 = walkers[:1].copy()
        w25 = walkers[:25].copy()
        ss.log_posterior(walkers)
        t1 = timeit(lambda: ss.log_posterior(w1), nrep)
        t25 = timeit(lambda: ss.log_posterior(w25), nrep // 5) / 25
        t50 = timeit(lambda: ss.log_posterior(walkers), nrep // 10) / 50
        lpf = ss.log_prob_fn(MCMC_LOGL_TOL)
        tm25 = timeit(lambda: lpf(w25), nrep // 5) / 25
        tlm = timeit(lambda: _lm_on_stampset(ss, guess, cfg), 3 if args.quick else 10, 3)
        method = "jointpix" if len(names) == 2 else names[0]
        tmc = timeit(lambda: fit_one({n: ims[n] for n in names}, {n: wts[n] for n in names},
                                     truth[2:4], 1, 1, method, cfg), 1, 2 if args.quick else 3) - tlm
        tst = timeit(lambda: fit_one({n: ims[n] for n in names}, {n: wts[n] for n in names},
                                     truth[2:4], 1, 1, method, cfg.replace(sampler="stretch")),
                     1, 2 if args.quick else 3) - tlm
        print(f"{label:<14}{t1 * 1e6:>16.2f}{t25 * 1e6:>14.2f}{t50 * 1e6:>14.2f}"
              f"{tm25 * 1e6:>11.2f}{tlm * 1e3:>8.2f}{tmc:>9.3f}{tst:>11.3f}")
    # per galaxy: the three fits + catcomb through the batch entry point
    n = args.galaxies
    gl = {"lsst": [], "euclid": []}
    wl = {"lsst": [], "euclid": []}
    es = []
    for _ in range(n):
        t = truth.copy()
        t[2:4] = rng.uniform(-0.4, 0.4, 2)
        t[4] = np.exp(rng.uniform(np.log(0.05), np.log(2.0)))
        t[5] = np.exp(rng.uniform(np.log(0.5), np.log(20.0)))
        im, wt = make_galaxy(t, rng, snr=rng.uniform(5, 50))
        for k in gl:
            gl[k].append(im[k])
            wl[k].append(wt[k])
        es.append(t[2:4])
    images = {k: np.array(v) for k, v in gl.items()}
    weights = {k: np.array(v) for k, v in wl.items()}
    print()
    print(f"emcee's own overhead per run (trivial log-prob, same settings): {emcee_overhead(cfg):.3f} s")
    for sampler in ("emcee", "stretch"):
        c = cfg.replace(sampler=sampler)
        fit_galaxies({k: v[:1] for k, v in images.items()}, {k: v[:1] for k, v in weights.items()},
                     np.array(es[:1]), np.arange(1), 7, c)  # warm-up (numba cache load)
        t0 = time.process_time()
        res = fit_galaxies(images, weights, np.array(es), np.arange(n), 7, c)
        dt = (time.process_time() - t0) / n
        print(f"per galaxy, sampler={sampler!r} (3 fits + catcomb, 50 walkers x (300+200) steps, "
              f"{n} random galaxies): {dt:.3f} s; flags: {np.unique(res['fit_flags'])}")


if __name__ == "__main__":
    main()
