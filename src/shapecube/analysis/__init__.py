"""Analysis (paper 2.3-2.4 and 3): the calibration grids and the one grid policy (``grids``), the
calibration kernels (``calibration_kernels``, numpy/numba) and their xarray layer
(``calibration``: ``calibrate``, ``with_delta_e``), bootstrap replicate weights
(``replicates``), the effective number (``neff``), the headline numbers with bootstrap errors
(``headline``), the convergence check (``convergence``: Gelman-Rubin) and the pending-galaxy
filter (``pending``)."""

import importlib as _importlib

#: public name -> the module of this package that defines it, imported on first use (PEP 562):
#: importing ``shapecube`` (which needs a module of this package) does not pull in flox and numba
#: dispatch tables that only the calibration uses
_PUBLIC = {"calibrate": "calibration", "with_delta_e": "calibration", "grid_edges": "grids"}
__all__ = sorted(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(_importlib.import_module(f"{__name__}.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
