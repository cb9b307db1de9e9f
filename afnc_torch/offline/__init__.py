"""Offline inverse models: excitation data (``excitation``), batched training (``training``), refinement
(``refinement``), datasets (``datasets``). Imports run excitation <- training -> refinement (no cycle); the
chunked least squares both fit with is ``linalg.ChunkedLeastSquares`` (re-exported here)."""

from importlib import import_module as _import_module

from ..linalg import ChunkedLeastSquares  # (the chunked least squares live with the others)
from .datasets import *  # noqa: F403
from .excitation import *  # noqa: F403
from .refinement import *  # noqa: F403
from .training import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [
    name
    for _m in ("datasets", "excitation", "refinement", "training")
    for name in _import_module(f"{__name__}.{_m}").__all__
] + ["ChunkedLeastSquares"]
