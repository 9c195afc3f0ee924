"""Whole-galaxy A/B of two shapecube versions in one process (not a test).

    NUMBA_NUM_THREADS=1 python benchmarks/bench_galaxy_ab.py --ref-src DIR [--n 4] [--psf mix3|gauss]
        [--samplers emcee,stretch,stretch-da]

DIR: the ``src`` folder of another version (``git archive <commit> src | tar -x -C /tmp/ref``, then
``--ref-src /tmp/ref/src``). Its ``shapecube`` package is copied into a temporary folder as
``shapecube_ref`` (its absolute imports rewritten), so both versions run in one process: per
galaxy of ``compare_ngmix_psf.choose_galaxies`` and sampler, the three fits (LSST, Euclid, joint;
``fit_one`` with the paper's 50 walkers x (300 + 200)) of the reference and of this tree, in
alternating order, CPU seconds (``time.process_time``). PSFs: the 3-Gaussian EM fits of the
realistic PSFs (``--psf mix3``, as compare_ngmix_psf.py) or each survey's round Gaussian. Also
says whether the posterior-mean e of every fit is identical between the versions.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/
from compare_ngmix import FITS  # noqa: E402
from compare_ngmix_psf import SURVEYS, choose_galaxies  # noqa: E402

import shapecube.fit.batch as this_batch  # noqa: E402
from shapecube.fit.config import FitConfig  # noqa: E402
from shapecube.fit.gmix.psfmix import PsfMixture  # noqa: E402
from shapecube.fit.psf import fit_psf_mixture  # noqa: E402
from shapecube.sim.psf import psf_image  # noqa: E402


def reference_package(src: str):
    tmp = Path(tempfile.mkdtemp(prefix="shapecube-refpkg-"))
    dst = tmp / "shapecube_ref"
    shutil.copytree(Path(src) / "shapecube", dst, ignore=shutil.ignore_patterns("__pycache__"))
    pat = re.compile(r"\b(from|import) shapecube(\.|\s|$)", re.M)
    for f in dst.rglob("*.py"):
        f.write_text(pat.sub(r"\1 shapecube_ref\2", f.read_text()))
    sys.path.insert(0, str(tmp))
    import shapecube_ref.fit.batch as rb
    import shapecube_ref.fit.config as rc
    import shapecube_ref.fit.gmix.psfmix as rp

    return rb, rc, rp


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref-src", required=True)
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--psf", choices=["mix3", "gauss"], default="mix3")
    ap.add_argument("--samplers", default="emcee,stretch,stretch-da")
    ap.add_argument("--seed", type=int, default=20190101)
    args = ap.parse_args()
    rb, rc, rp = reference_package(args.ref_src)
    samplers = args.samplers.split(",")
    gals = choose_galaxies(args.n, args.seed)
    if args.psf == "mix3":
        psfs = {s: fit_psf_mixture(psf_image(sv), sv.pixel_scale, 3) for s, sv in SURVEYS.items()}
    else:
        psfs = {s: PsfMixture.gaussian(sv.psf_sigma) for s, sv in SURVEYS.items()}
    versions = {"reference": (rb, rc.FitConfig(psf_ngauss=3),
                              {s: rp.PsfMixture(p.weights, p.centres, p.covariances) for s, p in psfs.items()}),
                "this tree": (this_batch, FitConfig(psf_ngauss=3), psfs)}

    def run(name, sampler, g, **kw):
        mod, cfg, ps = versions[name]
        cfg = cfg.replace(sampler=sampler, **kw)
        t0 = time.process_time()
        e = [mod.fit_one({k: g["images"][k] for k in names}, {k: g["weights"][k] for k in names}, g["e_lensed"],
                         g["index"], args.seed, fit, cfg, SURVEYS, psfs=ps)["e"] for fit, names in FITS.items()]
        return time.process_time() - t0, np.array(e)

    for sm in samplers:  # warm-up: compiles
        for name in versions:
            run(name, sm, gals[0], nwalkers=12, nburn=2, nsteps=2, thin=1)
    load0 = os.getloadavg()[0]
    t = {(v, sm): [] for v in versions for sm in samplers}
    same = True
    for gi, g in enumerate(gals):
        for sm in samplers:
            e = {}
            for name in (list(versions) if gi % 2 == 0 else list(versions)[::-1]):
                dt, e[name] = run(name, sm, g)
                t[(name, sm)].append(dt)
            same &= bool(np.array_equal(e["reference"], e["this tree"], equal_nan=True))
    print(f"{args.psf} PSFs, {args.n} galaxies (seed {args.seed}), load average {load0:.2f} -> "
          f"{os.getloadavg()[0]:.2f}; posterior-mean e of every fit identical: {same}\n")
    print("| sampler | reference s / galaxy | this tree s / galaxy | speed-up (totals) | per galaxy |")
    print("|---|---|---|---|---|")
    for sm in samplers:
        a, b = np.array(t[("reference", sm)]), np.array(t[("this tree", sm)])
        print(f"| {sm} | {a.mean():.3f} | {b.mean():.3f} | {a.sum() / b.sum():.3f} | "
              + ", ".join(f"{x:.2f}" for x in a / b) + " |")


if __name__ == "__main__":
    main()
