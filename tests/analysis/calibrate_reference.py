"""The calibration estimator as it was before the groupby/flox rewrite (shapecube 880e7c0,
``calibration_kernels.calibrate_arrays`` with its numba bootstrap over bin-sorted entries), frozen
as the reference of tests/test_calibrate_groupby.py. One addition: ``sigma_g=`` replaces the
bootstrap's (n_cells, n_shear_bins, k) errors, so that the rest of the estimator can be compared
exactly with the new one given the same bootstrap errors."""

import numpy as np
from numba import njit, prange

from shapecube.analysis.calibration_kernels import wls_line
from shapecube.analysis.replicates import _splitmix64
from shapecube.errors import ConfigError
from shapecube.schema import SIGMA_SN


def _segment_sum(values, starts):
    """Sums of ``values`` (n, k) over the contiguous, non-empty segments beginning at ``starts``."""
    return np.add.reduceat(values, starts, axis=0)


@njit(cache=True, parallel=True)
def bootstrap_bin_means(vw, bin_start, bin_count, n_bootstrap, seed):
    """Bootstrap weighted means of contiguous bins (numba kernel).

    vw: (n_entries, 2k) with the weights w of k methods in columns [0, k) and w*y in [k, 2k);
    bin_start, bin_count: the bins as contiguous runs of entries. Replicate b of bin j resamples
    its ``bin_count[j]`` entries with replacement; draw r of it picks entry
    ``start + floor(u * count)`` with u = splitmix64(splitmix64(seed + b) + start + r) / 2^64:
    a counter-based stream, so every draw is fixed by (seed, replicate, entry position) alone.
    Returns (n_bootstrap, n_bins, k): sum(w y)/sum(w) of each replicate (NaN where sum(w) = 0).
    """
    n_bins = bin_start.size
    k = vw.shape[1] // 2
    out = np.empty((n_bootstrap, n_bins, k))
    scale = 1.0 / 9007199254740992.0  # 2^-53
    bases = np.empty(n_bootstrap, dtype=np.uint64)
    for b in range(n_bootstrap):
        bases[b] = _splitmix64(np.uint64(seed) * np.uint64(1000003) + np.uint64(b))
    for j in prange(n_bins):  # bins are independent: parallel, and still deterministic
        s0 = bin_start[j]
        n = bin_count[j]
        acc = np.empty(2 * k)
        for b in range(n_bootstrap):
            acc[:] = 0.0
            for r in range(n):
                z = _splitmix64(bases[b] + np.uint64(s0 + r))
                u = np.float64(z >> np.uint64(11)) * scale
                p = s0 + np.int64(u * n)
                for q in range(2 * k):
                    acc[q] += vw[p, q]
            for q in range(k):
                out[b, j, q] = acc[k + q] / acc[q] if acc[q] > 0 else np.nan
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
    sigma_g=None,
):
    """The calibration kernel (pure numpy); see the module docstring for the method.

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
    n_shear_bins_used.
    """
    sigma_g_override = sigma_g
    if residuals not in ("calibrated", "observed"):
        raise ConfigError(f"residuals must be 'calibrated' or 'observed', not {residuals!r}")
    if n_bootstrap < 2:
        raise ConfigError(f"n_bootstrap must be at least 2, not {n_bootstrap}")
    if n_shear_bins < 3:
        raise ConfigError(f"n_shear_bins must be at least 3, not {n_shear_bins}")
    cell = np.asarray(cell, dtype=np.int64)
    n, k = err.shape
    nsb = int(n_shear_bins)
    good = np.asarray(good, dtype=bool) & (cell >= 0)[:, None]
    if counts is not None:
        counts = np.asarray(counts, dtype=float)
        good = good & (counts > 0)[:, None]

    # counts per cell, before and after exclusions (with frequency weights: galaxies drawn)
    inside = cell >= 0
    n_cell_all = np.bincount(cell[inside], minlength=n_cells)
    n_good = np.stack(
        [np.bincount(cell[good[:, i]], minlength=n_cells, weights=None if counts is None else counts[good[:, i]])
         for i in range(k)], axis=1
    ).astype(np.int64)
    usable_cell = n_cell_all >= nsb  # >= 2 entries per shear bin

    # entries: (galaxy, component) as row 2*j + alpha; per-entry columns built in natural
    # order and gathered once into (cell, g) order (one random gather instead of several)
    with np.errstate(invalid="ignore"):
        w_gal = np.where(good, 1.0 / (err**2 + sigma_sn**2), 0.0)  # (n, k)
    if counts is not None:
        w_gal = w_gal * counts[:, None]
    y_ent = np.where(np.repeat(good, 2, axis=0),
                     e.transpose(0, 2, 1).reshape(2 * n, k) - e_true.reshape(-1)[:, None], 0.0)
    keep = np.repeat(inside & usable_cell[np.where(inside, cell, 0)], 2)
    rows = np.flatnonzero(keep)
    g_all = g_true.reshape(-1)[rows]
    # sort by (cell, g): a stable sort on g, then a stable (radix) sort on the small cell ids
    o1 = np.argsort(g_all, kind="stable")
    cell_dtype = np.int16 if n_cells < 2**15 else np.int64
    ecell_unsorted = cell[rows >> 1].astype(cell_dtype)
    order = o1[np.argsort(ecell_unsorted[o1], kind="stable")]
    rows = rows[order]
    gal2 = rows >> 1
    ecell = ecell_unsorted[order].astype(np.int64)
    g = g_all[order]
    n_ent = rows.size

    # equal-count shear bins by rank inside each cell
    cell_count = np.bincount(ecell, minlength=n_cells)
    cell_start = np.concatenate([[0], np.cumsum(cell_count)[:-1]])
    rank = np.arange(n_ent) - cell_start[ecell]
    sb = rank * nsb // cell_count[ecell]
    ebin = ecell * nsb + sb  # global shear-bin id, non-decreasing along the entries
    first = np.flatnonzero(np.r_[True, ebin[1:] != ebin[:-1]]) if n_ent else np.zeros(0, int)
    bins_present, bin_start = ebin[first], first
    bin_count = np.diff(np.append(bin_start, n_ent))

    egood = good[gal2]
    w = w_gal[gal2]
    y = y_ent[rows]
    wy = w * y

    sw = _segment_sum(w, bin_start)
    sw2 = _segment_sum(w * w, bin_start)
    n_good_bin = _segment_sum(egood.astype(np.int64), bin_start)
    swx = _segment_sum(w * g[:, None], bin_start)
    swy = _segment_sum(wy, bin_start)
    with np.errstate(invalid="ignore", divide="ignore"):
        gt = swx / sw
        go = swy / sw
        neff_bin = sw**2 / sw2

    # bootstrap: multinomial resampling of each bin's entries (numba kernel, counter-based RNG)
    vw = np.ascontiguousarray(np.concatenate([w, wy], axis=1))
    boot = bootstrap_bin_means(vw, bin_start.astype(np.int64), bin_count.astype(np.int64),
                               int(n_bootstrap), int(seed))
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(boot).sum(axis=0)
        sigma_g = np.nanstd(np.where(finite[None] >= 2, boot, 0.0), axis=0, ddof=1)
    # a bin needs two usable entries for a meaningful bootstrap error
    sigma_g[(finite < 2) | (n_good_bin < 2)] = np.nan

    # scatter into (cell, shear bin, method) and fit
    def dense(a):
        out = np.full((n_cells * nsb, k), np.nan)
        out[bins_present] = a
        return out.reshape(n_cells, nsb, k)

    gt_d, go_d, sg_d, ne_d = dense(gt), dense(go), dense(sigma_g), dense(neff_bin)
    if sigma_g_override is not None:
        sg_d = np.asarray(sigma_g_override, dtype=float)
    slope, c, var_m, var_c, cov = wls_line(gt_d, go_d, sg_d, axis=1)
    m = slope - 1.0

    used = np.isfinite(gt_d) & np.isfinite(go_d) & np.isfinite(sg_d) & (sg_d > 0)
    n_used = used.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = gt_d - (go_d - c[:, None, :]) / slope[:, None, :]
        chi = np.where(used, ne_d * r * r, 0.0).sum(axis=1)
        delta_e = np.sqrt(chi / (n_used - 2))
        # direct per-entry scatter of the calibrated residuals
        d = (y - c[ecell]) / slope[ecell] - g[:, None]
        w2 = w * w
        num = np.stack(
            [np.bincount(ecell, weights=np.where(egood[:, i], w2[:, i] * d[:, i] ** 2, 0.0),
                         minlength=n_cells) for i in range(k)], axis=1)
        den = np.stack([np.bincount(ecell, weights=w2[:, i], minlength=n_cells)
                        for i in range(k)], axis=1)
        delta_e_direct = np.sqrt(num / den)
    if residuals == "observed":  # std(eta) of the model, free of the noise of m_hat
        delta_e = delta_e * np.abs(slope)
        delta_e_direct = delta_e_direct * np.abs(slope)
    bad = ~np.isfinite(m) | (n_used < 3) | (n_good < nsb)
    fitted = {"m": m, "m_err": np.sqrt(var_m), "c": c, "c_err": np.sqrt(var_c), "mc_cov": cov,
              "delta_e": delta_e, "delta_e_direct": delta_e_direct}
    out = {key: np.where(bad, np.nan, val) for key, val in fitted.items()}
    out["n_galaxies"] = n_good
    out["n_excluded"] = n_cell_all[:, None] - n_good
    out["n_shear_bins_used"] = np.where(bad, 0, n_used)
    out["sigma_g"], out["g_true_bin"], out["g_obs_bin"], out["neff_bin"] = dense(sigma_g), gt_d, go_d, ne_d
    return out
