"""A chunk's writes: its data, then its timing, then its ``status`` flag (so a chunk killed
part-way stays pending), under the writer lock's token; and marking a chunk pending again
before it is recomputed."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from shapecube.errors import StoreError
from shapecube.store.lock import describe_holder, lock_holder


def write_chunk(path: Path, start: int, stop: int, data: dict, compute_seconds: float, token: str | None = None,
                build: int | None = None):
    """Write one finished chunk: its variables (``data``: name -> numpy array over the chunk's
    galaxies), then its timing and ``build`` (the id of the build that computed it; None: not
    written, for stores without the variable), then its status flag. If ``token`` is given, refuse unless the
    store's lock still names it (a task orphaned by a dead client must not write after another
    run has taken the store over)."""
    import zarr

    path = Path(path)
    if token is not None:
        holder = lock_holder(path)
        if holder is None or holder.get("token") != token:
            raise StoreError(f"{path}: this run no longer holds the writer lock (held by {describe_holder(holder)}); "
                             "the chunk is not written")
    group = zarr.open_group(str(path), mode="r+", zarr_format=3)
    n = stop - start
    now = time.time()
    items = list(data.items()) + [("compute_seconds", np.full(n, compute_seconds)), ("done_at", np.full(n, now))]
    if build is not None:
        items.append(("build", np.full(n, build, dtype=np.int64)))
    items.append(("status", np.ones(n, dtype=np.uint8)))
    for name, values in items:
        try:
            arr = group[name].with_config({"write_empty_chunks": True})
            arr[start:stop] = np.asarray(values, dtype=arr.dtype)
        except PermissionError as err:
            raise StoreError(f"{path}: cannot write variable {name!r} of galaxies {start}-{stop - 1}: permission "
                             f"denied ({err.filename or ''}); finished chunks are intact") from err
        except OSError as err:
            raise StoreError(f"{path}: cannot write variable {name!r} of galaxies {start}-{stop - 1}: "
                             f"{err.strerror or err}; finished chunks are intact") from err
    return n


def mark_pending(path: Path, start: int, stop: int):
    """Mark a chunk pending (before recomputing it)."""
    import zarr

    group = zarr.open_group(str(path), mode="r+", zarr_format=3)
    arr = group["status"].with_config({"write_empty_chunks": True})
    arr[start:stop] = np.zeros(stop - start, dtype=np.uint8)
