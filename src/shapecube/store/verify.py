"""Verifying a store and repairing it: every variable of every finished chunk is present,
decodes (its crc32c checksum) and holds finite values where it must (``verify_store``); the
damaged chunks are the galaxy ranges to recompute (``damaged_chunks``); unreadable variable
metadata is rebuilt from the run's own definition (``repair_metadata``)."""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shapecube.errors import StoreError
from shapecube.store.group import STORE_MARKER, _chunk_starts, _read_status, check_shapecube_store, open_group

__all__ = ["Damage", "verify_store", "damaged_chunks", "repair_metadata"]

#: variables that are finite for every galaxy (truth and stamps)
ALWAYS_FINITE = ("mag", "size", "sersic_n", "flux", "e_true", "g_true", "e_lensed",
                 "image_lsst", "weight_lsst", "image_euclid", "weight_euclid")
#: fit variables finite wherever fit_flags == 0: name -> methods it applies to (None: all)
FINITE_WHEN_GOOD = {"e": None, "e_err": None, "T": ("lsst", "euclid", "jointpix"),
                    "F": ("lsst", "euclid", "jointpix")}


# --- opening and checking -------------------------------------------------------------------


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
