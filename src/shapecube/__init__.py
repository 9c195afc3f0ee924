"""shapecube: LSST-like x Euclid-like galaxy shape measurement synergies as one xarray cube.

Reproduces Schuhmann, Heymans & Zuntz (2019, MNRAS): simulate galaxies with GalSim, fit them
four ways (LSST alone, Euclid alone, catalogue combination, joint-pixel), calibrate shear bias
and precision, and report effective galaxy numbers.
"""

from . import simd as _simd  # noqa: F401  (first: applies SHAPECUBE_SIMD_WIDTH before numba loads)

# isort: split
from . import accessor as _accessor  # noqa: F401  (registers ds.shapecube)
from . import validate  # noqa: E402  (sc.validate.gelman_rubin)
from ._version import __version__
from .cube import METHODS, open_cube
from .errors import CatalogueError, ConfigError, CubeError, ShapecubeError, StoreError
from .fit import FitConfig
from .simulate import SimConfig, simulate
from .survey import EUCLID, LSST, Survey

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
