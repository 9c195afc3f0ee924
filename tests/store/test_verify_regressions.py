"""Regression tests: `status --verify` / `run --verify` on healthy stores whose galaxy count
equals a stamp size, and on stores with a damaged coordinate array (review defects 1 and 2)."""

import numpy as np
import pytest
from regress_stores import built_store, copy_store, run_args

import shapecube as sc
from shapecube.cli import main


@pytest.fixture(scope="session")
def store32(tmp_path_factory):
    return built_store(tmp_path_factory, 32, 16)


@pytest.fixture(scope="session")
def store6(tmp_path_factory):
    return built_store(tmp_path_factory, 6, 3)


def _store(request, n):
    if n == 32:
        return request.getfixturevalue("store32")
    return built_store(request.getfixturevalue("tmp_path_factory"), n, 16)


SIZES = [32, pytest.param(64, marks=pytest.mark.slow)]  # the LSST and Euclid stamp sizes


# --- defect 1: per-galaxy arrays recognised by shape[0] == n -----------------------------------

@pytest.mark.parametrize("n", SIZES)
def test_status_verify_healthy_store_with_stamp_sized_galaxy_count(request, capsys, n):
    """A freshly written, healthy store of 32 (64) galaxies: `status --verify` finds no damage
    (it once reported lsst_x/lsst_y 'galaxies 16-31: chunk missing', exit 4)."""
    store = _store(request, n)
    capsys.readouterr()
    rc = main(["status", str(store), "--verify"])
    out = capsys.readouterr().out
    assert "damaged" not in out and "chunk missing" not in out, out
    assert rc == 0, out


@pytest.mark.parametrize("n", SIZES)
def test_run_verify_on_healthy_stamp_sized_store_is_a_noop(request, tmp_path, capsys, n):
    """`run --verify` on that healthy store recomputes nothing, and the store stays verified."""
    store = copy_store(_store(request, n), tmp_path / "copy.zarr")
    before = sc.open_cube(store)["done_at"].values.copy()
    rc = main([*run_args(n, 16), "--store", str(store), "--verify"])
    assert rc == 0, capsys.readouterr()
    after = sc.open_cube(store)["done_at"].values
    np.testing.assert_array_equal(after, before, err_msg="run --verify recomputed chunks of a healthy store")
    capsys.readouterr()
    rc = main(["status", str(store), "--verify"])
    out = capsys.readouterr().out.replace(str(store), "STORE")
    assert rc == 0 and "damaged" not in out, out


# --- defect 2: damage to a coordinate array ------------------------------------------------------

def _damage(path, how):
    f = path / "method" / "c" / "0"  # zarr v3 layout of the one chunk of the 'method' coordinate
    assert f.is_file(), f
    if how == "delete":
        f.unlink()
    else:
        raw = bytearray(f.read_bytes())
        raw[len(raw) // 2 : len(raw) // 2 + 4] = b"ZZZZ"
        f.write_bytes(bytes(raw))


@pytest.mark.parametrize("how", ["delete", "corrupt"])
def test_damaged_method_coordinate_is_reported_as_such_and_not_left_damaged(store6, tmp_path, capsys, how):
    """Damage to the 'method' coordinate's chunk: `status --verify` reports it (exit 4) under the
    coordinate's name, not as a galaxy range; `run --verify` then either repairs it (coordinates
    follow from the run's definition) or refuses with a message naming 'method' -- never recomputes
    the chunks and fails with "cannot open ... as a cube", never leaves the store silently damaged.
    (On the current code a deleted chunk passes verification and the cube's method labels read as
    empty strings; a corrupted one is listed as "method: galaxies 0-3".)"""
    store = copy_store(store6, tmp_path / "copy.zarr")
    _damage(store, how)
    capsys.readouterr()
    rc = main(["status", str(store), "--verify"])
    out = capsys.readouterr().out.replace(str(store), "STORE")
    assert rc == 4, f"damaged coordinate not reported (exit {rc}):\n{out}"
    method_lines = [line for line in out.splitlines() if "method" in line]
    assert method_lines, out
    assert not any("galaxies" in line for line in method_lines), out

    rc = main([*run_args(6, 3), "--store", str(store), "--verify"])
    cap = capsys.readouterr()
    if rc == 0:  # repaired
        rc2 = main(["status", str(store), "--verify"])
        out2 = capsys.readouterr().out.replace(str(store), "STORE")  # the tmp path names the test
        assert rc2 == 0 and "damaged" not in out2, out2
        cube = sc.open_cube(store)
        assert [str(m) for m in cube["method"].values] == list(sc.METHODS)
    else:  # refused: says what is wrong, by name
        assert "method" in cap.err, cap.err
        assert "cannot open" not in cap.err, cap.err
        rc2 = main(["status", str(store), "--verify"])
        assert rc2 != 0, "a refused repair must leave the damage visible"
