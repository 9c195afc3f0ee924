"""Opening a shapecube store: its root group, the identity checks (foreign store, format,
unreadable metadata of a named variable), the lazy cube and the run's progress."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.errors import StoreError

STORE_MARKER = "shapecube_store"


#: 1: first stores (no checksums, empty chunks skipped); 2: crc32c on every array, every chunk written
STORE_FORMAT = 2


READABLE_FORMATS = (1, 2)


#: written per chunk by ``write_chunk`` besides the cube's own variables (``build``: the id of the
#: build that computed the chunk, ``shapecube.simd.build_id``; absent from stores written before it)
BOOKKEEPING = ("status", "compute_seconds", "done_at", "build")

#: the root attribute of a catalogue (``shapecube.store.catalogue``): JSON {source, left_out,
#: float32, written_at, shapecube}
CATALOGUE_ATTR = "shapecube_catalogue"

#: the root attribute holding the fingerprints of the builds of a store's chunks: JSON {hex id: fingerprint}
BUILDS_ATTR = "builds"


def compressors():
    """The codecs after serialisation of every array: zstd, then a crc32c checksum."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return (ZstdCodec(level=0), Crc32cCodec())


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


def recorded_builds(attrs: dict) -> dict:
    """The fingerprints of a store's ``builds`` attribute: {int id: fingerprint}."""
    import json

    raw = attrs.get(BUILDS_ATTR)
    if not raw:
        return {}
    try:
        table = json.loads(raw) if isinstance(raw, str) else dict(raw)
        return {int(k, 16): v for k, v in table.items()}
    except (ValueError, TypeError, AttributeError):
        return {}


def chunk_builds(arrays, status: np.ndarray, chunk: int) -> dict | None:
    """{build id: [(start, stop) of each finished chunk holding it]} of a store, or None where the
    store does not record builds (written before the ``build`` variable; 0: a finished chunk
    without a recorded build)."""
    if "build" not in arrays:
        return None
    arr = arrays["build"]
    try:
        build = np.asarray(arr[:])
    except Exception:  # a damaged chunk (verify reports it): read chunk by chunk, 0 where undecodable
        build = None
    n = status.size
    out: dict = {}
    for s in _chunk_starts(n, chunk):
        stop = min(s + chunk, n)
        if status[s:stop].all():
            if build is not None:
                bid = int(build[s])
            else:
                try:
                    bid = int(arr[s])
                except Exception:
                    bid = 0
            out.setdefault(bid, []).append((s, stop))
    return out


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
           "galaxies_per_core_hour": None, "compute_seconds": 0.0, "builds": None,
           "build_fingerprints": recorded_builds(attrs)}
    out["builds"] = chunk_builds(arrays, status, chunk)  # None: not recorded by this store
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


def open_cube(path) -> xr.Dataset:
    """Open a shapecube store lazily (dask-backed). Raises StoreError for foreign or damaged
    stores (naming the variable whose metadata is unreadable)."""
    from shapecube.store.group import check_shapecube_store

    path = Path(path)
    check_shapecube_store(path)
    try:
        return xr.open_zarr(path, consolidated=False, zarr_format=3)
    except Exception as err:
        raise StoreError(f"cannot open {path} as a cube ({type(err).__name__}: {err})") from err
