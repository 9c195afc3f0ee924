"""The package version, from its installed metadata (a leaf module: imports nothing of shapecube)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("shapecube")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0+unknown"
