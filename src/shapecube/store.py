"""The Zarr store of a run: creation, integrity, status, verification, region writes, the lock.

A store is one Zarr v3 group holding the whole cube. Its guarantees (docs/store.md):

- **Crash-safe creation**: the store is built in a hidden sibling folder and renamed into place
  in one atomic step, so at its path there is either nothing or a complete, resumable store.
- **Checksums**: every array's chunks end with a crc32c codec; a changed byte fails to decode.
  Every chunk of every variable is written (``write_empty_chunks``), so a missing chunk file is
  damage, never a silent fill value.
- **Status last**: a chunk's data are written first, then its timing, then its ``status`` flag;
  a chunk killed part-way stays pending and is recomputed.
- **One writer**: a run holds an exclusive ``flock`` on ``<store>.lock`` (beside the store) for
  its whole life (``shapecube.lock``); the file names the holder (host, pid, start time,
  command). The kernel releases the lock when its process dies, so a stale lock is taken over.

Every function here reads and writes through the zarr API; none builds chunk file paths.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import StoreError
from .lock import describe_holder, lock_holder, pid_alive

__all__ = ["STORE_MARKER", "STORE_FORMAT", "Damage", "open_group", "check_shapecube_store", "store_status",
           "verify_store", "damaged_chunks", "create_store", "write_chunk", "mark_pending", "repair_metadata",
           "check_writable", "estimate_store_bytes"]

STORE_MARKER = "shapecube_store"
#: 1: first stores (no checksums, empty chunks skipped); 2: crc32c on every array, every chunk written
STORE_FORMAT = 2
READABLE_FORMATS = (1, 2)
#: written per chunk by ``write_chunk`` besides the cube's own variables
BOOKKEEPING = ("status", "compute_seconds", "done_at")
#: variables that are finite for every galaxy (truth and stamps)
ALWAYS_FINITE = ("mag", "size", "sersic_n", "flux", "e_true", "g_true", "e_lensed",
                 "image_lsst", "weight_lsst", "image_euclid", "weight_euclid")
#: fit variables finite wherever fit_flags == 0: name -> methods it applies to (None: all)
FINITE_WHEN_GOOD = {"e": None, "e_err": None, "T": ("lsst", "euclid", "jointpix"),
                    "F": ("lsst", "euclid", "jointpix")}


def compressors():
    """The codecs after serialisation of every array: zstd, then a crc32c checksum."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return (ZstdCodec(level=0), Crc32cCodec())


# --- opening and checking -------------------------------------------------------------------

def _what_to_do(path) -> str:
    return (f"restore it from a backup, or run `shapecube run --verify` with the run's arguments to rebuild it "
            f"from the run's definition (or delete {path} and run again)")


def open_group(path: Path, mode: str = "r"):
    """The store's root group; StoreError (never a traceback) if it is not a readable Zarr group."""
    import zarr

    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path} does not exist")
    if path.is_file():
        raise StoreError(f"{path} is a file, not a shapecube Zarr store")
    if not (path / "zarr.json").exists() and not any((path / n).exists() for n in (".zgroup", ".zattrs")):
        raise StoreError(f"{path} exists but is not a Zarr store (no zarr.json)")
    try:
        return zarr.open_group(str(path), mode=mode, zarr_format=3)
    except PermissionError as err:
        raise StoreError(f"cannot open {path}: permission denied ({err.filename or path})") from err
    except Exception as err:  # zarr raises several types for "not a group" or broken JSON
        raise StoreError(f"{path} exists but its root metadata (zarr.json) is not a readable Zarr v3 group "
                         f"({type(err).__name__}: {err}); the run's identity is lost with it: restore that "
                         "file from a backup or start a new store") from err


def _open_array(group, name: str, path: Path):
    try:
        return group[name]
    except KeyError:
        raise StoreError(f"{path}: variable {name!r} is missing from the store; {_what_to_do(path)}") from None
    except Exception as err:
        raise StoreError(f"{path}: the metadata of variable {name!r} ({name}/zarr.json) is unreadable "
                         f"({type(err).__name__}: {err}); {_what_to_do(path)}") from err


def check_shapecube_store(path: Path, arrays: bool = True):
    """(group, attrs, {name: array}) of a shapecube store, or a StoreError naming the problem:
    foreign store, unknown format, unreadable metadata of a named variable, missing variable."""
    path = Path(path)
    group = open_group(path)
    attrs = dict(group.attrs)
    if attrs.get(STORE_MARKER) is None:
        raise StoreError(f"{path} is a Zarr store, but not one written by shapecube (no '{STORE_MARKER}' attribute)")
    if attrs[STORE_MARKER] not in READABLE_FORMATS:
        raise StoreError(f"{path} is a shapecube store of format {attrs[STORE_MARKER]!r}, which this version "
                         f"(formats {READABLE_FORMATS}) cannot read")
    names = attrs.get("shapecube_variables")
    if names is None:  # format 1: the members themselves
        try:
            names = sorted(k for k, _ in group.arrays())
        except Exception as err:
            raise StoreError(f"{path}: a variable's metadata is unreadable ({type(err).__name__}: {err}); "
                             f"{_what_to_do(path)}") from err
    out = {}
    if arrays:
        for name in names:
            out[name] = _open_array(group, name, path)
        if "status" not in out:
            raise StoreError(f"{path}: the shapecube store lacks its 'status' array (corrupted); {_what_to_do(path)}")
    return group, attrs, out


def _chunk_starts(n: int, chunk: int):
    return list(range(0, n, chunk))


def _read_status(arrays, path) -> np.ndarray:
    try:
        return np.asarray(arrays["status"][:])
    except Exception as err:
        raise StoreError(f"{path}: the 'status' array is damaged ({type(err).__name__}: {err}); "
                         f"{_what_to_do(path)}") from err


def store_status(path) -> dict:
    """Progress of a store: chunks done/total, galaxies done/total, timing so far."""
    path = Path(path)
    group, attrs, arrays = check_shapecube_store(path)
    status = _read_status(arrays, path)
    chunk = int(attrs["chunk"])
    n = status.size
    starts = _chunk_starts(n, chunk)
    done = status.astype(bool)
    done_chunks = int(sum(done[s : s + chunk].all() for s in starts))
    out = {"path": str(path), "chunks_done": done_chunks, "chunks_total": len(starts), "galaxies_done": int(done.sum()),
           "galaxies_total": int(n), "chunk": chunk, "attrs": attrs, "galaxies_per_hour": None,
           "galaxies_per_core_hour": None, "compute_seconds": 0.0}
    if done.any() and "done_at" in arrays:
        firsts = np.array([s for s in starts if done[s]])
        try:
            done_at = np.asarray(arrays["done_at"][:])[firsts]
            secs = np.asarray(arrays["compute_seconds"][:])[firsts]
        except Exception:  # timing is bookkeeping; verify reports its damage
            return out
        span = np.nanmax(done_at) - np.nanmin(done_at - secs)
        out["compute_seconds"] = float(np.nansum(secs))
        if span > 0:
            out["galaxies_per_hour"] = 3600.0 * done.sum() / span
        if np.nansum(secs) > 0:
            out["galaxies_per_core_hour"] = 3600.0 * done.sum() / np.nansum(secs)
    return out


# --- verification -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Damage:
    """One damaged chunk: the variable, its galaxy range [start, stop) and what is wrong."""

    variable: str
    start: int
    stop: int
    problem: str

    def __str__(self):
        return f"{self.variable}: galaxies {self.start}-{self.stop - 1}: {self.problem}"


def _chunk_exists(arr, key_coords) -> bool:
    from zarr.core.sync import sync

    key = arr.metadata.encode_chunk_key(key_coords)
    prefix = arr.store_path.path
    return bool(sync(arr.store_path.store.exists(f"{prefix}/{key}" if prefix else key)))


def verify_store(path, variables=None) -> list[Damage]:
    """Check every variable of every finished chunk: its chunk is present, decodes (crc32c
    checksum), the truth and stamps are finite, and the fit values are finite where the fit says
    good. Also checks that the arrays without a galaxy axis (coordinates) decode.
    variables: restrict to these names (default: all). Returns the damage (empty: healthy)."""
    path = Path(path)
    group, attrs, arrays = check_shapecube_store(path)
    fmt = attrs[STORE_MARKER]
    chunk = int(attrs["chunk"])
    status = _read_status(arrays, path)
    n = status.size
    names = [k for k in arrays if variables is None or k in variables or k == "fit_flags"]
    damage: list[Damage] = []
    per_galaxy = {}
    for name in names:
        arr = arrays[name]
        if arr.ndim >= 1 and arr.shape[0] == n and name != "galaxy":
            per_galaxy[name] = arr
        else:
            try:
                np.asarray(arr[...])
            except Exception as err:
                damage.append(Damage(name, 0, arr.shape[0] if arr.ndim else 1, f"does not decode ({_short(err)})"))
    methods = _methods(arrays)
    for start in _chunk_starts(n, chunk):
        stop = min(start + chunk, n)
        if not status[start:stop].all():
            continue
        k = start // chunk
        blocks = {}
        for name, arr in per_galaxy.items():
            if fmt >= 2 or name in ALWAYS_FINITE:  # format 1 skipped empty chunks
                if not _chunk_exists(arr, (k,) + (0,) * (arr.ndim - 1)):
                    damage.append(Damage(name, start, stop, "chunk missing"))
                    continue
            try:
                blocks[name] = np.asarray(arr[start:stop])
            except Exception as err:  # checksum mismatch, truncated or undecodable chunk
                damage.append(Damage(name, start, stop, f"does not decode ({_short(err)})"))
                continue
            if name in ALWAYS_FINITE and not np.isfinite(blocks[name]).all():
                damage.append(Damage(name, start, stop, "non-finite truth or stamp values"))
        flags = blocks.get("fit_flags")
        if flags is None or methods is None:
            continue
        for name, only in FINITE_WHEN_GOOD.items():
            if name not in blocks or (variables is not None and name not in variables):
                continue
            good = flags == 0
            if only is not None:
                good &= np.isin(methods, only)[None, :]
            vals = blocks[name]
            ok = np.isfinite(vals) if vals.ndim == 2 else np.isfinite(vals).all(axis=-1)
            if np.any(good & ~ok):
                damage.append(Damage(name, start, stop, "non-finite values where fit_flags says the fit is good"))
    if variables is not None:
        damage = [d for d in damage if d.variable in variables]
    return damage


def _methods(arrays):
    if "method" not in arrays:
        return None
    try:
        return np.array([str(m) for m in np.asarray(arrays["method"][:]).ravel()])
    except Exception:
        return None


def _short(err: Exception) -> str:
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}: {text[:120]}"


def damaged_chunks(damage: list[Damage]) -> list[tuple[int, int]]:
    """The sorted distinct galaxy ranges [start, stop) of a damage list (coordinates excluded)."""
    return sorted({(d.start, d.stop) for d in damage if d.variable not in ("galaxy",)})


# --- writing ---------------------------------------------------------------------------------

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


def estimate_store_bytes(image_pixels: int, n_galaxies: int) -> int:
    """An upper bound on a store's size: stamps uncompressed (float32 image + weight: 40 KiB per
    galaxy for Table 1's stamps), plus 1 KiB per galaxy of truth, fits and bookkeeping. Weights
    compress to almost nothing and noisy images to about half: 10.1 KiB per galaxy measured."""
    return int(n_galaxies) * (8 * int(image_pixels) + 1024)


def create_store(template, path: Path, encoding: dict):
    """Create the store of ``template`` (a lazy cube with its bookkeeping variables): metadata,
    coordinates and the pending status, built in a hidden sibling folder and renamed into place
    atomically. A crash at any moment leaves either no store or a complete one."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.creating-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    _remove_stale_creations(path)
    try:
        template.to_zarr(tmp, mode="w-", compute=False, zarr_format=3, consolidated=False, encoding=encoding)
        _fsync_tree(tmp)
        os.rename(tmp, path)
    except FileExistsError as err:
        raise StoreError(f"cannot create {path}: it appeared while this run was creating it "
                         "(another writer?)") from err
    except OSError as err:
        raise StoreError(f"cannot create {path}: {err.strerror or err}") from err
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    _fsync_dir(path.parent)


def _remove_stale_creations(path: Path):
    """Folders left by a creation killed on this host (its process is gone)."""
    host = socket.gethostname()
    for p in path.parent.glob(f".{path.name}.creating-*"):
        rest = p.name[len(f".{path.name}.creating-"):]
        try:
            h, pid, _ = rest.rsplit("-", 2)
            pid = int(pid)
        except ValueError:
            continue
        if h == host and not pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


def _fsync_tree(root: Path):
    for dirpath, _, files in os.walk(root):
        for f in files:
            with contextlib.suppress(OSError):
                fd = os.open(os.path.join(dirpath, f), os.O_RDONLY)
                os.fsync(fd)
                os.close(fd)
        _fsync_dir(Path(dirpath))


def _fsync_dir(d: Path):
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_chunk(path: Path, start: int, stop: int, data: dict, compute_seconds: float, token: str | None = None):
    """Write one finished chunk: its variables (``data``: name -> numpy array over the chunk's
    galaxies), then its timing, then its status flag. If ``token`` is given, refuse unless the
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
    items = list(data.items()) + [("compute_seconds", np.full(n, compute_seconds)), ("done_at", np.full(n, now)),
                                  ("status", np.ones(n, dtype=np.uint8))]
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


def repair_metadata(path: Path, template, encoding: dict) -> list[str]:
    """Rebuild the unreadable array metadata of a store from the run's own definition
    (``template``, the same lazy cube that created it). Arrays without a galaxy axis (the
    coordinates) are rebuilt whole; for per-galaxy variables only ``zarr.json`` is replaced,
    and their chunks are then checked by ``verify_store``. Returns the names repaired."""
    import zarr

    path = Path(path)
    group = open_group(path)
    names = dict(group.attrs).get("shapecube_variables") or []
    broken = []
    for name in names:
        try:
            group[name]
        except Exception:
            broken.append(name)
    if not broken:
        return []
    tmp = path.parent / f".{path.name}.repair-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        template.to_zarr(tmp, mode="w-", compute=False, zarr_format=3, consolidated=False, encoding=encoding)
        ref = zarr.open_group(str(tmp), mode="r")
        n = int(ref["status"].shape[0])
        for name in broken:
            if name not in ref:
                raise StoreError(f"{path}: variable {name!r} is not part of this run's definition; cannot repair it")
            if ref[name].ndim >= 1 and ref[name].shape[0] == n and name != "galaxy":
                shutil.copyfile(tmp / name / "zarr.json", path / name / "zarr.json")
            else:
                shutil.rmtree(path / name, ignore_errors=True)
                shutil.copytree(tmp / name, path / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return broken
