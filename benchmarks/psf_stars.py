"""PSF mixtures fitted to noisy stars (``FitConfig.psf_s2n``; docs/decisions.md#psf-model): the size
and ellipticity errors of the mixture against the true PSF over many noise realisations, for the
mixture-plus-flat EM (``fit_star_mixture``, what the fits use; also with the sky known, 0, as the
simulated star's is) and, for contrast, the plain EM with negative pixels clipped
(``fit_psf_mixture`` on the noisy star); and the cost per fit. Prints a Markdown table. Not a test.

    NUMBA_NUM_THREADS=1 python benchmarks/psf_stars.py [--n 100] [--s2n 1000 300 100]
        [--cases lsst-kolmogorov euclid-airy lsst-gaussian] [--variants ...] [--pedestal-sigmas 3] [--tol 1e-8]
        [--clock wall|cpu]

Errors as ``fitter_psf`` records them (adaptive moments, GalSim HSM, of the unit-flux mixture's
image and of the true PSF image on the same grid): T_err = (sigma_model / sigma_true)^2 - 1,
e_err = g_model - g_true. Stars: ``star_image`` (matched-filter S/N), realisation k of a case
drawn from ``galaxy_rng(1, k, "psf_star:<survey>")`` as the fits draw galaxy k's star. The
noiseless fit's errors (the mixture's own misfit, the floor the noisy fits scatter about) are
printed with each case. The same stars for every variant; flagged fits (``PSF_FLAG_*``) are
counted and left out of the means.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from shapecube.fit import psf as P
from shapecube.sim.psf import psf_image
from shapecube.sim.seeds import galaxy_rng
from shapecube.sim.survey import EUCLID, LSST

CASES = {
    "lsst-kolmogorov": (LSST.replace(psf_profile="kolmogorov"), 3),
    "euclid-airy": (EUCLID.replace(psf_profile="airy"), 3),
    "lsst-gaussian": (LSST, 1),
}


def _errors(mix, truth, h, ref):
    if mix.flags:
        return math.nan, math.nan, math.nan
    s, g1, g2 = P._adaptive(mix.image(truth.shape, h), h)
    return (s / ref[0]) ** 2 - 1.0, g1 - ref[1], g2 - ref[2]


def _summary(rows):
    """(mean, standard error, sd) of T_err, e1_err, e2_err over the unflagged rows, and the flagged count."""
    a = np.asarray(rows, dtype=float)
    ok = np.all(np.isfinite(a), axis=1)
    a = a[ok]
    m, s = a.mean(axis=0), a.std(axis=0, ddof=1)
    return m, s / math.sqrt(len(a)), s, int((~ok).sum())


VARIANTS = {
    "flat EM": lambda star, h, ng, tol: P.fit_star_mixture(star, h, ng, tol=tol)[0],
    "flat EM, sky known": lambda star, h, ng, tol: P.fit_star_mixture(star, h, ng, tol=tol, sky=0.0)[0],
    "clipped EM": lambda star, h, ng, tol: P.fit_psf_mixture(star, h, ng, tol=tol),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--s2n", type=float, nargs="+", default=[1000.0, 300.0, 100.0])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--pedestal-sigmas", type=float, default=None, help="the pedestal's margin (default: the module's)")
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="ms/fit as wall time (perf_counter) or CPU time (process_time: a shared machine)")
    args = ap.parse_args(argv)
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    if args.pedestal_sigmas is not None:
        P._PEDESTAL_SIGMAS = args.pedestal_sigmas
    print(f"pedestal: -min(I) + {P._PEDESTAL_SIGMAS} robust sigmas; tol {args.tol:g}; {args.n} stars per row; "
          f"oversample 1 (FitConfig.psf_oversample's default); ms/fit: {args.clock} time")
    print("\n| PSF | S/N | fit | T_err mean +- se | T_err sd | e1_err mean +- se | e1_err sd | e2_err mean +- se "
          "| e2_err sd | flagged | ms/fit | iterations (median, max) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        survey, ng = CASES[case]
        h = survey.pixel_scale
        truth = psf_image(survey, None)
        ref = P._adaptive(truth, h)
        P.fit_star_mixture(truth, h, ng)  # compile
        floor = _errors(P.fit_psf_mixture(truth, h, ng), truth, h, ref)
        print(f"| {case}, {ng} G | noiseless | EM | {floor[0]:+.4f} | | {floor[1]:+.1e} | | {floor[2]:+.1e} | | | | |")
        for s2n in args.s2n:
            stars = [P.star_image(truth, s2n, galaxy_rng(1, k, f"psf_star:{survey.name}")) for k in range(args.n)]
            for name in args.variants:
                rows, t, its = [], [], []
                for star in stars:
                    t0 = clock()
                    mix = VARIANTS[name](star, h, ng, args.tol)
                    t.append(clock() - t0)
                    its.append(mix.niter)
                    rows.append(_errors(mix, truth, h, ref))
                m, se, sd, nflag = _summary(rows)
                print(f"| {case}, {ng} G | {s2n:g} | {name} | {m[0]:+.4f} +- {se[0]:.4f} | {sd[0]:.4f} | "
                      f"{m[1]:+.4f} +- {se[1]:.4f} | {sd[1]:.4f} | {m[2]:+.4f} +- {se[2]:.4f} | {sd[2]:.4f} | "
                      f"{nflag}/{len(rows)} | {1e3 * np.median(t):.0f} | {int(np.median(its))}, {max(its)} |", flush=True)


if __name__ == "__main__":
    main()
