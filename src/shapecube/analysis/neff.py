"""Effective number of galaxies (paper 2.4 and 3, docs/decisions.md#effective-number; Chang et al. 2013).

N_eff = sum_j sigma_SN^2 / (delta_e_j^2 + sigma_SN^2) over the galaxies of a bin of true
magnitude with S/N > ``snr_min`` (and a usable fit: ``fit_flags == 0``, finite error);
N_tot = all galaxies of the bin, before any cut.

S/N of the catalogue combination: the paper's rule S/N_catcomb = sqrt(S/N_L^2 + S/N_E^2). The
engine stores it as ``s2n`` of ``catcomb``; where that value is missing (NaN) it is filled here by
the rule from the ``lsst`` and ``euclid`` values (:func:`catcomb_s2n`).

Binning uses xarray's ``groupby`` with the calibration's ``BinGrouper`` of explicit edges
(``shapecube.analysis.grids.bin_grouper``: bins [lo, hi), the last one closed; flox underneath), so a
dask-backed cube stays lazy until the tiny result is computed.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from shapecube.analysis.grids import bin_grouper
from shapecube.analysis.pending import PARTIAL_ATTR, finished_only
from shapecube.errors import ConfigError, CubeError
from shapecube.schema import SIGMA_SN

__all__ = ["DEFAULT_MAG_EDGES", "catcomb_s2n", "neff", "neff_terms"]

#: Default true-magnitude bins (Fig. 6): 0.5 mag wide from 20 to 24.5, then 24.5-25.2 (the
#: faint regime the paper quotes as one range).
DEFAULT_MAG_EDGES = np.array([20.0, 20.5, 21.0, 21.5, 22.0, 22.5, 23.0, 23.5, 24.0, 24.5, 25.2])


def neff_terms(delta_e, sigma_sn: float = SIGMA_SN):
    """Per-galaxy contribution sigma_SN^2 / (delta_e^2 + sigma_SN^2) (pure numpy; NaN -> 0)."""
    delta_e = np.asarray(delta_e, dtype=float)
    with np.errstate(invalid="ignore"):
        t = sigma_sn**2 / (delta_e**2 + sigma_sn**2)
    return np.where(np.isfinite(t), t, 0.0)


def catcomb_s2n(s2n: xr.DataArray) -> xr.DataArray:
    """``s2n`` (galaxy, method) with missing catcomb values filled by sqrt(S/N_L^2 + S/N_E^2)."""
    methods = [str(v) for v in s2n["method"].values]
    if "catcomb" not in methods or not {"lsst", "euclid"} <= set(methods):
        return s2n
    rule = np.hypot(s2n.sel({"method": "lsst"}), s2n.sel({"method": "euclid"}))
    cc = s2n.sel({"method": "catcomb"})
    filled = cc.where(np.isfinite(cc), rule)
    is_cc = s2n["method"] == "catcomb"
    return xr.where(is_cc, filled, s2n, keep_attrs=True).transpose(*s2n.dims)


def neff(
    ds: xr.Dataset,
    snr_min: float = 10.0,
    sigma_sn: float = SIGMA_SN,
    mag_edges=None,
    error: str = "delta_e",
    methods=None,
    partial: bool = False,
) -> xr.Dataset:
    """N_eff and N_tot per bin of true magnitude and method.

    ds: the cube with ``mag``, ``s2n``, and ``delta_e`` (``error="delta_e"``, the robust error,
    see ``shapecube.analysis.calibration.with_delta_e``) or ``e_err`` (``error="e_err"``, the fitter's).
    mag_edges: bin edges in mag (default :data:`DEFAULT_MAG_EDGES`; last bin closed).
    Returns a Dataset over (mag_bin, method): ``neff``, ``ntot``, ``n_selected`` (galaxies
    passing the cut) and ``neff_fraction`` = neff / ntot, with numeric bin midpoints and edges.
    partial: a cube with pending galaxies is refused unless True (then: finished galaxies only).
    """
    if error not in ("delta_e", "e_err"):
        raise ConfigError(f"error must be 'delta_e' or 'e_err', not {error!r}")
    missing = [v for v in ("mag", "s2n", error) if v not in ds.variables]
    if missing:
        raise CubeError(
            f"the cube lacks the variable(s) {', '.join(repr(v) for v in missing)} needed for N_eff"
            + (" (add 'delta_e' with shapecube.analysis.calibration.with_delta_e)" if "delta_e" in missing else "")
        )
    ds = finished_only(ds, partial, "neff()")
    edges = np.asarray(DEFAULT_MAG_EDGES if mag_edges is None else mag_edges, dtype=float)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ConfigError("mag_edges must be an increasing 1-D array of at least two edges")
    if methods is not None:
        ds = ds.sel({"method": list(methods)})
    err = ds[error]
    s2n = catcomb_s2n(ds["s2n"])
    sel = s2n > snr_min
    if "fit_flags" in ds:
        sel = sel & (ds["fit_flags"] == 0)
    term = xr.apply_ufunc(neff_terms, err, kwargs={"sigma_sn": sigma_sn}, dask="parallelized",
                          output_dtypes=[float])
    parts = xr.Dataset(
        {
            "neff": term.where(sel, 0.0),
            "n_selected": sel.astype(float),
            "ntot": xr.ones_like(ds["mag"], dtype=float),
        },
        coords={"mag": ds["mag"]},
    )
    # bins [lo, hi) with the last one closed, the calibration's binning (one helper for both)
    out = parts.groupby(mag=bin_grouper(edges)).sum()
    out = out.rename({"mag_bins": "mag_bin"})
    out = out.assign_coords(
        mag_bin=("mag_bin", 0.5 * (edges[:-1] + edges[1:]), {"units": "mag", "long_name": "true magnitude bin midpoint"}),
        mag_bin_lo=("mag_bin", edges[:-1], {"units": "mag", "long_name": "true magnitude bin lower edge"}),
        mag_bin_hi=("mag_bin", edges[1:], {"units": "mag", "long_name": "true magnitude bin upper edge"}),
    )
    out["ntot"] = out["ntot"].isel({"method": 0}, drop=True) if "method" in out["ntot"].dims else out["ntot"]
    out["ntot"] = out["ntot"].broadcast_like(out["neff"])
    out["neff_fraction"] = out["neff"] / out["ntot"].where(out["ntot"] > 0)
    out = out.transpose("mag_bin", "method")
    attrs = {
        "neff": ("1", "effective number of galaxies N_eff (Chang et al. 2013), S/N > snr_min"),
        "ntot": ("1", "total number of galaxies in the bin, before the S/N cut"),
        "n_selected": ("1", "galaxies passing the S/N cut with a usable fit"),
        "neff_fraction": ("1", "N_eff / N_tot"),
    }
    for k, (u, ln) in attrs.items():
        out[k].attrs = {"units": u, "long_name": ln}
    out.attrs = {"snr_min": float(snr_min), "sigma_sn": float(sigma_sn), "error": error,
                 "catcomb_s2n_rule": "sqrt(s2n_lsst**2 + s2n_euclid**2) where catcomb s2n is missing"}
    if PARTIAL_ATTR in ds.attrs:
        out.attrs[PARTIAL_ATTR] = ds.attrs[PARTIAL_ATTR]
    return out
