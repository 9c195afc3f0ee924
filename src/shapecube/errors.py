"""shapecube's own error types: every refusal names the problem."""


class ShapecubeError(Exception):
    """Base class of all shapecube errors."""


class ConfigError(ShapecubeError, ValueError):
    """An invalid configuration value (survey, fit or run settings)."""


class CatalogueError(ShapecubeError, ValueError):
    """An input catalogue that is missing, unreadable or lacks required columns."""


class CubeError(ShapecubeError, ValueError):
    """A Dataset that is not a valid shapecube cube (missing variable, wrong dims...)."""


class StoreError(ShapecubeError, OSError):
    """A Zarr store that is foreign, corrupted, read-only or holds a different run."""


class ClusterError(ShapecubeError, RuntimeError):
    """A dask scheduler that cannot be reached or used."""
