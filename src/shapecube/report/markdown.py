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
from shapecube.analysis.grids import grid_edges, grid_shape
from shapecube.analysis.headline import PAPER, _in_memory, bootstrap, headline_rows, products
from shapecube.analysis.neff import neff
from shapecube.errors import ConfigError
from shapecube.report import figures as plots
from shapecube.schema import decoded_attrs

__all__ = ["compare_table", "error_note", "store_labels", "summary_table", "table_markdown", "write_compare",
           "write_report"]


def summary_table(ds=None, cal=None, cal_acc=None, ne=None, gr=None, errors=None) -> pd.DataFrame:
    """Tidy table of the headline numbers: columns quantity, ours, paper, note (and ``error``
    after ``ours`` when ``errors`` is given).

    ds: the cube (used for N_eff windows and to compute missing products); cal: precision
    calibration; cal_acc: accuracy calibration; ne: N_eff; gr: a Gelman-Rubin result
    (``shapecube.analysis.convergence.gelman_rubin``); errors: {quantity: statistical error}, e.g. from
    ``shapecube.analysis.headline.bootstrap``. Rows whose inputs are missing are left out.
    """
    ds, cal, cal_acc, ne = products(ds, cal, cal_acc, ne)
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


def write_report(ds: xr.Dataset, outdir, cal=None, cal_acc=None, ne=None, gr=None, dpi: int = 120, errors=None):
    """Write ``fig1.png`` .. ``fig6.png`` and ``report.md`` (summary table + run configuration)
    into ``outdir`` (created); returns the path of ``report.md``. errors: a
    ``shapecube.analysis.headline.bootstrap`` result, giving the table an ``error`` column."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    ds2, cal, cal_acc, ne = products(ds, cal, cal_acc, ne)
    figures = []
    for n in range(1, 7):
        fig = plots.figure(ds2, n, cal=cal, cal_acc=cal_acc, ne=ne)
        path = outdir / f"fig{n}.png"
        fig.savefig(path, dpi=dpi, bbox_inches="tight")  # a pyplot-free Figure: the session's backend stays
        figures.append(path.name)
    table = summary_table(ds2, cal=cal, cal_acc=cal_acc, ne=ne, gr=gr,
                          errors=None if errors is None else errors["error"].to_dict())
    config = decoded_attrs({k: (v if isinstance(v, (str, int, float, bool)) else str(v)) for k, v in ds.attrs.items()})
    captions = [
        "input size vs magnitude", "delta_e over magnitude x size",
        "shrinkage delta_e^D / delta_e^jointpix", "fractional improvement of jointpix",
        "multiplicative bias m (accuracy grid)", "N_eff / N_tot and N_tot per magnitude bin",
    ]
    partial = ds.attrs.get("partial")
    text = [
        "# shapecube report" + (f" — {partial}" if partial else ""),
        "",
        f"{ds.sizes.get('galaxy', 0)} galaxies; methods: {', '.join(map(str, ds['method'].values))}.",
        "",
        "## Summary (ours vs Schuhmann, Heymans & Zuntz 2019)" + (f" — {partial}" if partial else ""),
        "",
        table_markdown(table),
        "",
    ]
    if errors is not None:
        text += [f"Statistical {error_note(errors)}.", ""]
    text += [
        "## Figures",
        "",
    ]
    text += [f"- Figure {i + 1}: {cap} — ![fig{i + 1}]({name})" for i, (cap, name) in enumerate(zip(captions, figures))]
    text += [
        "",
        "## Calibration settings",
        "",
        "```json",
        json.dumps({"precision": cal.attrs, "accuracy": cal_acc.attrs, "neff": ne.attrs}, indent=2, default=str),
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
    return labels


def compare_table(boots, labels) -> pd.DataFrame:
    """The headline numbers of several runs side by side: one row per quantity, one column per
    run with "value ± error" text, plus the paper's number."""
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

    The precision grid has the same shape for every cube (``precision_grid``, else
    :func:`grid_shape` of the smallest cube), its edges from each cube's own truth as in
    ``shapecube report``; columns are labelled by the settings that differ (:func:`store_labels`).
    residuals: the unit of delta_e (``calibrate``), the same for every cube.
    """
    if not cubes:
        raise ConfigError("compare needs at least one store")
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    shape = grid_shape(min(c.sizes["galaxy"] for c in cubes), precision_grid)
    labels = store_labels([c.attrs for c in cubes], names)
    boots, cals, nes = [], [], []
    for cube in cubes:
        sub = _in_memory(cube)
        edges = grid_edges("precision", sub["mag"].values, sub["size"].values, *shape)
        boots.append(bootstrap(sub, edges=edges, n_resamples=n_resamples, seed=seed, residuals=residuals))
        cal = calibrate(sub, edges=edges, residuals=residuals)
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
        f"Precision grid {shape[0]} x {shape[1]} for every run (equal-percentile magnitude x equal-width "
        "log-size bins of each run's truth). Value ± error: the error is the standard deviation over "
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
