"""Unit tests of the grid policy and the binning (shapecube.analysis.grids), by hand: fast and
deterministic (the mutation pass, scripts/mutation.py, runs them per mutant; tests/MUTATION.md)."""

import numpy as np
import pytest

from shapecube.analysis import grids
from shapecube.errors import ConfigError, CubeError


def test_paper_constants():
    np.testing.assert_array_equal(grids.ACCURACY_MAG_EDGES, [20.0, 23.0, 24.0, 24.6, 25.2])
    np.testing.assert_allclose(grids.ACCURACY_SIZE_EDGES, 0.05 * (3.0 / 0.05) ** (np.arange(7) / 6), rtol=1e-12)
    assert grids.MIN_PER_CELL == 200 and grids.GRIDS == ("precision", "accuracy")
    mags = [list(r[0]) for r in grids.ACCURACY_LADDER]
    sizes = [list(np.round(r[1], 12)) for r in grids.ACCURACY_LADDER]
    assert mags == [[20.0, 23.0, 24.0, 24.6, 25.2], [20.0, 24.0, 25.2], [20.0, 25.2]]
    assert sizes[1:] == [[0.05, 0.4, 3.0], [0.05, 3.0]]
    assert grids.min_galaxies(3) == 60 and grids.min_galaxies(4, 5) == 20


def test_grid_shape_rule():
    assert grids.grid_shape(72_000) == (30, 12) and grids.grid_shape(10**7) == (30, 12)
    # below 72,000: n_mag = floor(sqrt(n / 200 * 30 / 12)), n_size = floor(n / 200 / n_mag)
    for n in (71_999, 20_000, 8_000, 5_000, 1_000, 400, 250):
        n_mag = int(np.floor(np.sqrt(n / 200 * 2.5)))
        assert grids.grid_shape(n) == (n_mag, int(n / 200 // n_mag)), n
    assert grids.grid_shape(100) == (1, 1) and grids.grid_shape(0) == (1, 1)
    assert grids.grid_shape(5, precision_grid=(3, 2)) == (3, 2)
    assert grids.grid_shape(5, precision_grid=(1, 1)) == (1, 1)
    for bad in ((0, 1), (1, 0), (-1, 4)):
        with pytest.raises(ConfigError, match="two positive integers"):
            grids.grid_shape(100, precision_grid=bad)


def test_grid_edges_precision_and_accuracy():
    acc = grids.grid_edges("accuracy")
    np.testing.assert_array_equal(acc[0], [20.0, 23.0, 24.0, 24.6, 25.2])
    acc[0][0] = -1.0  # a copy: the constants stay
    assert grids.ACCURACY_MAG_EDGES[0] == 20.0
    mag = np.array([21.0, 22.0, 23.0, 24.0, 25.0, np.nan, 22.5])
    size = np.array([0.1, 0.2, 0.4, 0.8, 1.6, 0.3, -1.0])  # the NaN magnitude and size <= 0 are left out
    me, se = grids.grid_edges("precision", mag, size, n_mag=2, n_size=4)
    np.testing.assert_allclose(me, [21.0, 23.0, 25.0])
    np.testing.assert_allclose(se, [0.1, 0.2, 0.4, 0.8, 1.6], rtol=1e-12)  # equal widths in log10
    assert se[0] == 0.1 and se[-1] == 1.6  # exact ends
    with pytest.raises(ConfigError, match="grid must be one of"):
        grids.grid_edges("fine", mag, size)
    with pytest.raises(CubeError, match="no galaxy with finite"):
        grids.grid_edges("precision", [np.nan, 20.0], [1.0, 0.0])
    with pytest.raises(CubeError, match="degenerate"):
        grids.grid_edges("precision", [22.0, 22.0, 22.0], [0.1, 0.2, 0.3], n_mag=2, n_size=2)
    with pytest.raises(CubeError, match="degenerate"):
        grids.grid_edges("precision", [21.0, 22.0, 23.0], [0.2, 0.2, 0.2], n_mag=2, n_size=2)


def test_closed_edges_and_cell_index_by_hand():
    e = np.array([0.0, 1.0, 2.0])
    ce = grids.closed_edges(e)
    assert ce[-1] == np.nextafter(2.0, 3.0) and list(ce[:-1]) == [0.0, 1.0] and e[-1] == 2.0
    assert grids.closed_edges([0.0, np.inf])[-1] == np.inf
    x = np.array([-0.1, 0.0, 0.5, 1.0, 1.5, 2.0, 2.0001, np.nan])
    np.testing.assert_array_equal(grids._bin_index(x, e), [-1, 0, 0, 1, 1, 1, -1, -1])
    mag = np.array([0.0, 0.0, 1.0, 2.0, 2.0, 3.0, 0.5])
    size = np.array([10.0, 25.0, 29.9, 30.0, 31.0, 15.0, np.nan])
    # mag bins [0, 1), [1, 2]; size bins [10, 20), [20, 30]: cell = i_mag * 2 + i_size
    np.testing.assert_array_equal(grids.cell_index(mag, size, e[:2].tolist() + [2.0], [10.0, 20.0, 30.0]),
                                  [0, 1, 3, 3, -1, -1, -1])
    # three size bins: the stride is the number of size bins
    np.testing.assert_array_equal(grids.cell_index([1.5, 0.5], [35.0, 35.0], [0.0, 1.0, 2.0], [10, 20, 30, 40]),
                                  [5, 2])


def test_bin_grouper_is_closed_edges_with_index_labels():
    g = grids.bin_grouper([0.0, 1.0, 2.0, 4.0])
    np.testing.assert_array_equal(g.bins, grids.closed_edges([0.0, 1.0, 2.0, 4.0]))
    assert g.right is False and list(g.labels) == [0, 1, 2]


def _accuracy_truth(n_inside, n_outside=0):
    """n_inside galaxies spread over the 4 x 6 accuracy cells, n_outside beyond its range."""
    rng = np.random.default_rng(1)
    mag = rng.uniform(20.01, 25.19, n_inside)
    size = 10 ** rng.uniform(np.log10(0.051), np.log10(2.99), n_inside)
    return np.r_[mag, rng.uniform(25.3, 27.0, n_outside)], np.r_[size, rng.uniform(0.1, 1.0, n_outside)]


def test_accuracy_ladder_thresholds():
    for n_in, shape, label, sparse in ((4800, (4, 6), "accuracy", False), (4799, (2, 2), "coarse", False),
                                       (800, (2, 2), "coarse", False), (799, (1, 1), "coarse", False), (199, (1, 1), "coarse", True),
                                       (20, (1, 1), "coarse", True)):
        c = grids.grid_policy(*_accuracy_truth(n_in, 50))
        assert c.shape("accuracy") == shape, n_in
        assert c.labels["accuracy"] == label and c.n_inside["accuracy"] == n_in
        assert ("accuracy" in c.sparse) is sparse, n_in
        assert c.available("accuracy") and "accuracy" not in c.needs
    c = grids.grid_policy(*_accuracy_truth(19, 5000))
    assert not c.available("accuracy") and c.needs["accuracy"] == 20 and c.n_inside["accuracy"] == 19
    assert c.labels["accuracy"] == "coarse" and c.shape("accuracy") is None
    with pytest.raises(CubeError, match="19 galaxies are too few for any accuracy grid.*needs at least 20 inside"):
        c.edges_of("accuracy")
    assert "precision" not in c.sparse and c.available("precision")
    assert c.n_galaxies == 5019 and c.n_inside["precision"] == 5019


def test_grid_policy_choice_fields_and_note():
    rng = np.random.default_rng(0)
    n = 72_000
    mag, size = rng.uniform(20.0, 25.2, n), 10 ** rng.uniform(np.log10(0.05), np.log10(3.0), n)
    full = grids.grid_policy(mag, size)
    assert full.note == "" and full.sparse == () and full.needs == {}
    assert full.shape("precision") == (30, 12) and full.shape("accuracy") == (4, 6)
    assert full.attrs("precision") == {"grid": "precision", "grid_shape": "30 x 12"}
    assert not full.coarsened("precision") and not full.coarsened("accuracy")
    me, se = full.edges_of("precision")
    assert me.dtype == float and len(me) == 31 and len(se) == 13
    assert me[0] == mag.min() and me[-1] == mag.max()
    with pytest.raises(ConfigError, match="grid must be one of"):
        full.edges_of("fine")
    # non-finite or non-positive truth does not count
    bad = grids.grid_policy(np.r_[mag[:1000], np.nan, 21.0], np.r_[size[:1000], 0.5, 0.0])
    assert bad.n_galaxies == 1000 and bad.n_inside["precision"] == 1000
    # a coarse grid, sparse precision: the note says both
    mid = grids.grid_policy(mag[:150], size[:150], residuals="calibrated")
    assert mid.shape("precision") == (1, 1) and mid.coarsened("precision")
    assert mid.sparse == ("precision", "accuracy")
    assert mid.note == ("coarse grids for 150 galaxies: precision grid 1 x 1, accuracy grid 1 x 1 (the paper's "
                        "30 x 12 and 4 x 6 need 72,000 and 4,800 galaxies at >= 200 per cell); fewer than 200 "
                        "galaxies per cell of the precision and accuracy grid: illustrations only; "
                        "delta_e with residuals='calibrated'")
    assert mid.attrs("accuracy") == {"grid": "coarse", "grid_shape": "1 x 1", "grid_note": mid.note}
    # exactly 200 per cell: not sparse
    c400 = grids.grid_policy(mag[:400], size[:400])
    assert c400.shape("precision") == (2, 1) and "precision" not in c400.sparse
    # asked for: labelled, noted, left out (with what it needs) when too small
    asked = grids.grid_policy(mag, size, precision_grid=(3, 2))
    assert asked.labels["precision"] == "asked" and asked.shape("precision") == (3, 2)
    assert asked.note == "grids for 72,000 galaxies: precision grid 3 x 2 (as asked), accuracy grid 4 x 6"
    small = grids.grid_policy(mag[:100], size[:100], precision_grid=(3, 2), n_shear_bins=20)
    assert not small.available("precision") and small.needs["precision"] == 120
    assert small.n_inside["precision"] == 100 and "precision" not in small.sparse
    ok = grids.grid_policy(mag[:120], size[:120], precision_grid=(3, 2), n_shear_bins=20)
    assert ok.available("precision") and ok.sparse[0] == "precision"
    assert grids.grid_policy(mag[:60], size[:60], precision_grid=(3, 2), n_shear_bins=10).available("precision")
    tiny = grids.grid_policy(mag[:19], size[:19])
    assert tiny.note.startswith("coarse grids for 19 galaxies (the paper's") and "too few for the precision " \
        "calibration (Figures 2-4 and 6, the headline numbers and their errors), which needs at least 20 " \
        "galaxies and for the accuracy calibration" in tiny.note


def test_grid_edges_default_shape_is_the_papers():
    """Killed mutant: grid_edges' default n_mag 30 -> 31 (tests/MUTATION.md)."""
    rng = np.random.default_rng(2)
    me, se = grids.grid_edges("precision", rng.uniform(20, 25, 500), rng.uniform(0.1, 2.0, 500))
    assert (len(me), len(se)) == (31, 13)
