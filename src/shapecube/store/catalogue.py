"""A store's catalogue: every variable of the cube except the pixels (stamps, weights, PSF
images), in a store of its own that ``open_cube``, ``shapecube status``, ``report``, ``compare``
and the analysis functions read like the full store (docs/store.md#catalogues).

A store's stamps are ~99% of its bytes (Table 1's stamps are 40 KiB per galaxy before
compression; the truth, the four fits and the bookkeeping ~0.5 KiB), and they are what lets a run
be resumed or verified against its recomputation. A catalogue keeps the rest: what every
calibration, N_eff and figure reads, small enough to keep beside the results (a git repository,
a laptop) when the store itself stays on the machine that made it.

What it guarantees:

- **Faithful.** Each variable is copied value for value (``float32=True``: floating-point
  variables other than the bookkeeping rounded to float32, relative 6e-8, the catalogue's
  attribute says so); the source's finished chunks are verified first (a damaged source is
  refused, never copied), pending galaxies stay pending.
- **Read like a store.** The same root attributes (the run's identity, ``chunk``, the builds),
  the same checksummed encoding, one Zarr chunk per variable; ``shapecube_catalogue`` names the
  source and what was left out, and a run refuses to resume into a catalogue.
- **Atomic.** Built in a hidden sibling folder and renamed into place: at its path there is
  either nothing or a complete catalogue; an existing path is never overwritten."""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from pathlib import Path

import numpy as np
import xarray as xr

from shapecube.errors import StoreError
from shapecube.store.group import BOOKKEEPING, CATALOGUE_ATTR, check_shapecube_store, compressors, open_cube

__all__ = ["CATALOGUE_ATTR", "pixel_variables", "write_catalogue"]


def pixel_variables(ds: xr.Dataset) -> list[str]:
    """The variables on a pixel grid: those with a ``<survey>_x`` / ``<survey>_y`` axis (stamps,
    weights, stored PSF images; docs/cube.md)."""
    return sorted(name for name, var in ds.variables.items()
                  if any(str(d).endswith(("_x", "_y")) for d in var.dims))


def write_catalogue(path, out, float32: bool = False) -> Path:
    """Write the catalogue of the store at ``path`` to ``out`` (a new path) and return it.
    StoreError for a foreign or damaged source (``verify_store`` of what is copied) or an
    existing ``out``. float32: round the floating-point variables (not the bookkeeping) to
    float32, about half the bytes."""
    from shapecube import __version__
    from shapecube.store.create import _fsync_tree
    from shapecube.store.verify import verify_store

    path, out = Path(path), Path(out)
    _, attrs, _ = check_shapecube_store(path, arrays=False)
    if CATALOGUE_ATTR in attrs:
        raise StoreError(f"{path} is already a catalogue (of {json.loads(attrs[CATALOGUE_ATTR])['source']})")
    if out.exists() or out.is_symlink():
        raise StoreError(f"cannot write the catalogue to {out}: it exists (a catalogue never overwrites)")
    if not out.parent.is_dir():
        raise StoreError(f"cannot write the catalogue to {out}: folder {out.parent} does not exist")
    ds = open_cube(path)
    left_out = pixel_variables(ds)
    keep = [v for v in ds.data_vars if v not in left_out]
    damage = verify_store(path, variables=keep)
    if damage:
        raise StoreError(f"{path}: {len(damage)} chunk(s) of the variables a catalogue copies are damaged (first: "
                         f"{damage[0]}); `shapecube run --verify` with the run's arguments recomputes them")
    cat = ds[keep]
    cat = cat.drop_vars([c for c in cat.coords if c in left_out]).load()
    if float32:
        for name in keep:
            if name not in BOOKKEEPING and cat[name].dtype == np.float64:
                cat[name] = cat[name].astype(np.float32)
    for name in cat.variables:
        cat[name].encoding = {}
    cat.attrs = {k: v for k, v in attrs.items() if k != "shapecube_variables"}
    cat.attrs["shapecube_variables"] = sorted(cat.variables)
    cat.attrs[CATALOGUE_ATTR] = json.dumps({
        "source": str(path.resolve()), "left_out": left_out, "float32": bool(float32),
        "written_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "shapecube": __version__})
    encoding = {name: {"compressors": compressors()} for name in cat.variables}
    tmp = out.parent / f".{out.name}.writing-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        cat.to_zarr(tmp, mode="w-", zarr_format=3, consolidated=False, encoding=encoding, write_empty_chunks=True)
        _fsync_tree(tmp)
        os.rename(tmp, out)
    except OSError as err:
        raise StoreError(f"cannot write the catalogue to {out}: {err.strerror or err}") from err
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out
