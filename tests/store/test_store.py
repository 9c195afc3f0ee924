import numpy as np
import pytest
import xarray as xr

import shapecube as sc
from shapecube.sim.stamps import simulate
from shapecube.store.group import open_cube, store_status
from shapecube.store.write import to_store


@pytest.fixture(scope="module")
def cube():
    return simulate(20, seed=4, chunk=8)


def test_round_trip(tmp_path, cube):
    path = to_store(cube, tmp_path / "run.zarr", progress=False)
    back = open_cube(path)
    assert back.image_euclid.chunks[0] == (8, 8, 4)  # lazy, chunked like the run
    ref = cube.compute()
    for v in ref.data_vars:
        np.testing.assert_array_equal(back[v].values, ref[v].values)
        assert back[v].attrs["units"] == ref[v].attrs["units"]
    assert back.image_lsst.dtype == np.float32
    assert back.attrs["seed"] == 4 and "simulation_config" in back.attrs
    assert back.image_lsst.encoding.get("compressors"), "stamps must be compressed"
    st = store_status(path)
    assert st["chunks_done"] == st["chunks_total"] == 3
    # same run again: nothing to do, nothing changes
    to_store(cube, path, progress=False)
    xr.testing.assert_identical(open_cube(path).compute(), back.compute())


def test_store_of_something_else(tmp_path, cube):
    f = tmp_path / "file.zarr"
    f.write_text("hello")
    with pytest.raises(sc.StoreError, match="is a file"):
        to_store(cube, f, progress=False)
    d = tmp_path / "notes"
    d.mkdir()
    (d / "readme.txt").write_text("x")
    with pytest.raises(sc.StoreError, match="not a Zarr store"):
        to_store(cube, d, progress=False)
    assert (d / "readme.txt").read_text() == "x"
    foreign = tmp_path / "foreign.zarr"
    xr.Dataset({"a": ("x", np.arange(3))}).to_zarr(foreign, zarr_format=3)
    with pytest.raises(sc.StoreError, match="not one written by shapecube"):
        to_store(cube, foreign, progress=False)
    with pytest.raises(sc.StoreError, match="not one written by shapecube"):
        open_cube(foreign)
    with pytest.raises(sc.StoreError, match="does not exist"):
        open_cube(tmp_path / "missing.zarr")


def test_different_run_refused(tmp_path, cube):
    path = to_store(cube, tmp_path / "run.zarr", progress=False)
    before = open_cube(path).compute()
    with pytest.raises(sc.StoreError, match="seed"):
        to_store(simulate(20, seed=5, chunk=8), path, progress=False)
    with pytest.raises(sc.StoreError, match="n_galaxies"):
        to_store(simulate(24, seed=4, chunk=8), path, progress=False)
    xr.testing.assert_identical(open_cube(path).compute(), before)
