"""Finished and pending galaxies: the analysis never silently runs on part of a run.

A cube opened from a store carries ``status`` (0 pending, 1 done). Pending galaxies read back
as fill values (NaN estimates, ``fit_flags = 0``), which would pass for good fits. So the
analysis calls (``calibrate``, ``neff``, ``shapecube report``) refuse a cube with pending
galaxies unless asked for a partial result, which is then computed on the finished galaxies
only and says so in its ``attrs["partial"]``.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from shapecube.errors import CubeError

__all__ = ["PARTIAL_ATTR", "finished_only", "pending_count"]

PARTIAL_ATTR = "partial"


def pending_count(ds: xr.Dataset) -> tuple[int, int]:
    """(pending, total) galaxies of a cube; (0, n) for a cube without ``status``."""
    n = int(ds.sizes.get("galaxy", 0))
    if "status" not in ds.variables:
        return 0, n
    done = np.asarray(ds["status"].values).astype(bool)
    return int((~done).sum()), n


def finished_only(ds: xr.Dataset, partial: bool = False, what: str = "this analysis",
                  option: str = "partial=True") -> xr.Dataset:
    """The cube itself if every galaxy is finished; else a StoreError-free refusal (CubeError)
    naming how many are pending, or with ``partial=True`` the finished galaxies only, marked in
    ``attrs["partial"]``. what: the refusal's subject (``"calibrate()"``, a store's path);
    option: how the caller asks for a partial result (``"partial=True"``, or ``"--partial"`` on
    the command line)."""
    if PARTIAL_ATTR in ds.attrs or "status" not in ds.variables:
        return ds
    pending, n = pending_count(ds)
    if pending == 0:
        return ds
    if not partial:
        raise CubeError(f"{what}: {pending:,} of {n:,} galaxies are still pending (the run is unfinished); finish it "
                        "(run `shapecube run` again with the same arguments), or ask for a partial result on the "
                        f"{n - pending:,} finished galaxies ({option})")
    done = np.flatnonzero(np.asarray(ds["status"].values).astype(bool))
    out = ds.isel(galaxy=done)
    out.attrs = dict(ds.attrs)
    out.attrs[PARTIAL_ATTR] = (f"PARTIAL: computed on the {n - pending:,} finished galaxies of {n:,} "
                               f"({pending:,} pending)")
    return out
