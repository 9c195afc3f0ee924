"""Global multiplicative and additive shear bias per method, with bootstrap errors, of the
realistic-PSF study's stores (docs/results/realistic-psf.md), and each store's difference from a
reference store of the same galaxies (paired: the same bootstrap indices for both).

Per method and component a = 1, 2: the weighted least-squares line y_a = (1 + m_a) g_a + c_a
over the galaxies, with y = e - e_true (the estimate minus the intrinsic ellipticity, as the
package's accuracy calibration: ``shapecube.analysis.calibration_kernels``), g the applied
shear and the weight w = 1 / (sigma_sn^2 + Delta_e^2) (sigma_sn = 0.25), galaxies with
fit_flags == 0 and finite e only (a galaxy that fails any method is dropped from every method
of that store, so the methods compare the same galaxies). m = (m_1 + m_2) / 2. With a PSF
ellipticity (psf_e1, 0) the additive bias expected is c_1 = alpha psf_e1: alpha = c_1 / psf_e1.
Errors: standard deviation over B bootstrap resamplings of the galaxies (seed 0).

Usage: python bias.py [--ref STORE] [--bootstrap B] [--csv OUT.csv] LABEL=STORE ...
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from shapecube.analysis.calibration_kernels import wls_line
from shapecube.schema import METHODS, SIGMA_SN
from shapecube.store.group import open_cube


def arrays(path):
    ds = open_cube(path)
    e = ds["e"].transpose("galaxy", "method", "component").values
    err = ds["e_err"].transpose("galaxy", "method").values
    flags = ds["fit_flags"].transpose("galaxy", "method").values
    g = ds["g_true"].transpose("galaxy", "component").values
    et = ds["e_true"].transpose("galaxy", "component").values
    methods = [str(m) for m in ds["method"].values]
    sim = json.loads(ds.attrs["simulation_config"])
    psf_e1 = {s: float(sim[s].get("psf_e1", 0.0)) for s in ("lsst", "euclid")}
    good = np.all((flags == 0) & np.isfinite(e).all(axis=2) & np.isfinite(err), axis=1)
    return dict(e=e, err=err, g=g, et=et, good=good, methods=methods, psf_e1=psf_e1, n=len(g))


def mc(a, idx):
    """m (mean of the two components), c1, c2 per method for the galaxies idx (with repeats)."""
    good = a["good"][idx]
    idx = idx[good]
    out = np.empty((len(a["methods"]), 3))
    for k in range(len(a["methods"])):
        w = 1.0 / (SIGMA_SN**2 + a["err"][idx, k] ** 2)
        ms, cs = [], []
        for c in range(2):
            y = a["e"][idx, k, c] - a["et"][idx, c]
            slope, icpt, *_ = wls_line(a["g"][idx, c], y, 1.0 / np.sqrt(w))
            ms.append(slope - 1.0)
            cs.append(icpt)
        out[k] = (np.mean(ms), cs[0], cs[1])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stores", nargs="+", help="LABEL=STORE")
    ap.add_argument("--ref", default=None, help="LABEL of the reference store for the paired differences")
    ap.add_argument("--bootstrap", type=int, default=100)
    ap.add_argument("--csv", default=None)
    args = ap.parse_args(argv)
    runs = {}
    for s in args.stores:
        label, _, path = s.partition("=")
        runs[label] = arrays(path)
    n = min(a["n"] for a in runs.values())
    rng = np.random.default_rng(0)
    boots = [rng.integers(0, n, n) for _ in range(args.bootstrap)]
    full = np.arange(n)
    rows = []
    est = {lab: (mc(a, full), np.array([mc(a, b) for b in boots])) for lab, a in runs.items()}
    print(f"{n} galaxies per store (the first n of each), {args.bootstrap} bootstrap resamplings; "
          f"m = mean of m1, m2; alpha = c1 / psf_e1 (LSST's psf_e1 for lsst, Euclid's for euclid)\n")
    hdr = "| run | good | " + " | ".join(f"{m}: m | {m}: c1 | {m}: c2" for m in METHODS) + " |"
    print(hdr)
    print("| --- | --- |" + " --- | --- | --- |" * len(METHODS))
    for lab, (v, b) in est.items():
        a = runs[lab]
        sd = b.std(axis=0, ddof=1)
        cells = []
        for m in METHODS:
            k = a["methods"].index(m)
            cells += [f"{v[k, 0]:+.4f} ± {sd[k, 0]:.4f}", f"{v[k, 1]:+.5f} ± {sd[k, 1]:.5f}",
                      f"{v[k, 2]:+.5f} ± {sd[k, 2]:.5f}"]
            rows.append(dict(run=lab, method=m, m=v[k, 0], m_err=sd[k, 0], c1=v[k, 1], c1_err=sd[k, 1],
                             c2=v[k, 2], c2_err=sd[k, 2], n_good=int(a["good"][:n].sum())))
        print(f"| {lab} | {int(a['good'][:n].sum())} | " + " | ".join(cells) + " |")
    if args.ref:
        rv, rb = est[args.ref]
        print(f"\nPaired differences from `{args.ref}` (same galaxies, same bootstrap indices):\n")
        print("| run | " + " | ".join(f"{m}: dm | {m}: dc1" for m in METHODS) + " |")
        print("| --- |" + " --- | --- |" * len(METHODS))
        for lab, (v, b) in est.items():
            if lab == args.ref:
                continue
            d, db = v - rv, (b - rb).std(axis=0, ddof=1)
            cells = []
            for m in METHODS:
                k = runs[lab]["methods"].index(m)
                cells += [f"{d[k, 0]:+.4f} ± {db[k, 0]:.4f}", f"{d[k, 1]:+.5f} ± {db[k, 1]:.5f}"]
                rows.append(dict(run=lab, method=m, ref=args.ref, dm=d[k, 0], dm_err=db[k, 0], dc1=d[k, 1],
                                 dc1_err=db[k, 1]))
            print(f"| {lab} | " + " | ".join(cells) + " |")
    if args.csv:
        import pandas as pd

        pd.DataFrame(rows).to_csv(args.csv, index=False)


if __name__ == "__main__":
    main()
