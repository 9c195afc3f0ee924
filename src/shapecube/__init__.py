"""shapecube: LSST-like x Euclid-like galaxy shape measurement synergies as one xarray cube.

Reproduces Schuhmann, Heymans & Zuntz (2019, MNRAS): simulate galaxies with GalSim, fit them
four ways (LSST alone, Euclid alone, catalogue combination, joint-pixel), calibrate shear bias
and precision, and report effective galaxy numbers.
"""

from shapecube import simd as _simd  # noqa: F401  (first: applies SHAPECUBE_SIMD_WIDTH before numba loads)

# isort: split
from shapecube import accessor as _accessor  # noqa: F401  (registers ds.shapecube)
from shapecube._version import __version__
from shapecube.analysis import convergence as validate  # noqa: E402  (sc.validate.gelman_rubin)
from shapecube.errors import CatalogueError, ConfigError, CubeError, ShapecubeError, StoreError
from shapecube.fit.config import FitConfig
from shapecube.schema import METHODS
from shapecube.sim.stamps import SimConfig, simulate
from shapecube.sim.survey import EUCLID, LSST, Survey
from shapecube.store.group import open_cube

__all__ = [
    "__version__",
    "METHODS",
    "LSST",
    "EUCLID",
    "Survey",
    "SimConfig",
    "FitConfig",
    "simulate",
    "open_cube",
    "validate",
    "ShapecubeError",
    "ConfigError",
    "CatalogueError",
    "CubeError",
    "StoreError",
]
