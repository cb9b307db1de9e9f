"""Studies over many runs: task families, tuning (Optuna), spreading work (Dask)."""

from importlib import import_module as _import_module

from .cluster import *  # noqa: F403
from .tasks import *  # noqa: F403
from .tune import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [name for _m in ("cluster", "tasks", "tune") for name in _import_module(f"{__name__}.{_m}").__all__]
