"""A store's catalogue (``shapecube.store.catalogue``, `shapecube catalogue`): everything but the
pixels, value for value, read like the store by status, verify, compare; damage refused, never
copied; a run cannot resume into it."""

import json

import numpy as np
import pytest
import xarray as xr
from cli_inprocess import cli

import shapecube as sc
from shapecube.store.catalogue import pixel_variables, write_catalogue
from shapecube.store.group import CATALOGUE_ATTR, open_cube, store_status
from shapecube.store.preflight import check_store
from shapecube.store.verify import verify_store
from shapecube.testing import synthetic_cube

N, CHUNK = 1536, 256


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A finished synthetic store with stamps, six chunks."""
    path = tmp_path_factory.mktemp("cat") / "run.zarr"
    _cube().shapecube.to_store(path, progress=False, scheduler="synchronous")
    return path


def _cube():
    """A synthetic cube with small noise stamps on two pixel grids (with their coordinates)."""
    import dask.array as da

    cube = synthetic_cube(N, seed=11, noise=0.05, chunk=CHUNK, flag_fraction=0.02)
    rng = da.random.default_rng(5)
    for survey, n in (("lsst", 6), ("euclid", 10)):
        dims = ("galaxy", f"{survey}_y", f"{survey}_x")
        shape, chunks = (N, n, n), (CHUNK, n, n)
        cube[f"image_{survey}"] = xr.DataArray(rng.standard_normal(shape, chunks=chunks).astype(np.float32), dims=dims,
                                               attrs={"units": "ADU"})
        cube[f"weight_{survey}"] = xr.DataArray(da.ones(shape, chunks=chunks, dtype=np.float32), dims=dims,
                                                attrs={"units": "ADU-2"})
        cube = cube.assign_coords({d: (d, np.arange(n) - n / 2 + 0.5, {"units": "pixel"}) for d in dims[1:]})
    return cube


def _files(path):
    return sorted(p.relative_to(path) for p in path.rglob("*") if p.is_file())


def test_catalogue_is_the_store_without_pixels(source, tmp_path):
    out = write_catalogue(source, tmp_path / "cat.zarr")
    full, cat = open_cube(source), open_cube(out)
    pixels = pixel_variables(full)
    assert {"image_lsst", "weight_euclid"} <= set(pixels) and not set(pixels) & set(cat.variables)
    assert "lsst_x" in pixels  # the pixel coordinates go with the stamps
    kept = [v for v in full.variables if v not in pixels]
    assert sorted(cat.variables) == sorted(kept)
    for name in kept:  # value for value, dtype for dtype, units kept
        np.testing.assert_array_equal(cat[name].values, full[name].values, err_msg=name)
        assert cat[name].dtype == full[name].dtype, name
        assert cat[name].attrs == full[name].attrs, name
    for key, value in full.attrs.items():
        if key != "shapecube_variables":
            assert cat.attrs[key] == value, key
    meta = json.loads(cat.attrs[CATALOGUE_ATTR])
    assert meta["left_out"] == pixels and meta["float32"] is False
    # one Zarr chunk per variable, not one per run chunk: the catalogue is a handful of files
    assert all(cat[v].encoding["chunks"][0] == N for v in cat.data_vars if "galaxy" in cat[v].dims)
    assert len(_files(out)) < 3 * len(cat.variables)
    # read like the store: status (chunks, cost) and verification (no chunk reported missing)
    a, b = store_status(source), store_status(out)
    for key in ("chunks_done", "chunks_total", "galaxies_done", "chunk", "compute_seconds"):
        assert a[key] == b[key], key
    assert verify_store(out) == []


def test_float32_catalogue(source, tmp_path):
    out = write_catalogue(source, tmp_path / "cat32.zarr", float32=True)
    full, cat = open_cube(source), open_cube(out)
    assert cat["e"].dtype == np.float32 and cat["mag"].dtype == np.float32
    assert cat["compute_seconds"].dtype == np.float64 and cat["done_at"].dtype == np.float64  # bookkeeping kept
    assert cat["fit_flags"].dtype == full["fit_flags"].dtype
    e, ref = cat["e"].values.astype(float), full["e"].values
    good = np.isfinite(ref)
    assert np.array_equal(np.isfinite(e), good)
    np.testing.assert_allclose(e[good], ref[good], rtol=6e-8, atol=0)
    assert json.loads(cat.attrs[CATALOGUE_ATTR])["float32"] is True
    assert verify_store(out) == []


def test_compare_reads_a_catalogue_like_its_store(source, tmp_path):
    cat = write_catalogue(source, tmp_path / "cat.zarr")
    for name, path in (("store", source), ("cat", cat)):
        r = cli("compare", path, "--out", tmp_path / name, "--bootstrap", "3", "--precision-grid", "2", "2")
        assert r.returncode == 0, r.stdout + r.stderr
    def rows(name):  # the first column is the store's path
        return [line.split(",", 1)[1] for line in (tmp_path / name / "compare.csv").read_text().splitlines()]

    assert len(rows("store")) > 10 and rows("store") == rows("cat")


def test_damaged_source_is_refused_not_copied(source, tmp_path):
    broken = tmp_path / "broken.zarr"
    import shutil

    shutil.copytree(source, broken)
    chunk = broken / "e" / "c" / "2" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    with pytest.raises(sc.StoreError, match=r"damaged.*e: galaxies 512-767"):
        write_catalogue(broken, tmp_path / "cat.zarr")
    assert not (tmp_path / "cat.zarr").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".cat.zarr")]  # no half-written sibling


def test_damage_in_a_catalogue_is_found(source, tmp_path):
    out = write_catalogue(source, tmp_path / "cat.zarr")
    chunk = out / "e_err" / "c" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    damage = verify_store(out)
    assert damage and {d.variable for d in damage} == {"e_err"}


def test_pending_galaxies_stay_pending(source, tmp_path):
    import shutil

    half = tmp_path / "half.zarr"
    shutil.copytree(source, half)
    (half / "status" / "c" / "3").unlink()  # chunk 3 (galaxies 768-1023) pending
    out = write_catalogue(half, tmp_path / "cat.zarr")
    st = store_status(out)
    assert st["chunks_done"] == 5 and st["galaxies_done"] == N - CHUNK
    status = open_cube(out)["status"].values
    assert not status[768:1024].any() and status[:768].all() and status[1024:].all()


def test_refusals(source, tmp_path):
    out = write_catalogue(source, tmp_path / "cat.zarr")
    before = _files(out)
    with pytest.raises(sc.StoreError, match="exists"):
        write_catalogue(source, out)
    with pytest.raises(sc.StoreError, match="already a catalogue"):
        write_catalogue(out, tmp_path / "again.zarr")
    with pytest.raises(sc.StoreError, match="does not exist"):
        write_catalogue(source, tmp_path / "no" / "such" / "cat.zarr")
    # a run resuming into a catalogue is refused, naming what it is
    with pytest.raises(sc.StoreError, match="is a catalogue of"):
        check_store(_cube(), out)
    assert _files(out) == before
    r = cli("catalogue", tmp_path / "missing.zarr", "--out", tmp_path / "c2.zarr")
    assert r.returncode == 2 and "does not exist" in r.stderr and "Traceback" not in r.stderr


def test_cli_catalogue(source, tmp_path):
    r = cli("catalogue", source, "--out", tmp_path / "c.zarr", "--float32")
    assert r.returncode == 0, r.stderr
    assert "MiB" in r.stdout and "% of the store" in r.stdout
    xr.testing.assert_allclose(open_cube(tmp_path / "c.zarr")["e"].astype(float), open_cube(source)["e"], rtol=1e-7)


def test_the_studies_kept_catalogues_are_whole():
    """The catalogues the studies keep in the repository (docs/results/*/catalogues, written by
    their run.sh) open and verify: a corrupted or half-committed one fails here."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "docs" / "results"
    for path in sorted(root.glob("*/catalogues/*.zarr")):
        ds = open_cube(path)
        assert CATALOGUE_ATTR in ds.attrs and not pixel_variables(ds), path
        assert verify_store(path) == [], path
        st = store_status(path)
        assert st["galaxies_done"] == st["galaxies_total"], f"{path}: a kept catalogue of an unfinished run"
