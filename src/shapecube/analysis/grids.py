"""The calibration grids and the one binning rule of the package.

Grids (paper 2.3; docs/decisions.md#calibration): the precision grid (equal-percentile bins
of true magnitude x equal-width bins of true log10 size, from the cube's own truth; 30 x 12
for the paper's 2^20 galaxies, coarser for a cube that cannot fill it: :func:`grid_shape`) and
the accuracy grid (fixed edges). Binning: bins [lo, hi) with the last one closed, in numpy
(:func:`cell_index`) and as xarray groupers (:func:`bin_grouper`), both on :func:`closed_edges`;
``shapecube.analysis.calibration`` and ``shapecube.analysis.neff`` use nothing else.
"""

from __future__ import annotations

import numpy as np
from xarray.groupers import BinGrouper

from shapecube.errors import ConfigError, CubeError

__all__ = ["ACCURACY_MAG_EDGES", "ACCURACY_SIZE_EDGES", "GRIDS", "MIN_PER_CELL", "COARSE_ACCURACY_EDGES",
           "grid_shape", "grid_edges", "closed_edges", "cell_index", "bin_grouper"]

#: Accuracy grid (paper 2.3): magnitude edges and six log-spaced size bins 0.05"..3".
ACCURACY_MAG_EDGES = np.array([20.0, 23.0, 24.0, 24.6, 25.2])
ACCURACY_SIZE_EDGES = np.geomspace(0.05, 3.0, 7)
GRIDS = ("precision", "accuracy")
#: galaxies per precision cell below which a coarser grid is chosen (20 shear bins x ~10)
MIN_PER_CELL = 200
#: the accuracy grid of a cube too small for the paper's 4 x 6: 2 x 2
COARSE_ACCURACY_EDGES = (np.array([20.0, 24.0, 25.2]), np.array([0.05, 0.4, 3.0]))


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


def grid_edges(grid: str, mag=None, size=None, n_mag: int = 30, n_size: int = 12):
    """Bin edges ``(mag_edges, size_edges)`` of a calibration grid (size edges in arcsec).

    ``"precision"``: ``n_mag`` equal-percentile bins of ``mag`` and ``n_size`` equal-width bins
    of log10(``size``) (both need the truth arrays); ``"accuracy"``: the paper's fixed edges.
    """
    if grid == "accuracy":
        return ACCURACY_MAG_EDGES.copy(), ACCURACY_SIZE_EDGES.copy()
    if grid != "precision":
        raise ConfigError(f"grid must be one of {GRIDS}, not {grid!r}")
    mag = np.asarray(mag, dtype=float)
    size = np.asarray(size, dtype=float)
    ok = np.isfinite(mag) & np.isfinite(size) & (size > 0)
    if not ok.any():
        raise CubeError("no galaxy with finite true 'mag' and positive 'size'")
    mag_edges = np.quantile(mag[ok], np.linspace(0.0, 1.0, n_mag + 1))
    lo, hi = size[ok].min(), size[ok].max()
    size_edges = 10.0 ** np.linspace(np.log10(lo), np.log10(hi), n_size + 1)
    size_edges[0], size_edges[-1] = lo, hi  # exact, so the extreme galaxies stay inside
    if np.any(np.diff(mag_edges) <= 0) or np.any(np.diff(size_edges) <= 0):
        raise CubeError("degenerate precision grid: true 'mag' or 'size' has too few distinct values")
    return mag_edges, size_edges


def closed_edges(edges) -> np.ndarray:
    """``edges`` with the last one moved up by one ulp (``np.nextafter``): half-open bins
    [lo, hi) on these edges are the bins of ``edges`` with the last one closed, since no float
    lies between the last edge and its successor. The one binning convention of the package:
    :func:`_bin_index` and the ``BinGrouper`` of :func:`bin_grouper`
    (calibration and N_eff) both bin on these edges. (An infinite last edge stays open.)"""
    out = np.array(edges, dtype=float)
    out[-1] = np.nextafter(out[-1], np.inf)
    return out


def _bin_index(x, edges):
    """Index of the bin of ``edges`` holding each ``x`` (last bin closed); -1 outside / NaN."""
    x = np.asarray(x, dtype=float)
    i = np.searchsorted(closed_edges(edges), x, side="right") - 1
    i[i >= len(edges) - 1] = -1  # beyond the last edge, or NaN (sorted last)
    return i


def cell_index(mag, size, mag_edges, size_edges):
    """Flat cell index ``i_mag * n_size + i_size`` of each galaxy; -1 outside the grid."""
    im = _bin_index(mag, mag_edges)
    js = _bin_index(size, size_edges)
    cell = im * (len(size_edges) - 1) + js
    cell[(im < 0) | (js < 0)] = -1
    return cell


def bin_grouper(edges) -> BinGrouper:
    """The xarray grouper of the bins of ``edges``: [lo, hi) with the last one closed, the
    convention of :func:`cell_index` (both bin on :func:`closed_edges`), labelled by
    the bins' indices; used by the calibration and by ``shapecube.analysis.neff``."""
    edges = closed_edges(edges)
    # integer labels (the bin's index): pandas' own interval labels cannot format every edge
    return BinGrouper(bins=edges, right=False, labels=np.arange(len(edges) - 1))
