"""lar: active visual recognition on view grids (Jayaraman & Grauman, ECCV 2016)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lar")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.1.0"
