"""The cube: the Dataset schema, the fit driver (``xr.map_blocks``) and the Zarr store.

One Dataset holds every galaxy's truth, stamps and the four methods' estimates (CONTRACT.md).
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

__all__ = ["METHODS", "FIT_VARIABLES", "fit_cube", "fit_block", "to_store", "open_cube", "store_status",
           "verify_store", "check_store"]

METHODS = ("lsst", "euclid", "catcomb", "jointpix")
#: object dtype: Zarr v3 stores it as variable-length UTF-8 (fixed-width strings have no v3 spec)
_METHOD_COORD = np.array(METHODS, dtype=object)
STORE_MARKER = "shapecube_store"
STORE_FORMAT = 1

#: name -> (dims after galaxy, dtype, units, long_name)
FIT_VARIABLES = {
    "e": (("method", "component"), np.float64, "1", "estimated ellipticity (posterior mean; weighted mean for catcomb)"),
    "e_err": (("method",), np.float64, "1", "Delta_e: the fitter's error, std of |e| over the thinned chain"),
    "e_lm": (("method", "component"), np.float64, "1", "Levenberg-Marquardt maximum-posterior ellipticity (NaN for catcomb)"),
    "s2n": (("method",), np.float64, "1", "signal-to-noise of the fit (s2n_w; quadrature sum for catcomb)"),
    "T": (("method",), np.float64, "arcsec2", "fitted pre-PSF size T = Ixx + Iyy (posterior mean)"),
    "T_err": (("method",), np.float64, "arcsec2", "posterior std of T"),
    "F": (("method",), np.float64, "F0", "fitted total flux (posterior mean)"),
    "F_err": (("method",), np.float64, "F0", "posterior std of F"),
    "acceptance": (("method",), np.float64, "1", "MCMC acceptance fraction"),
    "fit_flags": (("method",), np.int32, "1", "0 = good; nonzero bits say what failed (shapecube.fit FLAG_*)"),
}
_ANCILLARY = {"e": "e_err", "T": "T_err", "F": "F_err"}
STAMP_VARIABLES = ("image_lsst", "weight_lsst", "image_euclid", "weight_euclid")


def _require(ds: xr.Dataset, names, what: str):
    missing = [n for n in names if n not in ds.variables]
    if missing:
        raise CubeError(f"{what} needs variable(s) {', '.join(missing)}, missing from the cube")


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
    sim = SimConfig.from_dict(json.loads(block.attrs["simulation_config"])) if "simulation_config" in block.attrs else SimConfig()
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


def fit_cube(ds: xr.Dataset, config=None, seed: int | None = None) -> xr.Dataset:
    """Add the fit variables of the four methods, lazily (``xr.map_blocks`` over galaxy chunks).

    config: ``shapecube.FitConfig`` (default: the paper's settings); seed: master seed of the MCMC
    starts (default: the cube's ``seed`` attribute, so one seed drives the whole run).
    """
    from .fit import FitConfig

    _require(ds, STAMP_VARIABLES + ("e_lensed",), "fit()")
    config = config or FitConfig()
    if not isinstance(config, FitConfig):
        raise ConfigError(f"config must be a shapecube.FitConfig, got {type(config).__name__}")
    seed = int(ds.attrs.get("seed", 0) if seed is None else seed)
    if ds.chunks is None or "galaxy" not in ds.chunks:
        ds = ds.chunk({"galaxy": min(256, ds.sizes["galaxy"])})
    inputs = ds[list(STAMP_VARIABLES) + ["e_lensed"]]
    inputs.attrs = {k: v for k, v in ds.attrs.items() if k == "simulation_config"}
    config_json = json.dumps(config.to_dict(), sort_keys=True)
    fitted = xr.map_blocks(fit_block, inputs, kwargs={"seed": seed, "config_json": config_json},
                           template=_fit_template(ds))
    out = xr.merge([ds, fitted], combine_attrs="override")
    out.attrs = dict(ds.attrs)
    out.attrs["fit_config"] = config_json
    out.attrs["fit_seed"] = seed
    out["method"].attrs = {"long_name": "shape measurement method", "units": "1"}
    return out


# --- the store -----------------------------------------------------------------------------

_RUN_KEYS = ("seed", "n_galaxies", "simulation_config", "fit_config", "fit_seed", "catalogue")


def _run_identity(attrs: dict) -> dict:
    return {k: attrs.get(k) for k in _RUN_KEYS}


def _open_group(path: Path):
    import zarr

    try:
        return zarr.open_group(str(path), mode="r")
    except Exception as err:  # zarr raises several types for "not a group"
        raise StoreError(f"{path} exists but is not a Zarr store ({type(err).__name__}: {err})") from err


def _check_shapecube_store(path: Path):
    if path.is_file():
        raise StoreError(f"{path} is a file, not a shapecube Zarr store")
    group = _open_group(path)
    attrs = dict(group.attrs)
    if attrs.get(STORE_MARKER) != STORE_FORMAT:
        raise StoreError(f"{path} is a Zarr store, but not one written by shapecube (no '{STORE_MARKER}' attribute)")
    if "status" not in group:
        raise StoreError(f"{path}: the shapecube store lacks its 'status' array (corrupted or partial creation)")
    return group, attrs


def store_status(path) -> dict:
    """Progress of a store: chunks done/total, galaxies done/total, timing so far."""
    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path} does not exist")
    group, attrs = _check_shapecube_store(path)
    status = np.asarray(group["status"][:])
    chunk = int(attrs["chunk"])
    n = status.size
    starts = np.arange(0, n, chunk)
    done_chunks = int(sum(bool(status[s]) and status[s : s + chunk].all() for s in starts))
    done = status.astype(bool)
    out = {"path": str(path), "chunks_done": done_chunks, "chunks_total": len(starts), "galaxies_done": int(done.sum()),
           "galaxies_total": int(n), "chunk": chunk, "attrs": attrs, "galaxies_per_hour": None,
           "galaxies_per_core_hour": None}
    if done.any() and "done_at" in group:
        # one entry per done chunk (every galaxy of a chunk carries the chunk's numbers)
        firsts = np.array([s for s in starts if done[s]])
        done_at = np.asarray(group["done_at"][:])[firsts]
        secs = np.asarray(group["compute_seconds"][:])[firsts]
        span = done_at.max() - (done_at - secs).min()
        if span > 0:
            out["galaxies_per_hour"] = 3600.0 * done.sum() / span
        if secs.sum() > 0:
            out["galaxies_per_core_hour"] = 3600.0 * done.sum() / secs.sum()
    return out


def _chunk_slices(n: int, chunk: int):
    return [slice(s, min(s + chunk, n)) for s in range(0, n, chunk)]


class _LazyChunk:
    """Hides a lazy chunk from dask's argument traversal, so the task itself computes it
    (synchronously, one chunk in memory per task) and can time it."""

    def __init__(self, ds: xr.Dataset):
        self.ds = ds


def _write_chunk(lazy: _LazyChunk, path: str, start: int, stop: int) -> int:
    """Compute one chunk, write its variables into its region, then mark its galaxies done."""
    import time

    t0 = time.time()
    block = lazy.ds.compute(scheduler="synchronous")
    region = {"galaxy": slice(start, stop)}
    data = block.drop_vars([v for v in block.coords if v != "galaxy"] + ["status", "done_at", "compute_seconds"],
                           errors="ignore")
    data = data.drop_vars("galaxy")
    for v in data.variables.values():
        v.encoding = {}
    data.to_zarr(path, region=region, mode="r+", zarr_format=3, consolidated=False)
    n = stop - start
    now = time.time()
    status = xr.Dataset({
        "compute_seconds": ("galaxy", np.full(n, now - t0, dtype=np.float64)),
        "done_at": ("galaxy", np.full(n, now, dtype=np.float64)),
    })
    status.to_zarr(path, region=region, mode="r+", zarr_format=3, consolidated=False)
    # the status flag goes last: a chunk killed part-way stays pending and is recomputed
    xr.Dataset({"status": ("galaxy", np.ones(n, dtype=np.uint8))}).to_zarr(
        path, region=region, mode="r+", zarr_format=3, consolidated=False)
    return n


def _encoding(ds: xr.Dataset, chunk: int) -> dict:
    enc = {}
    for name, var in ds.data_vars.items():
        if "galaxy" in var.dims:
            chunks = tuple(chunk if d == "galaxy" else var.sizes[d] for d in var.dims)
            enc[name] = {"chunks": chunks}
    return enc


def _check_writable(directory: Path, what: str):
    """Refuse early, with a clear message, where a write would fail part-way."""
    probe = directory / f".shapecube-write-probe-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise StoreError(f"{what}: {directory} is not writable ({err.strerror or err})") from err


def verify_store(path) -> list[int]:
    """Check every chunk marked done: each variable's chunk exists and decodes, and the
    stamps and truth are finite. Returns the start indices of the bad chunks (empty: healthy)."""
    import zarr

    path = Path(path)
    group, attrs = _check_shapecube_store(path)
    chunk = int(attrs["chunk"])
    status = np.asarray(group["status"][:])
    n = status.size
    bad = []
    names = [k for k, a in group.arrays() if k not in ("status",) and a.ndim >= 1 and a.shape[0] == n
             and k not in ("galaxy",)]
    must_be_finite = set(STAMP_VARIABLES) | {"mag", "size", "e_true", "g_true", "e_lensed"}
    for start in range(0, n, chunk):
        if not status[start]:
            continue
        k = start // chunk
        for name in names:
            arr = group[name]
            key = "/".join(["c", str(k)] + ["0"] * (arr.ndim - 1))
            # zarr skips chunks equal to the fill value (all-zero flags...): only the stamps
            # and the truth are sure to have a chunk file
            if name in must_be_finite and not (path / name / key).exists():
                bad.append(start)
                break
            try:
                block = np.asarray(arr[start : start + chunk])
            except Exception:  # undecodable chunk
                bad.append(start)
                break
            if name in must_be_finite and not np.isfinite(block).all():
                bad.append(start)
                break
    del zarr
    return bad


def check_store(ds: xr.Dataset, path) -> str:
    """Pre-flight of ``to_store`` without side effects: "new" (would be created), "resume" (a
    store of this same run) or a StoreError saying why the path cannot take this cube."""
    path = Path(path)
    attrs = _store_attrs(ds)
    if not path.exists():
        if not path.parent.exists():
            raise StoreError(f"cannot create {path}: folder {path.parent} does not exist")
        _check_writable(path.parent, f"cannot create {path}")
        return "new"
    from .config import attrs_diff

    group, stored = _check_shapecube_store(path)
    mine, theirs = _run_identity(attrs), _run_identity(stored)
    # configurations are compared setting by setting: the refusal names the dotted key
    diff = attrs_diff(mine, theirs, _RUN_KEYS) + (["chunk"] if stored.get("chunk") != attrs["chunk"] else [])
    if diff:
        raise StoreError(f"{path} holds a different run (differs in: {', '.join(diff)}); refusing to "
                         "overwrite it. Use the same arguments to resume, or another --store path.")
    missing = [v for v in ds.data_vars if v not in group]
    if missing:
        raise StoreError(f"{path} lacks variable(s) {', '.join(missing)} of this cube (written by another step?)")
    _check_writable(path, f"cannot resume {path}")
    return "resume"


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


def to_store(ds: xr.Dataset, path, scheduler=None, progress: bool = True, verify: bool = False) -> Path:
    """Write the lazy cube to a Zarr v3 store chunk by chunk; resume an interrupted run.

    A new store is created from the lazy cube (metadata only); an existing store must be a
    shapecube store of the same run (same seed, galaxy count, simulation and fit configuration),
    else StoreError and nothing is touched. Only chunks not marked done are computed.
    scheduler: "threads", "synchronous", "local" (a temporary process LocalCluster), a
    ``distributed.Client`` or its address; None follows dask's configured scheduler.
    """
    path = Path(path)
    attrs = _store_attrs(ds)
    chunk = attrs["chunk"]
    if check_store(ds, path) == "resume":
        status = np.asarray(_open_group(path)["status"][:])
        if verify:
            for start in verify_store(path):
                stop = min(start + chunk, status.size)
                status[start:stop] = 0  # marked pending in the store first, then recomputed below
                xr.Dataset({"status": ("galaxy", np.zeros(stop - start, dtype=np.uint8))}).to_zarr(
                    path, region={"galaxy": slice(start, stop)}, mode="r+", zarr_format=3, consolidated=False)
    else:
        template = ds.copy()
        template["status"] = xr.DataArray(
            np.zeros(ds.sizes["galaxy"], dtype=np.uint8), dims="galaxy",
            attrs={"long_name": "chunk write status", "units": "1", "flag_values": [0, 1], "flag_meanings": "pending done"})
        template["compute_seconds"] = xr.DataArray(np.full(ds.sizes["galaxy"], np.nan), dims="galaxy", attrs={
            "long_name": "wall time to compute and write this galaxy's chunk", "units": "s"})
        template["done_at"] = xr.DataArray(np.full(ds.sizes["galaxy"], np.nan), dims="galaxy", attrs={
            "long_name": "time this galaxy's chunk was written (Unix epoch)", "units": "s"})
        template.attrs = attrs
        try:
            template.to_zarr(path, mode="w-", compute=False, zarr_format=3, consolidated=False,
                             encoding=_encoding(template, chunk))
        except OSError as err:
            raise StoreError(f"cannot create {path}: {err}") from err
        status = np.zeros(ds.sizes["galaxy"], dtype=np.uint8)
    pending = [s for s in _chunk_slices(ds.sizes["galaxy"], chunk) if not status[s].all()]
    if pending:
        _run_chunks(ds, path, pending, scheduler, progress)
    return path


def _prepared_chunk(ds: xr.Dataset, sl: slice) -> _LazyChunk:
    """One chunk's lazy cube with its graph culled to that chunk (a few tens of kB to ship to a
    worker, instead of the whole run's graph and truth arrays)."""
    import dask

    (chunk,) = dask.optimize(ds.isel(galaxy=sl))
    return _LazyChunk(chunk)


def _run_chunks(ds: xr.Dataset, path: Path, pending: list, scheduler, progress: bool):
    """Compute and write the pending chunks, keeping a bounded number in flight.

    Chunks are prepared just in time and submitted as earlier ones finish, so the client's
    memory and the scheduler's task count stay flat whatever the number of galaxies.
    scheduler: "threads" (this process), "synchronous", "local" (a temporary LocalCluster of
    one single-threaded worker process per core: the fastest here, since emcee's Python loop
    holds the GIL; see benchmarks/RESULTS.md), a ``distributed.Client`` or a scheduler address;
    None follows dask's configured scheduler ("processes" -> "local"), else "threads".
    """
    import concurrent.futures as cf

    import dask
    from tqdm.auto import tqdm

    bar = tqdm(total=sum(s.stop - s.start for s in pending), unit="gal", desc="shapecube", disable=not progress,
               smoothing=0.05)
    todo = iter(pending)

    def submit(pool, sl):
        return pool.submit(_write_chunk, _prepared_chunk(ds, sl), str(path), sl.start, sl.stop)

    if scheduler is None:
        scheduler = {"processes": "local", "synchronous": "synchronous", "sync": "synchronous",
                     "single-threaded": "synchronous"}.get(dask.config.get("scheduler", None), "threads")
    if scheduler == "local":
        from distributed import Client, LocalCluster

        with LocalCluster(n_workers=os.cpu_count() or 1, threads_per_worker=1, processes=True,
                          dashboard_address=None, env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}) as cluster, \
                Client(cluster) as client:
            bar.close()
            return _run_chunks(ds, path, pending, client, progress)
    client = None
    if scheduler not in ("threads", "synchronous"):
        from distributed import Client

        client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    if scheduler == "synchronous":
        for sl in todo:
            bar.update(_write_chunk(_prepared_chunk(ds, sl), str(path), sl.start, sl.stop))
        bar.close()
        return
    if client is not None:
        from distributed import as_completed

        slots = 2 * max(1, sum(client.nthreads().values()))
        first = [client.submit(_write_chunk, _prepared_chunk(ds, sl), str(path), sl.start, sl.stop, pure=False)
                 for sl in _take(todo, slots)]
        done = as_completed(first)
        for fut in done:
            bar.update(fut.result())
            for sl in _take(todo, 1):
                done.add(client.submit(_write_chunk, _prepared_chunk(ds, sl), str(path), sl.start, sl.stop,
                                       pure=False))
        bar.close()
        return
    workers = os.cpu_count() or 1
    with cf.ThreadPoolExecutor(workers) as pool:
        running = {submit(pool, sl) for sl in _take(todo, 2 * workers)}
        while running:
            finished, running = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                bar.update(fut.result())
                running |= {submit(pool, sl) for sl in _take(todo, 1)}
    bar.close()


def _take(it, n: int) -> list:
    out = []
    for _ in range(n):
        try:
            out.append(next(it))
        except StopIteration:
            break
    return out


def open_cube(path) -> xr.Dataset:
    """Open a shapecube store lazily (dask-backed). Raises StoreError for foreign stores."""
    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path} does not exist")
    _check_shapecube_store(path)
    ds = xr.open_zarr(path, consolidated=False, zarr_format=3)
    return ds
