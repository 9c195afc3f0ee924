"""The Zarr store of a run (docs/store.md): opening and status (``group``), the pre-flight of a
run (``preflight``), creation (``create``), the chunk-by-chunk writes and resume (``write``:
``to_store``), verification and repair (``verify``), the writer lock (``lock``) and the executor
that runs pending chunks (``runner``).

A store is one Zarr v3 group holding the whole cube. Its guarantees (docs/store.md):

- **Crash-safe creation**: the store is built in a hidden sibling folder and renamed into place
  in one atomic step, so at its path there is either nothing or a complete, resumable store.
- **Checksums**: every array's chunks end with a crc32c codec; a changed byte fails to decode.
  Every chunk of every variable is written (``write_empty_chunks``), so a missing chunk file is
  damage, never a silent fill value.
- **Status last**: a chunk's data are written first, then its timing, then its ``status`` flag;
  a chunk killed part-way stays pending and is recomputed.
- **One writer**: a run holds an exclusive ``flock`` on ``<store>.lock`` (beside the store) for
  its whole life (``shapecube.store.lock``); the file names the holder (host, pid, start time,
  command). The kernel releases the lock when its process dies, so a stale lock is taken over.

Every function here reads and writes through the zarr API, except where noted (a chunk's
presence is asked of the zarr store by its key; repair copies metadata files).
"""

from shapecube.store.group import open_cube, store_status
from shapecube.store.preflight import check_store
from shapecube.store.verify import damaged_chunks, verify_store
from shapecube.store.write import to_store

__all__ = ["check_store", "damaged_chunks", "open_cube", "store_status", "to_store", "verify_store"]
