"""The cube: the Dataset schema, the fit driver (``xr.map_blocks``) and the Zarr store.

One Dataset holds every galaxy's truth, stamps and the four methods' estimates (docs/cube.md).
The store is created once from the lazy cube (metadata only) and filled chunk by chunk with
region writes; a per-galaxy ``status`` is written after each chunk's data, so an interrupted
run resumes from the chunks marked done and never recomputes or loses them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import xarray as xr

from .errors import ConfigError, CubeError, StoreError
from .schema import FIT_VARIABLES, METHODS, STAMP_VARIABLES, decode_setting, encode_setting, run_seed
from .schema import require as _require

__all__ = ["METHODS", "FIT_VARIABLES", "fit_cube", "fit_block", "to_store", "open_cube", "store_status",
           "verify_store", "check_store"]

from .store import STORE_FORMAT, STORE_MARKER, store_status, verify_store  # noqa: E402  (public here too)

#: object dtype: Zarr v3 stores it as variable-length UTF-8 (fixed-width strings have no v3 spec)
_METHOD_COORD = np.array(METHODS, dtype=object)

_ANCILLARY = {"e": "e_err", "T": "T_err", "F": "F_err"}


def _fit_attrs(name):
    dims, dtype, units, long_name = FIT_VARIABLES[name]
    attrs = {"units": units, "long_name": long_name}
    if name in _ANCILLARY:
        attrs["ancillary_variables"] = _ANCILLARY[name]
    return attrs


def fit_block(block: xr.Dataset, seed: int, config_json: str) -> xr.Dataset:
    """Fit the galaxies of one block (numpy-backed): the function ``fit_cube`` maps."""
    from .fit import FitConfig, fit_galaxies
    from .simulate import SimConfig

    config = FitConfig.from_dict(json.loads(config_json))
    sim = SimConfig.from_dict(decode_setting(block.attrs, "simulation_config", "fit(): the cube"))
    images = {s: block[f"image_{s}"].values for s in ("lsst", "euclid")}
    weights = {s: block[f"weight_{s}"].values for s in ("lsst", "euclid")}
    res = fit_galaxies(images, weights, block["e_lensed"].values, block["galaxy"].values, seed, config=config,
                       surveys={"lsst": sim.lsst, "euclid": sim.euclid})
    out = xr.Dataset(coords={"galaxy": block["galaxy"], "method": _METHOD_COORD, "component": block["component"]})
    for name, (dims, dtype, _, _) in FIT_VARIABLES.items():
        out[name] = xr.Variable(("galaxy",) + dims, np.asarray(res[name], dtype=dtype), _fit_attrs(name))
    return out


def _fit_template(ds: xr.Dataset) -> xr.Dataset:
    import dask.array as da

    chunks = ds.chunks["galaxy"]
    n = ds.sizes["galaxy"]
    out = xr.Dataset(coords={"galaxy": ds["galaxy"], "method": _METHOD_COORD, "component": ds["component"]})
    for name, (dims, dtype, _, _) in FIT_VARIABLES.items():
        shape = (n,) + tuple(len(METHODS) if d == "method" else 2 for d in dims)
        out[name] = xr.Variable(("galaxy",) + dims, da.empty(shape, chunks=(chunks,) + shape[1:], dtype=dtype), _fit_attrs(name))
    return out


def fit_cube(ds: xr.Dataset, config=None) -> xr.Dataset:
    """Add the fit variables of the four methods, lazily (``xr.map_blocks`` over galaxy chunks).

    config: ``shapecube.FitConfig`` (default: the paper's settings). The MCMC streams derive
    from the cube's ``seed`` attribute, so one seed drives the whole run; independent chains of
    the same galaxies come from ``FitConfig(repeat=k)``.
    """
    from .fit import FitConfig

    _require(ds, STAMP_VARIABLES + ("e_lensed",), "fit()")
    config = config or FitConfig()
    if not isinstance(config, FitConfig):
        raise ConfigError(f"config must be a shapecube.FitConfig, got {type(config).__name__}")
    seed = run_seed(ds.attrs, "fit(): the cube")
    if ds.chunks is None or "galaxy" not in ds.chunks:
        ds = ds.chunk({"galaxy": min(256, ds.sizes["galaxy"])})
    inputs = ds[list(STAMP_VARIABLES) + ["e_lensed"]]
    inputs.attrs = {k: v for k, v in ds.attrs.items() if k == "simulation_config"}
    decode_setting(ds.attrs, "simulation_config", "fit(): the cube")  # the surveys the stamps were made with
    config_json = encode_setting(config.to_dict())
    fitted = xr.map_blocks(fit_block, inputs, kwargs={"seed": seed, "config_json": config_json},
                           template=_fit_template(ds))
    out = xr.merge([ds, fitted], combine_attrs="override")
    out.attrs = dict(ds.attrs)
    out.attrs["fit_config"] = config_json
    out["method"].attrs = {"long_name": "shape measurement method", "units": "1"}
    return out


# --- the store -----------------------------------------------------------------------------

_RUN_KEYS = ("seed", "n_galaxies", "simulation_config", "fit_config", "catalogue")


def _run_identity(attrs: dict) -> dict:
    return {k: attrs.get(k) for k in _RUN_KEYS}


def _encoding(ds: xr.Dataset, chunk: int) -> dict:
    """Every variable (coordinates included) compressed and checksummed; per-galaxy variables
    chunked along galaxy only."""
    from .store import compressors

    enc = {}
    for name, var in ds.variables.items():
        enc[name] = {"compressors": compressors()}
        if "galaxy" in var.dims and name != "galaxy":
            enc[name]["chunks"] = tuple(chunk if d == "galaxy" else var.sizes[d] for d in var.dims)
    return enc


def _store_attrs(ds: xr.Dataset) -> dict:
    if ds.chunks is None or "galaxy" not in ds.chunks:
        raise CubeError("to_store() needs a dask-backed cube chunked along 'galaxy' (e.g. from sc.simulate)")
    chunks = ds.chunks["galaxy"]
    chunk = int(chunks[0])
    if any(c != chunk for c in chunks[:-1]) or chunks[-1] > chunk:
        raise CubeError(f"to_store() needs uniform galaxy chunks, got {chunks}")
    attrs = {k: (v if isinstance(v, (str, int, float, bool)) else json.dumps(v)) for k, v in ds.attrs.items()}
    attrs.update({STORE_MARKER: STORE_FORMAT, "chunk": chunk})
    return attrs


def _template(ds: xr.Dataset) -> xr.Dataset:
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
    attrs = _store_attrs(ds)
    attrs["shapecube_variables"] = sorted(template.variables)
    template.attrs = attrs
    return template


def _image_pixels(ds: xr.Dataset) -> int:
    return sum(int(np.prod(ds[v].shape[1:])) for v in ("image_lsst", "image_euclid") if v in ds)


def _free_bytes(directory: Path) -> int:
    st = os.statvfs(directory)
    return st.f_bavail * st.f_frsize


def check_store(ds: xr.Dataset, path) -> str:
    """Pre-flight of ``to_store`` without side effects: "new" (would be created), "resume" (a
    store of this same run) or a StoreError saying why the path cannot take this cube (foreign,
    damaged metadata, another run, not writable, not enough disk)."""
    from .store import check_shapecube_store, check_store_writable, check_writable, estimate_store_bytes

    path = Path(path)
    attrs = _store_attrs(ds)
    if not path.exists():
        if path.is_symlink():
            raise StoreError(f"cannot create {path}: it is a broken symbolic link")
        if not path.parent.exists():
            raise StoreError(f"cannot create {path}: folder {path.parent} does not exist")
        check_writable(path.parent, f"cannot create {path}")
        need = estimate_store_bytes(_image_pixels(ds), ds.sizes["galaxy"])
        free = _free_bytes(path.parent)
        if need > free:
            raise StoreError(f"cannot create {path}: {ds.sizes['galaxy']:,} galaxies need up to {need / 2**30:,.1f} GiB "
                             f"(about {need / ds.sizes['galaxy'] / 1024:.0f} KiB per galaxy before compression), "
                             f"but only {free / 2**30:,.1f} GiB are free there")
        return "new"
    group, stored, arrays = check_shapecube_store(path, arrays=False)
    from .config import attrs_diff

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


def to_store(ds: xr.Dataset, path, scheduler=None, progress: bool = True, verify: bool = False,
             workers: int | None = None) -> Path:
    """Write the lazy cube to a Zarr v3 store chunk by chunk; resume an interrupted run.

    A new store is created atomically from the lazy cube (metadata only); an existing store must
    be a shapecube store of the same run (same seed, galaxy count, simulation and fit
    configuration), else StoreError and nothing is touched. Only chunks not marked done are
    computed. The run holds the store's writer lock throughout (a second writer is refused).
    verify: first rebuild unreadable variable metadata from the run's definition, check every
    finished chunk (``verify_store``) and recompute exactly the damaged ones.
    scheduler: "threads", "synchronous", "local" (a temporary process LocalCluster), a
    ``distributed.Client`` or its address; None follows dask's configured scheduler.
    """
    from .execute import run_chunks, validate_scheduler
    from .lock import WriterLock
    from .store import check_shapecube_store, create_store, damaged_chunks, mark_pending, repair_metadata

    path = Path(path)
    validate_scheduler(scheduler)
    attrs = _store_attrs(ds)
    chunk = attrs["chunk"]
    check_store(ds, path)  # refuse foreign or other runs' stores before touching anything beside them
    with WriterLock(path) as lock:
        if check_store(ds, path) == "resume":
            if verify:
                template = _template(ds)
                repaired = repair_metadata(path, template, _encoding(template, chunk))
                if repaired and progress:
                    print(f"rebuilt the metadata of {', '.join(repaired)} from the run's definition")
            _, _, arrays = check_shapecube_store(path)
            status = np.asarray(arrays["status"][:])
            if verify:
                for start, stop in damaged_chunks(verify_store(path)):
                    mark_pending(path, start, stop)  # pending in the store first, then recomputed below
                    status[start:stop] = 0
        else:
            template = _template(ds)
            create_store(template, path, _encoding(template, chunk))
            status = np.zeros(ds.sizes["galaxy"], dtype=np.uint8)
        pending = [s for s in _chunk_slices(ds.sizes["galaxy"], chunk) if not status[s].all()]
        if pending:
            run_chunks(ds, path, pending, scheduler, progress, workers=workers, token=lock.token)
    return path


def _chunk_slices(n: int, chunk: int):
    return [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]


def open_cube(path) -> xr.Dataset:
    """Open a shapecube store lazily (dask-backed). Raises StoreError for foreign or damaged
    stores (naming the variable whose metadata is unreadable)."""
    from .store import check_shapecube_store

    path = Path(path)
    check_shapecube_store(path)
    try:
        return xr.open_zarr(path, consolidated=False, zarr_format=3)
    except Exception as err:
        raise StoreError(f"cannot open {path} as a cube ({type(err).__name__}: {err})") from err
