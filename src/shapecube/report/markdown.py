"""The report: the headline table beside the paper's (docs/decisions.md#headline-numbers), the
figures and Markdown of one run (:func:`write_report`), and several runs side by side
(:func:`write_compare`). Computes through ``shapecube.analysis``; draws through ``shapecube.report.figures``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

from shapecube import settings as config
from shapecube.analysis.calibration import calibrate, with_delta_e
from shapecube.analysis.grids import grid_policy
from shapecube.analysis.headline import PAPER, _in_memory, bootstrap, headline_rows, products
from shapecube.analysis.neff import neff
from shapecube.errors import ConfigError, CubeError
from shapecube.report import figures as plots
from shapecube.schema import decoded_attrs

__all__ = ["blend_markdown", "blend_table", "compare_table", "error_note", "fit_table", "plus_minus", "store_labels",
           "summary_table", "table_markdown", "write_compare", "write_report"]


def summary_table(ds=None, cal=None, cal_acc=None, ne=None, gr=None, errors=None,
                  need=("cal", "cal_acc", "ne")) -> pd.DataFrame:
    """Tidy table of the headline numbers: columns quantity, ours, paper, note (and ``error``
    after ``ours`` when ``errors`` is given).

    ds: the cube (used for N_eff windows and to compute missing products); cal: precision
    calibration; cal_acc: accuracy calibration; ne: N_eff; gr: a Gelman-Rubin result
    (``shapecube.analysis.convergence.gelman_rubin``); errors: {quantity: statistical error}, e.g. from
    ``shapecube.analysis.headline.bootstrap``. need: the missing products to compute
    (``products``); rows whose inputs are missing are left out.
    """
    ds, cal, cal_acc, ne = products(ds, cal, cal_acc, ne, need=need)
    rows = []

    def add(key, quantity, ours, note=""):
        rows.append({"quantity": quantity, "ours": ours, "paper": PAPER.get(key, ""), "note": note})

    for row in headline_rows(ds, cal, ne):
        add(row["key"], row["quantity"], row["ours"], row["note"])
    if cal_acc is not None:
        for d in [str(v) for v in cal_acc.method.values]:
            m = cal_acc["m"].sel({"method": d})
            if not np.isfinite(m).any():
                continue
            idx = np.unravel_index(int(np.nanargmax(np.abs(m.values))), m.shape)
            cell = m.isel(mag_bin=idx[0], size_bin=idx[1])
            err = float(cal_acc["m_err"].sel({"method": d}).isel(mag_bin=idx[0], size_bin=idx[1]))
            add(f"max_abs_m_{d}", f"largest |m|, {d} (accuracy grid)", float(abs(cell)),
                f"m = {float(cell):+.3g} +/- {err:.2g} at m_mag {float(cell.mag_bin_lo):.1f}-"
                f"{float(cell.mag_bin_hi):.1f}, size {float(cell.size_bin_lo):.2f}-"
                f"{float(cell.size_bin_hi):.2f}\"")
        c = np.abs(cal_acc["c"].values)
        c = c[np.isfinite(c)]
        if c.size:
            add("frac_c_small", "fraction of accuracy cells with |c| < 5e-3", float((c < 5e-3).mean()),
                "all methods")
    if gr is not None:
        for d in [str(v) for v in gr.method.values]:
            one = gr.sel({"method": d})
            add("gelman_rubin", f"Gelman-Rubin R {d}: mean (median, p95 in note)",
                float(one["R_mean"]),
                f"median {float(one['R_median']):.4f}, p95 {float(one['R_p95']):.4f}")
    df = pd.DataFrame(rows, columns=["quantity", "ours", "paper", "note"])
    if errors is not None:
        df.insert(2, "error", [errors.get(q, np.nan) for q in df["quantity"]])
    return df


def table_markdown(df: pd.DataFrame) -> str:
    """A pipe-table rendering of a DataFrame (no optional dependency)."""
    def fmt(v):
        if isinstance(v, (float, np.floating)):
            return "nan" if not np.isfinite(v) else f"{v:.4g}"
        return str(v).replace("|", "\\|")

    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(fmt(row[c]) for c in cols) + " |")
    return "\n".join(lines)


def fit_table(ds: xr.Dataset) -> pd.DataFrame:
    """Per method: galaxies, usable fits (``fit_flags == 0``, finite e and error), median fitter
    error ``e_err`` and median S/N of the usable ones; needs no calibration."""
    v = ds[[x for x in ("e", "e_err", "s2n", "fit_flags") if x in ds.variables]].compute()
    rows = []
    for method in [str(m) for m in v["method"].values]:
        one = v.sel({"method": method})
        good = np.isfinite(one["e"]).all("component") & np.isfinite(one["e_err"])
        if "fit_flags" in one:
            good = good & (one["fit_flags"] == 0)
        good = good.values
        rows.append({"method": method, "galaxies": int(good.size), "usable fits": int(good.sum()),
                     "median e_err": float(np.median(one["e_err"].values[good])) if good.any() else np.nan,
                     "median S/N": float(np.median(one["s2n"].values[good])) if good.any() and "s2n" in one
                     else np.nan})
    return pd.DataFrame(rows, columns=["method", "galaxies", "usable fits", "median e_err", "median S/N"])


CAPTIONS = {1: "input size vs magnitude", 2: "delta_e over magnitude x size",
            3: "shrinkage delta_e^D / delta_e^jointpix", 4: "fractional improvement of jointpix",
            5: "multiplicative bias m (accuracy grid)", 6: "N_eff / N_tot and N_tot per magnitude bin"}


def write_report(ds: xr.Dataset, outdir, cal=None, cal_acc=None, ne=None, gr=None, dpi: int = 120, errors=None,
                 grids=None, reference: xr.Dataset | None = None):
    """Write ``report.md`` (the fits per method, the summary table, the grids, the run
    configuration) and the figures its products allow, ``fig1.png`` .. ``fig6.png``, into
    ``outdir`` (created); returns the path of ``report.md``. errors: a
    ``shapecube.analysis.headline.bootstrap`` result, giving the table an ``error`` column.
    grids: the grid policy's choice (``shapecube.analysis.grids.grid_policy``, computed if not
    given); the products the cube is too small for are left out, and report.md says which and
    how many galaxies they need (Figure 1 needs only the cube). A blended cube (``sim.scene``
    pairs or field) gets a section on blending (``shapecube.analysis.blends``) and its figure,
    ``blending.png``; reference: the same galaxies fitted in isolation, for the inflations."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    if grids is None:
        grids = grid_policy(ds)
    need = ("cal", "ne") if grids.available("precision") else ()
    if need and grids.available("accuracy"):
        need += ("cal_acc",)
    ds2, cal, cal_acc, ne = products(ds, cal, cal_acc, ne, need=need, grids=grids) if need else (ds, cal, cal_acc, ne)
    given = {"ds": ds2, "cal": cal, "cal_acc": cal_acc, "ne": ne}
    drawn, missing = [], []
    for n in range(1, 7):
        if given[plots.FIGURE_INPUTS[n]] is None:
            missing.append(n)
            continue
        fig = plots.figure(ds2, n, cal=cal, cal_acc=cal_acc, ne=ne)
        path = outdir / f"fig{n}.png"
        fig.savefig(path, dpi=dpi, bbox_inches="tight")  # a pyplot-free Figure: the session's backend stays
        drawn.append(n)
    table = summary_table(ds2 if cal is not None else None, cal=cal, cal_acc=cal_acc, ne=ne, gr=gr,
                          errors=None if errors is None else errors["error"].to_dict(), need=())
    config = decoded_attrs({k: (v if isinstance(v, (str, int, float, bool)) else str(v)) for k, v in ds.attrs.items()})
    partial = ds.attrs.get("partial")
    used = ", ".join(f"{g} grid {' x '.join(map(str, grids.shape(g)))}" for g in ("precision", "accuracy")
                     if grids.available(g))
    text = [
        "# shapecube report" + (f" — {partial}" if partial else ""),
        "",
        f"{ds.sizes.get('galaxy', 0)} galaxies; methods: {', '.join(map(str, ds['method'].values))}.",
        "",
        "## Fits",
        "",
        table_markdown(fit_table(ds)),
        "",
        "## Grids",
        "",
        f"Calibration grids: {used or 'none'}." + (f" {grids.note[0].upper()}{grids.note[1:]}." if grids.note else ""),
        "",
        "## Summary (ours vs Schuhmann, Heymans & Zuntz 2019)" + (f" — {partial}" if partial else ""),
        "",
        table_markdown(table) if len(table) else "No headline numbers: the cube is too small for the calibration.",
        "",
    ]
    if errors is not None:
        text += [f"Statistical {error_note(errors)}.", ""]
    if "scene" in ds.variables:
        from shapecube.analysis.blends import blending, detection_fractions

        res = blending(ds, by="separation", reference=reference)
        plots.blend_figure(res).savefig(outdir / "blending.png", dpi=dpi, bbox_inches="tight")
        text += ["## Blending", "", *blend_markdown(res, detection_fractions(ds))]
    text += ["## Figures", ""]
    text += [f"- Figure {n}: {CAPTIONS[n]} — ![fig{n}](fig{n}.png)" for n in drawn]
    if "scene" in ds.variables:
        text += ["- Blending: precision against the separation from the nearest neighbour "
                 "(the inflation over the isolated twin where given) and the joint-pixel gain — "
                 "![blending](blending.png)"]
    if missing:
        text += [f"- Not drawn (too few galaxies for its calibration, see Grids): Figure "
                 f"{', '.join(map(str, missing))}"]
    settings = {"precision": None if cal is None else cal.attrs, "accuracy": None if cal_acc is None else cal_acc.attrs,
                "neff": None if ne is None else ne.attrs}
    text += [
        "",
        "## Calibration settings",
        "",
        "```json",
        json.dumps(settings, indent=2, default=str),
        "```",
        "",
        "## Run configuration (cube attrs)",
        "",
        "```json",
        json.dumps(config, indent=2, default=str),
        "```",
        "",
    ]
    path = outdir / "report.md"
    path.write_text("\n".join(text))
    return path


def plus_minus(value, error, digits=3) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:.{digits}f} ± {error:.{digits}f}"


def blend_table(res: xr.Dataset, value: str, extra: tuple | None = None) -> str:
    """A Markdown table of one quantity of a ``shapecube.analysis.blends.blending`` result: a row
    per bin (its range and usable galaxies), a column per method, ``value ± value_err``; extra:
    (header, name) of a per-bin quantity (e.g. ``jointpix_gain``) as a last column."""
    methods = [str(m) for m in res["method"].values]
    head = [res.attrs.get("by", "bin"), "n", *methods, *([extra[0]] if extra else [])]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i in range(res.sizes["bin"]):
        b = res.isel(bin=i)
        lo, hi = float(b["bin_lo"]), float(b["bin_hi"])
        label = f"{lo:g}-{hi:g}" if hi < 1e2 else ("all" if lo == 0 else f"> {lo:g}")
        cells = [plus_minus(float(b[value].sel({"method": m})), float(b[f"{value}_err"].sel({"method": m}))) for m in methods]
        if extra:
            cells.append(plus_minus(float(b[extra[1]]), float(b[f"{extra[1]}_err"])))
        rows.append(f"| {label} | {int(b['n_galaxies'].max()):,} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def blend_markdown(res: xr.Dataset, det: xr.Dataset | None = None) -> list[str]:
    """The report's lines on a blended cube from a ``blending`` result: precision (rms and MAD)
    per bin and method, the inflation over the isolated twin where one was given, m, the
    joint-pixel gain and the excluded fits; det: ``detection_fractions`` of the whole cube."""
    ref = "inflation" in res
    gain = ("jointpix gain", "jointpix_gain") if "jointpix_gain" in res else None
    units = res.attrs.get("units", "")
    lines = [f"Per bin of {res.attrs.get('by')} ({units}); errors from {res.attrs.get('n_bootstrap')} bootstrap "
             "resamplings of the galaxies" + (", paired with the isolated cube" if ref else "") + ".", ""]
    if ref:
        lines += ["Error inflation delta_e / delta_e(isolated):", "", blend_table(res, "inflation", gain), "",
                  "The same with the MAD (outlier-proof):", "", blend_table(res, "inflation_mad"), ""]
    lines += ["delta_e (rms residual per component):", "", blend_table(res, "delta_e", gain), "",
              "delta_e_mad (1.4826 x median absolute deviation):", "", blend_table(res, "delta_e_mad"), "",
              "m:", "", blend_table(res, "m"), ""]
    excluded = {str(m): int(res["n_excluded"].sel({"method": m}).sum()) for m in res["method"].values}
    lines += [f"Flagged or non-finite fits (left out above): {excluded}.", ""]
    if det is not None and len(det.data_vars):
        lines += ["Detection (every galaxy of the truth; binomial errors):", "",
                  "| catalogue | unrecognised blends | undetected |", "|---|---|---|"]
        for cat in ("lsst", "euclid", "joint"):
            if f"fraction_blended_{cat}" in det:
                lines.append(f"| {cat} | " + " | ".join(
                    plus_minus(float(det[f"fraction_{k}_{cat}"]), float(det[f"fraction_{k}_{cat}_err"]))
                    for k in ("blended", "undetected")) + " |")
        lines.append("")
    return lines


def error_note(boot: pd.DataFrame) -> str:
    """One sentence saying what the errors are (for tables)."""
    a = boot.attrs
    return (f"errors: standard deviation over {a['n_resamples']} bootstrap resamplings of the galaxies "
            f"(seed {a['seed']}; precision grid {a['grid']} held fixed; {a['cal_bootstrap']} internal "
            f"calibration resamplings per replicate; delta_e residuals {a.get('residuals', 'observed')!r})")


def store_labels(attrs_list, names) -> list[str]:
    """A label per run: the settings that differ between the runs (dotted keys, plus seed and
    n_galaxies), e.g. ``euclid.depth_definition=sky, euclid.zeta=4.3213``; a run's name where
    nothing recorded differs."""
    flats = []
    for attrs in attrs_list:
        sim, fit = config.from_attrs(attrs)
        flat = config.flatten(sim, fit) if (sim or fit) else {}
        for k in ("seed", "n_galaxies"):
            if k in attrs:
                flat[f"run.{k}"] = attrs[k]
        flats.append(flat)
    differing = []
    for f in flats[1:]:
        differing += [k for k in config.diff(flats[0], f) if k not in differing]
    labels = []
    for name, flat in zip(names, flats):
        parts = [f"{k}={flat.get(k, '-')}" for k in differing]
        labels.append(", ".join(parts) if parts else str(name))
    if len(set(labels)) < len(labels):  # identical settings: tell the runs apart by name
        labels = [f"{name}: {lab}" if lab != str(name) else lab for name, lab in zip(names, labels)]
    return _numbered(labels)


def _numbered(labels) -> list[str]:
    """``labels`` with every repeated one numbered in order, "A (1)", "A (2)" (the same store
    given twice): a table needs unique column labels."""
    counts = {lab: labels.count(lab) for lab in labels}
    seen = {}
    out = []
    for lab in labels:
        if counts[lab] > 1:
            seen[lab] = seen.get(lab, 0) + 1
            lab = f"{lab} ({seen[lab]})"
        out.append(lab)
    return out


def compare_table(boots, labels) -> pd.DataFrame:
    """The headline numbers of several runs side by side: one row per quantity, one column per
    run with "value ± error" text, plus the paper's number. labels: unique (:func:`store_labels`)."""
    if len(set(labels)) < len(labels):
        raise ConfigError(f"compare_table needs unique run labels, got {list(labels)}")
    quantities, paper = [], {}
    for b in boots:
        quantities += [q for q in b.index if q not in quantities]
        paper.update({q: PAPER.get(k, "") for q, k in b["key"].items()})
    rows = []
    for q in quantities:
        row = {"quantity": q}
        for b, lab in zip(boots, labels):
            if q in b.index and np.isfinite(b.loc[q, "value"]):
                v, e = b.loc[q, "value"], b.loc[q, "error"]
                row[lab] = f"{v:.4g} ± {e:.2g}" if np.isfinite(e) else f"{v:.4g}"
            else:
                row[lab] = "nan"
        row["paper"] = paper.get(q, "")
        rows.append(row)
    return pd.DataFrame(rows, columns=["quantity", *labels, "paper"])


def write_compare(cubes, names, outdir, precision_grid=None, n_resamples: int = 100, seed: int = 0,
                  dpi: int = 120, residuals: str = "observed"):
    """``shapecube compare``: the headline table of several cubes side by side with bootstrap
    errors (``compare.md``, ``compare.csv``), Figure 6 overlaid (``compare_fig6.png``) and
    Figure 3 side by side (``compare_fig3.png``) in ``outdir``; returns the path of compare.md.

    The precision grid has the same shape for every cube (``precision_grid``, else the grid
    policy's for the smallest cube, ``shapecube.analysis.grids.grid_policy``), its edges from each
    cube's own truth as in ``shapecube report``; columns are labelled by the settings that differ
    (:func:`store_labels`, numbered where the same store is given twice).
    residuals: the unit of delta_e (``calibrate``), the same for every cube.
    """
    if not cubes:
        raise ConfigError("compare needs at least one store")
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    subs = [_in_memory(c) for c in cubes]
    choices = [grid_policy(sub, precision_grid=precision_grid, residuals=residuals) for sub in subs]
    smallest = min(range(len(subs)), key=lambda i: choices[i].n_galaxies)
    if not choices[smallest].available("precision"):
        raise CubeError(f"{names[smallest]}: {choices[smallest].note}")
    shape = choices[smallest].shape("precision")
    labels = store_labels([c.attrs for c in cubes], names)
    boots, cals, nes = [], [], []
    for sub, name in zip(subs, names):
        choice = grid_policy(sub, precision_grid=shape, residuals=residuals)
        if not choice.available("precision"):
            raise CubeError(f"{name}: {choice.note}")
        edges = choice.edges_of("precision")
        boots.append(bootstrap(sub, edges=edges, n_resamples=n_resamples, seed=seed, residuals=residuals))
        cal = calibrate(sub, grids=choice, residuals=residuals)
        cals.append(cal)
        nes.append(neff(with_delta_e(sub, cal)).compute())
    table = compare_table(boots, labels)
    long = pd.concat([b.reset_index().assign(run=lab) for b, lab in zip(boots, labels)], ignore_index=True)
    long[["run", "quantity", "key", "value", "error", "n_finite"]].to_csv(outdir / "compare.csv", index=False)
    for name, fig in (("compare_fig6.png", plots.compare_fig6(nes, labels)),
                      ("compare_fig3.png", plots.compare_fig3(cals, labels))):
        fig.savefig(outdir / name, dpi=dpi, bbox_inches="tight")
    text = [
        "# shapecube compare",
        "",
        "Runs (column label: store):",
        "",
        *[f"- `{lab}`: {name} ({c.sizes['galaxy']} galaxies)" for lab, name, c in zip(labels, names, cubes)],
        "",
        f"Precision grid {shape[0]} x {shape[1]} for every run "
        f"({'as asked' if precision_grid is not None else 'the grid policy of the smallest run'}; equal-percentile "
        "magnitude x equal-width "
        "log-size bins of each run's truth)" + (f"; {choices[smallest].note}" if choices[smallest].note else "")
        + ". Value ± error: the error is the standard deviation over "
        f"{int(n_resamples)} bootstrap resamplings of the galaxies (seed {int(seed)}; see shapecube.analysis). "
        f"delta_e residuals: {residuals!r}.",
        "",
        table_markdown(table),
        "",
        "- Figure 6, all runs overlaid: ![N_eff / N_tot](compare_fig6.png)",
        "- Figure 3, side by side: ![shrinkage histograms](compare_fig3.png)",
        "",
    ]
    path = outdir / "compare.md"
    path.write_text("\n".join(text))
    return path
