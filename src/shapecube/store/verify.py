"""Verifying a store and repairing it: every variable of every finished chunk is present,
decodes (its crc32c checksum) and holds finite values where it must, and every chunk of every
coordinate is present and decodes (``verify_store``); the damaged chunks are the galaxy ranges to
recompute (``damaged_chunks``); unreadable variable metadata and damaged coordinates are rebuilt
from the run's own definition (``repair_metadata``, ``repair_coordinates``).

Arrays are told apart by their dimension names (``galaxy`` among them: per-galaxy, chunked along
galaxy only; otherwise a coordinate, written whole at creation), never by their lengths: a store
of 32 galaxies has a galaxy axis as long as its LSST pixel axes."""

from __future__ import annotations

import itertools
import math
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shapecube.errors import StoreError
from shapecube.store.group import STORE_MARKER, _chunk_starts, _read_status, check_shapecube_store, open_group

__all__ = ["Damage", "verify_store", "damaged_chunks", "repair_metadata", "repair_coordinates", "per_galaxy"]

#: variables that are finite for every galaxy (truth and stamps)
ALWAYS_FINITE = ("mag", "size", "sersic_n", "flux", "e_true", "g_true", "e_lensed",
                 "image_lsst", "weight_lsst", "image_euclid", "weight_euclid")
#: fit variables finite wherever fit_flags == 0: name -> methods it applies to (None: all)
FINITE_WHEN_GOOD = {"e": None, "e_err": None, "T": ("lsst", "euclid", "jointpix"),
                    "F": ("lsst", "euclid", "jointpix")}


@dataclass(frozen=True)
class Damage:
    """One damaged chunk: the variable, its galaxy range [start, stop) and what is wrong; for a
    coordinate (an array without a galaxy axis, or the galaxy coordinate itself) start and stop
    are None: it is rebuilt whole, not recomputed by galaxy."""

    variable: str
    start: int | None
    stop: int | None
    problem: str

    @property
    def coordinate(self) -> bool:
        return self.start is None

    def __str__(self):
        where = "coordinate" if self.coordinate else f"galaxies {self.start}-{self.stop - 1}"
        return f"{self.variable}: {where}: {self.problem}"


def per_galaxy(name: str, arr) -> bool:
    """Whether a store array is a per-galaxy variable (chunked along galaxy, recomputed by chunk),
    by its dimension names; the galaxy coordinate itself is a coordinate."""
    dims = getattr(arr.metadata, "dimension_names", None) or ()
    return name != "galaxy" and "galaxy" in dims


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
    galaxy_arrays = {}
    for name in names:
        arr = arrays[name]
        if per_galaxy(name, arr):
            galaxy_arrays[name] = arr
        else:
            damage += _coordinate_damage(name, arr)
    methods = None if any(d.variable == "method" for d in damage) else _methods(arrays)
    for start in _chunk_starts(n, chunk):
        stop = min(start + chunk, n)
        if not status[start:stop].all():
            continue
        blocks = {}
        for name, arr in galaxy_arrays.items():
            if fmt >= 2 or name in ALWAYS_FINITE:  # format 1 skipped empty chunks
                # the Zarr chunk that holds galaxy `start`: the run's chunk in a store, the one
                # chunk of a catalogue's variable (shapecube.store.catalogue)
                k = start // arr.chunks[0]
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


def _coordinate_damage(name: str, arr) -> list[Damage]:
    """A coordinate is written whole when the store is created: every chunk of it must be
    present (zarr would read a missing one as fill values, silently) and decode."""
    grid = [range(math.ceil(s / c)) for s, c in zip(arr.shape, arr.chunks)]
    missing = [k for k in itertools.product(*grid) if not _chunk_exists(arr, k)]
    if missing and name == "galaxy" and _is_arange(arr):
        missing = []  # stores created before every coordinate chunk was written: index 0 is the fill value
    if missing:
        return [Damage(name, None, None, f"chunk {'.'.join(map(str, missing[0]))} missing"
                       + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))]
    try:
        np.asarray(arr[...])
    except Exception as err:
        return [Damage(name, None, None, f"does not decode ({_short(err)})")]
    return []


def _is_arange(arr) -> bool:
    try:
        return bool(np.array_equal(np.asarray(arr[...]), np.arange(arr.shape[0])))
    except Exception:
        return False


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
    """The sorted distinct galaxy ranges [start, stop) of a damage list (coordinates excluded:
    they are rebuilt whole, ``repair_coordinates``)."""
    return sorted({(d.start, d.stop) for d in damage if not d.coordinate})


# --- writing ---------------------------------------------------------------------------------


def _from_definition(path: Path, template, encoding: dict, names: list[str], whole: bool):
    """Rebuild arrays ``names`` of the store at ``path`` from the run's own definition
    (``template``, the lazy cube that created it), written to a temporary sibling: coordinates
    (and, with ``whole``, any array) are replaced whole; for per-galaxy variables only
    ``zarr.json`` is replaced, and their chunks are then checked by ``verify_store``."""
    import zarr

    tmp = path.parent / f".{path.name}.repair-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        template.to_zarr(tmp, mode="w-", compute=False, zarr_format=3, consolidated=False, encoding=encoding,
                         write_empty_chunks=True)
        ref = zarr.open_group(str(tmp), mode="r")
        for name in names:
            if name not in ref:
                raise StoreError(f"{path}: variable {name!r} is not part of this run's definition; cannot repair it")
            if per_galaxy(name, ref[name]) and not whole:
                shutil.copyfile(tmp / name / "zarr.json", path / name / "zarr.json")
            else:
                shutil.rmtree(path / name, ignore_errors=True)
                shutil.copytree(tmp / name, path / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def repair_coordinates(path: Path, template, encoding: dict, damage: list[Damage]) -> list[str]:
    """Rebuild the damaged coordinates of ``damage`` (missing or undecodable chunks) whole from the
    run's own definition; coordinates follow from it (galaxy indices, methods, components, pixel
    centres). Returns the names rebuilt."""
    names = sorted({d.variable for d in damage if d.coordinate})
    if names:
        _from_definition(Path(path), template, encoding, names, whole=True)
    return names


def repair_metadata(path: Path, template, encoding: dict) -> list[str]:
    """Rebuild the unreadable array metadata of a store from the run's own definition
    (``template``, the same lazy cube that created it). Coordinates are rebuilt whole; for
    per-galaxy variables only ``zarr.json`` is replaced, and their chunks are then checked by
    ``verify_store``. Returns the names repaired."""
    path = Path(path)
    group = open_group(path)
    names = dict(group.attrs).get("shapecube_variables") or []
    broken = []
    for name in names:
        try:
            group[name]
        except Exception:
            broken.append(name)
    if broken:
        _from_definition(path, template, encoding, broken, whole=False)
    return broken
