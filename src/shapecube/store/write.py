"""Writing a run into its store: ``to_store`` creates the store from the lazy cube (metadata
only) or resumes it, and fills it chunk by chunk with region writes; a per-galaxy ``status`` is
written after each chunk's data, so an interrupted run resumes from the chunks marked done and
never recomputes or loses them (docs/store.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.simd import build_hex, build_id
from shapecube.store.chunks import mark_pending
from shapecube.store.create import create_store, store_encoding, store_template
from shapecube.store.group import BUILDS_ATTR, check_shapecube_store, chunk_builds, open_group, recorded_builds
from shapecube.store.lock import WriterLock
from shapecube.store.preflight import build_words, check_builds, check_store, preflight
from shapecube.store.runner import run_chunks
from shapecube.store.verify import damaged_chunks, repair_coordinates, repair_metadata, verify_store

__all__ = ["to_store"]


def to_store(ds: xr.Dataset, path, scheduler=None, progress: bool = True, verify: bool = False,
             workers: int | None = None, plan=None, allow_mixed_builds: bool = False) -> Path:
    """Write the lazy cube to a Zarr v3 store chunk by chunk; resume an interrupted run.

    A new store is created atomically from the lazy cube (metadata only); an existing store must
    be a shapecube store of the same run (same seed, galaxy count, simulation and fit
    configuration), else StoreError and nothing is touched. Only chunks not marked done are
    computed. The run holds the store's writer lock throughout (a second writer is refused).
    verify: first rebuild unreadable variable metadata from the run's definition, check every
    finished chunk (``verify_store``) and recompute exactly the damaged ones.
    scheduler: "threads", "synchronous", "local" (a temporary process LocalCluster), a
    ``distributed.Client`` or its address; None follows dask's configured scheduler.
    Every check happens first, once (``shapecube.store.preflight.preflight``); ``plan``: that
    pre-flight's result where the caller ran it already (the CLI, to report it before any work),
    with the same cube, path and scheduler.
    Builds: every chunk records the id of the build that computed it (variable ``build``; the
    fingerprints in the attribute ``builds``). Workers of different builds, or a resume (or
    ``verify`` recomputation) on workers of another build than the store's finished chunks, are
    refused (ClusterError, StoreError) naming the builds, unless ``allow_mixed_builds``: then the
    run proceeds and the per-chunk record shows the mix (docs/decisions.md#reproducibility).
    """
    path = Path(path)
    plan = plan or preflight(ds, path, scheduler, allow_mixed_builds=allow_mixed_builds)
    allow = allow_mixed_builds or plan.allow_mixed_builds
    try:
        chunk = int(ds.chunks["galaxy"][0])
        with WriterLock(path) as lock:
            # another writer may have created the store between the pre-flight and the lock
            state = plan.state if path.exists() == (plan.state == "resume") else check_store(ds, path)
            if state == "resume":
                if verify:
                    template = store_template(ds)
                    repaired = repair_metadata(path, template, store_encoding(template, chunk))
                    if repaired and progress:
                        print(f"rebuilt the metadata of {', '.join(repaired)} from the run's definition")
                _, attrs, arrays = check_shapecube_store(path)
                status = np.asarray(arrays["status"][:])
                stored = chunk_builds(arrays, status, chunk)
                recorded = recorded_builds(attrs)
                if stored is None:
                    print(f"note: {path} was written before shapecube recorded each chunk's build: builds are not "
                          "recorded for this store (its chunks are not checked for mixed builds, and new chunks "
                          "do not record theirs)", flush=True)
                damaged = []
                if verify:
                    damage = verify_store(path)
                    damaged = damaged_chunks(damage)
                pending = [s for s in _chunk_slices(ds.sizes["galaxy"], chunk) if not status[s].all()]
                # the recomputation of damaged chunks goes through the same check as a resume
                check_builds(path, plan.worker_builds or {}, stored, recorded, work=bool(pending or damaged),
                             recompute=damaged, allow=allow)
                if verify:
                    rebuilt = repair_coordinates(path, template, store_encoding(template, chunk), damage)
                    if rebuilt and progress:
                        print(f"rebuilt the coordinate(s) {', '.join(rebuilt)} from the run's definition")
                    for start, stop in damaged:
                        mark_pending(path, start, stop)  # pending in the store first, then recomputed below
                        status[start:stop] = 0
            else:
                template = store_template(ds)
                create_store(template, path, store_encoding(template, chunk))
                status = np.zeros(ds.sizes["galaxy"], dtype=np.uint8)
                stored, recorded = {}, {}
            pending = [s for s in _chunk_slices(ds.sizes["galaxy"], chunk) if not status[s].all()]
            if pending:
                builds = _Builds(path, stored, recorded, plan.worker_builds or {}, pending, allow)
                run_chunks(ds, path, pending, plan.scheduler, progress, workers=workers, token=lock.token,
                           record_build=stored is not None, on_workers=builds.workers, on_chunk=builds.chunk)
    finally:
        plan.close()
    return path


class _Builds:
    """The client's side of the per-chunk build record while chunks run: the store's ``builds``
    attribute (written holding the writer lock, for every build a worker reports), the workers of
    a LocalCluster checked once they run, and each chunk's build checked as it is written (a
    worker that joined later with another build: its chunk is marked pending again and the run
    stops, unless mixed builds are allowed)."""

    def __init__(self, path: Path, stored: dict | None, recorded: dict, workers: dict, pending: list, allow: bool):
        self.path, self.stored, self.allow = path, stored, allow
        self.recorded = dict(recorded)
        self.todo = {(s.start, s.stop) for s in pending}
        #: builds of the finished chunks that stay (not recomputed by this run)
        self.kept = {b for b, rs in (stored or {}).items() if b and any(r not in self.todo for r in rs)}
        #: the builds the store may hold without mixing: the kept chunks' and the workers'
        self.allowed = self.kept | {build_id(fp) for fp in workers.values()}
        self._record(workers.values())

    def workers(self, fingerprints: dict):
        """A LocalCluster's workers, asked once they run (the pre-flight assumed this process's
        build): the same check as the pre-flight, with their real builds."""
        check_builds(self.path, fingerprints, self.stored, self.recorded, work=True, recompute=self.todo,
                     allow=self.allow)
        self.allowed = self.kept | {build_id(fp) for fp in fingerprints.values()}
        self._record(fingerprints.values())

    def chunk(self, sl: slice, bid: int, fp: dict):
        if self.allow or not self.allowed or self.allowed == {bid}:
            self.allowed.add(bid)
            self._record([fp])
            return None
        mark_pending(self.path, sl.start, sl.stop)
        others = sorted(self.allowed - {bid})
        return (f"{self.path}: the chunk of galaxies {sl.start}-{sl.stop - 1} was computed by a worker of "
                f"{build_words(bid, {bid: fp})}, but the run's workers and finished chunks are of "
                f"{', '.join(build_words(b, self.recorded) for b in others)}; builds would mix in one store "
                "(last-bit differences, docs/decisions.md#reproducibility), so that chunk is marked pending again "
                "and the run stops. Run on workers of one build, or pass --allow-mixed-builds (Python: "
                "to_store(..., allow_mixed_builds=True)) to proceed with each chunk's build recorded")

    def _record(self, fingerprints):
        """Add the fingerprints to the store's ``builds`` attribute (stores that record builds only)."""
        new = {build_id(fp): fp for fp in fingerprints if build_id(fp) not in self.recorded}
        if self.stored is None or not new:
            return
        self.recorded.update(new)
        group = open_group(self.path, mode="r+")
        table = {build_hex(b): fp for b, fp in sorted(self.recorded.items())}
        group.attrs[BUILDS_ATTR] = json.dumps(table, sort_keys=True)


def _chunk_slices(n: int, chunk: int):
    return [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]
