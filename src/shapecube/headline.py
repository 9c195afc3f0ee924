"""The headline numbers with statistical errors, and several runs side by side.

The headline numbers are those of ``shapecube.report.headline_rows`` (mean shrinkage of
delta_e against jointpix, jointpix gains over catcomb in two regions, N_eff gains at i ~ 24.5
and over 24.5-25.2), computed by the same code here: :func:`bootstrap` only changes the sample.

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

from .errors import ConfigError, CubeError

__all__ = ["MIN_PER_CELL", "bootstrap", "grid_shape", "precision_edges", "headline_values", "error_note",
           "store_labels", "compare_table", "write_compare", "edges_of"]

#: galaxies per precision cell below which the report and compare coarsen the grid
MIN_PER_CELL = 200
#: variables the headline chain reads (stamps never)
_NEEDED = ("mag", "size", "g_true", "e_true", "e", "e_err", "s2n", "fit_flags")


def grid_shape(n_galaxies: int, precision_grid=None) -> tuple[int, int]:
    """(n_mag, n_size) of the precision grid for a cube of ``n_galaxies``: ``precision_grid``
    when given, the paper's 30 x 12 when every cell can hold >= MIN_PER_CELL galaxies, else
    the largest coarser grid (aspect ratio kept near 30:12) that can."""
    if precision_grid is not None:
        n_mag, n_size = (int(v) for v in precision_grid)
        if n_mag < 1 or n_size < 1:
            raise ConfigError(f"precision grid must be two positive integers, got {precision_grid!r}")
        return n_mag, n_size
    n = int(n_galaxies)
    if n >= 360 * MIN_PER_CELL:
        return 30, 12
    n_mag = max(1, min(30, int(np.sqrt(n / MIN_PER_CELL * 30 / 12))))
    return n_mag, max(1, min(12, int(n / MIN_PER_CELL / n_mag)))


def precision_edges(ds: xr.Dataset, precision_grid=None):
    """(mag_edges, size_edges) of the precision grid of :func:`grid_shape` for this cube."""
    from .calibrate import grid_edges

    truth = ds[["mag", "size"]].compute()
    n_mag, n_size = grid_shape(ds.sizes["galaxy"], precision_grid)
    return grid_edges("precision", truth["mag"].values, truth["size"].values, n_mag, n_size)


def edges_of(cal: xr.Dataset):
    """(mag_edges, size_edges) of a calibration result's grid."""
    from .calibrate import _edges_of

    return _edges_of(cal, "mag_bin"), _edges_of(cal, "size_bin")


def headline_values(ds: xr.Dataset, edges, n_bootstrap: int = 50, resample=None, residuals: str = "observed") -> dict:
    """{quantity: (key, value)} of ``report.headline_rows`` on this cube: precision calibration
    on ``edges`` with ``n_bootstrap`` internal resamplings, delta_e, N_eff windows.

    resample: optional galaxy indices (with repeats) of a bootstrap replicate: the calibration
    counts each galaxy as often as it is drawn (frequency weights, ``calibrate(counts=...)``),
    N_eff sums over the drawn galaxies. residuals: the unit of delta_e (``calibrate``)."""
    from .calibrate import calibrate, with_delta_e
    from .report import headline_rows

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
    Returns a DataFrame indexed by quantity with columns key (into ``report.PAPER``), value,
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
    from . import config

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
    from .report import PAPER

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
    from pathlib import Path

    from . import plots
    from .calibrate import calibrate, grid_edges, with_delta_e
    from .neff import neff
    from .report import table_markdown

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
        f"{int(n_resamples)} bootstrap resamplings of the galaxies (seed {int(seed)}; see shapecube.headline). "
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
