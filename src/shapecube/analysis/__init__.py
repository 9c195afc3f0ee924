"""Analysis (paper 2.3-2.4 and 3): the calibration grids and the one grid policy (``grids``), the
calibration kernels (``calibration_kernels``, numpy/numba) and their xarray layer
(``calibration``: ``calibrate``, ``with_delta_e``), bootstrap replicate weights
(``replicates``), the effective number (``neff``), the headline numbers with bootstrap errors
(``headline``), the convergence check (``convergence``: Gelman-Rubin) and the pending-galaxy
filter (``pending``)."""

from shapecube.analysis.calibration import calibrate, with_delta_e
from shapecube.analysis.grids import grid_edges

__all__ = ["calibrate", "grid_edges", "with_delta_e"]
