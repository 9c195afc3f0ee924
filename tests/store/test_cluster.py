"""Faults on a real cluster: a `dask scheduler` and `dask worker` processes started here,
addressed as --scheduler tcp://127.0.0.1:PORT. A worker killed mid-chunk and a client killed
mid-run both end in a store equal to an uninterrupted run."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from shapecube.store.group import store_status
from shapecube.store.verify import verify_store
from shapecube.testing import assert_stores_equal

ARGS = ["run", "--galaxies", "72", "--chunk", "8", "--walkers", "12", "--burn", "50", "--steps", "50",
        "--seed", "11", "--no-progress"]
ENV = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "shapecube.cli", *args], capture_output=True, text=True, env=ENV, **kw)


def _wait_workers(address, n, timeout=90):
    from distributed import Client

    with Client(address, timeout=30) as client:
        if n:
            client.wait_for_workers(n, timeout=timeout)
        return list(client.scheduler_info()["workers"])


@pytest.fixture(scope="module")
def scheduler():
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                             str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
    address = f"tcp://127.0.0.1:{port}"
    try:
        _wait_workers(address, 0)
        yield address
    finally:
        proc.kill()
        proc.wait()


class Workers:
    def __init__(self, address, n):
        self.procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                        "--no-nanny", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL, env=ENV) for _ in range(n)]
        _wait_workers(address, n)

    def close(self):
        for p in self.procs:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    path = tmp_path_factory.mktemp("cluster") / "ref.zarr"
    r = _cli(*ARGS, "--scheduler", "synchronous", "--store", str(path))
    assert r.returncode == 0, r.stderr
    return path


def _wait_chunks(path, n, proc, timeout=240):
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, "the run ended before the fault could be injected"
        if path.exists():
            try:
                if store_status(path)["chunks_done"] >= n:
                    return
            except Exception:  # noqa: BLE001 - being created
                pass
        time.sleep(0.05)
    raise AssertionError("no progress")


def test_worker_killed_mid_chunk(tmp_path, scheduler, reference):
    workers = Workers(scheduler, 2)
    path = tmp_path / "run.zarr"
    try:
        run = subprocess.Popen([sys.executable, "-m", "shapecube.cli", *ARGS, "--scheduler", scheduler, "--store",
                                str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        _wait_chunks(path, 1, run)
        # both workers hold running chunks (two per worker in flight): this kill lands mid-chunk
        workers.procs[0].send_signal(signal.SIGKILL)
        out, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
    finally:
        workers.close()
    assert store_status(path)["chunks_done"] == 9
    assert verify_store(path) == []
    assert_stores_equal(path, reference)


@pytest.mark.slow  # ~35 s; a killed client resuming: tests/store/test_cube.py::test_kill_and_resume
def test_client_killed_then_rerun_resumes(tmp_path, scheduler, reference):
    workers = Workers(scheduler, 2)
    path = tmp_path / "run.zarr"
    try:
        run = subprocess.Popen([sys.executable, "-m", "shapecube.cli", *ARGS, "--scheduler", scheduler, "--store",
                                str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
        _wait_chunks(path, 2, run)
        run.send_signal(signal.SIGKILL)
        run.wait()
        done = store_status(path)["chunks_done"]
        assert done < 9, "the kill should land part-way"
        r = _cli(*ARGS, "--scheduler", scheduler, "--store", str(path), timeout=300)
        assert r.returncode == 0, r.stderr
        assert "resuming:" in r.stdout
    finally:
        workers.close()
    assert verify_store(path) == []
    assert_stores_equal(path, reference)
