"""What single-survey errors would the paper's N_eff gains need? (sensitivity.md, "N_eff")

On a finished run: robust delta_e per galaxy from the precision calibration (grid --grid),
then the single-survey errors are scaled, delta_e^L -> kL delta_e^L and delta_e^E -> kE
delta_e^E (their S/N divided by the same factors, for the S/N > 10 cut), the combination is
taken as the inverse-variance one, 1/delta_c^2 = 1/delta_L^2 + 1/delta_E^2 (S/N in quadrature),
and the N_eff gains of the combination over each survey at 24.25 <= m <= 24.75 and 24.5-25.2 are
recomputed. kL = kE = 1 with the inverse-variance combination is the row to compare with the
run's own catcomb and jointpix numbers. This is a scaling model (noise-dominated errors scale
as 1/S/N), not a simulation: it says which error level the paper's gains imply, not why.

Usage: python neff_scale.py STORE [--grid 14 5] [--out neff_scale.csv]
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from shapecube.analysis.calibration import calibrate, with_delta_e
from shapecube.analysis.grids import grid_edges
from shapecube.store.group import open_cube

SIG = 0.28


def gain(a, b):
    return a / b - 1 if b > 0 else np.nan


def neff_sum(de, s2n, good):
    t = SIG**2 / (de**2 + SIG**2)
    return float(np.where(good & (s2n > 10) & np.isfinite(t), t, 0.0).sum())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("store")
    ap.add_argument("--grid", type=int, nargs=2, default=(14, 5))
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    sub = open_cube(a.store)[["mag", "size", "g_true", "e_true", "e", "e_err", "s2n", "fit_flags"]].compute()
    edges = grid_edges("precision", sub["mag"].values, sub["size"].values, *a.grid)
    ds = with_delta_e(sub, calibrate(sub, edges=edges))
    mag = ds["mag"].values
    de = {m: ds["delta_e"].sel({"method": m}).values for m in ("lsst", "euclid", "catcomb", "jointpix")}
    s2n = {m: ds["s2n"].sel({"method": m}).values for m in ("lsst", "euclid", "catcomb", "jointpix")}
    good = {m: ds["fit_flags"].sel({"method": m}).values == 0 for m in de}
    rows = []
    for lo, hi in ((24.25, 24.75), (24.5, 25.2)):
        w = (mag >= lo) & (mag <= hi)
        n_tot = int(w.sum())
        # the run itself
        own = {m: neff_sum(de[m][w], np.nan_to_num(s2n[m][w], nan=np.hypot(s2n["lsst"][w], s2n["euclid"][w]))
                           if m == "catcomb" else s2n[m][w], good[m][w]) for m in de}
        rows.append({"window": f"{lo}-{hi}", "kL": "run", "kE": "run", "n_tot": n_tot,
                     **{f"neff/ntot {m}": own[m] / max(n_tot, 1) for m in de},
                     "gain cc vs lsst": gain(own["catcomb"], own["lsst"]),
                     "gain cc vs euclid": gain(own["catcomb"], own["euclid"]),
                     "gain jp vs lsst": gain(own["jointpix"], own["lsst"]),
                     "gain jp vs euclid": gain(own["jointpix"], own["euclid"])})
        for kL in (1.0, 1.5, 2.0, 2.5, 3.0, 4.0):
            for kE in (1.0, 1.5, 2.0, 2.5, 3.0):
                dL, dE = kL * de["lsst"][w], kE * de["euclid"][w]
                sL, sE = s2n["lsst"][w] / kL, s2n["euclid"][w] / kE
                gL, gE = good["lsst"][w], good["euclid"][w]
                with np.errstate(divide="ignore", invalid="ignore"):
                    ivar = np.where(gL, 1 / dL**2, 0) + np.where(gE, 1 / dE**2, 0)
                    dC = 1 / np.sqrt(ivar)
                sC = np.hypot(np.where(gL, sL, 0), np.where(gE, sE, 0))
                nL, nE = neff_sum(dL, sL, gL), neff_sum(dE, sE, gE)
                nC = neff_sum(dC, sC, gL | gE)
                rows.append({"window": f"{lo}-{hi}", "kL": kL, "kE": kE, "n_tot": n_tot,
                             "neff/ntot lsst": nL / max(n_tot, 1), "neff/ntot euclid": nE / max(n_tot, 1),
                             "neff/ntot catcomb": nC / max(n_tot, 1),
                             "gain cc vs lsst": gain(nC, nL), "gain cc vs euclid": gain(nC, nE)})
    df = pd.DataFrame(rows)
    pd.set_option("display.width", 200)
    print(df.round(3).to_string(index=False))
    if a.out:
        df.round(4).to_csv(a.out, index=False)


if __name__ == "__main__":
    main()
