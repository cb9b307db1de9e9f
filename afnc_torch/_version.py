"""The installed distribution's version (``afnc_torch.__version__``); "0.0.0" from a source tree."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("afnc-torch")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0"

__all__ = ["__version__"]
