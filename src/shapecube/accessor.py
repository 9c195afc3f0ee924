"""``ds.shapecube``: a thin accessor; every method looks up variables and delegates.

Following xarray's accessor rules: a cheap ``__init__``, no state (configuration lives in
``ds.attrs``), never an AttributeError in ``__init__``.
"""

from __future__ import annotations

import xarray as xr

__all__ = ["ShapecubeAccessor"]


class _PlotNamespace:
    def __init__(self, ds: xr.Dataset):
        self._ds = ds

    def figure(self, n: int, cal=None, cal_acc=None, ne=None, **kwargs):
        """The paper's figure ``n`` (1..6) as a matplotlib Figure (``shapecube.report.figures``); the
        calibrations and N_eff it needs are computed (``shapecube.analysis.headline.products``) unless given."""
        from shapecube.analysis.headline import products
        from shapecube.report.figures import FIGURE_INPUTS, figure

        need = FIGURE_INPUTS.get(n)
        if need != "ds" and {"cal": cal, "cal_acc": cal_acc, "ne": ne}.get(need, 0) is None:
            _, cal, cal_acc, ne = products(self._ds, cal, cal_acc, ne, need=(need,))
        return figure(self._ds, n, cal=cal, cal_acc=cal_acc, ne=ne, **kwargs)


@xr.register_dataset_accessor("shapecube")
class ShapecubeAccessor:
    def __init__(self, ds: xr.Dataset):
        self._ds = ds

    # --- fitting and storage --------------------------------------------------------------
    def fit(self, config=None, **kwargs) -> xr.Dataset:
        """Add the fit variables (lazy ``xr.map_blocks`` over galaxy chunks; ``shapecube.fit.cube``)."""
        from shapecube.fit.cube import fit_cube

        return fit_cube(self._ds, config=config, **kwargs)

    def to_store(self, path, **kwargs):
        """Write (or resume writing) the cube to a Zarr v3 store, region by region (``shapecube.store.write``)."""
        from shapecube.store.write import to_store

        return to_store(self._ds, path, **kwargs)

    def method(self, name: str) -> xr.Dataset:
        """The cube for one method: ``ds.sel({"method": name})``. (``ds.sel(method=name)`` does not
        do this: ``method`` is ``.sel``'s own interpolation keyword, and that call selects
        nothing, silently.)"""
        from shapecube.errors import CubeError

        methods = [str(m) for m in self._ds["method"].values] if "method" in self._ds.coords else []
        if name not in methods:
            raise CubeError(f"method {name!r} is not in this cube; its methods are: {', '.join(methods) or 'none'}")
        return self._ds.sel({"method": name})

    # --- calibration and effective number -----------------------------------------------
    def calibrate(self, grid: str = "precision", weights: str = "fitter", **kwargs) -> xr.Dataset:
        """Shear calibration over (mag_bin, size_bin, method): m, c, delta_e (``shapecube.analysis.calibration``)."""
        from shapecube.analysis.calibration import calibrate

        return calibrate(self._ds, grid=grid, weights=weights, **kwargs)

    def with_delta_e(self, cal: xr.Dataset) -> xr.Dataset:
        """Add the robust per-galaxy error ``delta_e`` from a calibration result."""
        from shapecube.analysis.calibration import with_delta_e

        return with_delta_e(self._ds, cal)

    def neff(self, snr_min: float = 10.0, **kwargs) -> xr.Dataset:
        """Effective number N_eff and N_tot per true-magnitude bin and method (``shapecube.analysis.neff``)."""
        from shapecube.analysis.neff import neff

        return neff(self._ds, snr_min=snr_min, **kwargs)

    def blending(self, by: str = "separation", **kwargs) -> xr.Dataset:
        """delta_e, m, c per bin of a blending variable and method, with bootstrap errors; the error
        inflation against an isolated ``reference`` cube (``shapecube.analysis.blends``)."""
        from shapecube.analysis.blends import blending

        return blending(self._ds, by=by, **kwargs)

    @property
    def plot(self) -> _PlotNamespace:
        return _PlotNamespace(self._ds)
