"""Every chunk records the build that computed it (issue 20 item 3, option B): the ``build``
variable and the ``builds`` attribute; a run that would mix builds in one store (workers that
disagree, or workers of another build than the finished chunks, on resume and on ``run --verify``)
is refused naming both builds, unless mixed builds are allowed; ``status`` shows the builds; stores
written before the variable still resume and verify."""

import json
import shutil

import numpy as np
import pytest
import zarr

import shapecube as sc
from shapecube.errors import ClusterError
from shapecube.simd import build_fingerprint, build_hex, build_id, describe_build
from shapecube.store.chunks import mark_pending
from shapecube.store.group import store_status
from shapecube.store.preflight import preflight
from shapecube.store.verify import verify_store
from shapecube.store.write import to_store
from shapecube.testing import synthetic_cube

N, CHUNK = 40, 10
#: a build of another machine: an AVX2 Haswell with an older numba
FAKE_FP = {"arch": "x86_64", "cpu": "haswell", "features_sha": "0123456789ab",
           "features": {"avx2": True, "avx512f": False, "fma": True, "prefer-256-bit": None},
           "vector_width": "default", "numba": "0.60.0", "llvmlite": "0.43.0", "llvm": "14.0.6", "opt": 3,
           "loop_vectorize": 1, "slp_vectorize": 0}
FAKE = build_id(FAKE_FP)


def _cube():
    return synthetic_cube(N, seed=2, chunk=CHUNK)


def _run(path, **kw):
    return to_store(_cube(), path, scheduler="synchronous", progress=False, **kw)


@pytest.fixture(scope="module")
def here():
    return build_id(build_fingerprint())


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("builds") / "ref.zarr"
    _run(path)
    return path


@pytest.fixture
def store(tmp_path, reference):
    path = tmp_path / "s.zarr"
    shutil.copytree(reference, path)
    return path


def _foreign(path, chunks=None):
    """Edit the store as if its chunks (default: all) had been computed on another machine."""
    g = zarr.open_group(str(path), mode="r+")
    arr = g["build"].with_config({"write_empty_chunks": True})
    for k in chunks if chunks is not None else range(N // CHUNK):
        arr[k * CHUNK:(k + 1) * CHUNK] = np.full(CHUNK, FAKE, dtype=np.int64)
    table = json.loads(g.attrs["builds"])
    table[build_hex(FAKE)] = FAKE_FP
    g.attrs["builds"] = json.dumps(table)


def _builds(path):
    return np.asarray(zarr.open_group(str(path), mode="r")["build"][:])


def _chunk_file(path, name, k):
    f = path / name / "c" / str(k)
    while f.is_dir():
        f = f / "0"
    return f


# --- the fingerprint ----------------------------------------------------------------------------

def test_fingerprint_follows_what_numba_compiles_for(monkeypatch):
    from numba.core import config

    fp = build_fingerprint()
    assert {"cpu", "features_sha", "features", "vector_width", "numba", "llvmlite"} <= set(fp)
    assert set(fp["features"]) == {"avx2", "avx512f", "fma", "prefer-256-bit"}
    assert build_id(fp) == build_id(dict(fp)) and 0 < build_id(fp) < 2**63
    monkeypatch.setattr(config, "CPU_NAME", "haswell")
    monkeypatch.setattr(config, "CPU_FEATURES", "+avx2,+fma,-avx512f")
    other = build_fingerprint()
    assert other["cpu"] == "haswell" and other["features"]["avx512f"] is False and other["features"]["avx2"]
    assert other["features_sha"] != fp["features_sha"] and build_id(other) != build_id(fp)
    monkeypatch.setattr(config, "CPU_NAME", None)
    monkeypatch.setattr(config, "CPU_FEATURES", "+avx2,+fma,+avx512f,-prefer-256-bit")
    wide = build_fingerprint()
    assert wide["vector_width"] == "512" and "512-bit vectors" in describe_build(wide)


def test_build_id_is_stable():
    """The id is a hash of the canonical JSON: the same in every process and version of Python."""
    assert build_id(FAKE_FP) == build_id(dict(reversed(list(FAKE_FP.items()))))
    assert build_hex(FAKE) == "12512ea20ec27484"
    assert "haswell, 256-bit vectors, numba 0.60.0" in describe_build(FAKE_FP)


# --- the record ---------------------------------------------------------------------------------

def test_every_finished_chunk_records_this_machines_build(reference, here):
    g = zarr.open_group(str(reference), mode="r")
    assert g["build"].dtype == np.int64
    assert (np.asarray(g["build"][:]) == here).all()
    assert g["build"].attrs["units"] == "1" and "build" in g["build"].attrs["long_name"]
    assert json.loads(g.attrs["builds"]) == {build_hex(here): build_fingerprint()}
    assert verify_store(reference) == []
    assert store_status(reference)["builds"] == {here: [(s, s + CHUNK) for s in range(0, N, CHUNK)]}


def test_pending_chunk_records_no_build_until_computed(tmp_path, here):
    path = _run(tmp_path / "s.zarr")
    mark_pending(path, 10, 20)
    _run(path)
    assert (_builds(path) == here).all()


# --- refusal ------------------------------------------------------------------------------------

def test_resume_on_another_build_is_refused_naming_both(store, here):
    _foreign(store)
    mark_pending(store, 30, 40)
    before = _builds(store)
    with pytest.raises(sc.StoreError) as err:
        _run(store)
    msg = str(err.value)
    assert build_hex(FAKE) in msg and build_hex(here) in msg
    assert "haswell" in msg and build_fingerprint()["cpu"] in msg and "numba 0.60.0" in msg
    assert "3 chunk(s): galaxies 0-9, 10-19, 20-29" in msg
    assert "--allow-mixed-builds" in msg and "allow_mixed_builds=True" in msg
    assert store_status(store)["chunks_done"] == 3  # nothing computed
    np.testing.assert_array_equal(_builds(store), before)


def test_finished_store_on_another_build_has_nothing_to_mix(store):
    _foreign(store)
    _run(store)  # nothing pending: nothing computed, nothing refused
    assert (_builds(store) == FAKE).all()


def test_verify_recomputation_on_another_build_is_refused(store, here):
    _foreign(store)
    _chunk_file(store, "e", 1).unlink()  # galaxies 10-19 damaged
    with pytest.raises(sc.StoreError) as err:
        _run(store, verify=True)
    msg = str(err.value)
    assert build_hex(FAKE) in msg and build_hex(here) in msg and "haswell" in msg
    assert "galaxies 0-9, 20-29, 30-39" in msg  # the chunks that stay; the damaged one is recomputed
    assert not _chunk_file(store, "e", 1).exists()  # not recomputed
    assert store_status(store)["chunks_done"] == 4  # not even marked pending


def test_verify_recomputes_a_chunk_of_the_same_build(store, here):
    _foreign(store, chunks=[1])
    _chunk_file(store, "e", 1).unlink()  # the only chunk of the other build is the damaged one
    _run(store, verify=True)
    assert (_builds(store) == here).all() and verify_store(store) == []


def test_allow_mixed_builds_proceeds_and_status_shows_both(store, here, capsys):
    from shapecube.cli import main

    _foreign(store, chunks=[0, 1, 2])
    mark_pending(store, 30, 40)
    _run(store, allow_mixed_builds=True)
    b = _builds(store)
    assert (b[:30] == FAKE).all() and (b[30:] == here).all()
    assert set(json.loads(zarr.open_group(str(store), mode="r").attrs["builds"])) == {build_hex(FAKE),
                                                                                     build_hex(here)}
    capsys.readouterr()
    assert main(["status", str(store)]) == 0
    out = capsys.readouterr().out
    assert "computed with 2 builds" in out
    assert f"build {build_hex(FAKE)}: x86_64 haswell, 256-bit vectors, numba 0.60.0" in out
    assert "(3 of 4 chunks)" in out and "(1 of 4 chunks, this machine's build)" in out
    # resuming the mixed store again without the option is refused: it already holds another build
    mark_pending(store, 30, 40)
    with pytest.raises(sc.StoreError, match=build_hex(FAKE)):
        _run(store)


class _FakeClient:
    """A distributed Client as the pre-flight sees it: ``run`` gives each worker's answer."""

    def __init__(self, answers):
        self.answers = answers

    def run(self, fn):
        assert fn is build_fingerprint
        return dict(self.answers)


def test_workers_of_different_builds_are_refused(tmp_path, here):
    client = _FakeClient({"tcp://10.0.0.1:4001": build_fingerprint(), "tcp://10.0.0.2:4001": FAKE_FP})
    path = tmp_path / "s.zarr"
    with pytest.raises(ClusterError) as err:
        preflight(_cube(), path, client)
    msg = str(err.value)
    assert "2 different builds" in msg and build_hex(FAKE) in msg and build_hex(here) in msg
    assert "tcp://10.0.0.2:4001" in msg and "haswell" in msg and "--allow-mixed-builds" in msg
    assert not path.exists()
    plan = preflight(_cube(), path, client, allow_mixed_builds=True)
    assert {build_id(fp) for fp in plan.worker_builds.values()} == {here, FAKE}


def test_workers_of_another_build_than_the_store_are_refused(store):
    mark_pending(store, 30, 40)
    client = _FakeClient({"tcp://10.0.0.2:4001": FAKE_FP, "tcp://10.0.0.3:4001": FAKE_FP})
    with pytest.raises(sc.StoreError, match=f"build {build_hex(FAKE)}.*haswell.*galaxies 0-9, 10-19, 20-29"):
        preflight(_cube(), store, client)


def test_a_chunk_of_another_build_mid_run_is_refused_and_left_pending(tmp_path, monkeypatch, here):
    """A worker that joins after the pre-flight with another build: its chunk is marked pending
    again and the run stops, naming both builds (the pre-flight saw this process's build)."""
    import shapecube.simd

    path = tmp_path / "s.zarr"
    monkeypatch.setattr(shapecube.simd, "build_fingerprint", lambda: FAKE_FP)  # what the chunk task reads
    with pytest.raises(ClusterError) as err:
        _run(path)
    msg = str(err.value)
    assert "galaxies 0-9" in msg and build_hex(FAKE) in msg and build_hex(here) in msg
    st = store_status(path)
    assert st["chunks_done"] == 0
    monkeypatch.undo()
    _run(path)
    assert (_builds(path) == here).all()


# --- stores written before the build variable ---------------------------------------------------

def _without_build(path):
    """A store of format 2 as written before the ``build`` variable."""
    shutil.rmtree(path / "build")
    g = zarr.open_group(str(path), mode="r+")
    g.attrs["shapecube_variables"] = [v for v in g.attrs["shapecube_variables"] if v != "build"]
    del g.attrs["builds"]


def test_old_store_without_build_resumes_and_verifies(store, capsys):
    from shapecube.cli import main

    _without_build(store)
    mark_pending(store, 10, 20)
    _chunk_file(store, "e", 2).unlink()
    capsys.readouterr()
    _run(store, verify=True)
    out = capsys.readouterr().out
    assert out.count("builds are not recorded for this store") == 1
    assert not (store / "build").exists() and "builds" not in zarr.open_group(str(store), mode="r").attrs
    assert verify_store(store) == [] and store_status(store)["chunks_done"] == 4
    assert main(["status", str(store), "--verify"]) == 0
    assert "builds: not recorded" in capsys.readouterr().out


# --- the command line ---------------------------------------------------------------------------

def test_cli_run_verify_refuses_another_build_then_allows_it(tmp_path, here, capsys):
    """One tiny real run (fits included): `run --verify` on workers of another build than the
    store's is refused (exit 2, both builds named); with --allow-mixed-builds it recomputes the
    damaged chunk and `status` shows the two builds."""
    from shapecube.cli import main

    path = tmp_path / "run.zarr"
    args = ["run", "--store", str(path), "--galaxies", "4", "--chunk", "2", "--walkers", "12", "--burn", "2",
            "--steps", "2", "--set", "fit.thin=1", "--scheduler", "synchronous", "--no-progress"]
    assert main(args) == 0
    assert (_builds(path) == here).all()
    g = zarr.open_group(str(path), mode="r+")
    g["build"].with_config({"write_empty_chunks": True})[0:2] = np.full(2, FAKE, dtype=np.int64)
    g.attrs["builds"] = json.dumps({**json.loads(g.attrs["builds"]), build_hex(FAKE): FAKE_FP})
    _chunk_file(path, "e", 1).unlink()
    capsys.readouterr()
    assert main([*args, "--verify"]) == 2
    err = capsys.readouterr().err
    assert build_hex(FAKE) in err and build_hex(here) in err and "galaxies 0-1" in err and "Traceback" not in err
    assert not _chunk_file(path, "e", 1).exists()
    assert main([*args, "--verify", "--allow-mixed-builds"]) == 0
    assert list(_builds(path)) == [FAKE, FAKE, here, here]
    capsys.readouterr()
    main(["status", str(path)])
    out = capsys.readouterr().out
    assert "computed with 2 builds" in out and "(1 of 2 chunks, this machine's build)" in out
