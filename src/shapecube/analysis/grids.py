"""The calibration grids and the one binning rule of the package.

Grids (paper 2.3; docs/decisions.md#grids): the precision grid (equal-percentile bins
of true magnitude x equal-width bins of true log10 size, from the cube's own truth; 30 x 12
for the paper's 2^20 galaxies) and the accuracy grid (fixed edges, 4 x 6).

The grid policy, :func:`grid_policy`, is the one place that decides which grids a cube gets;
``calibrate()``, the headline bootstrap, ``write_report``/``write_compare``, ``shapecube report``
/ ``compare`` and the notebooks all ask it. Rule: each grid is the finest of its ladder whose
cells hold at least :data:`MIN_PER_CELL` galaxies on average (precision: the paper's 30 x 12,
else the largest grid of about its 30:12 shape, :func:`grid_shape`; accuracy: 4 x 6, then 2 x 2,
then one cell over the same range); a cube too small even for that gets its one-cell grid as
long as the cell holds ``n_shear_bins`` galaxies (the calibration's minimum, :func:`min_galaxies`),
and below that the product is left out, the :class:`GridChoice` saying how many galaxies it needs.

Binning: bins [lo, hi) with the last one closed, in numpy
(:func:`cell_index`) and as xarray groupers (:func:`bin_grouper`), both on :func:`closed_edges`;
``shapecube.analysis.calibration`` and ``shapecube.analysis.neff`` use nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from xarray.groupers import BinGrouper

from shapecube.errors import ConfigError, CubeError

__all__ = ["ACCURACY_MAG_EDGES", "ACCURACY_SIZE_EDGES", "GRIDS", "MIN_PER_CELL", "ACCURACY_LADDER", "GridChoice",
           "grid_policy", "grid_shape", "grid_edges", "min_galaxies", "closed_edges", "cell_index", "bin_grouper"]

#: Accuracy grid (paper 2.3): magnitude edges and six log-spaced size bins 0.05"..3".
ACCURACY_MAG_EDGES = np.array([20.0, 23.0, 24.0, 24.6, 25.2])
ACCURACY_SIZE_EDGES = np.geomspace(0.05, 3.0, 7)
GRIDS = ("precision", "accuracy")
#: galaxies per cell (on average) below which the policy takes a coarser grid (20 shear bins x ~10)
MIN_PER_CELL = 200
#: the accuracy grids, finest first: the paper's 4 x 6, then 2 x 2, then one cell over the same range
ACCURACY_LADDER = (
    (ACCURACY_MAG_EDGES, ACCURACY_SIZE_EDGES),
    (np.array([20.0, 24.0, 25.2]), np.array([0.05, 0.4, 3.0])),
    (ACCURACY_MAG_EDGES[[0, -1]], ACCURACY_SIZE_EDGES[[0, -1]]),
)
#: what each calibration gives (for the note on a cube too small for it)
PRODUCTS = {"precision": "the precision calibration (Figures 2-4 and 6, the headline numbers and their errors)",
            "accuracy": "the accuracy calibration (Figure 5, the m and c rows)"}


def min_galaxies(n_cells: int, n_shear_bins: int = 20) -> int:
    """The fewest galaxies inside a grid of ``n_cells`` that the calibration accepts: every cell
    can fill its ``n_shear_bins`` shear bins with two entries (one galaxy) each."""
    return int(n_cells) * int(n_shear_bins)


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


def _shape(edges) -> tuple[int, int]:
    return len(edges[0]) - 1, len(edges[1]) - 1


def _count_inside(mag, size, edges) -> int:
    return int((cell_index(mag, size, *edges) >= 0).sum())


@dataclass(frozen=True)
class GridChoice:
    """The grids :func:`grid_policy` chose for a cube.

    edges: {grid: (mag_edges, size_edges)} of the grids the cube can be calibrated on;
    labels: {grid: "precision" | "accuracy" (the paper's) | "coarse" | "asked"};
    n_inside: {grid: galaxies inside the chosen (or, if none, the coarsest) grid};
    needs: {grid: galaxies it needs} for the grids the cube is too small for;
    sparse: the grids with fewer than MIN_PER_CELL galaxies per cell;
    note: one line saying all this ("" for the paper's grids on a cube that fills them).
    """

    n_galaxies: int
    edges: dict
    labels: dict
    n_inside: dict
    needs: dict
    sparse: tuple
    note: str

    def available(self, grid: str) -> bool:
        return grid in self.edges

    def shape(self, grid: str):
        """(n_mag, n_size) of a chosen grid; None for a grid the cube is too small for."""
        return _shape(self.edges[grid]) if grid in self.edges else None

    def edges_of(self, grid: str):
        """(mag_edges, size_edges) of ``grid``; CubeError, saying how many galaxies it needs, if
        the cube is too small for it."""
        if grid not in GRIDS:
            raise ConfigError(f"grid must be one of {GRIDS}, not {grid!r}")
        if grid not in self.edges:
            raise CubeError(f"{self.n_inside[grid]:,} galaxies are too few for any {grid} grid: "
                            f"{PRODUCTS[grid].split(' (')[0]} needs at least {self.needs[grid]:,}"
                            + (_ACC_RANGE if grid == "accuracy" else ""))
        return tuple(np.array(e, dtype=float) for e in self.edges[grid])

    def coarsened(self, grid: str) -> bool:
        return self.labels.get(grid) == "coarse"

    def attrs(self, grid: str) -> dict:
        """The choice as a calibration result's attrs: grid (its label), grid_shape, grid_note."""
        n_mag, n_size = self.shape(grid)
        return {"grid": self.labels[grid], "grid_shape": f"{n_mag} x {n_size}",
                **({"grid_note": self.note} if self.note else {})}


_ACC_RANGE = f" inside {ACCURACY_MAG_EDGES[0]:g}-{ACCURACY_MAG_EDGES[-1]:g} mag, " \
             f"{ACCURACY_SIZE_EDGES[0]:g}\"-{ACCURACY_SIZE_EDGES[-1]:g}\""


def _truth(ds_or_mag, size):
    if size is None:  # a cube (Dataset): its truth
        truth = ds_or_mag[["mag", "size"]].compute()
        return truth["mag"].values.astype(float), truth["size"].values.astype(float)
    return np.asarray(ds_or_mag, dtype=float), np.asarray(size, dtype=float)


def grid_policy(ds_or_mag, size=None, precision_grid=None, n_shear_bins: int = 20,
                residuals: str = "observed") -> GridChoice:
    """The grids of a cube: the package's one grid policy (module docstring).

    ds_or_mag: the cube (its ``mag`` and ``size`` are loaded) or the true magnitudes, with
    ``size`` the true sizes. precision_grid: (n_mag, n_size) asked for instead of the rule's
    (then it is used if the cube can fill it at all, else left out). n_shear_bins: the
    calibration's, for its minimum. residuals: the unit of delta_e, named in the note when not
    the default. Returns a :class:`GridChoice`.
    """
    mag, size = _truth(ds_or_mag, size)
    ok = np.isfinite(mag) & np.isfinite(size) & (size > 0)
    n = int(ok.sum())
    edges, labels, n_inside, needs, sparse = {}, {}, {}, {}, []
    # precision: the rule's shape (or the one asked for), on the cube's own truth
    n_mag, n_size = grid_shape(n, precision_grid)
    labels["precision"] = "asked" if precision_grid is not None else (
        "precision" if (n_mag, n_size) == (30, 12) else "coarse")
    n_inside["precision"] = n
    if n >= min_galaxies(n_mag * n_size, n_shear_bins):
        edges["precision"] = grid_edges("precision", mag[ok], size[ok], n_mag, n_size)
        if n < MIN_PER_CELL * n_mag * n_size:
            sparse.append("precision")
    else:
        needs["precision"] = min_galaxies(n_mag * n_size, n_shear_bins)
    # accuracy: the finest rung with MIN_PER_CELL per cell, else the last if the cube fills it at all
    for i, rung in enumerate(ACCURACY_LADDER):
        cells = np.prod(_shape(rung))
        inside = _count_inside(mag, size, rung)
        last = i == len(ACCURACY_LADDER) - 1
        if inside >= MIN_PER_CELL * cells or (last and inside >= min_galaxies(cells, n_shear_bins)):
            edges["accuracy"] = tuple(np.array(e, dtype=float) for e in rung)
            labels["accuracy"] = "accuracy" if i == 0 else "coarse"
            n_inside["accuracy"] = inside
            if inside < MIN_PER_CELL * cells:
                sparse.append("accuracy")
            break
        if last:
            labels["accuracy"], n_inside["accuracy"] = "coarse", inside
            needs["accuracy"] = min_galaxies(cells, n_shear_bins)
    note = _note(n, edges, labels, needs, sparse, residuals)
    return GridChoice(n, edges, labels, n_inside, needs, tuple(sparse), note)


def _note(n, edges, labels, needs, sparse, residuals) -> str:
    """One line: the grids used, why, and what the cube is too small for."""
    parts = []
    used = [f"{g} grid {' x '.join(map(str, _shape(edges[g])))}" + (" (as asked)" if labels[g] == "asked" else "")
            for g in GRIDS if g in edges]
    coarse = [g for g in GRIDS if labels.get(g) == "coarse"]
    if coarse or needs or sparse or labels.get("precision") == "asked":
        head = f"{'coarse grids' if coarse else 'grids'} for {n:,} galaxies"
        parts.append(head + (": " + ", ".join(used) if used else ""))
        if coarse:
            parts[-1] += (f" (the paper's 30 x 12 and 4 x 6 need {MIN_PER_CELL * 360:,} and {MIN_PER_CELL * 24:,} "
                          f"galaxies at >= {MIN_PER_CELL} per cell)")
        if sparse:
            parts.append(f"fewer than {MIN_PER_CELL} galaxies per cell of the {' and '.join(sparse)} grid: "
                         "illustrations only")
        if needs:
            parts.append("too few for " + " and for ".join(
                f"{PRODUCTS[g]}, which needs at least {k:,} galaxies" + (_ACC_RANGE if g == "accuracy" else "")
                for g, k in needs.items()))
    if residuals != "observed":
        parts.append(f"delta_e with residuals={residuals!r}")
    return "; ".join(parts)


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
