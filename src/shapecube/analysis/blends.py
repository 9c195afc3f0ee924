"""What blending does to the shapes (docs/decisions.md#blend-analysis): per method, the precision
delta_e and the shear biases m, c of the galaxies of a blended cube (``sim.scene = "pairs"`` or
``"field"``) in bins of a blending variable, with bootstrap errors, and, against a reference cube
of the same galaxies drawn in isolation, the error inflation delta_e(blended) / delta_e(isolated).

The model in every bin and method is the calibration's (docs/decisions.md#calibration):
e^D_k - e^true_k = (1 + m) g_k + c_k + eta, k = 1, 2, one m for both components and one c per
component, fitted by ordinary least squares over the bin's usable galaxies (``fit_flags == 0``,
finite e); delta_e^2 = sum(eta^2) / (2 n - 3), the residual variance per component, and beside
it ``delta_e_mad`` = 1.4826 median|eta - median eta|, the same for Gaussian residuals but blind
to a minority of catastrophic fits (a swapped or merged pair): where the two differ, outliers
drive delta_e. Each is the
whole bin's scatter, not a per-cell value: bins of a variable drawn independently of the
galaxies' magnitudes and sizes (a pair's separation, its angle) hold the same mix of galaxies,
so bins compare like with like; for blendedness or flux ratio, which correlate with the
galaxy's own flux, compare each bin with its own reference value (``inflation``), which pairs
galaxy for galaxy.

Binning variables (``by``): ``"separation"``, the distance to the nearest other galaxy of the
scene in units of the LSST-like PSF FWHM (``neighbour_distance / psf_fwhm_lsst``);
``"flux_ratio"``, that neighbour's true flux over the galaxy's (:func:`nearest_neighbour`);
``"blendedness_lsst"`` / ``"blendedness_euclid"``, the truth's footprint blendedness; or any
other (galaxy,) variable of the cube.

Bootstrap (:func:`bin_statistics`): galaxies resampled with replacement within each bin
(multinomial counts), the same draw for every method and for the reference cube, so ratios and
differences between them carry their paired errors. Errors are the replicates' standard deviation.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from shapecube.analysis.grids import _bin_index
from shapecube.analysis.pending import PARTIAL_ATTR, finished_only
from shapecube.errors import ConfigError, CubeError
from shapecube.schema import decode_setting

__all__ = ["DEFAULT_EDGES", "BLEND_AXES", "nearest_neighbour", "blend_axis", "bin_statistics", "blending",
           "detection_fractions"]

#: the built-in binning variables, their units and default edges
BLEND_AXES = {
    "separation": ("LSST PSF FWHM", "distance to the nearest other galaxy of the scene, in LSST-like PSF FWHMs"),
    "flux_ratio": ("1", "the nearest other galaxy's true flux over this galaxy's"),
    "blendedness_lsst": ("1", "fraction of the flux in the galaxy's LSST-like footprint from other galaxies"),
    "blendedness_euclid": ("1", "fraction of the flux in the galaxy's Euclid-like footprint from other galaxies"),
}
DEFAULT_EDGES = {
    "separation": np.array([0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.5, 1e3]),
    "flux_ratio": np.array([0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 1e6]),
    "blendedness_lsst": np.array([0.0, 0.01, 0.03, 0.1, 0.3, 1.0]),
    "blendedness_euclid": np.array([0.0, 0.01, 0.03, 0.1, 0.3, 1.0]),
}
#: the two precision estimators of a bin: the rms residual and its outlier-proof twin, the MAD
PRECISIONS = ("delta_e", "delta_e_mad")
#: detection outcomes of ``detection_S`` (``shapecube.fit.detect``: MATCHED 0, BLENDED 1, UNDETECTED 2)
_OUTCOMES = {"blended": 1, "undetected": 2}


def _inflation(precision: str) -> str:
    return "inflation" + precision[len("delta_e"):]


def _gain(precision: str, ref: bool) -> str:
    return "jointpix_gain" + precision[len("delta_e"):] + ("_ref" if ref else "")


def _scene_kind(ds: xr.Dataset) -> str:
    if "scene" not in ds.variables or "position" not in ds.variables:
        raise CubeError("this cube has no scenes (variables 'scene' and 'position'): the blending analysis needs a "
                        "cube simulated with sim.scene = 'pairs' or 'field'")
    return decode_setting(ds.attrs, "simulation_config").get("scene", "pairs")


def nearest_neighbour(scene: np.ndarray, position: np.ndarray, side: float | None = None) -> tuple:
    """(index, distance) of each galaxy's nearest other galaxy of its scene: ``scene`` (n,) the
    scene index, ``position`` (n, 2) arcsec in the scene's tile, ``side`` the side of a periodic
    tile (minimum image) or None. index -1 and distance inf for a galaxy alone in its scene."""
    scene = np.asarray(scene)
    pos = np.asarray(position, dtype=float)
    n = scene.size
    order = np.argsort(scene, kind="stable")
    bounds = np.flatnonzero(np.diff(scene[order])) + 1
    index = np.full(n, -1, dtype=np.int64)
    dist = np.full(n, np.inf)
    for rows in np.split(order, bounds):
        if rows.size < 2:
            continue
        rel = pos[rows][:, None, :] - pos[rows][None, :, :]
        if side is not None:
            rel = rel - side * np.round(rel / side)
        d = np.hypot(rel[..., 0], rel[..., 1])
        np.fill_diagonal(d, np.inf)
        j = np.argmin(d, axis=1)
        index[rows] = rows[j]
        dist[rows] = d[np.arange(rows.size), j]
    return index, dist


def blend_axis(ds: xr.Dataset, by: str) -> tuple[np.ndarray, str, str]:
    """The per-galaxy values of the binning variable ``by`` (module docstring), its units and its
    description."""
    if by == "separation":
        kind = _scene_kind(ds)
        if "psf_fwhm_lsst" not in ds.variables:
            raise CubeError("the cube lacks 'psf_fwhm_lsst', the unit of the separation axis")
        side = float(ds.attrs["scene_tile_side"]) if kind == "field" else None
        _, dist = nearest_neighbour(ds["scene"].values, ds["position"].values, side)
        return dist / np.asarray(ds["psf_fwhm_lsst"].values, dtype=float), *BLEND_AXES[by]
    if by == "flux_ratio":
        kind = _scene_kind(ds)
        side = float(ds.attrs["scene_tile_side"]) if kind == "field" else None
        j, _ = nearest_neighbour(ds["scene"].values, ds["position"].values, side)
        flux = np.asarray(ds["flux"].values, dtype=float)
        return np.where(j >= 0, flux[np.maximum(j, 0)] / flux, np.nan), *BLEND_AXES[by]
    if by not in ds.variables or ds[by].dims != ("galaxy",):
        raise CubeError(f"cannot bin by {by!r}: not one of {', '.join(BLEND_AXES)} and not a (galaxy,) variable of "
                        "this cube")
    units, name = BLEND_AXES.get(by, (ds[by].attrs.get("units", "1"), ds[by].attrs.get("long_name", by)))
    return np.asarray(ds[by].values, dtype=float), units, name


def _sums(w: np.ndarray, d: np.ndarray, g: np.ndarray) -> tuple:
    """The least-squares fit of d_k = b g_k + c_k + eta (k = 1, 2) with weights w (B, n): slope b,
    intercepts c (B, 2) and residual variance per component, from weighted sums (vectorised over
    the B weight rows)."""
    s = w.sum(axis=1)[:, None]  # (B, 1)
    sg, sd = w @ g, w @ d  # (B, 2)
    sgg, sgd, sdd = w @ (g * g), w @ (g * d), w @ (d * d)
    with np.errstate(invalid="ignore", divide="ignore"):
        b = (sgd - sg * sd / s).sum(axis=1) / (sgg - sg**2 / s).sum(axis=1)  # (B,)
        c = (sd - b[:, None] * sg) / s
        ss = (sdd - 2 * b[:, None] * sgd - 2 * c * sd + b[:, None] ** 2 * sgg + 2 * b[:, None] * c * sg
              + c**2 * s).sum(axis=1)
        dof = 2 * s[:, 0] - 3
        var = np.where(dof > 0, np.maximum(ss, 0.0) / np.where(dof > 0, dof, 1.0), np.nan)
    return b, c, var


def _sd(replicates, axis=0) -> np.ndarray:
    """The bootstrap error: the replicates' standard deviation (a degenerate replicate of a tiny
    bin, NaN, left out)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(np.isfinite(replicates), replicates, np.nan)
        if np.isfinite(r).sum(axis=axis).min() < 2:
            return np.full(np.shape(r)[1:] if axis == 0 else (), np.nan)
        return np.nanstd(r, axis=axis, ddof=1)


def _mad(eta: np.ndarray) -> float:
    """The normalised median absolute deviation, 1.4826 median(|eta - median(eta)|): the rms of a
    Gaussian, insensitive to a minority of catastrophic fits."""
    if eta.size < 3:
        return np.nan
    return 1.4826 * float(np.median(np.abs(eta - np.median(eta))))


def bin_statistics(d: np.ndarray, g: np.ndarray, usable: np.ndarray, draws: np.ndarray) -> dict:
    """One bin, one method: m, c (2,), delta_e, delta_e_mad and their bootstrap replicates.

    d: (n, 2) e - e_true; g: (n, 2) the true shear; usable: (n,) bool; draws: (B, n) bootstrap
    counts over the bin's galaxies (``np.random.Generator.multinomial``; rows summing to n). The
    unusable galaxies get weight 0 in the estimate and in every replicate. delta_e is the rms
    residual (module docstring); delta_e_mad the residuals' normalised MAD (:func:`_mad`) about the
    same line. Returns ``m``, ``c``, ``delta_e``, ``delta_e_mad`` and their replicates ``m_rep``
    (B,), ``c_rep`` (B, 2), ``delta_e_rep``, ``delta_e_mad_rep`` (B,)."""
    g = np.asarray(g, dtype=float)
    ok = usable & np.isfinite(d).all(axis=1)
    d0 = np.where(ok[:, None], d, 0.0)
    w = np.vstack([ok.astype(float)[None, :], draws * ok[None, :]])
    b, c, var = _sums(w, d0, g)
    de = np.sqrt(var)
    mad = np.empty(len(w))
    rows = np.arange(len(d))
    for r in range(len(w)):
        idx = np.repeat(rows, w[r].astype(np.int64))
        mad[r] = _mad((d0[idx] - b[r] * g[idx] - c[r]).ravel()) if np.isfinite(b[r]) else np.nan
    return {"m": b[0] - 1.0, "c": c[0], "delta_e": de[0], "delta_e_mad": mad[0], "m_rep": b[1:] - 1.0,
            "c_rep": c[1:], "delta_e_rep": de[1:], "delta_e_mad_rep": mad[1:]}


def _method_rows(ds: xr.Dataset, methods) -> list[str]:
    have = [str(m) for m in ds["method"].values]
    if methods is None:
        return have
    missing = [m for m in methods if m not in have]
    if missing:
        raise CubeError(f"method(s) {', '.join(map(repr, missing))} not in this cube; its methods are {', '.join(have)}")
    return list(methods)


def _arrays(ds: xr.Dataset, methods: list[str]) -> dict:
    need = [v for v in ("e", "e_true", "g_true") if v not in ds.variables]
    if need:
        raise CubeError(f"the cube lacks {', '.join(map(repr, need))}: the blending analysis needs a fitted cube")
    out = {}
    g = ds["g_true"].transpose("galaxy", "component").values.astype(float)
    et = ds["e_true"].transpose("galaxy", "component").values.astype(float)
    for m in methods:
        sub = ds.sel({"method": m})
        e = sub["e"].transpose("galaxy", "component").values.astype(float)
        ok = np.isfinite(e).all(axis=1)
        if "fit_flags" in sub:
            ok &= sub["fit_flags"].values == 0
        out[m] = (e - et, ok)
    return {"g": g, "methods": out}


def _check_reference(ds: xr.Dataset, ref: xr.Dataset) -> None:
    for v in ("source_id", "e_true"):
        if v not in ref.variables or ref.sizes.get("galaxy") != ds.sizes.get("galaxy") or not np.array_equal(
                np.asarray(ref[v].values), np.asarray(ds[v].values)):
            raise CubeError(f"the reference cube does not hold the same galaxies as this one ({v!r} differs or is "
                            "missing): simulate it with the same seed, galaxy count and catalogue, sim.scene = "
                            "'isolated'")


def blending(ds: xr.Dataset, by: str = "separation", edges=None, reference: xr.Dataset | None = None,
             methods=None, roles=None, n_bootstrap: int = 100, seed: int = 0, partial: bool = False) -> xr.Dataset:
    """Precision and shear bias per bin of a blending variable and method (module docstring).

    ds: a fitted blended cube. by: the binning variable; edges: its bin edges (default
    :data:`DEFAULT_EDGES` for the built-in ones, else required; bins [lo, hi), the last closed).
    reference: the same galaxies fitted in isolation (the cube of the same seed, galaxy count and
    catalogue with ``sim.scene = "isolated"``): adds ``delta_e_ref``, ``m_ref`` and the paired
    ``inflation`` = delta_e / delta_e_ref. roles: keep only galaxies of these ``scene_role``
    values (e.g. ``(0,)`` the primaries, whose truth equals the isolated run's exactly).
    Returns a Dataset over (bin, method): ``n_galaxies`` (usable), ``n_excluded`` (flagged or
    non-finite fits), ``delta_e``, ``delta_e_mad``, ``m``, ``c`` (with component) and their
    ``_err``; with a reference ``*_ref`` of each and ``inflation`` / ``inflation_mad``; with both
    ``catcomb`` and ``jointpix``, ``jointpix_gain`` = (delta_e^catcomb - delta_e^jointpix) /
    delta_e^jointpix per bin (``jointpix_gain_mad`` of the MADs, ``*_ref`` of the reference's); with detection variables
    (``fit.detection = "sep"``), the fractions of unrecognised blends and undetected galaxies
    per catalogue (:func:`detection_fractions`)."""
    if not isinstance(n_bootstrap, (int, np.integer)) or n_bootstrap < 2:
        raise ConfigError(f"n_bootstrap must be an integer >= 2, got {n_bootstrap!r}")
    ds = finished_only(ds, partial, "blending()")
    x, units, long_name = blend_axis(ds, by)
    if edges is None:
        if by not in DEFAULT_EDGES:
            raise ConfigError(f"edges are needed to bin by {by!r} (defaults exist for {', '.join(DEFAULT_EDGES)})")
        edges = DEFAULT_EDGES[by]
    edges = np.asarray(edges, dtype=float)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ConfigError("edges must be an increasing 1-D array of at least two edges")
    methods = _method_rows(ds, methods)
    keep = np.ones(ds.sizes["galaxy"], dtype=bool)
    if roles is not None:
        keep &= np.isin(ds["scene_role"].values, list(roles))
    if reference is not None:
        if PARTIAL_ATTR in ds.attrs:
            raise CubeError("a partial cube cannot be paired with a reference: finish the run first")
        reference = finished_only(reference, False, "the reference cube")
        _check_reference(ds, reference)
        methods_ref = _method_rows(reference, methods)
    which = _bin_index(x, edges)  # the package's one binning rule: [lo, hi), the last bin closed; -1 outside
    inside = (which >= 0) & keep
    arrays = _arrays(ds, methods)
    ref_arrays = _arrays(reference, methods_ref) if reference is not None else None
    rng = np.random.default_rng(seed)
    nb, nm = edges.size - 1, len(methods)
    shape = (nb, nm)
    scalars = ["m", *PRECISIONS]
    out = {k: np.full(shape, np.nan) for v in scalars for k in (v, f"{v}_err")}
    out.update({k: np.full(shape + (2,), np.nan) for k in ("c", "c_err")})
    out["n_galaxies"] = np.zeros(shape, dtype=np.int64)
    out["n_excluded"] = np.zeros(shape, dtype=np.int64)
    if reference is not None:
        out.update({k: np.full(shape, np.nan) for v in scalars for k in (f"{v}_ref", f"{v}_ref_err")})
        out.update({k: np.full(shape, np.nan) for p in PRECISIONS for k in (_inflation(p), f"{_inflation(p)}_err")})
    gains = [(p, ref) for p in PRECISIONS for ref in ((False, True) if reference is not None else (False,))
             ] if "catcomb" in methods and "jointpix" in methods else []
    out.update({k: np.full(nb, np.nan) for p, ref in gains for k in (_gain(p, ref), f"{_gain(p, ref)}_err")})
    for i in range(nb):
        rows = np.flatnonzero(inside & (which == i))
        if rows.size < 3:
            continue
        draws = rng.multinomial(rows.size, np.full(rows.size, 1.0 / rows.size), size=n_bootstrap).astype(float)
        per = {}
        for j, m in enumerate(methods):
            d, ok = arrays["methods"][m]
            usable = ok[rows]
            if reference is not None:
                dr, okr = ref_arrays["methods"][m]
                usable = usable & okr[rows]
            out["n_galaxies"][i, j] = int(usable.sum())
            out["n_excluded"][i, j] = int((~ok[rows]).sum())
            per[m, False] = r = bin_statistics(d[rows], arrays["g"][rows], usable, draws)
            out["c"][i, j], out["c_err"][i, j] = r["c"], _sd(r["c_rep"])
            for v in scalars:
                out[v][i, j], out[f"{v}_err"][i, j] = r[v], _sd(r[f"{v}_rep"])
            if reference is not None:
                per[m, True] = rr = bin_statistics(dr[rows], ref_arrays["g"][rows], usable, draws)
                for v in scalars:
                    out[f"{v}_ref"][i, j], out[f"{v}_ref_err"][i, j] = rr[v], _sd(rr[f"{v}_rep"])
                for p in PRECISIONS:
                    with np.errstate(invalid="ignore", divide="ignore"):
                        out[_inflation(p)][i, j] = r[p] / rr[p]
                        out[f"{_inflation(p)}_err"][i, j] = _sd(r[f"{p}_rep"] / rr[f"{p}_rep"])
        for p, ref in gains:
            cc, jp = per["catcomb", ref], per["jointpix", ref]
            with np.errstate(invalid="ignore", divide="ignore"):
                out[_gain(p, ref)][i] = (cc[p] - jp[p]) / jp[p]
                out[f"{_gain(p, ref)}_err"][i] = _sd((cc[f"{p}_rep"] - jp[f"{p}_rep"]) / jp[f"{p}_rep"])
    return _dataset(out, edges, methods, by, units, long_name, ds, x, inside, which, n_bootstrap, seed, reference)


_ATTRS = {
    "n_galaxies": ("1", "usable galaxies of the bin (fit_flags == 0, finite e; in the reference too, if given)"),
    "n_excluded": ("1", "galaxies of the bin whose fit in this cube is flagged or non-finite"),
    "delta_e": ("1", "rms residual per component of e - e_true about (1 + m) g + c"),
    "delta_e_mad": ("1", "1.4826 x the median absolute deviation of the residuals about (1 + m) g + c"),
    "delta_e_mad_ref": ("1", "delta_e_mad of the same galaxies in the reference (isolated) cube"),
    "inflation_mad": ("1", "error inflation delta_e_mad / delta_e_mad_ref (paired)"),
    "jointpix_gain_mad": ("1", "(delta_e_mad^catcomb - delta_e_mad^jointpix) / delta_e_mad^jointpix"),
    "jointpix_gain_mad_ref": ("1", "jointpix_gain_mad of the same galaxies in the reference (isolated) cube"),
    "m": ("1", "multiplicative shear bias"),
    "c": ("1", "additive shear bias per component"),
    "delta_e_ref": ("1", "delta_e of the same galaxies in the reference (isolated) cube"),
    "m_ref": ("1", "m of the same galaxies in the reference (isolated) cube"),
    "inflation": ("1", "error inflation delta_e / delta_e_ref (paired)"),
    "jointpix_gain": ("1", "(delta_e^catcomb - delta_e^jointpix) / delta_e^jointpix"),
    "jointpix_gain_ref": ("1", "jointpix_gain of the same galaxies in the reference (isolated) cube"),
}


def _dataset(out, edges, methods, by, units, long_name, ds, x, inside, which, n_bootstrap, seed, reference):
    dims = {0: ("bin",), 1: ("bin", "method"), 2: ("bin", "method", "component")}
    data = {}
    for k, v in out.items():
        base = k[:-4] if k.endswith("_err") else k
        u, ln = _ATTRS[base]
        attrs = {"units": u, "long_name": ("bootstrap standard error of " if k.endswith("_err") else "") + ln}
        if not k.endswith("_err") and f"{k}_err" in out:
            attrs["ancillary_variables"] = f"{k}_err"
        data[k] = (dims[v.ndim - 1], v, attrs)
    res = xr.Dataset(data, coords={
        "bin": ("bin", 0.5 * (edges[:-1] + edges[1:]), {"units": units, "long_name": f"{long_name}: bin midpoint"}),
        "bin_lo": ("bin", edges[:-1], {"units": units, "long_name": "bin lower edge"}),
        "bin_hi": ("bin", edges[1:], {"units": units, "long_name": "bin upper edge"}),
        "method": ("method", np.array(methods, dtype=object)),
        "component": ("component", np.array([1, 2])),
    })
    res.update(detection_fractions(ds, x, inside, which, edges.size - 1))
    res.attrs = {"by": by, "units": units, "n_bootstrap": int(n_bootstrap), "bootstrap_seed": int(seed),
                 "model": "e - e_true = (1 + m) g + c + eta, OLS per bin and method",
                 "reference": "yes" if reference is not None else "none"}
    if PARTIAL_ATTR in ds.attrs:
        res.attrs[PARTIAL_ATTR] = ds.attrs[PARTIAL_ATTR]
    return res


def detection_fractions(ds: xr.Dataset, x=None, inside=None, which=None, n_bins: int | None = None) -> xr.Dataset:
    """The fractions of a cube's galaxies that detection records as unrecognised blends (merged
    into another galaxy's detection) and as undetected, per catalogue (``detection_lsst``,
    ``_euclid``, ``_joint``; only in cubes fitted with ``fit.detection = "sep"``), with binomial
    errors: overall, or per bin (``x``, ``inside``, ``which``, ``n_bins`` as :func:`blending`
    bins). An empty Dataset for a cube without detection."""
    out = {}
    for cat in ("lsst", "euclid", "joint"):
        v = f"detection_{cat}"
        if v not in ds.variables:
            continue
        outcome = np.asarray(ds[v].values)
        groups = [np.flatnonzero(inside & (which == i)) for i in range(n_bins)] if n_bins else [np.arange(outcome.size)]
        for name, code in _OUTCOMES.items():
            n = np.array([g.size for g in groups], dtype=float)
            p = np.array([(outcome[g] == code).mean() if g.size else np.nan for g in groups])
            err = np.sqrt(p * (1 - p) / np.where(n > 0, n, np.nan))
            dims = ("bin",) if n_bins else ()
            what = "unrecognised blends" if name == "blended" else "undetected galaxies"
            out[f"fraction_{name}_{cat}"] = (dims, p if n_bins else p[0], {
                "units": "1", "long_name": f"fraction of {what} in the {cat} catalogue",
                "ancillary_variables": f"fraction_{name}_{cat}_err"})
            out[f"fraction_{name}_{cat}_err"] = (dims, err if n_bins else err[0], {
                "units": "1", "long_name": f"binomial error of the fraction of {what} in the {cat} catalogue"})
    return xr.Dataset(out)
