"""Running a store's pending chunks: one loop over a ``concurrent.futures`` executor.

Every scheduler becomes an executor: "synchronous" (in the calling thread), "threads" (a
thread pool), "local" (a temporary LocalCluster of single-threaded worker processes), or a
running dask scheduler (a ``distributed.Client`` or its address, through
``Client.get_executor``). Chunks are prepared just in time and submitted as earlier ones finish,
so the client's memory and the scheduler's task count stay flat whatever the number of galaxies.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
import re
import sys
import time
from pathlib import Path

from shapecube.errors import ClusterError, ConfigError

__all__ = ["SCHEDULERS", "validate_scheduler", "connect", "local_cluster", "executor", "run_chunks"]

#: the named schedulers; anything else must be a scheduler address
SCHEDULERS = ("local", "threads", "synchronous")
_ADDRESS = re.compile(r"^((tcp|tls|ucx|ws|wss)://)?[A-Za-z0-9_.\-\[\]:]+:\d{1,5}$|^inproc://.+$")
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def validate_scheduler(scheduler) -> object:
    """The scheduler if it is one of SCHEDULERS, a distributed Client, None, or a well-formed
    address (``tcp://host:port``); otherwise a ConfigError naming the choices."""
    if scheduler is None or scheduler in SCHEDULERS or not isinstance(scheduler, str):
        return scheduler
    if _ADDRESS.match(scheduler):
        return scheduler
    raise ConfigError(f"scheduler {scheduler!r} is neither one of {', '.join(SCHEDULERS)} nor a dask scheduler "
                      "address such as tcp://127.0.0.1:8786")


def connect(address: str, timeout: float = 10.0):
    """A distributed Client of a running scheduler, or a ClusterError saying it is unreachable."""
    from distributed import Client

    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError) as err:
        raise ClusterError(f"cannot reach the dask scheduler at {address} within {timeout:.0f} s ({err}); is "
                           "`dask scheduler` running there and reachable from this machine?") from err


class _Synchronous(cf.Executor):
    """Runs each task at submission, in the calling thread."""

    def submit(self, fn, *args, **kwargs):
        fut = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as err:  # noqa: BLE001 - delivered through the future
            fut.set_exception(err)
        return fut


@contextlib.contextmanager
def _workers_do_not_rerun_the_script():
    """Worker processes are started with multiprocessing's "spawn", which re-imports the
    caller's ``__main__`` module: a script calling ``to_store(scheduler="local")`` without an
    ``if __name__ == "__main__":`` guard would then run again in every worker. The workers need
    nothing from ``__main__`` (their tasks are shapecube's functions), so while the cluster
    lives the main module is presented as an interactive session's, which spawn does not
    re-import."""
    main = sys.modules.get("__main__")
    if main is None or not getattr(main, "__file__", None):
        yield
        return
    saved = {k: main.__dict__[k] for k in ("__file__", "__spec__") if k in main.__dict__}
    main.__dict__.pop("__file__", None)
    main.__spec__ = None
    try:
        yield
    finally:
        main.__dict__.update(saved)


#: where the scheduler's HTTP server listens when no dashboard is asked for: distributed starts
#: it whatever ``dashboard_address`` says (None means its default port, 8787, and a "Port 8787 is
#: already in use" warning when that is taken); a free port of the loopback interface, no dashboard
_NO_DASHBOARD = "127.0.0.1:0"


@contextlib.contextmanager
def local_cluster(workers: int | None = None, dashboard_address: str | None = None):
    """A distributed Client of a temporary LocalCluster: ``workers`` single-threaded worker
    processes (default: one per core). No dashboard unless ``dashboard_address`` is given
    (":8787", "localhost:0"...; ``client.dashboard_link`` then says where)."""
    from distributed import Client, LocalCluster

    n = workers or os.cpu_count() or 1
    if dashboard_address is None:
        http = {"dashboard_address": None, "scheduler_kwargs": {"dashboard": False, "dashboard_address": _NO_DASHBOARD}}
    else:
        http = {"dashboard_address": dashboard_address}
    with _workers_do_not_rerun_the_script(), \
            LocalCluster(n_workers=n, threads_per_worker=1, processes=True, env=WORKER_ENV, **http) as cluster, \
            Client(cluster) as client:
        yield client


@contextlib.contextmanager
def _executor(scheduler, workers: int | None = None):
    """(executor, slots, client): as ``executor``, plus the distributed Client of the temporary
    LocalCluster for "local" (None otherwise), to ask its workers for their build."""
    import dask

    scheduler = validate_scheduler(scheduler)
    if scheduler is None:
        scheduler = {"processes": "local", "synchronous": "synchronous", "sync": "synchronous",
                     "single-threaded": "synchronous"}.get(dask.config.get("scheduler", None), "threads")
    n = workers or os.cpu_count() or 1
    if scheduler == "synchronous":
        yield _Synchronous(), 1, None
    elif scheduler == "threads":
        with cf.ThreadPoolExecutor(n) as pool:
            yield pool, 2 * n, None
    elif scheduler == "local":
        with local_cluster(n) as client:
            yield client.get_executor(pure=False), 2 * n, client
    else:
        from distributed import Client

        own = not isinstance(scheduler, Client)
        client = connect(scheduler) if own else scheduler
        try:
            yield client.get_executor(pure=False), 2 * max(1, sum(client.nthreads().values())), None
        finally:
            if own:
                client.close()


@contextlib.contextmanager
def executor(scheduler, workers: int | None = None):
    """(executor, slots): a concurrent.futures executor for ``scheduler`` and how many tasks to
    keep in flight (two per worker thread)."""
    with _executor(scheduler, workers) as (pool, slots, _):
        yield pool, slots


def _take(it, n: int) -> list:
    out = []
    for _ in range(n):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out


class LazyChunk:
    """Hides a lazy chunk from dask's argument traversal, so the task itself computes it
    (synchronously, one chunk in memory per task) and can time it."""

    def __init__(self, ds):
        self.ds = ds


def prepared_chunk(ds, sl: slice) -> LazyChunk:
    """One chunk's lazy cube with its graph culled to that chunk (a few tens of kB to ship to a
    worker, instead of the whole run's graph and truth arrays)."""
    import dask

    (chunk,) = dask.optimize(ds.isel(galaxy=sl))
    return LazyChunk(chunk)


def compute_and_write(lazy: LazyChunk, path: str, start: int, stop: int, token: str | None = None,
                      record_build: bool = True) -> tuple:
    """The task: compute one chunk, then write it (data, timing and build, status last).
    Returns (galaxies, build id, build fingerprint) of the worker that ran it: the build is this
    process's (``shapecube.simd.build_fingerprint``), computed here, on the worker, not on the
    client. record_build: False for stores written before the ``build`` variable."""
    from shapecube.simd import build_fingerprint, build_id
    from shapecube.store.chunks import write_chunk
    from shapecube.store.group import BOOKKEEPING

    fp = build_fingerprint()
    bid = build_id(fp)
    t0 = time.time()
    block = lazy.ds.compute(scheduler="synchronous")
    data = {name: var.values for name, var in block.data_vars.items() if name not in BOOKKEEPING}
    n = write_chunk(Path(path), start, stop, data, time.time() - t0, token=token,
                    build=bid if record_build else None)
    return n, bid, fp


def run_chunks(ds, path: Path, pending: list, scheduler=None, progress: bool = True, workers: int | None = None,
               token: str | None = None, record_build: bool = True, on_workers=None, on_chunk=None):
    """Compute and write the pending chunks (slices), keeping a bounded number in flight.

    on_workers(fingerprints): called with {worker: build fingerprint} of the temporary
    LocalCluster ("local") once it runs, before any chunk is submitted (it may raise to refuse).
    on_chunk(slice, build id, fingerprint): called as each chunk is written; a string returned
    refuses that chunk's build: nothing more is submitted, the chunks in flight are finished
    (and passed to on_chunk too), then ClusterError with that string."""
    from tqdm.auto import tqdm

    from shapecube.simd import build_fingerprint

    bar = tqdm(total=sum(s.stop - s.start for s in pending), unit="gal", desc="shapecube", disable=not progress,
               smoothing=0.05)
    todo = iter(pending)
    path = Path(path).absolute()  # workers may run elsewhere (another cwd, another node)
    refused: list[str] = []
    try:
        with _executor(scheduler, workers) as (pool, slots, client):
            if client is not None and on_workers is not None:
                on_workers(client.run(build_fingerprint))

            def submit(sl):
                fut = pool.submit(compute_and_write, prepared_chunk(ds, sl), str(path), sl.start, sl.stop, token,
                                  record_build)
                chunks[fut] = sl
                return fut

            chunks = {}
            running = {submit(sl) for sl in _take(todo, slots)}
            while running:
                finished, running = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for fut in finished:
                    n, bid, fp = fut.result()
                    bar.update(n)
                    problem = on_chunk(chunks.pop(fut), bid, fp) if on_chunk is not None else None
                    if problem:
                        refused.append(problem)
                    if not refused:
                        running |= {submit(sl) for sl in _take(todo, 1)}
        if refused:
            more = f" (and {len(refused) - 1} more chunk(s) like it)" if len(refused) > 1 else ""
            raise ClusterError(refused[0] + more)
    finally:
        bar.close()
