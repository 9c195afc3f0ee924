"""A/B of the MCMC log-posterior kernel, two versions in one process (not a test).

    NUMBA_NUM_THREADS=1 python benchmarks/bench_kernel_ab.py --ref-src DIR [--galaxies 12]
        [--rounds 7] [--reps 40]

DIR: the ``src`` folder of another shapecube version (``git archive <commit> src | tar -x -C
/tmp/ref``, then ``--ref-src /tmp/ref/src``). Its ``gmix/{mixture,prior,likelihood}.py`` are
copied into a temporary package and imported beside this tree's, so both kernels run in one
process, interleaved. Per galaxy of the real COSMOS mix (seed 20190101) and fit (LSST, Euclid,
joint): a batch of 25 walkers drawn from Normal(LM point, LM covariance), as the sampler calls
it, ``logpost_batch(..., tol=MCMC_LOGL_TOL)`` called ``--reps`` (40) times from numba (no
dispatch overhead), best of ``--rounds`` (7) rounds, microseconds per evaluation (CPU time of
the process, ``time.process_time``: on a shared machine the wall clock also counts other
processes' time slices); the two
versions alternate which runs first in a round (on a shared machine the second of a pair was
measured ~10% faster with both versions the same code). The speed-up column: mean, median and
range over the galaxies of the per-galaxy ratio. Also checks that both versions stay within
the truncation bound of the exact (tol = 0) log-posterior of this tree.

``--npsf3``: also times this tree with each stamp's round PSF replaced by a 3-Gaussian round
mixture of the same T (``PSF3_SPLIT``: weights 0.5, 0.3, 0.2 at 0.6, 1.0, 1.9 times the variance,
rescaled) on the same walkers, interleaved in the same rounds, and prints its cost relative to
the one-Gaussian PSF.

``--realistic-psf``: both versions fit through the 3-Gaussian mixtures of the realistic PSFs
(``fit_psf_mixture`` of LSST's Kolmogorov and Euclid's Airy PSF images, as
``compare_ngmix_psf.py``), on the same stamps; the reference must know mixture PSFs (868577a on).
The speed-up column is then also given as the median over interleaved rounds of the paired
per-round ratio (robust to a load that changes between rounds).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np
from machine import cpu_model  # benchmarks/machine.py
from numba import njit

from shapecube.fit.config import MCMC_LOGL_TOL, FitConfig, make_stampset
from shapecube.fit.gmix.likelihood import logpost_batch
from shapecube.fit.lm import _lm_on_stampset, start_point
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
FITS = {"lsst": ["lsst"], "euclid": ["euclid"], "joint": ["lsst", "euclid"]}


def reference_kernel(src: str):
    """logpost_batch of the version in ``src`` (its gmix kernels as a temporary package) and
    the number of geoms columns it expects."""
    tmp = Path(tempfile.mkdtemp(prefix="shapecube-ref-"))
    pkg = tmp / "ref_gmix"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in ("mixture", "prior", "likelihood"):
        gmix = next(g for g in (Path(src) / "shapecube" / "fit" / "gmix", Path(src) / "shapecube" / "gmix") if g.is_dir())
        shutil.copy(gmix / f"{name}.py", pkg / f"{name}.py")
    sys.path.insert(0, str(tmp))
    from ref_gmix.likelihood import logpost_batch as ref
    from ref_gmix.mixture import NGEOM

    return ref, NGEOM


def reference_geoms(geoms, ref_ngeom):
    """This tree's ``geoms`` for a reference version: the first ``ref_ngeom`` columns, and where
    the reference predates the mixture PSF (its column 6 the round PSF's per-axis variance,
    ``G_PSF_VAR``, where this tree holds the number of PSF Gaussians) that variance: the Ixx of
    this tree's one-Gaussian, round, centred PSF."""
    from shapecube.fit.gmix.mixture import G_NPSF, G_PSF, NGEOM, PSF_DX, PSF_DY, PSF_IXX, PSF_IXY, PSF_IYY

    ref = np.array(geoms[:, :ref_ngeom], order="C")  # a copy (a 1-row slice counts as contiguous)
    if ref_ngeom < NGEOM:
        psf = geoms[:, G_PSF:G_PSF + PSF_IYY + 1]
        if not (np.all(geoms[:, G_NPSF] == 1) and np.all(psf[:, PSF_IXX] == psf[:, PSF_IYY])
                and np.all(psf[:, [PSF_IXY, PSF_DX, PSF_DY]] == 0)):
            raise SystemExit("the reference kernel knows only round Gaussian PSFs")
        ref[:, G_NPSF] = psf[:, PSF_IXX]
    return ref


#: ``--npsf3``'s round 3-Gaussian PSF: weights and variance scales (rescaled to keep T)
PSF3_SPLIT = ((0.5, 0.6), (0.3, 1.0), (0.2, 1.9))


def three_gaussian_geoms(ss):
    """``ss.geoms`` with each stamp's one round Gaussian (variance v) replaced by PSF3_SPLIT."""
    from shapecube.fit.gmix import PsfMixture, StampSet

    norm = sum(w * f for w, f in PSF3_SPLIT)
    psfs = []
    for p in ss.psfs:
        v = p.covariances[0, 0]
        psfs.append(PsfMixture([w for w, _ in PSF3_SPLIT], np.zeros((3, 2)),
                               [(v * f / norm, 0.0, v * f / norm) for _, f in PSF3_SPLIT]))
    imgs = [ss.data[ss.offsets[s]:ss.offsets[s + 1]].reshape(ss.shapes[s]) for s in range(len(ss.shapes))]
    wts = [ss.wts[ss.offsets[s]:ss.offsets[s + 1]].reshape(ss.shapes[s]) for s in range(len(ss.shapes))]
    return StampSet(imgs, wts, ss.pixel_scales, psfs=psfs, model=ss.model).geoms


def looped(f):
    @njit
    def loop(reps, x, data, wts, geoms, pk, fk, prior, tol, out):
        for _ in range(reps):
            f(x, data, wts, geoms, pk, fk, prior, tol, out)

    return loop


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref-src", required=True)
    ap.add_argument("--galaxies", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--reps", type=int, default=40)
    ap.add_argument("--npsf3", action="store_true")
    ap.add_argument("--realistic-psf", action="store_true")
    args = ap.parse_args()
    import shapecube as sc

    ref, ref_ngeom = reference_kernel(args.ref_src)
    kernels = {"reference": looped(ref), "this tree": looped(logpost_batch)}
    if args.npsf3:
        kernels["this tree, 3-Gaussian PSF"] = kernels["this tree"]
    n = args.galaxies
    cube = sc.simulate(n, seed=20190101, chunk=n).compute()
    ims = {s: cube[f"image_{s}"].values.astype(np.float64) for s in SURVEYS}
    wts = {s: cube[f"weight_{s}"].values.astype(np.float64) for s in SURVEYS}
    e0 = cube["e_lensed"].values
    cfg = FitConfig()
    psfs = None
    if args.realistic_psf:
        from shapecube.fit.psf import fit_psf_mixture
        from shapecube.sim.psf import psf_image

        real = {"lsst": LSST.replace(psf_profile="kolmogorov"), "euclid": EUCLID.replace(psf_profile="airy")}
        psfs = {s: fit_psf_mixture(psf_image(sv), sv.pixel_scale, 3) for s, sv in real.items()}
    rows = []
    rows3 = []
    paired = {}
    load0 = os.getloadavg()[0]
    for fit, names in FITS.items():
        t = {k: [] for k in kernels}
        worst = {k: 0.0 for k in ("reference", "this tree")}
        for g in range(n):
            ss = make_stampset({s: ims[s][g] for s in names}, {s: wts[s][g] for s in names}, SURVEYS, cfg, psfs=psfs)
            p, c, _ = _lm_on_stampset(ss, start_point(ss, e0[g]), cfg)
            try:
                x = p + np.random.default_rng(g).standard_normal((25, 6)) @ np.linalg.cholesky(c).T
            except (np.linalg.LinAlgError, ValueError):
                continue
            exact = ss.log_posterior(x)
            geoms = {"reference": reference_geoms(ss.geoms, ref_ngeom), "this tree": ss.geoms}
            if args.npsf3:
                geoms["this tree, 3-Gaussian PSF"] = three_gaussian_geoms(ss)
            out = np.empty(25)
            best = {k: np.inf for k in kernels}
            for k, f in kernels.items():
                f(1, x, ss.data, ss.wts, geoms[k], ss.pk, ss.fk, ss.prior_arr, MCMC_LOGL_TOL, out)
                if k not in worst:
                    continue
                fin = np.isfinite(exact)
                worst[k] = max(worst[k], float(np.max(np.abs(out[fin] - exact[fin]), initial=0.0)))
            order = list(kernels.items())
            rt = {k: [] for k in kernels}
            for rnd in range(args.rounds):
                for k, f in order[::-1] if rnd % 2 else order:
                    t0 = time.process_time()
                    f(args.reps, x, ss.data, ss.wts, geoms[k], ss.pk, ss.fk, ss.prior_arr, MCMC_LOGL_TOL, out)
                    rt[k].append(time.process_time() - t0)
                    best[k] = min(best[k], rt[k][-1])
            paired.setdefault(fit, []).extend(np.array(rt["reference"]) / np.array(rt["this tree"]))
            for k in kernels:
                t[k].append(best[k] / args.reps / 25 * 1e6)
        a, b = np.array(t["reference"]), np.array(t["this tree"])
        rows.append((fit, len(a), a.mean(), b.mean(), (a / b).mean(), np.median(a / b), (a / b).min(),
                     (a / b).max(), worst["reference"], worst["this tree"]))
        if args.npsf3:
            c = np.array(t["this tree, 3-Gaussian PSF"])
            rows3.append((fit, c.mean(), (c / b).mean(), np.median(c / b), (c / b).min(), (c / b).max()))
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, load average {load0:.2f} -> "
          f"{os.getloadavg()[0]:.2f}; {n} galaxies of the real mix, batches of 25 "
          f"walkers about the LM point, tol = {MCMC_LOGL_TOL:g}, best of {args.rounds} interleaved rounds of "
          f"{args.reps} calls\n")
    print("| fit | galaxies | reference µs / eval | this tree µs / eval | speed-up (mean, median, min-max per "
          "galaxy) | max abs(trunc - exact): reference / this tree |")
    print("| --- | --- | --- | --- | --- | --- |")
    for fit, ng, a, b, r, rmed, rmin, rmax, wa, wb in rows:
        print(f"| {fit} | {ng} | {a:.2f} | {b:.2f} | {r:.3f}, {rmed:.3f} ({rmin:.2f}-{rmax:.2f}) "
              f"| {wa:.1e} / {wb:.1e} |")
    if args.realistic_psf:
        print("\nPaired per-round ratio reference / this tree (median, quartiles, over galaxies x rounds):\n")
        for fit, v in paired.items():
            q = np.percentile(v, [25, 50, 75])
            print(f"- {fit}: {q[1]:.3f} ({q[0]:.3f}-{q[2]:.3f})")
    if rows3:
        print("\n| fit | 3-Gaussian PSF µs / eval | cost / 1-Gaussian PSF (mean, median, min-max per galaxy) |")
        print("| --- | --- | --- |")
        for fit, c, r, rmed, rmin, rmax in rows3:
            print(f"| {fit} | {c:.2f} | {r:.3f}, {rmed:.3f} ({rmin:.2f}-{rmax:.2f}) |")


if __name__ == "__main__":
    main()
