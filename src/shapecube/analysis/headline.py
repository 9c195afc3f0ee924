"""The analysis chain: calibration -> delta_e -> N_eff -> the headline numbers, with errors.

Pure xarray functions above ``calibrate`` and ``neff``, below ``plots`` and ``report``:
:func:`products` runs the chain once (precision calibration -> delta_e per galaxy -> accuracy
calibration with robust weights -> N_eff), reusing whatever the caller already has;
:func:`headline_rows` gives the headline numbers (mean shrinkage of delta_e against jointpix,
jointpix gains over catcomb in two regions, N_eff gains at i ~ 24.5 and over 24.5-25.2) beside
:data:`PAPER`; :func:`bootstrap` recomputes them on resampled galaxies for their errors.

Bootstrap over galaxies (decisions)
-----------------------------------
* A replicate draws ``n`` galaxies with replacement from the ``n`` of the cube (numpy
  ``default_rng(seed)``, one stream for all replicates, so a seed fixes every replicate) and
  recomputes the whole chain on them: precision calibration -> delta_e per galaxy -> N_eff ->
  headline numbers. In the calibration a galaxy drawn c times counts with weight c (replicate
  frequency weights, ``calibrate(counts=...)``), not as c entries: delta_e is the scatter of
  shear-bin means scaled by each bin's effective number (sum w)^2 / sum w^2, which identical
  duplicated entries would overstate (delta_e would come out ~sqrt(2) too large, measured).
  N_eff, a plain sum, runs over the drawn galaxies. The error of a number is the standard deviation (ddof = 1) of its
  replicates; the table states their number.
* The calibration grid is held fixed at the nominal one (the edges of the cube's own precision
  grid): the error is the sampling noise of the numbers on that grid, not of where percentile
  edges fall.
* Cost: the calibration has its own bootstrap (sigma_g of each shear bin, 50 resamplings, used
  only as least-squares weights for m and c). Inside a replicate it runs with
  ``cal_bootstrap`` = 10 resamplings: the weights are a little noisier, which can only widen the
  replicate spread slightly (m, c stay unbiased); delta_e itself is the scatter of the
  residuals and does not depend on them. One replicate costs about one calibration plus two
  N_eff windows (measured ~0.3 s for a few thousand galaxies on a shared 2-core machine, mostly
  xarray overhead; for 2^20 galaxies the calibration dominates).
* Galaxies are resampled as independent units. Galaxies drawn from the same catalogue object
  share its truth but not their shear or noise; the errors are those of the simulation given
  the input catalogue (its own sample variance is not included).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import xarray as xr

from shapecube.analysis import neff as _neff
from shapecube.analysis.calibration import _edges_of, calibrate, with_delta_e
from shapecube.analysis.grids import grid_policy
from shapecube.errors import ConfigError, CubeError

__all__ = ["PAPER", "bootstrap", "edges_of", "headline_rows", "headline_values", "precision_edges", "products"]

#: The paper's numbers (docs/decisions.md#headline-numbers).
PAPER = {
    "shrinkage_lsst": "2.32",
    "shrinkage_euclid": "1.55",
    "shrinkage_catcomb": "1.14",
    "neff_gain_245": "~45-50%",
    "neff_gain_faint_lsst": "~45-55%",
    "neff_gain_faint_jp_cc": "~5%",
    "jp_over_cc_faint_mid": "~20%",
    "jp_over_cc_bright_small": "~20%",
    "max_abs_m_euclid": "1.4 +/- 0.4 (m = -1.4, lowest surface brightness)",
    "frac_c_small": "most |c| < 5e-3",
    "gelman_rubin": "within 1% of 1",
}


def products(ds=None, cal=None, cal_acc=None, ne=None, need=("cal", "cal_acc", "ne"), **cal_kwargs):
    """The analysis products ``(ds_with_delta_e, cal, cal_acc, ne)``, computing missing ones.

    cal: precision calibration (fitter weights); cal_acc: accuracy calibration with robust
    weights (delta_e of ``cal``); ne: N_eff with delta_e and the default magnitude bins.
    Only the products named in ``need`` (and what they depend on) are computed.
    """
    need = set(need)
    if ds is not None:
        if cal is None and ("cal" in need or "delta_e" not in ds):
            cal = calibrate(ds, grid="precision", weights="fitter", **cal_kwargs)
        if "delta_e" not in ds:
            ds = with_delta_e(ds, cal)
        if cal_acc is None and "cal_acc" in need:
            cal_acc = calibrate(ds, grid="accuracy", weights="robust", **cal_kwargs)
        if ne is None and "ne" in need:
            ne = _neff.neff(ds).compute()
    return ds, cal, cal_acc, ne


def _ratio_mean(cal, num, den="jointpix"):
    r = (cal["delta_e"].sel({"method": num}) / cal["delta_e"].sel({"method": den})).values
    r = r[np.isfinite(r)]
    return float(r.mean()) if r.size else np.nan


def _region_gain(cal, mag_lo, mag_hi, size_lo, size_hi, num="catcomb", den="jointpix"):
    """Mean fractional improvement (delta_e^num - delta_e^den)/delta_e^den over the cells whose
    midpoints lie in the region."""
    sel = cal.where(
        (cal.mag_bin > mag_lo) & (cal.mag_bin < mag_hi)
        & (cal.size_bin >= size_lo) & (cal.size_bin <= size_hi), drop=True)
    if sel.sizes.get("mag_bin", 0) == 0 or sel.sizes.get("size_bin", 0) == 0:
        return np.nan
    f = ((sel.delta_e.sel({"method": num}) - sel.delta_e.sel({"method": den})) / sel.delta_e.sel({"method": den})).values
    f = f[np.isfinite(f)]
    return float(f.mean()) if f.size else np.nan


def _neff_window(ds, ne, lo, hi):
    """N_eff per method summed over true magnitudes in [lo, hi]: computed exactly from the cube
    if there is one with delta_e, else from the bins of ``ne`` whose midpoints lie inside."""
    if ds is not None and "delta_e" in ds and "s2n" in ds:
        return _neff.neff(ds, mag_edges=[lo, hi])["neff"].isel(mag_bin=0).compute()
    if ne is None:
        return None
    inside = (ne.mag_bin >= lo) & (ne.mag_bin <= hi)
    if not bool(inside.any()):
        return None
    return ne["neff"].where(inside, 0.0).sum("mag_bin")


def headline_rows(ds=None, cal=None, ne=None) -> list[dict]:
    """The headline numbers of the precision calibration and N_eff (the rows of
    :func:`summary_table` that the :func:`bootstrap` recomputes): a list of
    dicts with key (into :data:`PAPER`), quantity (unique), ours, note.

    cal: precision calibration; ds: the cube with ``delta_e`` (for the N_eff windows, exact),
    else ``ne`` (N_eff per bin; windows from the bins inside). Rows whose inputs are missing are
    left out.
    """
    rows = []

    def add(key, quantity, ours, note=""):
        rows.append({"key": key, "quantity": quantity, "ours": ours, "note": note})

    if cal is not None:
        n_cells = int(np.isfinite(cal.delta_e.sel({"method": "jointpix"})).sum())
        for d in ("lsst", "euclid", "catcomb"):
            add(f"shrinkage_{d}", f"mean shrinkage delta_e^{d} / delta_e^jointpix",
                _ratio_mean(cal, d), f"mean over {n_cells} {cal.attrs.get('grid', '')} cells")
        add("jp_over_cc_faint_mid", "jointpix gain over catcomb, m > 24, 0.2\"-0.7\"",
            _region_gain(cal, 24.0, np.inf, 0.2, 0.7),
            "mean (delta_e^cc - delta_e^jp)/delta_e^jp over cells (bin midpoints)")
        add("jp_over_cc_bright_small", "jointpix gain over catcomb, m < 21, 0.1\"-0.5\"",
            _region_gain(cal, -np.inf, 21.0, 0.1, 0.5), "as above")
    w245 = _neff_window(ds, ne, 24.25, 24.75)
    wfaint = _neff_window(ds, ne, 24.5, 25.2)
    if w245 is not None:
        for comb in ("catcomb", "jointpix"):
            for single in ("lsst", "euclid"):
                add("neff_gain_245", f"N_eff gain {comb} vs {single} at m ~ 24.5",
                    float(w245.sel({"method": comb}) / w245.sel({"method": single}) - 1), "24.25 <= m <= 24.75")
    if wfaint is not None:
        for comb in ("catcomb", "jointpix"):
            add("neff_gain_faint_lsst", f"N_eff gain {comb} vs lsst, 24.5-25.2",
                float(wfaint.sel({"method": comb}) / wfaint.sel({"method": "lsst"}) - 1), "")
        add("neff_gain_faint_jp_cc", "N_eff gain jointpix vs catcomb, 24.5-25.2",
            float(wfaint.sel({"method": "jointpix"}) / wfaint.sel({"method": "catcomb"}) - 1), "")
    return rows


#: variables the headline chain reads (stamps never)
_NEEDED = ("mag", "size", "g_true", "e_true", "e", "e_err", "s2n", "fit_flags")


def precision_edges(ds: xr.Dataset, precision_grid=None):
    """(mag_edges, size_edges) of this cube's precision grid, as the grid policy chooses it
    (``shapecube.analysis.grids.grid_policy``); CubeError if the cube is too small for any."""
    return grid_policy(ds, precision_grid=precision_grid).edges_of("precision")


def edges_of(cal: xr.Dataset):
    """(mag_edges, size_edges) of a calibration result's grid."""
    return _edges_of(cal, "mag_bin"), _edges_of(cal, "size_bin")


def headline_values(ds: xr.Dataset, edges, n_bootstrap: int = 50, resample=None, residuals: str = "observed") -> dict:
    """{quantity: (key, value)} of ``headline_rows`` on this cube: precision calibration
    on ``edges`` with ``n_bootstrap`` internal resamplings, delta_e, N_eff windows.

    resample: optional galaxy indices (with repeats) of a bootstrap replicate: the calibration
    counts each galaxy as often as it is drawn (frequency weights, ``calibrate(counts=...)``),
    N_eff sums over the drawn galaxies. residuals: the unit of delta_e (``calibrate``)."""
    counts = None if resample is None else np.bincount(resample, minlength=ds.sizes["galaxy"])
    cal = calibrate(ds, edges=edges, n_bootstrap=n_bootstrap, counts=counts, residuals=residuals)
    if resample is not None:
        ds = ds.isel(galaxy=resample).assign_coords(galaxy=np.arange(len(resample)))
    return {r["quantity"]: (r["key"], r["ours"]) for r in headline_rows(with_delta_e(ds, cal), cal)}


def _in_memory(ds: xr.Dataset) -> xr.Dataset:
    missing = [v for v in _NEEDED if v not in ds.variables and v != "fit_flags"]
    if missing:
        raise CubeError(f"the headline numbers need variable(s) {', '.join(missing)}, missing from the cube")
    sub = ds[[v for v in _NEEDED if v in ds.variables]].compute()
    sub.attrs = {}
    return sub


def bootstrap(ds: xr.Dataset, edges=None, n_resamples: int = 100, seed: int = 0, cal_bootstrap: int = 10,
              precision_grid=None, residuals: str = "observed") -> pd.DataFrame:
    """The headline numbers of ``ds`` with bootstrap errors over galaxies (module docstring).

    edges: the precision grid's (mag_edges, size_edges) (default: :func:`precision_edges` with
    ``precision_grid``); n_resamples: bootstrap replicates; seed: their seed; cal_bootstrap: the
    calibration's internal resamplings inside a replicate (the nominal values use 50);
    residuals: the unit of delta_e (``calibrate``), for the nominal values and every replicate.
    Returns a DataFrame indexed by quantity with columns key (into ``PAPER``), value,
    error, n_finite (replicates with a finite value); ``attrs`` hold n_resamples, seed, cal_bootstrap.
    """
    if int(n_resamples) < 2:
        raise ConfigError(f"the bootstrap needs at least 2 resamplings, got {n_resamples}")
    sub = _in_memory(ds)
    if edges is None:
        edges = precision_edges(sub, precision_grid)
    nominal = headline_values(sub, edges, residuals=residuals)
    n = sub.sizes["galaxy"]
    rng = np.random.default_rng(int(seed))
    reps = {q: [] for q in nominal}
    for _ in range(int(n_resamples)):
        values = headline_values(sub, edges, n_bootstrap=cal_bootstrap, resample=rng.integers(0, n, n),
                                 residuals=residuals)
        for q in reps:
            reps[q].append(values.get(q, (None, np.nan))[1])
    arr = {q: np.asarray(v, dtype=float) for q, v in reps.items()}
    out = pd.DataFrame({
        "key": [nominal[q][0] for q in nominal],
        "value": [nominal[q][1] for q in nominal],
        "error": [float(np.std(a[np.isfinite(a)], ddof=1)) if np.isfinite(a).sum() >= 2 else np.nan
                  for a in arr.values()],
        "n_finite": [int(np.isfinite(a).sum()) for a in arr.values()],
    }, index=pd.Index(list(nominal), name="quantity"))
    out.attrs = {"n_resamples": int(n_resamples), "seed": int(seed), "cal_bootstrap": int(cal_bootstrap),
                 "grid": f"{len(edges[0]) - 1} x {len(edges[1]) - 1}", "residuals": residuals}
    return out
