"""Unit tests of the store's verification (shapecube.store.verify) on a store written from a
synthetic cube (no fits: a few seconds, built once per module and copied per test), damaged
by hand; the expected galaxy ranges follow from n and chunk alone. Fast enough for the
mutation pass (scripts/mutation.py, tests/MUTATION.md)."""

import dataclasses
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import zarr

import shapecube as sc
from shapecube.store import verify as V
from shapecube.testing import raise_if_dask_computes, synthetic_cube

N, CHUNK = 10, 4  # chunks [0, 4), [4, 8), [8, 10)


def _expected_range(k):
    return k * CHUNK, min((k + 1) * CHUNK, N)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    path = tmp_path_factory.mktemp("verify") / "s.zarr"
    synthetic_cube(N, seed=3, noise=0.1, chunk=CHUNK).shapecube.to_store(path, progress=False,
                                                                         scheduler="synchronous")
    return path


@pytest.fixture
def store(built, tmp_path):
    dest = tmp_path / "s.zarr"
    shutil.copytree(built, dest)
    return dest


def _chunk_file(store, name, k):
    """The file of galaxy chunk k of ``name`` (its other axes in one chunk)."""
    ndim = len(zarr.open_group(str(store), mode="r")[name].shape)
    return store / name / "c" / "/".join([str(k)] + ["0"] * (ndim - 1))


def _set(store, name, index, value):
    zarr.open_group(str(store), mode="r+")[name][index] = value  # rewrites that chunk only


def test_healthy_store_has_no_damage(store):
    assert V.verify_store(store) == []
    assert V.verify_store(store, variables=["e", "mag"]) == []


@pytest.mark.parametrize("k", [0, 1, 2])
def test_deleted_chunk_is_missing_with_its_galaxy_range(store, k):
    _chunk_file(store, "e", k).unlink()
    start, stop = _expected_range(k)
    damage = V.verify_store(store)
    assert damage == [V.Damage("e", start, stop, "chunk missing")]
    assert not damage[0].coordinate and str(damage[0]) == f"e: galaxies {start}-{stop - 1}: chunk missing"
    assert V.damaged_chunks(damage) == [(start, stop)]
    assert V.verify_store(store, variables=["mag"]) == []  # restricted to other variables


def test_deleted_truth_chunk_and_unfinished_chunks(store):
    _chunk_file(store, "mag", 2).unlink()
    _chunk_file(store, "e", 1).unlink()
    assert sorted(V.verify_store(store), key=lambda d: d.start) == [V.Damage("e", 4, 8, "chunk missing"),
                                                                   V.Damage("mag", 8, 10, "chunk missing")]
    _set(store, "status", slice(4, 8), 0)  # chunk 1 not finished: not checked
    assert V.verify_store(store) == [V.Damage("mag", 8, 10, "chunk missing")]
    _set(store, "status", 9, 0)  # one galaxy of the last chunk pending: the chunk is not finished
    assert V.verify_store(store) == []


def test_corrupted_chunk_does_not_decode(store):
    f = _chunk_file(store, "e_err", 1)
    f.write_bytes(b"\x00garbage" * 7)
    damage = V.verify_store(store)
    assert [(d.variable, d.start, d.stop) for d in damage] == [("e_err", 4, 8)]
    assert damage[0].problem.startswith("does not decode (") and damage[0].problem.endswith(")")
    # every variable of the chunk is checked, not only up to the first that fails
    # (killed mutant: the `continue` after a decode failure -> `break`, tests/MUTATION.md)
    names = ["e", "mag", "size", "fit_flags", "s2n"]
    for name in names:
        _chunk_file(store, name, 1).write_bytes(b"\x00garbage" * 7)
    damage = V.verify_store(store)
    assert sorted(d.variable for d in damage) == sorted(names + ["e_err"])
    assert all(d.problem.startswith("does not decode (") and (d.start, d.stop) == (4, 8) for d in damage)


def test_coordinate_damage(store):
    (store / "method" / "c" / "0").unlink()
    shutil.copyfile(store / "e" / "c" / "0" / "0" / "0", store / "component" / "c" / "0")  # wrong bytes
    damage = V.verify_store(store)
    by_name = {d.variable: d for d in damage}
    assert set(by_name) == {"method", "component"}
    assert by_name["method"] == V.Damage("method", None, None, "chunk 0 missing")
    assert by_name["method"].coordinate and str(by_name["method"]) == "method: coordinate: chunk 0 missing"
    assert by_name["component"].start is None and by_name["component"].stop is None
    assert by_name["component"].problem.startswith("does not decode (")
    assert V.damaged_chunks(damage) == []


def test_undecodable_method_coordinate_outside_the_variables_asked_for(store):
    """Killed mutant: _methods' `except Exception` (tests/MUTATION.md): verifying some variables
    of a store whose method coordinate does not decode checks them without the fit rule."""
    shutil.copyfile(store / "e" / "c" / "0" / "0" / "0", store / "method" / "c" / "0")  # wrong bytes
    assert V.verify_store(store, variables=["e", "mag"]) == []
    assert [d.variable for d in V.verify_store(store)] == ["method"]


def test_deleted_galaxy_coordinate_is_damage(store):
    (store / "galaxy" / "c" / "0").unlink()  # read as fill values, not 0..n-1
    assert V.verify_store(store) == [V.Damage("galaxy", None, None, "chunk 0 missing")]


def test_non_finite_values(store):
    _set(store, "e", (5, 0, 1), np.nan)  # one component of a good fit
    damage = V.verify_store(store)
    assert damage == [V.Damage("e", 4, 8, "non-finite values where fit_flags says the fit is good")]
    assert V.verify_store(store, variables=["e_err"]) == []
    _set(store, "fit_flags", (5, 0), 1)  # the fit says bad: NaN allowed
    assert V.verify_store(store) == []
    _set(store, "e_err", (0, 3), np.inf)
    assert V.verify_store(store) == [V.Damage("e_err", 0, 4, "non-finite values where fit_flags says the fit is good")]
    assert V.verify_store(store, variables=["e_err"]) == V.verify_store(store)
    _set(store, "size", 9, np.nan)
    assert V.Damage("size", 8, 10, "non-finite truth or stamp values") in V.verify_store(store)


def test_damaged_chunks_sorts_dedups_and_skips_coordinates():
    d = [V.Damage("e", 8, 10, "x"), V.Damage("mag", 0, 4, "y"), V.Damage("e_err", 8, 10, "z"),
         V.Damage("method", None, None, "w"), V.Damage("e", 4, 8, "x")]
    assert V.damaged_chunks(d) == [(0, 4), (4, 8), (8, 10)]
    assert V.damaged_chunks([]) == []
    assert len(set(d + d[:1])) == 5  # hashable (killed mutant: Damage's frozen=True -> False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        d[0].start = 0


def test_per_galaxy_by_dimension_names():
    def arr(dims):
        return SimpleNamespace(metadata=SimpleNamespace(dimension_names=dims))

    assert V.per_galaxy("e", arr(("galaxy", "method", "component")))
    assert V.per_galaxy("image_lsst", arr(("galaxy", "lsst_y", "lsst_x")))
    assert not V.per_galaxy("galaxy", arr(("galaxy",)))
    assert not V.per_galaxy("method", arr(("method",)))
    assert not V.per_galaxy("x", arr(None)) and not V.per_galaxy("x", SimpleNamespace(metadata=None))


def _mem_array(name, values, chunks, missing_as_fill=True):
    group = zarr.open_group(zarr.storage.MemoryStore(), mode="w")
    a = group.create_array(name, shape=values.shape, chunks=chunks, dtype=values.dtype, fill_value=0,
                           dimension_names=(name,), config={"write_empty_chunks": not missing_as_fill})
    a[:] = values
    return a


def test_coordinate_damage_of_arrays_in_memory():
    # chunk 0 holds only the fill value: not written; the galaxy coordinate still reads 0..n-1
    assert V._coordinate_damage("galaxy", _mem_array("galaxy", np.arange(3), (1,))) == []
    assert V._coordinate_damage("galaxy", _mem_array("galaxy", np.arange(3), (1,), False)) == []
    assert V._coordinate_damage("other", _mem_array("other", np.arange(3), (1,))) == [
        V.Damage("other", None, None, "chunk 0 missing")]
    # three chunks missing: the first named, the others counted
    assert V._coordinate_damage("method", _mem_array("method", np.zeros(5, dtype=int), (2,))) == [
        V.Damage("method", None, None, "chunk 0 missing (and 2 more)")]
    # the galaxy coordinate with a missing chunk that is not 0..n-1
    assert V._coordinate_damage("galaxy", _mem_array("galaxy", np.array([0, 5, 6]), (1,))) == [
        V.Damage("galaxy", None, None, "chunk 0 missing")]
    assert V._coordinate_damage("lsst_x", _mem_array("lsst_x", np.arange(1, 5), (2,))) == []


def test_repair_through_to_store_verify(store):
    before = np.asarray(zarr.open_group(str(store), mode="r")["e"][:])
    _chunk_file(store, "e", 1).unlink()
    (store / "method" / "c" / "0").unlink()
    synthetic_cube(N, seed=3, noise=0.1, chunk=CHUNK).shapecube.to_store(store, progress=False, verify=True,
                                                                         scheduler="synchronous")
    assert V.verify_store(store) == []
    np.testing.assert_array_equal(np.asarray(zarr.open_group(str(store), mode="r")["e"][:]), before)
    assert list(sc.open_cube(store)["method"].values) == list(synthetic_cube(2)["method"].values)


def test_unreadable_metadata_is_rebuilt(store):
    """Killed mutants (tests/MUTATION.md): repair_metadata's variable list `or []` -> `and []`,
    _from_definition's `compute=False` -> `True` and its `tmp / name / "zarr.json"`."""
    from shapecube.store.create import store_encoding, store_template

    before = np.asarray(zarr.open_group(str(store), mode="r")["e_err"][:])
    (store / "e_err" / "zarr.json").write_text("{ not json")
    template = store_template(synthetic_cube(N, seed=3, noise=0.1, chunk=CHUNK))
    with raise_if_dask_computes():  # the definition's metadata only, never its values (a run's fits)
        assert V.repair_metadata(store, template, store_encoding(template, CHUNK)) == ["e_err"]
    np.testing.assert_array_equal(np.asarray(zarr.open_group(str(store), mode="r")["e_err"][:]), before)
    assert V.verify_store(store) == []
    assert V.repair_metadata(store, template, store_encoding(template, CHUNK)) == []


def test_galaxy_coordinate_missing_and_undecodable_chunks(tmp_path):
    """A galaxy coordinate with a missing chunk and an undecodable one is damage, not a crash."""
    group = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    a = group.create_array("galaxy", shape=(3,), chunks=(1,), dtype=int, fill_value=0, dimension_names=("galaxy",),
                           config={"write_empty_chunks": False})
    a[:] = np.arange(3)  # chunk 0 holds the fill value only: not written
    (tmp_path / "g.zarr" / "galaxy" / "c" / "1").write_bytes(b"\x01garbage" * 5)
    assert V._coordinate_damage("galaxy", a) == [V.Damage("galaxy", None, None, "chunk 0 missing")]
