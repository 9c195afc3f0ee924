"""Creating a store from the lazy cube: its bookkeeping variables, attributes and encoding
(compressed, checksummed, chunked along galaxy only), built in a hidden sibling folder and
renamed into place atomically, so at its path there is either nothing or a complete store."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import uuid
from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.errors import CubeError, StoreError
from shapecube.store.group import STORE_FORMAT, STORE_MARKER
from shapecube.store.lock import pid_alive


def store_encoding(ds: xr.Dataset, chunk: int) -> dict:
    """Every variable (coordinates included) compressed and checksummed; per-galaxy variables
    chunked along galaxy only."""
    from shapecube.store.group import compressors

    enc = {}
    for name, var in ds.variables.items():
        enc[name] = {"compressors": compressors()}
        if "galaxy" in var.dims and name != "galaxy":
            enc[name]["chunks"] = tuple(chunk if d == "galaxy" else var.sizes[d] for d in var.dims)
    return enc


def store_attrs(ds: xr.Dataset) -> dict:
    if ds.chunks is None or "galaxy" not in ds.chunks:
        raise CubeError("to_store() needs a dask-backed cube chunked along 'galaxy' (e.g. from sc.simulate)")
    chunks = ds.chunks["galaxy"]
    chunk = int(chunks[0])
    if any(c != chunk for c in chunks[:-1]) or chunks[-1] > chunk:
        raise CubeError(f"to_store() needs uniform galaxy chunks, got {chunks}")
    attrs = {k: (v if isinstance(v, (str, int, float, bool)) else json.dumps(v)) for k, v in ds.attrs.items()}
    attrs.update({STORE_MARKER: STORE_FORMAT, "chunk": chunk})
    return attrs


def store_template(ds: xr.Dataset) -> xr.Dataset:
    """The cube plus its bookkeeping variables, with the store's attributes: what creates it."""
    n = ds.sizes["galaxy"]
    template = ds.copy()
    template["status"] = xr.DataArray(
        np.zeros(n, dtype=np.uint8), dims="galaxy",
        attrs={"long_name": "chunk write status", "units": "1", "flag_values": [0, 1], "flag_meanings": "pending done"})
    template["compute_seconds"] = xr.DataArray(np.full(n, np.nan), dims="galaxy", attrs={
        "long_name": "wall time to compute and write this galaxy's chunk", "units": "s"})
    template["done_at"] = xr.DataArray(np.full(n, np.nan), dims="galaxy", attrs={
        "long_name": "time this galaxy's chunk was written (Unix epoch)", "units": "s"})
    template["build"] = xr.DataArray(np.zeros(n, dtype=np.int64), dims="galaxy", attrs={
        "long_name": "id of the build (CPU, vector width, numba/llvmlite) that computed this galaxy's chunk "
        "(shapecube.simd.build_id; the store's 'builds' attribute holds each id's fingerprint; 0: not computed)",
        "units": "1"})
    attrs = store_attrs(ds)
    attrs["shapecube_variables"] = sorted(template.variables)
    template.attrs = attrs
    return template


def create_store(template, path: Path, encoding: dict):
    """Create the store of ``template`` (a lazy cube with its bookkeeping variables): metadata,
    coordinates and the pending status, built in a hidden sibling folder and renamed into place
    atomically. A crash at any moment leaves either no store or a complete one."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.creating-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    _remove_stale_creations(path)
    try:
        # every chunk written, fill values included: a coordinate chunk that is missing is damage
        template.to_zarr(tmp, mode="w-", compute=False, zarr_format=3, consolidated=False, encoding=encoding,
                         write_empty_chunks=True)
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
