"""A run's pre-flight, in one place: before any worker starts, the settings against the store
(a store of another run is refused naming the key), writability, the disk bound, the writer
lock and the scheduler, so a run that cannot finish is refused before it starts."""

from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.errors import StoreError
from shapecube.settings import attrs_diff
from shapecube.store.create import store_attrs
from shapecube.store.group import STORE_FORMAT, STORE_MARKER, check_shapecube_store, store_status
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
    was given) and the store's progress when resuming."""

    state: str
    scheduler: object
    chunks_done: int | None = 0
    chunks_total: int | None = 0
    _client: object = None

    def close(self):
        if self._client is not None:
            self._client.close()
            self._client = None


def preflight(ds: xr.Dataset, path, scheduler=None) -> Preflight:
    """Every check of a run, once, before any work starts: the scheduler's name or address (an
    address is connected, so an unreachable cluster is refused now), the store against the run
    (``check_store``) and the writer lock (a second live writer is refused). The memory bound is
    checked earlier, by ``shapecube.sim.stamps`` before the cube is built."""
    scheduler = validate_scheduler(scheduler)
    state = check_store(ds, path)
    check_unlocked(Path(path))
    out = Preflight(state, scheduler)
    if state == "resume":
        try:
            st = store_status(path)
            out.chunks_done, out.chunks_total = st["chunks_done"], st["chunks_total"]
        except StoreError:  # damaged metadata: what ``verify=True`` repairs; progress unknown until then
            out.chunks_done = out.chunks_total = None
    if isinstance(scheduler, str) and scheduler not in SCHEDULERS:
        out.scheduler = out._client = connect(scheduler)
    return out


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
