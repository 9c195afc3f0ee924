"""The 2^20 grid effect (issue 9 part 4): what mean shrinkage would the paper's 30 x 12 grid give
at 2^20 galaxies, given the per-cell shrinkage measured on a small run?

Method (docs/results/sensitivity.md, "The grid effect"):

1. Occupancy at 2^20 from the truth only: draw 2^20 galaxies from the embedded catalogue
   (``shapecube.sim.population.draw_population``, seed 1, no stamps), take the paper's grid edges
   (``grids.grid_edges("precision", ..., 30, 12)``) and count the galaxies per cell; keep the
   cells holding >= MIN_COUNT galaxies (20: the calibration needs one galaxy, two entries, per
   shear bin on average; 20 shear bins) and each cell's galaxy-mean true magnitude and log10 size.
2. A smooth model of the per-cell shrinkage: on a run's calibration (grid FIT_GRID), fit
   log(delta_e^D / delta_e^jointpix) of the populated cells as a polynomial of total degree
   DEGREE in (mean true magnitude, mean log10 size) of the cell, weighted by the cell's
   number of galaxies.
3. Prediction: evaluate the model at every kept 2^20 cell and average the ratios (the paper's
   "mean shrinkage" is the plain mean over cells). Cell centres outside the range of the fitted
   cells are clamped to it ("clamped"; the unclamped polynomial extrapolation is given too).
4. Check: fit on one random half of the run's galaxies, predict the other full-run grids'
   direct means (14 x 5 and the finer 30 x 12 of the run itself), compare with the direct
   values (each also with its own bootstrap error from compare).

Usage: python grid_effect.py STORE [--fit-grid 14 5] [--degree 2] [--out grid_effect.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from shapecube.analysis.calibration import calibrate
from shapecube.analysis.grids import cell_index, grid_edges
from shapecube.sim.population import draw_population
from shapecube.store.group import open_cube

METHODS = ("lsst", "euclid", "catcomb")
MIN_COUNT = 20


def cell_centres(mag, size, me, se):
    """(n_cells,) counts, mean mag, mean log10 size of galaxies per cell."""
    c = cell_index(mag, size, me, se)
    ok = c >= 0
    n_cells = (len(me) - 1) * (len(se) - 1)
    cnt = np.bincount(c[ok], minlength=n_cells).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        mm = np.bincount(c[ok], weights=mag[ok], minlength=n_cells) / cnt
        ls = np.bincount(c[ok], weights=np.log10(size[ok]), minlength=n_cells) / cnt
    return cnt, mm, ls


def design(m, ls, degree):
    cols = []
    for i in range(degree + 1):
        for j in range(degree + 1 - i):
            cols.append(((m - 24.0) ** i) * (ls + 0.5) ** j)
    return np.stack(cols, axis=-1)


def cal_cells(sub, edges):
    """Per-cell ratios and centres of a calibration of ``sub`` on ``edges``."""
    cal = calibrate(sub, edges=edges)
    mag, size = sub["mag"].values, sub["size"].values
    cnt, mm, ls = cell_centres(mag, size, *edges)
    de = cal["delta_e"].transpose("mag_bin", "size_bin", "method")
    out = {"count": cnt, "mag": mm, "logsize": ls}
    jp = de.sel({"method": "jointpix"}).values.ravel()
    for d in METHODS:
        out[d] = de.sel({"method": d}).values.ravel() / jp
    return out


def direct_mean(cells):
    return {d: float(np.nanmean(cells[d])) for d in METHODS}, int(np.isfinite(cells["lsst"]).sum())


class Model:
    def __init__(self, cells, degree):
        self.degree = degree
        self.coef = {}
        self.range = {}
        for d in METHODS:
            ok = np.isfinite(cells[d]) & (cells[d] > 0)
            X = design(cells["mag"][ok], cells["logsize"][ok], degree)
            w = np.sqrt(cells["count"][ok])
            y = np.log(cells[d][ok])
            self.coef[d] = np.linalg.lstsq(X * w[:, None], y * w, rcond=None)[0]
            self.range[d] = (cells["mag"][ok].min(), cells["mag"][ok].max(),
                             cells["logsize"][ok].min(), cells["logsize"][ok].max())

    def predict(self, d, m, ls, clamp=True):
        if clamp:
            lo_m, hi_m, lo_s, hi_s = self.range[d]
            m, ls = np.clip(m, lo_m, hi_m), np.clip(ls, lo_s, hi_s)
        return np.exp(design(m, ls, self.degree) @ self.coef[d])

    def mean_over(self, cnt, m, ls, min_count=MIN_COUNT, clamp=True):
        keep = cnt >= min_count
        return {d: float(self.predict(d, m[keep], ls[keep], clamp).mean()) for d in METHODS}, int(keep.sum())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("store")
    ap.add_argument("--fit-grid", type=int, nargs=2, default=(14, 5))
    ap.add_argument("--degree", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="seed of the half split")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()

    cube = open_cube(a.store)
    names = ["mag", "size", "g_true", "e_true", "e", "e_err", "fit_flags"]
    sub = cube[names].compute()
    n = sub.sizes["galaxy"]
    mag, size = sub["mag"].values, sub["size"].values
    res = {"store": a.store, "n_galaxies": n, "fit_grid": list(a.fit_grid), "degree": a.degree,
           "min_count": MIN_COUNT}

    # occupancy at 2^20 (truth only)
    pop = draw_population(2**20, 1)
    pe = grid_edges("precision", pop["mag"], pop["size"], 30, 12)
    pcnt, pm, pls = cell_centres(pop["mag"], pop["size"], *pe)
    res["paper_grid_2^20"] = {"size_range": [float(pe[1][0]), float(pe[1][-1])],
                             "mag_range": [float(pe[0][0]), float(pe[0][-1])],
                             "cells_ge": {str(k): int((pcnt >= k).sum()) for k in (1, 20, 45, 200, 1000)}}

    # direct values on the run
    fit_edges = grid_edges("precision", mag, size, *a.fit_grid)
    own30 = grid_edges("precision", mag, size, 30, 12)
    full_fit = cal_cells(sub, fit_edges)
    try:
        full_30 = cal_cells(sub, own30)
    except Exception:  # fewer than 360 x 20 galaxies: use the fit grid in its place
        full_30 = full_fit
    res["direct"] = {f"{a.fit_grid[0]}x{a.fit_grid[1]}": direct_mean(full_fit),
                     "30x12 (run's own edges)": direct_mean(full_30)}
    # paper's 2^20 edges applied to the run's galaxies (cells with >= 20 of the run's galaxies)
    try:
        run_on_paper = cal_cells(sub, pe)
        res["direct"]["30x12 (2^20 edges)"] = direct_mean(run_on_paper)
    except Exception as err:  # too few galaxies inside
        res["direct"]["30x12 (2^20 edges)"] = str(err)

    # model from the full run -> 2^20 prediction
    model = Model(full_fit, a.degree)
    res["prediction_2^20"] = {
        "clamped": model.mean_over(pcnt, pm, pls),
        "unclamped": model.mean_over(pcnt, pm, pls, clamp=False),
        "clamped, cells >= 200": model.mean_over(pcnt, pm, pls, min_count=200),
    }
    # the same model on the run's own grids (what the model says the run's direct means are)
    cf, mf, lf = full_fit["count"], full_fit["mag"], full_fit["logsize"]
    c30, m30, l30 = full_30["count"], full_30["mag"], full_30["logsize"]
    res["model_on_run"] = {f"{a.fit_grid[0]}x{a.fit_grid[1]}": model.mean_over(cf, np.nan_to_num(mf), np.nan_to_num(lf)),
                           "30x12 (run's own edges)": model.mean_over(c30, np.nan_to_num(m30), np.nan_to_num(l30))}

    # check: fit on a random half, predict the full run's direct means
    rng = np.random.default_rng(a.seed)
    half = np.sort(rng.permutation(n)[: n // 2])
    other = np.setdiff1d(np.arange(n), half)
    cells_half = cal_cells(sub.isel(galaxy=half), fit_edges)
    mh = Model(cells_half, a.degree)
    cells_other = cal_cells(sub.isel(galaxy=other), fit_edges)
    res["check"] = {
        "fit on half A (fit grid), predicted full-run fit-grid mean": mh.mean_over(cf, np.nan_to_num(mf), np.nan_to_num(lf)),
        "fit on half A, predicted full-run 30x12 mean": mh.mean_over(c30, np.nan_to_num(m30), np.nan_to_num(l30)),
        "fit on half A, predicted 2^20 mean (clamped)": mh.mean_over(pcnt, pm, pls),
        "direct, half A (fit grid)": direct_mean(cells_half),
        "direct, half B (fit grid)": direct_mean(cells_other),
    }
    text = json.dumps(res, indent=1, default=float)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")




# ------------------------------------------------------------------------------------------
# Second estimator ("hybrid") and the noise bias of a mean of per-cell ratios
# ------------------------------------------------------------------------------------------
def raw_cells(sub, edges, idx=None, n_bootstrap=20):
    """Per-cell ratios on ``edges`` from calibrate_arrays (no minimum-size refusal), optionally
    on the galaxies ``idx`` only; plus the median per-galaxy fitter-error ratio per cell."""
    from shapecube.analysis.calibration_kernels import calibrate_arrays

    s = sub if idx is None else sub.isel(galaxy=idx)
    mag, size = s["mag"].values, s["size"].values
    me, se = edges
    cell = cell_index(mag, size, me, se)
    n_cells = (len(me) - 1) * (len(se) - 1)
    meth = ["lsst", "euclid", "catcomb", "jointpix"]
    e = s["e"].sel({"method": meth}).transpose("galaxy", "method", "component").values
    err = s["e_err"].sel({"method": meth}).transpose("galaxy", "method").values
    good = np.isfinite(e).all(-1) & np.isfinite(err) & (s["fit_flags"].sel({"method": meth}).transpose("galaxy", "method").values == 0)
    out = calibrate_arrays(cell, s["g_true"].transpose("galaxy", "component").values,
                           s["e_true"].transpose("galaxy", "component").values, e, err, good, n_cells,
                           n_bootstrap=n_bootstrap)
    de = out["delta_e"]
    res = {"count": np.bincount(cell[cell >= 0], minlength=n_cells).astype(float)}
    for k, d in enumerate(meth[:3]):
        res[d] = de[:, k] / de[:, 3]
        lr = np.log(err[:, k] / err[:, 3])
        med = np.full(n_cells, np.nan)
        for c in np.unique(cell[cell >= 0]):
            v = lr[(cell == c) & np.isfinite(lr)]
            if v.size:
                med[c] = np.median(v)
        res[f"{d}_errratio"] = med
    return res


def hybrid_mean(cells, keep, model=None, centres=None):
    """Mean over the ``keep`` cells: the direct ratio where the cells hold a calibration, else
    exp(a + b * median log fitter-error ratio) with (a, b) fitted on the direct cells, else the
    smooth model (clamped) at the cell centre. Returns ({method: mean}, {how: n_cells})."""
    out, how = {}, {}
    for d in METHODS:
        r = cells[d].copy()
        direct = np.isfinite(r) & (r > 0)
        x = cells[f"{d}_errratio"]
        fit = direct & np.isfinite(x)
        b, a = np.polyfit(x[fit], np.log(r[fit]), 1, w=np.sqrt(cells["count"][fit]))
        proxy = ~direct & np.isfinite(x)
        r[proxy] = np.exp(a + b * x[proxy])
        rest = ~direct & ~proxy
        if model is not None:
            m, ls = centres
            r[rest] = model.predict(d, np.nan_to_num(m[rest]), np.nan_to_num(ls[rest]))
        sel = keep & np.isfinite(r)
        out[d] = float(r[sel].mean())
        bounds = {}
        for v in (1.0, 2.0, 3.0):  # the cells without any run galaxy set to v instead
            rb = r.copy()
            rb[rest] = v
            bounds[f"no-galaxy cells = {v}"] = float(rb[keep].mean())
        how[d] = {"bounds": bounds, "mean size of no-galaxy cells (arcsec)":
                  float(10 ** np.mean(centres[1][keep & rest])) if centres is not None and (keep & rest).any() else None,
                  "direct": int((keep & direct).sum()), "fitter-error proxy": int((keep & proxy).sum()),
                  "smooth model": int((keep & rest & np.isfinite(r)).sum()), "a": float(a), "b": float(b)}
    return out, how


def hybrid_main():
    ap = argparse.ArgumentParser()
    ap.add_argument("store")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    sub = open_cube(a.store)[["mag", "size", "g_true", "e_true", "e", "e_err", "fit_flags"]].compute()
    n = sub.sizes["galaxy"]
    pop = draw_population(2**20, 1)
    pe = grid_edges("precision", pop["mag"], pop["size"], 30, 12)
    pcnt, pm, pls = cell_centres(pop["mag"], pop["size"], *pe)
    keep = pcnt >= MIN_COUNT
    res = {"store": a.store, "grid": "30 x 12, edges of 2^20 draws (seed 1)", "kept cells": int(keep.sum())}
    full = raw_cells(sub, pe)
    smooth = Model(cal_cells(sub, grid_edges("precision", sub["mag"].values, sub["size"].values, 14, 5)), 2)
    res["run direct (cells with >= 20 of the run)"] = direct_mean(full)
    res["2^20 hybrid prediction"] = hybrid_mean(full, keep, smooth, (pm, pls))
    # noise bias of the mean of ratios: halves vs full on the common cells (Richardson: bias ~ 1/N)
    rng = np.random.default_rng(a.seed)
    perm = rng.permutation(n)
    A, B = np.sort(perm[: n // 2]), np.sort(perm[n // 2:])
    hA, hB = raw_cells(sub, pe, A), raw_cells(sub, pe, B)
    bias = {}
    for d in METHODS:
        common = np.isfinite(full[d]) & np.isfinite(hA[d]) & np.isfinite(hB[d])
        f, h = full[d][common].mean(), 0.5 * (hA[d][common].mean() + hB[d][common].mean())
        bias[d] = {"cells": int(common.sum()), "full": float(f), "halves": float(h),
                   "noise-free (2 full - halves)": float(2 * f - h)}
    res["noise bias, common direct cells"] = bias
    # check: from half A alone, predict the full run's direct mean over the full run's direct cells
    fullcells = np.isfinite(full["lsst"])
    smoothA = Model(cal_cells(sub.isel(galaxy=A), grid_edges("precision", sub["mag"].values, sub["size"].values, 14, 5)), 2)
    predA, howA = hybrid_mean(hA, fullcells, smoothA, (pm, pls))
    res["check: half A -> full-run direct cells"] = {"predicted": predA, "how": howA,
                                                     "direct (full run)": direct_mean(full)}
    text = json.dumps(res, indent=1, default=float)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    import sys

    if "--hybrid" in sys.argv:
        sys.argv.remove("--hybrid")
        hybrid_main()
    else:
        main()
