"""A run's pre-flight, in one place: before any worker starts, the settings against the store
(a store of another run is refused naming the key), writability, the disk bound, the writer
lock, the scheduler and the workers' builds (workers of different builds, or workers of another
build than the store's finished chunks, are refused: their chunks would differ in the last bits),
so a run that cannot finish, or would mix builds silently, is refused before it starts."""

from __future__ import annotations

import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.errors import ClusterError, StoreError
from shapecube.settings import attrs_diff
from shapecube.simd import build_fingerprint, build_hex, build_id, describe_build
from shapecube.store.create import store_attrs
from shapecube.store.group import (
    CATALOGUE_ATTR,
    STORE_FORMAT,
    STORE_MARKER,
    _read_status,
    check_shapecube_store,
    chunk_builds,
    recorded_builds,
    store_status,
)
from shapecube.store.lock import check_unlocked
from shapecube.store.runner import SCHEDULERS, connect, validate_scheduler

_RUN_KEYS = ("seed", "n_galaxies", "simulation_config", "fit_config", "catalogue")


def _run_identity(attrs: dict) -> dict:
    return {k: attrs.get(k) for k in _RUN_KEYS}


def image_pixels(ds: xr.Dataset) -> int:
    """Pixels of one galaxy's stamps, both surveys."""
    return sum(int(np.prod(ds[v].shape[1:])) for v in ("image_lsst", "image_euclid") if v in ds)


def _free_bytes(directory: Path) -> int:
    st = os.statvfs(directory)
    return st.f_bavail * st.f_frsize


def check_store(ds: xr.Dataset, path) -> str:
    """The store's part of the pre-flight, without side effects: "new" (would be created),
    "resume" (a store of this same run) or a StoreError saying why the path cannot take this cube
    (foreign, damaged metadata, another run, not writable, not enough disk)."""
    path = Path(path)
    attrs = store_attrs(ds)
    if not path.exists():
        if path.is_symlink():
            raise StoreError(f"cannot create {path}: it is a broken symbolic link")
        if not path.parent.exists():
            raise StoreError(f"cannot create {path}: folder {path.parent} does not exist")
        check_writable(path.parent, f"cannot create {path}")
        need = estimate_store_bytes(image_pixels(ds), ds.sizes["galaxy"])
        free = _free_bytes(path.parent)
        if need > free:
            raise StoreError(f"cannot create {path}: {ds.sizes['galaxy']:,} galaxies need up to {need / 2**30:,.1f} GiB "
                             f"(about {need / ds.sizes['galaxy'] / 1024:.0f} KiB per galaxy before compression), "
                             f"but only {free / 2**30:,.1f} GiB are free there")
        return "new"
    _, stored, _ = check_shapecube_store(path, arrays=False)
    if CATALOGUE_ATTR in stored:
        source = json.loads(stored[CATALOGUE_ATTR])["source"]
        raise StoreError(f"{path} is a catalogue of {source} (no stamps): a run cannot resume into it; run into "
                         "the source store or another --store path")
    mine, theirs = _run_identity(attrs), _run_identity(stored)
    # configurations are compared setting by setting: the refusal names the dotted key
    diff = attrs_diff(mine, theirs, _RUN_KEYS) + (["chunk"] if stored.get("chunk") != attrs["chunk"] else [])
    if diff:
        raise StoreError(f"{path} holds a different run (differs in: {', '.join(diff)}); refusing to "
                         "overwrite it. Use the same arguments to resume, or another --store path.")
    if stored.get(STORE_MARKER) != STORE_FORMAT:
        raise StoreError(f"{path} was written by an older shapecube (store format {stored.get(STORE_MARKER)}, without "
                         f"checksums); it can be read, but a run resumes only stores of format {STORE_FORMAT}: "
                         "use another --store path")
    names = stored.get("shapecube_variables") or []
    missing = [v for v in list(ds.variables) + ["status"] if v not in names]
    if missing:
        raise StoreError(f"{path} lacks variable(s) {', '.join(missing)} of this cube (written by another step?)")
    check_store_writable(path, names)
    return "resume"


@dataclass
class Preflight:
    """What the pre-flight found: ``state`` "new" or "resume", the scheduler to run on (a
    ``distributed.Client`` this pre-flight connected, which ``close`` closes, where an address
    was given), the store's progress when resuming, and the workers' builds ({worker:
    fingerprint}; for "synchronous", "threads" and "local" this machine's)."""

    state: str
    scheduler: object
    chunks_done: int | None = 0
    chunks_total: int | None = 0
    worker_builds: dict | None = None
    allow_mixed_builds: bool = False
    _client: object = None

    def close(self):
        if self._client is not None:
            self._client.close()
            self._client = None


def preflight(ds: xr.Dataset, path, scheduler=None, allow_mixed_builds: bool = False) -> Preflight:
    """Every check of a run, once, before any work starts: the scheduler's name or address (an
    address is connected, so an unreachable cluster is refused now), the store against the run
    (``check_store``), the writer lock (a second live writer is refused) and the workers' builds
    (``check_builds``: workers of different builds, or, with chunks to compute, a resumed store
    whose finished chunks hold another build, are refused unless ``allow_mixed_builds``). The
    memory bound is checked earlier, by ``shapecube.sim.stamps`` before the cube is built."""
    scheduler = validate_scheduler(scheduler)
    state = check_store(ds, path)
    check_unlocked(Path(path))
    out = Preflight(state, scheduler, allow_mixed_builds=allow_mixed_builds)
    if state == "resume":
        try:
            st = store_status(path)
            out.chunks_done, out.chunks_total = st["chunks_done"], st["chunks_total"]
        except StoreError:  # damaged metadata: what ``verify=True`` repairs; progress unknown until then
            out.chunks_done = out.chunks_total = None
    if isinstance(scheduler, str) and scheduler not in SCHEDULERS:
        out.scheduler = out._client = connect(scheduler)
    try:
        out.worker_builds = worker_fingerprints(out.scheduler)
        stored, recorded = {}, {}
        if state == "resume" and out.chunks_total is not None:
            group, attrs, arrays = check_shapecube_store(Path(path))
            stored = chunk_builds(arrays, _read_status(arrays, path), int(attrs["chunk"]))
            recorded = recorded_builds(attrs)
        work = state == "new" or out.chunks_total is None or out.chunks_done < out.chunks_total
        check_builds(path, out.worker_builds, stored, recorded, work=work, allow=allow_mixed_builds)
    except BaseException:
        out.close()
        raise
    return out


def worker_fingerprints(scheduler) -> dict:
    """{worker: build fingerprint} of the workers that will compute the chunks. "synchronous",
    "threads", "local" (and None, dask's configured scheduler: one of those): this process's build
    (a LocalCluster's workers inherit its environment; ``run_chunks`` asks them again once they
    run). A ``distributed.Client``: each connected worker's, by ``client.run`` (a worker joining
    later is checked on its first chunk)."""
    if scheduler is None or isinstance(scheduler, str):
        return {"this machine" if scheduler == "local" else "this process": build_fingerprint()}
    try:
        return dict(scheduler.run(build_fingerprint))
    except Exception as err:
        raise ClusterError(f"cannot ask the dask workers which build they run ({type(err).__name__}: {err})") from err


def build_words(bid: int, fingerprints: dict) -> str:
    """"build 3f2a...: x86_64 skylake-avx512, 256-bit vectors, numba 0.62.1, ..." of an id."""
    return f"build {build_hex(bid)} ({describe_build(fingerprints.get(bid))})"


def chunk_ranges(ranges: list, shown: int = 4) -> str:
    """"3 chunk(s): galaxies 0-7, 8-15, 16-23" (the first ``shown`` ranges)."""
    text = ", ".join(f"{a}-{b - 1}" for a, b in ranges[:shown])
    more = f" and {len(ranges) - shown} more" if len(ranges) > shown else ""
    return f"{len(ranges)} chunk(s): galaxies {text}{more}"


_WHAT_TO_DO = ("run on workers of {which} (same CPU model, SHAPECUBE_SIMD_WIDTH / NUMBA_CPU_NAME / "
               "NUMBA_CPU_FEATURES settings and numba/llvmlite versions), or pass --allow-mixed-builds "
               "(Python: to_store(..., allow_mixed_builds=True)) to proceed with each chunk's build recorded "
               "(`shapecube status` shows the mix)")


def check_builds(path, workers: dict, stored: dict | None, recorded: dict, work: bool = True, recompute=(),
                 allow: bool = False):
    """Refuse a run that would mix builds in one store, unless ``allow``: ClusterError where the
    workers ({worker: fingerprint}) run different builds; StoreError where there is ``work`` and
    finished chunks that stay (``stored``: {build id: chunk ranges}, minus the ranges to
    ``recompute``) hold another build than the workers'. ``stored`` None: the store records no
    builds (written before the ``build`` variable); 0: a chunk without a recorded build."""
    by_id: dict = {}
    for name, fp in workers.items():
        by_id.setdefault(build_id(fp), []).append(str(name))
    fps = {**recorded, **{build_id(fp): fp for fp in workers.values()}}
    if allow:
        return
    if len(by_id) > 1:
        parts = "; ".join(f"{build_words(b, fps)} on {len(names)} worker(s) ({', '.join(sorted(names)[:3])}"
                          f"{', ...' if len(names) > 3 else ''})" for b, names in by_id.items())
        raise ClusterError(f"the workers run {len(by_id)} different builds, whose chunks would differ in the last "
                           f"bits (docs/decisions.md#reproducibility): {parts}. Refusing to mix them in {path}: "
                           + _WHAT_TO_DO.format(which="one build"))
    if not work or not stored or not by_id:
        return
    (mine,) = by_id
    recompute = set(recompute)
    other = {b: [r for r in rs if r not in recompute] for b, rs in stored.items() if b not in (0, mine)}
    other = {b: rs for b, rs in other.items() if rs}
    if other:
        parts = "; ".join(f"{build_words(b, fps)}: {chunk_ranges(rs)}" for b, rs in other.items())
        raise StoreError(f"{path}: finished chunks were computed with another build than this run's workers' "
                         f"({build_words(mine, fps)}): {parts}. Computing the remaining chunks here would mix "
                         "builds in one store (last-bit differences, docs/decisions.md#reproducibility): "
                         + _WHAT_TO_DO.format(which="the recorded build"))


def check_writable(directory: Path, what: str):
    """Refuse early, with a clear message, where a write would fail part-way."""
    probe = Path(directory) / f".shapecube-write-probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise StoreError(f"{what}: {directory} is not writable ({err.strerror or err})") from err


def check_store_writable(path: Path, arrays: dict):
    """Every folder a resumed run writes into: the store and each array's folder (and its chunk
    folder 'c' where one exists)."""
    check_writable(path, f"cannot resume {path}")
    for name in arrays:
        for sub in (path / name, path / name / "c"):
            if sub.is_dir():
                check_writable(sub, f"cannot resume {path} (variable {name!r})")


def estimate_store_bytes(pixels: int, n_galaxies: int) -> int:
    """An upper bound on a store's size: stamps uncompressed (float32 image + weight: 40 KiB per
    galaxy for Table 1's stamps), plus 1 KiB per galaxy of truth, fits and bookkeeping. Weights
    compress to almost nothing and noisy images to about half: 10.1 KiB per galaxy measured."""
    return int(n_galaxies) * (8 * int(pixels) + 1024)
