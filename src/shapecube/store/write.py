"""Writing a run into its store: ``to_store`` creates the store from the lazy cube (metadata
only) or resumes it, and fills it chunk by chunk with region writes; a per-galaxy ``status`` is
written after each chunk's data, so an interrupted run resumes from the chunks marked done and
never recomputes or loses them (docs/store.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.store.chunks import mark_pending
from shapecube.store.create import create_store, store_encoding, store_template
from shapecube.store.group import check_shapecube_store
from shapecube.store.lock import WriterLock
from shapecube.store.preflight import check_store, preflight
from shapecube.store.runner import run_chunks
from shapecube.store.verify import damaged_chunks, repair_coordinates, repair_metadata, verify_store

__all__ = ["to_store"]


def to_store(ds: xr.Dataset, path, scheduler=None, progress: bool = True, verify: bool = False,
             workers: int | None = None, plan=None) -> Path:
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
    """
    path = Path(path)
    plan = plan or preflight(ds, path, scheduler)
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
                _, _, arrays = check_shapecube_store(path)
                status = np.asarray(arrays["status"][:])
                if verify:
                    damage = verify_store(path)
                    rebuilt = repair_coordinates(path, template, store_encoding(template, chunk), damage)
                    if rebuilt and progress:
                        print(f"rebuilt the coordinate(s) {', '.join(rebuilt)} from the run's definition")
                    for start, stop in damaged_chunks(damage):
                        mark_pending(path, start, stop)  # pending in the store first, then recomputed below
                        status[start:stop] = 0
            else:
                template = store_template(ds)
                create_store(template, path, store_encoding(template, chunk))
                status = np.zeros(ds.sizes["galaxy"], dtype=np.uint8)
            pending = [s for s in _chunk_slices(ds.sizes["galaxy"], chunk) if not status[s].all()]
            if pending:
                run_chunks(ds, path, pending, plan.scheduler, progress, workers=workers, token=lock.token)
    finally:
        plan.close()
    return path


def _chunk_slices(n: int, chunk: int):
    return [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]
