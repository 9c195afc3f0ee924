"""Shear calibration and robust ellipticity errors (paper 2.3; docs/decisions.md#calibration).

Model, per method D and component i:  e_i^D = (1 + m^D) e_i^lensed-part + c^D + eta_i^D,
with eta of variance (delta_e^D)^2.

Layers (STYLE): the kernels of ``calibration_kernels`` are pure numpy and know nothing of
xarray; :func:`calibrate` and :func:`with_delta_e` take and return xarray objects; the accessor
(``ds.shapecube.calibrate``) only delegates.

How the calibration is computed (decisions, all visible in the result's ``attrs``)
----------------------------------------------------------------------------------
* Cells. Precision grid: 30 equal-percentile bins of true magnitude (percentiles over every
  galaxy with finite truth) x 12 equal-width bins of true log10(size) between the smallest and
  largest size. Accuracy grid: magnitude edges 20, 23, 24, 24.6, 25.2 x six log-spaced size bins
  from 0.05" to 3" (the paper says "32 bins"; 4 x 6 = 24). The last bin of each axis is closed.
* Shear bins. Every galaxy enters twice, (g_1, e_1) and (g_2, e_2) as two *entries*. In each
  cell the entries are sorted by true shear and split by rank into ``n_shear_bins`` bins of
  (almost) equal count: equal-percentile bins. The bins are fixed by the truth only, so all
  methods share them; a galaxy excluded for a method (``fit_flags != 0`` or a non-finite
  e / error) keeps its place with zero weight.
* Per shear bin: g_true = sum(w g)/sum(w), g_obs = sum(w (e^D - e^true))/sum(w), with
  w = 1 / (Delta_e^2 + sigma_SN^2); Delta_e is ``e_err`` (``weights="fitter"``) or a previous
  precision calibration's ``delta_e`` mapped onto the galaxies (``weights="robust"``).
  e^true is the intrinsic ellipticity, so e^D - e^true is shape-noise free: (1+m) g + c + eta.
* Bootstrap. sigma_g is the standard deviation (ddof=1) of g_obs over ``n_bootstrap``
  Poisson bootstrap replicates: in replicate b every entry counts P times, P ~ Poisson(1) (the
  large-sample limit of resampling a bin with replacement), so the replicate's g_obs of a bin
  is sum(P w y)/sum(P w); the same weights serve every method. P comes from a counter-based
  generator, the Poisson(1) inverse CDF of splitmix64(splitmix64(seed * 1000003 + b) + entry)
  with entry = 2 * galaxy + component - 1 (:func:`shapecube.analysis.replicates.replicate_weights`), so each
  chunk of galaxies draws its own weights and a seed gives the same numbers whatever the
  chunking of the input. (Before the calibration moved to groupby/flox, each replicate drew,
  per bin, as many entries as the bin holds, uniformly among them: a multinomial resampling
  that needs the whole bin at once; the two give statistically the same sigma_g,
  benchmarks/RESULTS.md#calibration.)
* Fit. Weighted least squares of g_obs = (1+m) g_true + c over the shear bins with weights
  1/sigma_g^2 (bins with sigma_g = 0 or non-finite are dropped); m_err, c_err are the square
  roots of the diagonal of the inverse normal matrix (not rescaled by the reduced chi^2).
* delta_e. The residual r_b = g_true,b - (g_obs,b - c)/(1+m) of shear bin b is the error of a
  weighted MEAN; its variance is delta_e^2 / N_b with N_b = (sum w)^2 / sum w^2 the effective
  number of entries of the bin. Decision: delta_e = sqrt(sum_b N_b r_b^2 / (n_bins - 2))
  (the scatter of the residuals, converted per galaxy by sqrt(N_b), ddof = 2 for the two fitted
  parameters). Cross-check, ``delta_e_direct``: the per-entry calibrated residuals
  d = (e^D - e^true - c)/(1+m) - g, delta_e_direct^2 = sum(w^2 d^2) / sum(w^2) over the cell
  (w^2-weighted, because that is the average of delta_e_j^2 the shear-bin estimator measures).
  Units, decision: by default (``residuals="observed"``) both are std(eta) of the model above
  (the residuals are multiplied back by |1+m|), because in calibrated units (the paper's
  literal "difference between the true and calibrated shear", ``residuals="calibrated"``,
  = std(eta)/|1+m_hat|) the noise of m_hat enters delta_e: with the paper's numbers (~2900
  galaxies per precision cell, shear rms 0.02, delta_e ~ 0.3) m_err ~ 0.2 per cell.
* Cells holding fewer than ``n_shear_bins`` usable galaxies (2 entries per shear bin), or, in a
  bootstrap replicate (``counts=``), fewer distinct galaxies than that, give NaN,
  shear bins with fewer than 2 usable entries are dropped from the fit; a cube
  with fewer galaxies in the grid than n_cells x n_shear_bins is refused (CubeError).

How it runs: the truth (``mag``, ``size``, ``g_true``) is loaded for the grid's percentile edges
and the shear bins' ranks, global order statistics; everything else is one pass over the cube,
chunk by chunk (``CHUNK_GALAXIES``): per entry the terms of ``calibration_kernels.TERMS`` summed per
(magnitude bin, size bin, shear bin, method) by ``Dataset.groupby`` with ``BinGrouper``s on
``mag`` and ``size`` (:func:`bin_grouper`) and the shear-bin labels (flox underneath), and the
bootstrap's per-replicate sums by the same groupers through a flox ``Aggregation`` (a numba kernel
that draws the replicate weights as it sums). The small per-bin tables then go to
``calibration_kernels.estimate`` (sigma_g, the fit, delta_e). On a dask-backed cube that is two
computes (the truth, then the reductions); the data are read chunk by chunk. The bootstrap's
partial sums are n_bootstrap x (1 + 2 methods) x n_bins floats a chunk (26 MB for 50 replicates
on the precision grid), so memory grows with ``n_bootstrap``. See ``benchmarks/bench_calibrate.py``.
"""

from __future__ import annotations

import functools
import uuid
import warnings

import dask
import dask.array as da
import numpy as np
import pandas as pd
import xarray as xr
from flox import Aggregation
from flox.xarray import xarray_reduce
from xarray.groupers import EncodedGroups, Grouper

from shapecube.analysis.calibration_kernels import (
    CHUNK_GALAXIES,
    TERMS,
    bootstrap_columns,
    check_settings,
    entry_terms,
    estimate,
    shear_bins,
)
from shapecube.analysis.grids import GRIDS, bin_grouper, cell_index, grid_policy, min_galaxies
from shapecube.analysis.pending import PARTIAL_ATTR, finished_only
from shapecube.analysis.replicates import bootstrap_group_sums
from shapecube.errors import ConfigError, CubeError
from shapecube.schema import SIGMA_SN, require

__all__ = ["binned_sums", "calibrate", "with_delta_e"]

def _caller_stacklevel() -> int:
    """The ``stacklevel`` of ``warnings.warn`` that names the first frame outside the shapecube
    package (the user's call, not ``accessor.py``)."""
    import os
    import sys

    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(package + os.sep):
        frame, level = frame.f_back, level + 1
    return level


# ------------------------------------------------------------------------------------------
# xarray layer
# ------------------------------------------------------------------------------------------
class _LabelGrouper(Grouper):
    """An xarray grouper of a variable that holds its group's index already, 0 .. n - 1
    (-1: in no group): the shear bins (ranks within a cell, not bins of fixed edges). Unlike
    ``UniqueGrouper(labels=...)`` it does no work per chunk."""

    def __init__(self, n: int):
        self.n = int(n)

    def factorize(self, group) -> EncodedGroups:
        return EncodedGroups(codes=group.copy(data=group.data.astype(np.int64)), full_index=pd.RangeIndex(self.n),
                             unique_coord=xr.Variable(group.name, np.arange(self.n)))

    def reset(self):
        return _LabelGrouper(self.n)


#: the bootstrap's reduction runs on chunks of this many ``binned_sums`` chunks
BOOTSTRAP_CHUNKS = 4


def _flox_bootstrap_chunk(group_idx, array, *, size, n_bootstrap, seed, **_):
    """flox chunk function of the bootstrap sums: ``array`` (n_bootstrap, 2 + 2k, N) is the
    bootstrap input (:func:`bootstrap_columns`) broadcast along the replicate axis (a view, not a
    copy: the kernel reads its first row, and draws replicate b's weights itself)."""
    if array.shape[0] != n_bootstrap:
        raise ValueError(f"the replicate axis must be one chunk of {n_bootstrap}, got {array.shape[0]}")
    cols = array[0]
    out = bootstrap_group_sums(np.asarray(group_idx, dtype=np.int64), cols[0].astype(np.int64),
                               cols[1].astype(np.int64), cols[2:].T, int(size), int(n_bootstrap), int(seed))
    # keep the input's column count (flox keeps the axis): a zero row where the counts were
    return np.concatenate([out[:, :1], np.zeros_like(out[:, :1]), out[:, 1:]], axis=1)


def _bootstrap_aggregation(n_bootstrap: int, seed: int) -> Aggregation:
    """A flox Aggregation: per group and replicate, sum(P) and sum(P x) of the bootstrap input,
    with P the counter-based Poisson(1) replicate weights; chunks combine by summing."""
    chunk = functools.partial(_flox_bootstrap_chunk, n_bootstrap=int(n_bootstrap), seed=int(seed))
    return Aggregation("shapecube_bootstrap_sums", numpy=chunk, chunk=chunk, combine="sum", fill_value=0.0,
                       final_fill_value=0.0, dtypes=np.float64, final_dtype=np.float64)


def _good_block(e, err, flags):
    """(n, k) usable galaxies of a chunk: finite e and error, ``fit_flags == 0``."""
    good = np.isfinite(e).all(axis=-1) & np.isfinite(err)
    return good if flags is None else good & (flags == 0)


def _terms_block(g_true, e_true, e, err, flags=None, counts=None, *, sigma_sn):
    return entry_terms(g_true, e_true, e, err, _good_block(e, err, flags), counts, sigma_sn)


def _boot_block(e, e_true, err, galaxy, flags=None, counts=None, *, sigma_sn):
    return bootstrap_columns(e, e_true, err, _good_block(e, err, flags), counts, galaxy, sigma_sn)


def binned_sums(sub: xr.Dataset, err_name: str, mag_edges, size_edges, shear_bin, n_shear_bins: int = 20,
                n_bootstrap: int = 50, seed: int = 0, sigma_sn: float = SIGMA_SN, counts=None,
                chunk: int = CHUNK_GALAXIES):
    """The calibration's binned reductions, lazily: ``(sums, boot)`` as dask-backed DataArrays.

    sub: the cube's ``mag``, ``size``, ``g_true``, ``e_true``, ``e``, ``err_name`` (and
    ``fit_flags``), numpy- or dask-backed, (re)chunked to ``chunk`` galaxies, so that the sums
    are the same, bit for bit, whatever the input's chunking. shear_bin: (galaxy, component) numpy
    labels (:func:`calibrate_core.shear_bins`). sums: :data:`TERMS` summed per (mag_bins,
    size_bins, shear_bin, method, term), by ``groupby`` with :func:`bin_grouper` on ``mag`` and
    ``size``; boot: (replicate, mag, size, shear_bin, column) the bootstrap sums (sum P, then
    sum P w and sum P w y per method) by the same groupers through flox. Nothing is computed.
    """
    token = uuid.uuid4().hex  # names the in-memory arrays' chunks, instead of hashing their data
    sub = sub.chunk({"galaxy": int(chunk), "method": -1, "component": -1}, token=token)
    n, k = sub.sizes["galaxy"], sub.sizes["method"]
    gchunks = sub.chunks["galaxy"]
    # the group variables, dask-backed like the data (xarray then factorizes them lazily, chunk
    # by chunk, instead of listing every group's members), without index coordinates
    groups = {
        "mag": xr.DataArray(sub["mag"].data.astype(float), dims="galaxy", name="mag"),
        "size": xr.DataArray(sub["size"].data.astype(float), dims="galaxy", name="size"),
        "shear_bin": xr.DataArray(da.from_array(np.asarray(shear_bin), chunks=(gchunks, 2), name=f"sb-{token}"),
                                  dims=("galaxy", "component"), name="shear_bin"),
    }
    g = sub["g_true"].transpose("galaxy", "component").data
    et = sub["e_true"].transpose("galaxy", "component").data
    e = sub["e"].transpose("galaxy", "method", "component").data
    err = sub[err_name].transpose("galaxy", "method").data
    # optional inputs, by keyword: fit_flags (the usable galaxies are found chunk by chunk) and counts
    flags = (sub["fit_flags"].transpose("galaxy", "method").data, "gk") if "fit_flags" in sub else (None, None)
    cnt = (None, None) if counts is None else \
        (da.from_array(np.asarray(counts, dtype=float), chunks=(gchunks,), name=f"counts-{token}"), "g")
    terms = da.blockwise(_terms_block, "tkgc", g, "gc", et, "gc", e, "gkc", err, "gk", *flags, *cnt,
                         new_axes={"t": len(TERMS)}, dtype=float, concatenate=True, sigma_sn=float(sigma_sn),
                         meta=np.empty((0, 0, 0, 0), dtype=float))
    pos = da.arange(n, chunks=(gchunks,))
    bcols = da.blockwise(_boot_block, "qgc", e, "gkc", et, "gc", err, "gk", pos, "g", *flags, *cnt,
                         new_axes={"q": 2 + 2 * k}, dtype=float, concatenate=True, sigma_sn=float(sigma_sn),
                         meta=np.empty((0, 0, 0), dtype=float))
    groupers = {"mag": bin_grouper(mag_edges), "size": bin_grouper(size_edges),
                "shear_bin": _LabelGrouper(n_shear_bins)}
    cube = xr.Dataset({"terms": (("term", "method", "galaxy", "component"), terms)},
                      coords={"term": list(TERMS), **groups})
    sums = cube.groupby(**groupers).sum(skipna=False, min_count=0, fill_value=0.0)["terms"]
    sums = sums.transpose("mag_bins", "size_bins", "shear_bin", "method", "term")
    # the bootstrap in chunks of BOOTSTRAP_CHUNKS chunks: its partial sums per chunk are large
    # (n_bootstrap x (1 + 2k) x n_bins), so fewer of them to combine
    big = {"galaxy": BOOTSTRAP_CHUNKS * int(chunk)}
    codes = [groupers[name].factorize(groups[name]).codes.rename(name).chunk(big) for name in groupers]
    rep = xr.DataArray(bcols, dims=("column", "galaxy", "component")).chunk(big)
    rep = rep.expand_dims(replicate=int(n_bootstrap))
    boot = xarray_reduce(rep, *codes, func=_bootstrap_aggregation(n_bootstrap, seed),
                         expected_groups=tuple(pd.RangeIndex(len(x) - 1) for x in (mag_edges, size_edges))
                         + (pd.RangeIndex(int(n_shear_bins)),),
                         isbin=False, dim=("galaxy", "component"))
    boot = boot.transpose("replicate", "mag", "size", "shear_bin", "column")
    boot = boot.isel(column=[0, *range(2, 2 + 2 * k)])  # drop the counts' placeholder row
    return sums, boot


def _bin_coords(mag_edges, size_edges, methods):
    return {
        "mag_bin": ("mag_bin", 0.5 * (mag_edges[:-1] + mag_edges[1:]),
                    {"units": "mag", "long_name": "true magnitude bin midpoint"}),
        "mag_bin_lo": ("mag_bin", mag_edges[:-1], {"units": "mag", "long_name": "true magnitude bin lower edge"}),
        "mag_bin_hi": ("mag_bin", mag_edges[1:], {"units": "mag", "long_name": "true magnitude bin upper edge"}),
        "size_bin": ("size_bin", np.sqrt(size_edges[:-1] * size_edges[1:]),
                     {"units": "arcsec", "long_name": "true size bin midpoint (geometric, i.e. in log size)"}),
        "size_bin_lo": ("size_bin", size_edges[:-1], {"units": "arcsec", "long_name": "true size bin lower edge"}),
        "size_bin_hi": ("size_bin", size_edges[1:], {"units": "arcsec", "long_name": "true size bin upper edge"}),
        "method": ("method", list(methods), {"units": "1", "long_name": "shape measurement method"}),
    }


_CAL_ATTRS = {
    "m": ("1", "multiplicative shear bias m", "m_err"),
    "m_err": ("1", "1 sigma error of m", None),
    "c": ("1", "additive shear bias c", "c_err"),
    "c_err": ("1", "1 sigma error of c", None),
    "mc_cov": ("1", "covariance of m and c", None),
    "delta_e": ("1", "robust ellipticity error per galaxy and component (shear-bin scatter)", None),
    "delta_e_direct": ("1", "robust ellipticity error, direct per-galaxy scatter of calibrated residuals", None),
    "n_galaxies": ("1", "number of usable galaxies in the bin", None),
    "n_excluded": ("1", "galaxies in the bin excluded (fit_flags != 0 or non-finite e / error)", None),
    "n_shear_bins_used": ("1", "number of shear bins entering the fit", None),
}


def calibrate(
    ds: xr.Dataset,
    grid: str = "precision",
    weights: str = "fitter",
    sigma_sn: float = SIGMA_SN,
    n_bootstrap: int = 50,
    n_shear_bins: int = 20,
    seed: int = 0,
    methods=None,
    edges=None,
    residuals: str = "observed",
    partial: bool = False,
    counts=None,
    grids=None,
) -> xr.Dataset:
    """Shear calibration of a cube: m, c and the robust error delta_e per cell and method.

    ds: the cube; reads only ``mag``, ``size`` (galaxy), ``g_true``, ``e_true`` (galaxy,
    component), ``e`` (galaxy, method, component), ``e_err`` or ``delta_e`` (galaxy, method) and
    ``fit_flags`` if present: the truth (mag, size, g_true) is loaded, the rest read chunk by
    chunk in one pass (:func:`binned_sums`); stamps never are.
    grid: ``"precision"`` (30 x 12) or ``"accuracy"`` (4 x 6). weights: ``"fitter"`` (Delta_e =
    ``e_err``) or ``"robust"`` (Delta_e = ``delta_e``, see :func:`with_delta_e`).
    edges: optional ``(mag_edges, size_edges)`` (mag, arcsec) replacing the grid's edges; without
    them the grid is the grid policy's (``shapecube.analysis.grids.grid_policy``: the paper's on a
    cube that fills it, else coarser, with a warning and ``attrs["grid_note"]``, as `shapecube
    report` chooses it). grids: a ``GridChoice`` of that policy computed already (no warning).
    residuals: ``"observed"`` (default: delta_e = std(eta)) or ``"calibrated"`` (std(eta)/|1+m|).
    partial: a cube from an unfinished store (pending galaxies) is refused unless True; then the
    finished galaxies only are used and ``attrs["partial"]`` says so.
    counts: optional frequency weight per galaxy (see :func:`calibrate_arrays`).

    Returns a Dataset over (mag_bin, size_bin, method) with m, m_err, c, c_err, mc_cov,
    delta_e, delta_e_direct, n_galaxies, n_excluded, n_shear_bins_used; numeric bin midpoints
    and edges as coordinates; the settings in ``attrs``. See the module docstring.
    """
    if grid not in GRIDS:
        raise ConfigError(f"grid must be one of {GRIDS}, not {grid!r}")
    if weights not in ("fitter", "robust"):
        raise ConfigError(f"weights must be 'fitter' or 'robust', not {weights!r}")
    err_name = "e_err" if weights == "fitter" else "delta_e"
    require(ds, ["e", err_name, "mag", "size", "g_true", "e_true"], "calibrate()")
    ds = finished_only(ds, partial, "calibrate()")
    if methods is None:
        methods = [str(v) for v in ds["method"].values]
    methods = list(methods)
    check_settings(residuals, n_bootstrap, n_shear_bins)
    names = ["mag", "size", "g_true", "e_true", "e", err_name]
    if "fit_flags" in ds:
        names.append("fit_flags")
    sub = ds[names]
    if [str(v) for v in sub["method"].values] != methods:
        sub = sub.sel({"method": methods})
    if list(sub["component"].values) != [1, 2]:
        sub = sub.sel(component=[1, 2])
    # the truth pass: grid edges and shear-bin ranks are order statistics of all galaxies
    truth = sub[["mag", "size", "g_true"]].compute()
    sub = sub.assign(truth)

    mag = truth["mag"].values.astype(float)
    size = truth["size"].values.astype(float)
    if edges is None:  # the grid policy's (shapecube.analysis.grids.grid_policy), as `shapecube report` has it
        choice = grids if grids is not None else grid_policy(mag, size, n_shear_bins=int(n_shear_bins),
                                                            residuals=residuals)
        try:
            mag_edges, size_edges = choice.edges_of(grid)
        except CubeError as err:
            raise CubeError(f"calibrate(): {err}; pass edges=(mag_edges, size_edges) to choose a grid, or simulate "
                            "more galaxies") from None
        grid_attrs = choice.attrs(grid)
        if grids is None and (choice.coarsened(grid) or grid in choice.sparse):
            warnings.warn(f"calibrate(): {choice.note}", stacklevel=_caller_stacklevel())
    else:
        mag_edges, size_edges = (np.asarray(a, dtype=float) for a in edges)
        if mag_edges.ndim != 1 or size_edges.ndim != 1 or len(mag_edges) < 2 or len(size_edges) < 2 \
                or np.any(np.diff(mag_edges) <= 0) or np.any(np.diff(size_edges) <= 0):
            raise ConfigError("edges must be two increasing 1-D arrays (mag_edges, size_edges)")
        grid_attrs = {"grid": "custom", "grid_shape": f"{len(mag_edges) - 1} x {len(size_edges) - 1}"}
    cell = cell_index(mag, size, mag_edges, size_edges)
    n_mag, n_size = len(mag_edges) - 1, len(size_edges) - 1
    n_cells = n_mag * n_size
    n_inside = int((cell >= 0).sum())
    minimum = min_galaxies(n_cells, n_shear_bins)
    if n_inside < minimum:
        raise CubeError(
            f"too few galaxies for the {grid} grid: {n_inside} inside it, need at least "
            f"{minimum} ({n_cells} cells x {n_shear_bins} shear bins); pass a coarser grid with "
            f"edges=shapecube.analysis.grids.grid_edges({grid!r}, mag, size, n_mag, n_size) (or leave edges out: "
            "the grid policy picks one the cube can fill), or simulate more galaxies"
        )
    g_true = truth["g_true"].transpose("galaxy", "component").values.astype(float)
    sb = shear_bins(cell, g_true, n_cells, int(n_shear_bins))
    sums, boot = binned_sums(sub, err_name, mag_edges, size_edges, sb, n_shear_bins=int(n_shear_bins),
                             n_bootstrap=int(n_bootstrap), seed=int(seed), sigma_sn=sigma_sn, counts=counts)
    sums, boot = dask.compute(sums.data, boot.data)  # the one pass over the cube
    nsb, k = int(n_shear_bins), len(methods)
    out = estimate(sums.reshape(n_cells, nsb, k, len(TERMS)), boot.reshape(int(n_bootstrap), n_cells, nsb, -1),
                   np.bincount(cell[cell >= 0], minlength=n_cells), nsb, residuals)
    data_vars = {}
    for key, (units, long_name, anc) in _CAL_ATTRS.items():
        attrs = {"units": units, "long_name": long_name}
        if anc:
            attrs["ancillary_variables"] = anc
        data_vars[key] = (("mag_bin", "size_bin", "method"),
                          out[key].reshape(n_mag, n_size, len(methods)), attrs)
    from shapecube._version import __version__

    return xr.Dataset(
        data_vars,
        coords=_bin_coords(mag_edges, size_edges, methods),
        attrs={
            **grid_attrs,
            "grid_base": grid,
            "weights": weights,
            "sigma_sn": float(sigma_sn),
            "seed": int(seed),
            "n_bootstrap": int(n_bootstrap),
            "n_shear_bins": int(n_shear_bins),
            "residuals": residuals,
            "n_galaxies_total": int(mag.size),
            "n_galaxies_outside_grid": int(mag.size - n_inside),
            "shapecube_version": __version__,
            **({PARTIAL_ATTR: ds.attrs[PARTIAL_ATTR]} if PARTIAL_ATTR in ds.attrs else {}),
        },
    )


def _edges_of(cal: xr.Dataset, name: str) -> np.ndarray:
    lo, hi = cal[f"{name}_lo"].values, cal[f"{name}_hi"].values
    return np.append(lo, hi[-1]).astype(float)


def _lookup(mag, size, mag_edges, size_edges, table):
    """table (n_mag * n_size, k) looked up at each galaxy's cell -> (n, k); NaN outside."""
    cell = cell_index(mag, size, mag_edges, size_edges)
    out = table[np.where(cell >= 0, cell, 0)]
    out[cell < 0] = np.nan
    return out


def with_delta_e(ds: xr.Dataset, cal: xr.Dataset) -> xr.Dataset:
    """``ds`` with ``delta_e`` (galaxy, method): each galaxy's cell value of ``cal.delta_e``.

    cal: a calibration result (normally the precision grid). Galaxies outside the grid (and
    methods absent from ``cal``) get NaN. Lazy: dask-backed ``mag``/``size`` stay lazy.
    """
    require(ds, ["mag", "size"], "with_delta_e()")
    if "delta_e" not in cal:
        raise CubeError("the calibration result lacks 'delta_e'")
    mag_edges, size_edges = _edges_of(cal, "mag_bin"), _edges_of(cal, "size_bin")
    methods = [str(v) for v in ds["method"].values] if "method" in ds.dims else list(cal.method.values)
    de = cal["delta_e"].reindex(indexers={"method": methods}).transpose("mag_bin", "size_bin", "method")
    table = de.values.reshape(-1, len(methods))
    delta_e = xr.apply_ufunc(
        _lookup,
        ds["mag"],
        ds["size"],
        kwargs={"mag_edges": mag_edges, "size_edges": size_edges, "table": table},
        output_core_dims=[["method"]],
        dask="parallelized",
        output_dtypes=[float],
        dask_gufunc_kwargs={"output_sizes": {"method": len(methods)}},
    )
    delta_e = delta_e.assign_coords(method=methods)
    delta_e.attrs = {
        "units": "1",
        "long_name": "robust ellipticity error per galaxy (from the calibration cell)",
        "grid": cal.attrs.get("grid", ""),
    }
    return ds.assign(delta_e=delta_e.transpose("galaxy", "method"))
