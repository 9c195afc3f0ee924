"""The calibration kernels (pure numpy / numba, no xarray), as the named steps of the estimator.

The method is described in ``shapecube.analysis.calibration`` and docs/decisions.md#calibration; the xarray
layer there runs the same steps, with the binned sums done by xarray's ``groupby`` (flox) chunk
by chunk. :func:`calibrate_arrays` runs them on numpy arrays:

1. :func:`shear_bins` (the truth only): every galaxy enters twice, (g_1, e_1) and (g_2, e_2);
   the entries of each cell are ranked by true shear and split into equal-count bins;
2. :func:`entry_terms`: per entry and method the terms to be summed per shear bin
   (:data:`TERMS`: counts, w, w^2, w g, w y, ..., y = e - e_true), and
   :func:`bootstrap_columns`, the bootstrap's input;
3. :func:`bin_sums` and :func:`bootstrap_sums`: those summed per (cell, shear bin), the latter
   once per bootstrap replicate with counter-based Poisson replicate weights
   (:func:`bootstrap_group_sums`);
4. :func:`estimate`: from the small per-bin tables, :func:`shear_bin_means`,
   :func:`bootstrap_sigma`, :func:`fit_cells` (weighted least squares for m and c) and
   :func:`robust_errors` (delta_e, delta_e_direct).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from shapecube.analysis.replicates import bootstrap_group_sums
from shapecube.errors import ConfigError
from shapecube.schema import SIGMA_SN

__all__ = ["CHUNK_GALAXIES", "TERMS", "bin_sums", "bootstrap_sigma", "bootstrap_sums", "calibrate_arrays", "check_settings", "bootstrap_columns", "entry_terms", "estimate", "fit_cells", "robust_errors", "shear_bin_means", "shear_bins", "wls_line"]

#: galaxies per chunk of the binned reductions (numpy blocks here, dask chunks in the xarray layer)
CHUNK_GALAXIES = 65536


def wls_line(x, y, sigma, axis=-1):
    """Weighted least squares of ``y = slope * x + intercept`` along ``axis``.

    Points with non-finite or non-positive ``sigma`` (or non-finite x, y) are ignored.
    Returns ``slope, intercept, var_slope, var_intercept, cov`` from the inverse normal matrix;
    NaN where fewer than 3 points remain or the normal matrix is singular.
    """
    x, y, sigma = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, sigma)))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(sigma) & (sigma > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(ok, 1.0 / np.where(ok, sigma, 1.0) ** 2, 0.0)
        x0, y0 = np.where(ok, x, 0.0), np.where(ok, y, 0.0)
        s = w.sum(axis)
        sx, sy = (w * x0).sum(axis), (w * y0).sum(axis)
        sxx, sxy = (w * x0 * x0).sum(axis), (w * x0 * y0).sum(axis)
        det = s * sxx - sx * sx
        bad = (ok.sum(axis) < 3) | ~(det > 0)
        det = np.where(bad, np.nan, det)
        slope = (s * sxy - sx * sy) / det
        intercept = (sxx * sy - sx * sxy) / det
        return slope, intercept, s / det, sxx / det, -sx / det


# ------------------------------------------------------------------------------------------
# the steps
# ------------------------------------------------------------------------------------------
def check_settings(residuals: str, n_bootstrap: int, n_shear_bins: int) -> None:
    if residuals not in ("calibrated", "observed"):
        raise ConfigError(f"residuals must be 'calibrated' or 'observed', not {residuals!r}")
    if n_bootstrap < 2:
        raise ConfigError(f"n_bootstrap must be at least 2, not {n_bootstrap}")
    if n_shear_bins < 3:
        raise ConfigError(f"n_shear_bins must be at least 3, not {n_shear_bins}")


@njit(cache=True, nogil=True)
def _shear_bins_kernel(cell, g, n_cells, n_shear_bins, out):
    """out[entry] = shear bin of entry 2 j + alpha (g: its true shear, flat); see shear_bins."""
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for j in range(cell.size):
        if cell[j] >= 0:
            start[cell[j] + 1] += 2
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    entries = np.empty(start[n_cells], dtype=np.int64)  # by cell, in entry order within a cell
    for j in range(cell.size):
        c = cell[j]
        if c >= 0:
            entries[fill[c]] = 2 * j
            entries[fill[c] + 1] = 2 * j + 1
            fill[c] += 2
    for c in range(n_cells):
        seg = entries[start[c]:start[c + 1]]
        m = seg.size
        # a stable sort by g, NaN last in entry order (as numpy's stable argsort)
        finite = seg[np.isfinite(g[seg])]
        order = np.concatenate((finite[np.argsort(g[finite], kind="mergesort")], seg[~np.isfinite(g[seg])]))
        for r in range(m):
            out[order[r]] = r * n_shear_bins // m


def shear_bins(cell, g_true, n_cells: int, n_shear_bins: int) -> np.ndarray:
    """Step 1: (n, 2) shear bin of each entry in its cell (-1 outside the grid).

    Entry (j, alpha) is galaxy j's (g_alpha, e_alpha). In each cell the entries are ranked by
    true shear (ties in entry order: a stable sort; non-finite shears last) and rank r of N goes
    to bin floor(r n_shear_bins / N): equal-count bins fixed by the truth alone. A sort of the
    truth per cell (16 bytes an entry), the one step that needs every galaxy of a cell at once.
    """
    cell = np.asarray(cell, dtype=np.int64)
    out = np.full(2 * cell.size, -1, dtype=np.int64)
    _shear_bins_kernel(cell, np.ascontiguousarray(g_true, dtype=float).reshape(-1), int(n_cells),
                       int(n_shear_bins), out)
    return out.reshape(cell.size, 2)


#: the per-entry terms summed per (cell, shear bin, method), with w the weight (0 for an
#: unusable galaxy), c the frequency weight, y = e - e_true, g the true shear: n_good (usable
#: entries), n_drawn (c of usable entries), w, w^2, w g, w y, and for delta_e_direct, with
#: u = y - g (usable entries only), w^2 u, w^2 u^2, w^2 g, w^2 g u, w^2 g^2.
TERMS = ("n_good", "n_drawn", "w", "w2", "wg", "wy", "w2u", "w2uu", "w2g", "w2gu", "w2gg")


@njit(cache=True, nogil=True)
def _entry_terms_kernel(g_true, e_true, e, err, good, c, sigma_sn2, out):
    n, k = err.shape
    for m in range(k):
        for i in range(n):
            ok = good[i, m] and c[i] > 0
            w = 1.0 / (err[i, m] * err[i, m] + sigma_sn2) * c[i] if ok else 0.0
            w2 = w * w
            for a in range(2):
                g = g_true[i, a]
                y = e[i, m, a] - e_true[i, a] if ok else 0.0
                u = y - g if ok else 0.0
                gu = g if ok else 0.0
                w2u = w2 * u
                w2g = w2 * gu
                out[0, m, i, a] = 1.0 if ok else 0.0
                out[1, m, i, a] = c[i] if ok else 0.0
                out[2, m, i, a] = w
                out[3, m, i, a] = w2
                out[4, m, i, a] = w * g
                out[5, m, i, a] = w * y
                out[6, m, i, a] = w2u
                out[7, m, i, a] = w2u * u
                out[8, m, i, a] = w2g
                out[9, m, i, a] = w2g * u
                out[10, m, i, a] = w2g * gu


def entry_terms(g_true, e_true, e, err, good, counts=None, sigma_sn: float = SIGMA_SN):
    """Step 2, galaxy by galaxy (any chunk of galaxies alone): the :data:`TERMS` of each entry.

    g_true, e_true: (n, 2); e: (n, k, 2); err, good: (n, k); counts: (n,) frequency weights or
    None. Returns (len(TERMS), k, n, 2), entries last (as flox sums them, no transposition).
    """
    n, k = np.shape(err)
    c = np.ones(n) if counts is None else np.asarray(counts, dtype=float)
    out = np.empty((len(TERMS), k, n, 2))
    _entry_terms_kernel(np.asarray(g_true, dtype=float), np.asarray(e_true, dtype=float),
                        np.asarray(e, dtype=float), np.asarray(err, dtype=float), np.asarray(good, dtype=bool),
                        c, float(sigma_sn) ** 2, out)
    return out


@njit(cache=True, nogil=True)
def _bootstrap_columns_kernel(e, e_true, err, good, c, galaxy, sigma_sn2, out):
    n, k = err.shape
    for i in range(n):
        for a in range(2):
            out[0, i, a] = 2 * galaxy[i] + a
            out[1, i, a] = c[i]
    for m in range(k):
        for i in range(n):
            ok = good[i, m] and c[i] > 0
            w = 1.0 / (err[i, m] * err[i, m] + sigma_sn2) if ok else 0.0  # per copy: no c here
            for a in range(2):
                out[2 + m, i, a] = w
                out[2 + k + m, i, a] = w * (e[i, m, a] - e_true[i, a]) if ok else 0.0


def bootstrap_columns(e, e_true, err, good, counts=None, galaxy=None, sigma_sn: float = SIGMA_SN):
    """Step 2': the bootstrap's input of each entry, (2 + 2k, n, 2): the entry's counter
    2 * galaxy + component - 1 (galaxy: positions in the cube, default 0..n-1), its frequency
    weight (``counts``, default 1), then w of the k methods, then w y (the ``w`` and ``wy`` of
    :func:`entry_terms` per copy: the replicate weights carry the counts,
    :func:`shapecube.analysis.replicates.bootstrap_group_sums`)."""
    n, k = np.shape(err)
    c = np.ones(n) if counts is None else np.asarray(counts, dtype=float)
    pos = np.arange(n) if galaxy is None else np.asarray(galaxy, dtype=np.int64)
    out = np.empty((2 + 2 * k, n, 2))
    _bootstrap_columns_kernel(np.asarray(e, dtype=float), np.asarray(e_true, dtype=float),
                              np.asarray(err, dtype=float), np.asarray(good, dtype=bool), c, pos,
                              float(sigma_sn) ** 2, out)
    return out


def bin_sums(label, terms, n_bins: int) -> np.ndarray:
    """Step 3 (numpy; the xarray layer uses groupby): ``terms`` (T, k, n, 2) summed per
    ``label`` (n, 2) in [0, n_bins) (others left out) -> (n_bins, k, T)."""
    lab = np.asarray(label).reshape(-1)
    ok = (lab >= 0) & (lab < n_bins)
    flat = terms.reshape(terms.shape[0] * terms.shape[1], -1)[:, ok]
    out = np.stack([np.bincount(lab[ok], weights=row, minlength=n_bins) for row in flat], axis=-1)
    return out.reshape(n_bins, terms.shape[0], terms.shape[1]).transpose(0, 2, 1)


def bootstrap_sums(label, boot, n_bins: int, n_bootstrap: int, seed: int) -> np.ndarray:
    """Step 3': the bootstrap's sums per ``label`` and replicate, (n_bootstrap, n_bins, 1 + 2k):
    sum of the replicate weights, then sum(P w) and sum(P w y) of each method."""
    b = np.asarray(boot, dtype=float).reshape(boot.shape[0], -1)
    out = bootstrap_group_sums(np.asarray(label, dtype=np.int64).reshape(-1), b[0].astype(np.int64),
                               b[1].astype(np.int64), b[2:].T, int(n_bins), int(n_bootstrap), int(seed))
    return out.transpose(0, 2, 1)


def shear_bin_means(sums):
    """Step 4a: per shear bin (sums: (..., k, T)) g_true = sum(w g)/sum(w), g_obs = sum(w y)/sum(w),
    the effective number (sum w)^2 / sum w^2 and the number of usable entries."""
    s = {t: sums[..., i] for i, t in enumerate(TERMS)}
    with np.errstate(invalid="ignore", divide="ignore"):
        return s["wg"] / s["w"], s["wy"] / s["w"], s["w"] ** 2 / s["w2"], s["n_good"]


def bootstrap_sigma(boot, n_good_bin):
    """Step 4b: sigma_g, the standard deviation (ddof = 1) of the replicates' g_obs, from the
    bootstrap sums ``boot`` (n_bootstrap, ..., 1 + 2k); NaN where fewer than 2 replicates have
    weight or the bin fewer than 2 usable entries."""
    k = (boot.shape[-1] - 1) // 2
    sw, swy = boot[..., 1:1 + k], boot[..., 1 + k:]
    with np.errstate(invalid="ignore", divide="ignore"):
        means = np.where(sw > 0, swy / sw, np.nan)
        finite = np.isfinite(means).sum(axis=0)
        sigma_g = np.nanstd(np.where(finite[None] >= 2, means, 0.0), axis=0, ddof=1)
    sigma_g[(finite < 2) | (n_good_bin < 2)] = np.nan
    return sigma_g


def fit_cells(gt, go, sigma_g):
    """Step 4c: the weighted least-squares line g_obs = (1 + m) g_true + c over the shear bins
    (axis 1 of (n_cells, n_shear_bins, k)); returns slope, c, var(m), var(c), cov, used."""
    slope, c, var_m, var_c, cov = wls_line(gt, go, sigma_g, axis=1)
    used = np.isfinite(gt) & np.isfinite(go) & np.isfinite(sigma_g) & (sigma_g > 0)
    return slope, c, var_m, var_c, cov, used


def robust_errors(gt, go, neff_bin, used, slope, c, direct):
    """Step 4d: delta_e from the shear-bin residuals, delta_e_direct from the per-cell sums
    ``direct`` (n_cells, k, T) of the direct terms, both in calibrated units (1/|1 + m|).

    delta_e = sqrt(sum_b N_b r_b^2 / (n_bins - 2)), r_b = g_true,b - (g_obs,b - c)/(1 + m);
    delta_e_direct^2 = sum(w^2 d^2) / sum(w^2) with d = (y - c)/(1 + m) - g: as
    (1 + m) d = u - m g - c with u = y - g, the sums of w^2 {u, u^2, g, g u, g^2} give it in one
    pass over the galaxies, without cancellation (m and c are small, u^2 dominates)."""
    s = {t: direct[..., i] for i, t in enumerate(TERMS)}
    n_used = used.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = gt - (go - c[:, None, :]) / slope[:, None, :]
        chi = np.where(used, neff_bin * r * r, 0.0).sum(axis=1)
        delta_e = np.sqrt(chi / (n_used - 2))
        m = slope - 1.0
        num = (s["w2uu"] - 2.0 * m * s["w2gu"] - 2.0 * c * s["w2u"] + m * m * s["w2gg"]
               + 2.0 * m * c * s["w2g"] + c * c * s["w2"])  # sum w^2 (u - m g - c)^2
        delta_e_direct = np.sqrt(num / s["w2"]) / np.abs(slope)
    return delta_e, delta_e_direct


def estimate(sums, boot, n_cell_all, n_shear_bins: int, residuals: str = "observed") -> dict:
    """Step 4, the whole fit from the binned sums: ``sums`` (n_cells, n_shear_bins, k, T) of
    :data:`TERMS`, ``boot`` (n_bootstrap, n_cells, n_shear_bins, 1 + 2k) and ``n_cell_all``
    (n_cells,) the galaxies in each cell. Returns the dict of :func:`calibrate_arrays`."""
    nsb = int(n_shear_bins)
    gt, go, neff_bin, n_good_bin = shear_bin_means(sums)
    sigma_g = bootstrap_sigma(boot, n_good_bin)
    slope, c, var_m, var_c, cov, used = fit_cells(gt, go, sigma_g)
    m = slope - 1.0
    cell_sums = sums.sum(axis=1)  # (n_cells, k, T)
    delta_e, delta_e_direct = robust_errors(gt, go, neff_bin, used, slope, c, cell_sums)
    if residuals == "observed":  # std(eta) of the model, free of the noise of m_hat
        delta_e = delta_e * np.abs(slope)
        delta_e_direct = delta_e_direct * np.abs(slope)
    # each galaxy has its two entries in its cell: galaxies = entries / 2
    n_good = (cell_sums[..., TERMS.index("n_drawn")] / 2).astype(np.int64)
    n_used = used.sum(axis=1)
    # a cell needs n_shear_bins usable galaxies (two entries per shear bin) and, in a bootstrap
    # replicate (frequency weights), as many distinct galaxies: copies of a few galaxies do not
    # fill its shear bins (a cell of 12 galaxies drawn 23 times would fit m to 2-4 bins)
    bad = ~np.isfinite(m) | (n_used < 3) | (n_good < nsb) | (np.asarray(n_cell_all) < nsb)[:, None]
    fitted = {"m": m, "m_err": np.sqrt(var_m), "c": c, "c_err": np.sqrt(var_c), "mc_cov": cov,
              "delta_e": delta_e, "delta_e_direct": delta_e_direct}
    out = {key: np.where(bad, np.nan, val) for key, val in fitted.items()}
    out["n_galaxies"] = n_good
    out["n_excluded"] = n_cell_all[:, None] - n_good
    out["n_shear_bins_used"] = np.where(bad, 0, n_used)
    return out


def calibrate_arrays(
    cell,
    g_true,
    e_true,
    e,
    err,
    good,
    n_cells: int,
    sigma_sn: float = SIGMA_SN,
    n_bootstrap: int = 50,
    n_shear_bins: int = 20,
    seed: int = 0,
    residuals: str = "observed",
    counts=None,
):
    """The calibration on numpy arrays, in the named steps of the module docstring.

    cell: (n,) int, flat cell index of each galaxy (-1: outside the grid);
    g_true, e_true: (n, 2) applied shear and intrinsic ellipticity;
    e: (n, k, 2) estimates of k methods; err: (n, k) the error used in the weights;
    good: (n, k) bool, galaxies usable for each method;
    counts: optional (n,) frequency weights, how many times each galaxy counts (a bootstrap
    replicate: ``shapecube.analysis.headline.bootstrap``): a galaxy drawn c times enters with weight c w, so the
    effective number per shear bin (sum w)^2 / sum w^2 stays right where a duplicated entry
    would overstate it; c = 0 galaxies keep their place in the shear bins with zero weight.
    Returns a dict of (n_cells, k) arrays: m, m_err, c, c_err, mc_cov, delta_e, delta_e_direct,
    n_galaxies (good galaxies), n_excluded (in the cell but not usable) and
    n_shear_bins_used. ``shapecube.analysis.calibration.calibrate`` gives the same numbers from a cube.
    """
    check_settings(residuals, n_bootstrap, n_shear_bins)
    nsb = int(n_shear_bins)
    cell = np.asarray(cell, dtype=np.int64)
    n, k = np.shape(err)
    good = np.asarray(good, dtype=bool) & (cell >= 0)[:, None]
    sb = shear_bins(cell, g_true, n_cells, nsb)
    label = np.where(sb >= 0, cell[:, None] * nsb + sb, -1)
    n_bins = n_cells * nsb
    sums = np.zeros((n_bins, k, len(TERMS)))
    boot = np.zeros((int(n_bootstrap), n_bins, 1 + 2 * k))
    for lo in range(0, n, CHUNK_GALAXIES):  # chunk by chunk, as the xarray layer does with dask
        s = slice(lo, lo + CHUNK_GALAXIES)
        c = None if counts is None else np.asarray(counts)[s]
        terms = entry_terms(g_true[s], e_true[s], e[s], err[s], good[s], c, sigma_sn)
        sums += bin_sums(label[s], terms, n_bins)
        bcols = bootstrap_columns(e[s], e_true[s], err[s], good[s], c, np.arange(lo, min(lo + CHUNK_GALAXIES, n)),
                                  sigma_sn)
        boot += bootstrap_sums(label[s], bcols, n_bins, n_bootstrap, seed)
    n_cell_all = np.bincount(cell[cell >= 0], minlength=n_cells)
    return estimate(sums.reshape(n_cells, nsb, k, -1), boot.reshape(int(n_bootstrap), n_cells, nsb, -1),
                    n_cell_all, nsb, residuals)
