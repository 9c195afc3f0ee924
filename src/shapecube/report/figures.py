"""The paper's six figures (docs/decisions.md#figures) as matplotlib Figures.

Functions that take the analysis products (``cal``, ``cal_acc``, ``ne``: see
``shapecube.analysis``) and return ``matplotlib.figure.Figure`` objects; they compute nothing. Colour maps are viridis / cividis
(perceptually uniform, readable in grey print); sizes are on log axes as in the paper.
"""

from __future__ import annotations

import numpy as np

from shapecube.sim.survey import LSST

__all__ = ["FIGURES", "METHOD_LABELS", "blend_figure", "compare_fig3", "compare_fig6", "figure"]

METHOD_LABELS = {"lsst": "LSST-like", "euclid": "Euclid-like", "catcomb": "CatComb", "jointpix": "JointPix"}
_STYLE = {"lsst": ("C0", "o"), "euclid": ("C1", "s"), "catcomb": ("C2", "^"), "jointpix": ("C3", "D")}
LSST_PSF_FWHM = LSST.psf_fwhm  # arcsec (Table 1)
EUCLID_DEPTH = 24.5  # i-band 10 sigma extended-source depth (Cropper et al. 2016)


def _figure(**kwargs):
    """A Figure of its own (matplotlib's object API): never registered with pyplot's global figure
    manager, never touching the session's backend; ``savefig`` writes it, and Jupyter shows it
    when it is a cell's value (``_repr_png_``), pyplot imported or not."""
    from matplotlib.figure import Figure

    class ShapecubeFigure(Figure):
        def _repr_png_(self):
            import io

            buf = io.BytesIO()
            self.savefig(buf, format="png", dpi=100, bbox_inches="tight")
            return buf.getvalue()

    return ShapecubeFigure(**kwargs)


def _edges(cal, name):
    return np.append(cal[f"{name}_lo"].values, cal[f"{name}_hi"].values[-1])


def _fig1(ds, figsize=(6, 4.5), bins=(40, 40), **_):
    from matplotlib.colors import LogNorm

    mag = np.asarray(ds["mag"].values, float)
    size = np.asarray(ds["size"].values, float)
    ok = np.isfinite(mag) & np.isfinite(size) & (size > 0)
    fig = _figure(figsize=figsize)
    ax = fig.subplots()
    xb = np.linspace(mag[ok].min(), mag[ok].max(), bins[0] + 1)
    yb = np.geomspace(size[ok].min(), size[ok].max(), bins[1] + 1)
    _, _, _, im = ax.hist2d(mag[ok], size[ok], bins=(xb, yb), cmap="viridis", norm=LogNorm(), cmin=1)
    ax.set_yscale("log")
    ax.axhline(LSST_PSF_FWHM, color="k", ls="--", lw=1, label='LSST PSF 0.7"')
    ax.axvline(EUCLID_DEPTH, color="k", ls=":", lw=1, label="Euclid depth m = 24.5")
    ax.set_xlabel("true magnitude (F814W, AB mag)")
    ax.set_ylabel("true half-light radius, major axis (arcsec)")
    ax.legend(loc="upper left", fontsize=8)
    fig.colorbar(im, ax=ax, label="number of galaxies")
    return fig


def _maps(cal, values, titles, label, cmap, norm, figsize):
    me, se = _edges(cal, "mag_bin"), _edges(cal, "size_bin")
    fig = _figure(figsize=figsize, constrained_layout=True)
    axes = fig.subplots(1, len(values), sharex=True, sharey=True, squeeze=False)
    axes = axes[0]
    for ax, v, t in zip(axes, values, titles):
        im = ax.pcolormesh(me, se, np.asarray(v).T, cmap=cmap, norm=norm, shading="flat")
        ax.set_yscale("log")
        ax.set_title(t)
        ax.set_xlabel("true magnitude (AB mag)")
        ax.set_ylabel("true size (arcsec)")
    fig.colorbar(im, ax=list(axes), label=label)
    return fig


def _fig2(cal, figsize=(16, 4), **_):
    from matplotlib.colors import LogNorm

    de = cal["delta_e"].transpose("mag_bin", "size_bin", "method")
    finite = de.values[np.isfinite(de.values) & (de.values > 0)]
    norm = LogNorm(vmin=finite.min(), vmax=finite.max()) if finite.size else None
    methods = [str(m) for m in cal.method.values]
    return _maps(cal, [de.sel({"method": m}).values for m in methods],
                 [METHOD_LABELS.get(m, m) for m in methods],
                 r"$\delta\epsilon$ (per galaxy, per component)", "viridis", norm, figsize)


def _ratio(cal, d):
    return (cal["delta_e"].sel({"method": d}) / cal["delta_e"].sel({"method": "jointpix"})).transpose(
        "mag_bin", "size_bin").values


def _ratio_hist(ax, cal, d, bins, fontsize):
    """Histogram of delta_e^d / delta_e^jointpix over the cells, with its mean marked."""
    r = _ratio(cal, d).ravel()
    r = r[np.isfinite(r)]
    if r.size:
        ax.hist(r, bins=bins, color="0.4")
        ax.axvline(r.mean(), color="k", ls="--", label=f"mean {r.mean():.2f}")
        ax.legend(fontsize=fontsize)


def _fig3(cal, figsize=(13, 3.8), bins=30, **_):
    fig = _figure(figsize=figsize, constrained_layout=True)
    axes = fig.subplots(1, 3)
    for ax, d in zip(axes, ("lsst", "euclid", "catcomb")):
        _ratio_hist(ax, cal, d, bins, fontsize=8)
        ax.set_xlabel(rf"$\delta\epsilon^{{\rm {METHOD_LABELS[d]}}} / \delta\epsilon^{{\rm JointPix}}$")
        ax.set_ylabel("number of magnitude-size bins")
        ax.set_title(METHOD_LABELS[d])
    return fig


def _fig4(cal, figsize=(13, 4), **_):
    from matplotlib.colors import Normalize

    vals = [_ratio(cal, d) - 1.0 for d in ("lsst", "euclid", "catcomb")]
    allv = np.concatenate([v[np.isfinite(v)] for v in vals]) if vals else np.array([])
    vmax = np.nanpercentile(allv, 98) if allv.size else 1.0
    vmin = min(0.0, np.nanpercentile(allv, 2)) if allv.size else 0.0
    return _maps(cal, vals, [f"{METHOD_LABELS[d]} vs JointPix" for d in ("lsst", "euclid", "catcomb")],
                 r"$(\delta\epsilon^D - \delta\epsilon^{\rm JP}) / \delta\epsilon^{\rm JP}$",
                 "cividis", Normalize(vmin=vmin, vmax=vmax), figsize)


def _fig5(cal_acc, figsize=None, **_):
    from matplotlib.ticker import NullFormatter

    n_mag = cal_acc.sizes["mag_bin"]
    fig = _figure(figsize=figsize or (3.6 * n_mag, 3.6), constrained_layout=True)
    axes = fig.subplots(1, n_mag, sharey=True, squeeze=False)
    axes = axes[0]
    methods = [str(m) for m in cal_acc.method.values]
    x = cal_acc["size_bin"].values
    for i, ax in enumerate(axes):
        sub = cal_acc.isel(mag_bin=i)
        for j, d in enumerate(methods):
            color, marker = _STYLE.get(d, (f"C{j}", "o"))
            shift = (1 + 0.03 * (j - (len(methods) - 1) / 2))  # dodge the error bars
            ax.errorbar(x * shift, sub["m"].sel({"method": d}).values, yerr=sub["m_err"].sel({"method": d}).values,
                        color=color, marker=marker, ms=4, lw=1, capsize=2, label=METHOD_LABELS.get(d, d))
        ax.axhline(0.0, color="k", lw=0.7)
        ax.set_xscale("log")
        # the grid's size range: a log axis needs limits where every m is NaN (every fit flagged)
        ax.set_xlim(float(cal_acc["size_bin_lo"].min()), float(cal_acc["size_bin_hi"].max()))
        # ticks at the bin midpoints only: log axes' automatic minor labels collide when the
        # grid has few size bins
        ax.set_xticks(x)
        ax.set_xticklabels([f"{v:.2g}" for v in x], rotation=45 if len(x) > 3 else 0)
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(f"{float(sub.mag_bin_lo):.1f} < m < {float(sub.mag_bin_hi):.1f}")
        ax.set_xlabel("true size, bin midpoint (arcsec)")
        ax.set_ylabel("multiplicative bias m")
    axes[0].legend(fontsize=8)
    return fig


def _fig6(ne, figsize=(6, 6), **_):
    fig = _figure(figsize=figsize, constrained_layout=True)
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    x = ne["mag_bin"].values
    methods = [str(m) for m in ne.method.values]
    for j, d in enumerate(methods):
        color, marker = _STYLE.get(d, (f"C{j}", "o"))
        top.plot(x, ne["neff_fraction"].sel({"method": d}).values, color=color, marker=marker,
                 label=METHOD_LABELS.get(d, d))
    top.set_ylabel(r"$N_{\rm eff} / N_{\rm tot}$")
    top.set_xlabel("true magnitude (AB mag)")
    top.legend(fontsize=8)
    ntot = ne["ntot"].isel({"method": 0}).values
    width = (ne["mag_bin_hi"] - ne["mag_bin_lo"]).values
    bottom.bar(ne["mag_bin_lo"].values, ntot, width=width, align="edge", color="0.5")
    bottom.set_ylabel(r"$N_{\rm tot}$ per bin")
    bottom.set_xlabel("true magnitude (AB mag)")
    return fig


FIGURES = {1: _fig1, 2: _fig2, 3: _fig3, 4: _fig4, 5: _fig5, 6: _fig6}
#: the product each figure is drawn from: the cube, the precision or accuracy calibration, N_eff
FIGURE_INPUTS = {1: "ds", 2: "cal", 3: "cal", 4: "cal", 5: "cal_acc", 6: "ne"}


def figure(ds, n: int, cal=None, cal_acc=None, ne=None, **kwargs):
    """The paper's figure ``n`` (1..6) as a matplotlib Figure, drawn from what it is given (it
    computes nothing: ``shapecube.analysis.headline.products`` or ``ds.shapecube.plot.figure(n)`` do).

    1: size-magnitude histogram of ``ds`` (lines at 0.7" and m = 24.5); 2: delta_e maps, four
    methods (``cal``); 3: histograms of delta_e^D / delta_e^jointpix (``cal``); 4: fractional
    improvement maps (``cal``); 5: m +/- 1 sigma vs size-bin midpoint per magnitude bin
    (``cal_acc``, the accuracy grid); 6: N_eff / N_tot and N_tot per magnitude bin (``ne``).
    ``kwargs`` go to the figure function (``figsize``, ``bins``).
    """
    from shapecube.errors import ConfigError

    if n not in FIGURES:
        raise ConfigError(f"figure number must be 1..6, not {n!r}")
    given = {"ds": ds, "cal": cal, "cal_acc": cal_acc, "ne": ne}
    name = FIGURE_INPUTS[n]
    if given[name] is None:
        raise ConfigError(f"figure {n} is drawn from {name}=...: compute it with shapecube.analysis.headline.products(ds) "
                          f"(or let ds.shapecube.plot.figure({n}) do it)")
    return FIGURES[n](given[name], **kwargs)


# --- several runs side by side (``shapecube compare``) -------------------------------------------
_LINESTYLES = ("-", "--", ":", "-.")


def compare_fig6(nes, labels, figsize=(7, 6.5)):
    """Figure 6 of several runs overlaid: N_eff / N_tot per magnitude bin (top; colour = method,
    line style = run) and N_tot per bin (bottom, one step line per run). ``nes``: N_eff results
    (``shapecube.analysis.neff.neff``) in the order of ``labels``. Returns a matplotlib Figure."""
    from matplotlib.lines import Line2D

    fig = _figure(figsize=figsize, constrained_layout=True)
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    methods = []
    for i, (ne, label) in enumerate(zip(nes, labels)):
        ls = _LINESTYLES[i % len(_LINESTYLES)]
        x = ne["mag_bin"].values
        for j, d in enumerate(str(m) for m in ne.method.values):
            color, marker = _STYLE.get(d, (f"C{j}", "o"))
            top.plot(x, ne["neff_fraction"].sel({"method": d}).values, color=color, marker=marker, ms=3, ls=ls)
            if d not in methods:
                methods.append(d)
        edges = np.append(ne["mag_bin_lo"].values, ne["mag_bin_hi"].values[-1])
        ntot = ne["ntot"].isel({"method": 0}).values
        bottom.stairs(ntot, edges, color="0.3", ls=ls, label=label)
    handles = [Line2D([], [], color=_STYLE.get(d, ("k", "o"))[0], marker=_STYLE.get(d, ("k", "o"))[1],
                      label=METHOD_LABELS.get(d, d)) for d in methods]
    handles += [Line2D([], [], color="k", ls=_LINESTYLES[i % len(_LINESTYLES)], label=lab)
                for i, lab in enumerate(labels)]
    top.legend(handles=handles, fontsize=7)
    top.set_ylabel(r"$N_{\rm eff} / N_{\rm tot}$")
    bottom.set_ylabel(r"$N_{\rm tot}$ per bin")
    bottom.set_xlabel("true magnitude (AB mag)")
    return fig


def compare_fig3(cals, labels, bins=30, figsize=None):
    """Figure 3 of several runs side by side: one row per run, histograms of
    delta_e^D / delta_e^jointpix over the precision cells for D = lsst, euclid, catcomb (shared
    x axis per column). Returns a matplotlib Figure."""
    n = len(cals)
    fig = _figure(figsize=figsize or (12, 2.8 * n), constrained_layout=True)
    axes = fig.subplots(n, 3, sharex="col", squeeze=False)
    for i, (cal, label) in enumerate(zip(cals, labels)):
        for ax, d in zip(axes[i], ("lsst", "euclid", "catcomb")):
            _ratio_hist(ax, cal, d, bins, fontsize=7)
            ax.set_title(f"{METHOD_LABELS[d]} — {label}", fontsize=8)
            ax.set_ylabel("cells")
    for ax, d in zip(axes[-1], ("lsst", "euclid", "catcomb")):
        ax.set_xlabel(rf"$\delta\epsilon^{{\rm {METHOD_LABELS[d]}}} / \delta\epsilon^{{\rm JointPix}}$")
    return fig


def blend_figure(res, figsize=None):
    """What neighbours do, from a ``shapecube.analysis.blends.blending`` result: per method against
    the binning variable, delta_e and delta_e_mad (with a reference: the inflations over the
    isolated twin, 1 = no loss), and the joint-pixel gain over catcomb (blended, and isolated
    where a reference was given). Empty bins are left out; error bars are the bootstrap's."""
    ref = "inflation" in res
    panels = [("inflation", "inflation_mad") if ref else ("delta_e", "delta_e_mad")]
    gain = "jointpix_gain" in res
    fig = _figure(figsize=figsize or (11 if gain else 6, 4))
    axes = np.atleast_1d(fig.subplots(1, 2 if gain else 1))
    x = res["bin"].values
    lo, hi = res["bin_lo"].values, res["bin_hi"].values
    x = np.where(hi > 10 * np.maximum(lo, 1e-9) + 1e2, lo * 1.25, x)  # an open last bin: plotted beside its lower edge
    ax = axes[0]
    for m in [str(v) for v in res["method"].values]:
        colour, marker = _STYLE.get(m, ("k", "o"))
        for name, style in zip(panels[0], ("-", ":")):
            y, e = res[name].sel({"method": m}).values, res[f"{name}_err"].sel({"method": m}).values
            ok = np.isfinite(y)
            ax.errorbar(x[ok], y[ok], yerr=e[ok], color=colour, marker=marker, ls=style, ms=4, capsize=2,
                        label=f"{METHOD_LABELS.get(m, m)}" + (" (MAD)" if name.endswith("_mad") else ""))
    ax.set_xscale("log" if res.attrs.get("by") == "flux_ratio" else "linear")
    ax.set_xlabel(f"{res.attrs.get('by', 'bin')} ({res.attrs.get('units', '')})")
    ax.set_ylabel("delta_e / delta_e(isolated)" if ref else "delta_e")
    if ref:
        ax.axhline(1, color="k", lw=0.8)
    ax.legend(fontsize=7, ncol=2)
    if gain:
        ax = axes[1]
        for name, label, colour in (("jointpix_gain", "blended", "C3"), ("jointpix_gain_ref", "isolated", "k")):
            if name not in res:
                continue
            y, e = res[name].values, res[f"{name}_err"].values
            ok = np.isfinite(y)
            ax.errorbar(x[ok], y[ok], yerr=e[ok], color=colour, marker="o", ms=4, capsize=2, label=label)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xscale(axes[0].get_xscale())
        ax.set_xlabel(axes[0].get_xlabel())
        ax.set_ylabel("(delta_e^CatComb - delta_e^JointPix) / delta_e^JointPix")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
