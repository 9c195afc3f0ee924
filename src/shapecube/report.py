"""The headline numbers beside the paper's (docs/decisions.md#headline-numbers), and the report: figures + Markdown.

:func:`products` runs the analysis chain once (precision calibration -> delta_e per galaxy ->
accuracy calibration with robust weights -> N_eff), reusing whatever the caller already has.
:func:`summary_table` turns the products into a tidy table (quantity, ours, paper, note);
:func:`write_report` writes ``fig1.png`` .. ``fig6.png`` and ``report.md``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import xarray as xr

__all__ = ["PAPER", "headline_rows", "products", "summary_table", "table_markdown", "write_report"]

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
    from . import calibrate as _cal
    from . import neff as _neff

    need = set(need)
    if ds is not None:
        if cal is None and ("cal" in need or "delta_e" not in ds):
            cal = _cal.calibrate(ds, grid="precision", weights="fitter", **cal_kwargs)
        if "delta_e" not in ds:
            ds = _cal.with_delta_e(ds, cal)
        if cal_acc is None and "cal_acc" in need:
            cal_acc = _cal.calibrate(ds, grid="accuracy", weights="robust", **cal_kwargs)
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
    from . import neff as _neff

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
    :func:`summary_table` that the bootstrap of ``shapecube.headline`` recomputes): a list of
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


def summary_table(ds=None, cal=None, cal_acc=None, ne=None, gr=None, errors=None) -> pd.DataFrame:
    """Tidy table of the headline numbers: columns quantity, ours, paper, note (and ``error``
    after ``ours`` when ``errors`` is given).

    ds: the cube (used for N_eff windows and to compute missing products); cal: precision
    calibration; cal_acc: accuracy calibration; ne: N_eff; gr: a Gelman-Rubin result
    (``shapecube.validate.gelman_rubin``); errors: {quantity: statistical error}, e.g. from
    ``shapecube.headline.bootstrap``. Rows whose inputs are missing are left out.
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
    ``shapecube.headline.bootstrap`` result, giving the table an ``error`` column."""
    from . import plots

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
    config = {k: (v if isinstance(v, (str, int, float, bool)) else str(v)) for k, v in ds.attrs.items()}
    for k, v in list(config.items()):
        if isinstance(v, str) and v.strip().startswith("{"):
            try:
                config[k] = json.loads(v)
            except ValueError:
                pass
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
        from .headline import error_note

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
