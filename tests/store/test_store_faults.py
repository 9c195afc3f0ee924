"""Fault injection on the store: every way a run's only copy of its results can be damaged,
interrupted or misused ends in one clear message, and finished work stays intact (or is
recomputed to exactly what an undamaged run holds)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import xarray as xr
from cli_inprocess import cli

import shapecube as sc
from shapecube.store.chunks import mark_pending
from shapecube.store.group import open_cube, store_status
from shapecube.store.lock import WriterLock, lock_holder, lock_path
from shapecube.store.verify import damaged_chunks, verify_store
from shapecube.store.write import to_store
from shapecube.testing import assert_stores_equal, synthetic_cube

FAST = sc.FitConfig(nwalkers=12, nburn=10, nsteps=10)
N, CHUNK, SEED = 16, 4, 7
TIMING = ["compute_seconds", "done_at"]


def _cube():
    return sc.simulate(N, seed=SEED, chunk=CHUNK).shapecube.fit(config=FAST)


def _cli(*args):
    """`shapecube *args` in this process (tests/cli_inprocess.py)."""
    return cli(*args)


def _no_traceback(r):
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout, r.stderr


def _values(path):
    ds = open_cube(path).drop_vars(TIMING).compute()
    return {v: ds[v].values for v in ds.variables}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("faults") / "ref.zarr"
    to_store(_cube(), path, scheduler="synchronous", progress=False)
    assert verify_store(path) == []
    return path


@pytest.fixture
def copy(tmp_path, reference):
    path = tmp_path / "copy.zarr"
    shutil.copytree(reference, path)
    return path


def _chunk_file(path, name, k):
    arr_dir = path / name / "c"
    f = arr_dir / str(k)
    while f.is_dir():
        f = f / "0"
    assert f.is_file(), f
    return f


def _repair_and_compare(path, reference):
    to_store(_cube(), path, scheduler="synchronous", progress=False, verify=True)
    assert verify_store(path) == []
    assert_stores_equal(path, reference)


# --- integrity --------------------------------------------------------------------------------

def test_every_array_is_checksummed(reference):
    import zarr

    group = zarr.open_group(str(reference), mode="r")
    for name, arr in group.arrays():
        assert any(type(c).__name__ == "Crc32cCodec" for c in arr.compressors), name


def test_overwritten_bytes_detected_and_repaired(copy, reference):
    f = _chunk_file(copy, "e", 1)
    raw = bytearray(f.read_bytes())
    size = len(raw)
    raw[size // 2 : size // 2 + 8] = bytes(8 * [0x5A])
    f.write_bytes(bytes(raw))
    assert f.stat().st_size == size
    damage = verify_store(copy)
    assert [(d.variable, d.start, d.stop) for d in damage] == [("e", 4, 8)]
    assert "does not decode" in damage[0].problem
    r = _cli("status", str(copy), "--verify")
    assert r.returncode == 4 and "e: galaxies 4-7" in r.stdout
    done_at = open_cube(copy).done_at.values.copy()
    _repair_and_compare(copy, reference)
    after = open_cube(copy).done_at.values
    # exactly the damaged chunk was recomputed
    np.testing.assert_array_equal(after[np.r_[0:4, 8:16]], done_at[np.r_[0:4, 8:16]])
    assert np.all(after[4:8] > done_at[4:8])


@pytest.mark.parametrize("name", ["e", "fit_flags", "status"])
def test_deleted_chunk_detected_and_repaired(copy, reference, name):
    _chunk_file(copy, name, 2).unlink()
    if name == "status":  # a lost status flag makes the chunk pending: recomputed by a plain resume
        assert store_status(copy)["chunks_done"] == 3
        to_store(_cube(), copy, scheduler="synchronous", progress=False)
        assert_stores_equal(copy, reference)
        return
    damage = verify_store(copy)
    assert [(d.variable, d.start, d.stop, d.problem) for d in damage] == [(name, 8, 12, "chunk missing")]
    _repair_and_compare(copy, reference)


def test_nonfinite_fit_where_good_detected(copy):
    import zarr

    arr = zarr.open_group(str(copy), mode="r+")["e_err"].with_config({"write_empty_chunks": True})
    block = arr[0:4]
    flags = zarr.open_group(str(copy), mode="r")["fit_flags"][0:4]
    good = np.argwhere(flags == 0)[0]
    block[tuple(good)] = np.nan
    arr[0:4] = block
    damage = verify_store(copy)
    assert [(d.variable, d.start) for d in damage] == [("e_err", 0)]
    assert "fit_flags says the fit is good" in damage[0].problem


def test_garbage_metadata_named_and_repaired(copy, reference):
    (copy / "T" / "zarr.json").write_text("{ this is not json")
    for args in (["status", str(copy)], ["status", str(copy), "--verify"], ["report", str(copy)]):
        r = _cli(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "variable 'T'" in r.stderr and "run --verify" in r.stderr, r.stderr
        _no_traceback(r)
    with pytest.raises(sc.StoreError, match="variable 'T'"):
        to_store(_cube(), copy, scheduler="synchronous", progress=False)
    _repair_and_compare(copy, reference)


def test_garbage_root_metadata(copy):
    (copy / "zarr.json").write_text("garbage")
    r = _cli("status", str(copy))
    assert r.returncode == 2 and "root metadata" in r.stderr
    _no_traceback(r)


def test_truncated_chunk_then_report(tmp_path):
    store = tmp_path / "syn.zarr"
    synthetic_cube(2000, seed=3, chunk=500).shapecube.to_store(store, progress=False)
    f = _chunk_file(store, "e_err", 1)
    f.write_bytes(f.read_bytes()[:20])
    r = _cli("report", str(store), "--out", str(tmp_path / "rep"))
    assert r.returncode == 2 and "e_err: galaxies 500-999" in r.stderr and "run --verify" in r.stderr
    _no_traceback(r)
    assert not (tmp_path / "rep" / "report.md").exists()


# --- crash-safe creation ------------------------------------------------------------------------

_CREATE = """
import os, sys
import shapecube as sc
import shapecube.store.create as st
point = sys.argv[2]
if point == "before_rename":
    real = os.rename
    st.os.rename = lambda *a: os._exit(9)
elif point == "mid_metadata":
    import xarray as xr
    real_to_zarr = xr.Dataset.to_zarr
    def to_zarr(self, path, **kw):
        kw["encoding"] = {"mag": kw["encoding"]["mag"]}
        real_to_zarr(self[["mag"]], path, **kw)  # part of it, then die
        os._exit(9)
    xr.Dataset.to_zarr = to_zarr
cube = sc.simulate(16, seed=7, chunk=4).shapecube.fit(config=sc.FitConfig(nwalkers=12, nburn=10, nsteps=10))
cube.shapecube.to_store(sys.argv[1], scheduler="synchronous", progress=False)
"""


@pytest.mark.parametrize("point", ["mid_metadata", "before_rename"])
def test_killed_creation_leaves_nothing_or_a_resumable_store(tmp_path, reference, point):
    path = tmp_path / "run.zarr"
    r = subprocess.run([sys.executable, "-c", _CREATE, str(path), point], capture_output=True, text=True)
    assert r.returncode == 9, r.stderr
    assert not path.exists()  # absent: never a half-made store
    r = _cli("status", str(path))
    assert r.returncode == 2 and "does not exist" in r.stderr
    # the same command then creates it; the dead run's leftovers are cleaned
    to_store(_cube(), path, scheduler="synchronous", progress=False)
    assert not list(tmp_path.glob(".run.zarr.creating-*"))
    assert_stores_equal(path, reference)


def _wait_for(pred, proc, timeout=120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def test_sigkill_at_any_moment_of_a_run(tmp_path, reference):
    """Real SIGKILLs at three moments of a run: before the store exists (it stays absent), as
    soon as it exists (complete and resumable, nothing done), after a chunk is done (resumable,
    that chunk kept); the same command then finishes it, equal to an uninterrupted run. Each
    moment is waited for, not guessed with a delay, so every branch is exercised."""
    path = tmp_path / "run.zarr"
    args = ["run", "--galaxies", str(N), "--chunk", str(CHUNK), "--walkers", "12", "--burn", "10", "--steps", "10",
            "--seed", str(SEED), "--scheduler", "synchronous", "--no-progress", "--store", str(path)]

    def done():
        try:
            return store_status(path)["chunks_done"] >= 1
        except Exception:  # noqa: BLE001 - being created
            return False

    moments = {"before the store exists": lambda: True, "once the store exists": path.exists, "after a chunk": done}
    seen = {}
    for moment, ready in moments.items():
        proc = subprocess.Popen([sys.executable, "-m", "shapecube.cli", *args], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        assert _wait_for(ready, proc), f"the run ended before the moment {moment!r}"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        seen[moment] = store_status(path)["chunks_done"] if path.exists() else None
    assert seen["before the store exists"] is None  # killed during its imports: nothing made
    assert 0 <= seen["once the store exists"] < N // CHUNK  # complete and resumable
    assert 1 <= seen["after a chunk"] < N // CHUNK  # the finished chunk kept
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    assert "resuming:" in r.stdout
    assert_stores_equal(path, reference)


# --- one writer at a time ---------------------------------------------------------------------

_HOLD = """
import sys, time
from shapecube.store.lock import WriterLock
lock = WriterLock(sys.argv[1]).acquire()
print("locked", flush=True)
time.sleep(120)
"""


def test_second_writer_refused_and_stale_lock_taken_over(tmp_path, reference):
    path = tmp_path / "run.zarr"
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(sc.StoreError, match=f"pid {holder.pid} on host {os.uname().nodename}, started"):
            to_store(_cube(), path, scheduler="synchronous", progress=False)
        r = _cli("run", "--galaxies", str(N), "--chunk", str(CHUNK), "--walkers", "12", "--burn", "10", "--steps",
                 "10", "--seed", str(SEED), "--scheduler", "synchronous", "--store", str(path))
        assert r.returncode == 2 and f"pid {holder.pid}" in r.stderr and "another shapecube run" in r.stderr
        _no_traceback(r)
        assert not path.exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert lock_holder(path)["pid"] == holder.pid  # a stale lock file of a dead process...
    to_store(_cube(), path, scheduler="synchronous", progress=False)  # ...is taken over
    assert_stores_equal(path, reference)
    assert not lock_path(path).exists()  # released at the end


def test_lock_excludes_within_one_process_too(tmp_path):
    path = tmp_path / "x.zarr"
    with WriterLock(path):
        with pytest.raises(sc.StoreError, match=f"pid {os.getpid()}"):
            WriterLock(path).acquire()
    with WriterLock(path):  # released: free again
        pass


def test_orphaned_task_does_not_write_after_takeover(copy):
    """A chunk task whose run lost the lock (its client died, another run took over) refuses
    to write."""
    from shapecube.store.chunks import write_chunk

    with WriterLock(copy):
        with pytest.raises(sc.StoreError, match="no longer holds the writer lock"):
            write_chunk(copy, 0, 4, {}, 1.0, token="a-token-of-a-dead-run")


# --- no silent partial results ------------------------------------------------------------------

@pytest.fixture(scope="module")
def partial_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("partial") / "syn.zarr"
    synthetic_cube(4000, seed=5, chunk=500, noise=0.1).shapecube.to_store(path, progress=False)
    mark_pending(path, 3500, 4000)  # 7 of 8 chunks done
    return path


def test_partial_store_refused_by_analysis(partial_store):
    cube = open_cube(partial_store)
    for call in (lambda: cube.shapecube.calibrate(), lambda: cube.shapecube.neff(error="e_err")):
        with pytest.raises(sc.CubeError, match="500 of 4,000 galaxies are still pending"):
            call()
    ne = cube.shapecube.neff(error="e_err", partial=True)
    assert "3,500 finished galaxies of 4,000" in ne.attrs["partial"]
    assert int(ne.ntot.isel(method=0).sum()) <= 3500


def test_partial_report(partial_store, tmp_path):
    r = _cli("report", str(partial_store), "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "500 of 4,000 galaxies are still pending" in r.stderr and "--partial" in r.stderr
    _no_traceback(r)
    r = _cli("report", str(partial_store), "--out", str(tmp_path / "b"), "--partial", "--bootstrap", "2")
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "b" / "report.md").read_text().splitlines()
    assert text[0].startswith("# shapecube report — PARTIAL: computed on the 3,500 finished galaxies of 4,000")
    assert any(line.startswith("## Summary") and "PARTIAL" in line for line in text)


# --- bad input, clear errors --------------------------------------------------------------------

def test_absurd_galaxy_count_refused_up_front(tmp_path):
    # "up front": refused by the memory check before any array or store exists (no timing here)
    r = _cli("run", "--galaxies", "1000000000000", "--store", str(tmp_path / "big.zarr"))
    assert r.returncode == 2 and "GiB of memory" in r.stderr and "bytes per galaxy" in r.stderr
    _no_traceback(r)
    assert not (tmp_path / "big.zarr").exists()
    with pytest.raises(sc.ConfigError, match="GiB of memory"):
        sc.simulate(10**12)


def test_disk_estimate_refuses_a_store_that_cannot_fit(tmp_path, monkeypatch):
    import shapecube.store.preflight as cube_mod

    monkeypatch.setattr(cube_mod, "_free_bytes", lambda d: 1000)
    with pytest.raises(sc.StoreError, match=r"need up to .* GiB .* KiB per galaxy .* free"):
        to_store(_cube(), tmp_path / "full.zarr", scheduler="synchronous", progress=False)
    assert not (tmp_path / "full.zarr").exists()


def test_signal_free_images_flagged_in_every_method_that_uses_them():
    from shapecube.fit.batch import fit_galaxies
    from shapecube.fit.config import FLAG_BAD_INPUT
    from shapecube.schema import METHODS

    truth = sc.simulate(4, seed=2, chunk=4).compute()
    images = {s: truth[f"image_{s}"].values.copy() for s in ("lsst", "euclid")}
    weights = {s: truth[f"weight_{s}"].values for s in ("lsst", "euclid")}
    images["lsst"][1] = 0.0  # an all-zero LSST image
    images["euclid"][2] = 3.0  # a constant Euclid image
    res = fit_galaxies(images, weights, truth.e_lensed.values, truth.galaxy.values, 1,
                       config=sc.FitConfig(nwalkers=12, nburn=20, nsteps=20))
    flags = dict(zip(METHODS, res["fit_flags"].T))
    for m in ("lsst", "catcomb", "jointpix"):
        assert flags[m][1] & FLAG_BAD_INPUT, m
    for m in ("euclid", "catcomb", "jointpix"):
        assert flags[m][2] & FLAG_BAD_INPUT, m
    assert not flags["euclid"][1] & FLAG_BAD_INPUT and not flags["lsst"][2] & FLAG_BAD_INPUT
    assert not any(flags[m][0] & FLAG_BAD_INPUT for m in METHODS)  # galaxy 0 untouched


def test_bad_scheduler_refused_before_any_work(tmp_path):
    base = ["run", "--galaxies", "8", "--chunk", "4", "--walkers", "12", "--burn", "2", "--steps", "2"]
    r = _cli(*base, "--scheduler", "bogus", "--store", str(tmp_path / "a.zarr"))
    assert r.returncode == 2 and "scheduler 'bogus'" in r.stderr
    _no_traceback(r)
    import socket

    with socket.socket() as s:  # a free port: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = _cli(*base, "--scheduler", f"tcp://127.0.0.1:{port}", "--store", str(tmp_path / "b.zarr"))
    assert r.returncode == 2 and f"cannot reach the dask scheduler at tcp://127.0.0.1:{port}" in r.stderr
    _no_traceback(r)
    assert not (tmp_path / "b.zarr").exists()


def test_read_only_subfolder_inside_the_store(copy):
    from test_cube import read_only

    mark_pending(copy, 8, 12)
    before = _values(copy)
    with read_only(copy / "e" / "c"):
        r = _cli("run", "--galaxies", str(N), "--chunk", str(CHUNK), "--walkers", "12", "--burn", "10", "--steps",
                 "10", "--seed", str(SEED), "--scheduler", "synchronous", "--store", str(copy))
        assert r.returncode == 2 and "not writable" in r.stderr and "'e'" in r.stderr, r.stderr
        _no_traceback(r)
    after = _values(copy)
    for v in before:
        np.testing.assert_array_equal(after[v], before[v], err_msg=v)


def test_write_failure_mid_run_is_one_clear_message(copy, monkeypatch):
    """A write that fails part-way (disk full...) stops the run with a StoreError naming the
    variable and range; the finished chunks are intact."""
    import zarr

    mark_pending(copy, 8, 12)
    before = _values(copy)
    real = zarr.Array.__setitem__

    def failing(self, key, value):
        if self.basename == "T":
            raise OSError(28, "No space left on device")
        return real(self, key, value)

    monkeypatch.setattr(zarr.Array, "__setitem__", failing)
    with pytest.raises(sc.StoreError, match=r"cannot write variable 'T' of galaxies 8-11: No space left"):
        to_store(_cube(), copy, scheduler="synchronous", progress=False)
    monkeypatch.undo()
    assert store_status(copy)["chunks_done"] == 3
    after = _values(copy)
    for v in ("e", "T", "fit_flags"):
        np.testing.assert_array_equal(after[v][:8], before[v][:8])


def test_damaged_chunks_helper():
    from shapecube.store.verify import Damage

    d = [Damage("e", 4, 8, "x"), Damage("T", 4, 8, "y"), Damage("e", 0, 4, "z")]
    assert damaged_chunks(d) == [(0, 4), (4, 8)]
    assert str(d[0]) == "e: galaxies 4-7: x"


def test_store_attrs_list_every_variable(reference):
    import zarr

    attrs = dict(zarr.open_group(str(reference), mode="r").attrs)
    names = set(attrs["shapecube_variables"])
    assert {"e", "fit_flags", "status", "image_lsst", "galaxy", "method"} <= names
    assert json.loads(attrs["fit_config"])["nwalkers"] == 12
    assert names == set(xr.open_zarr(reference, consolidated=False).variables)


def test_format_1_store_is_readable_but_not_resumed(copy):
    """Stores of the first format (no checksums, no variable list) are still opened, verified
    (stamps and truth) and reported, but a run does not resume them."""
    import zarr

    group = zarr.open_group(str(copy), mode="r+")
    attrs = dict(group.attrs)
    attrs["shapecube_store"] = 1
    del attrs["shapecube_variables"]
    group.attrs.clear()
    group.attrs.update(attrs)
    assert store_status(copy)["chunks_done"] == N // CHUNK
    assert verify_store(copy) == []
    _chunk_file(copy, "image_lsst", 1).unlink()
    assert [(d.variable, d.start) for d in verify_store(copy)] == [("image_lsst", 4)]
    assert open_cube(copy).sizes["galaxy"] == N
    with pytest.raises(sc.StoreError, match="older shapecube .*format 1"):
        to_store(_cube(), copy, scheduler="synchronous", progress=False)
