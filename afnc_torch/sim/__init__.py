"""The closed loop: simulate (records, logs nothing), the paper's experiment, population evaluation."""

from importlib import import_module as _import_module

from .evaluate import *  # noqa: F403
from .experiment import *  # noqa: F403
from .simulate import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [
    name
    for _m in ("evaluate", "experiment", "simulate")
    for name in _import_module(f"{__name__}.{_m}").__all__
]
