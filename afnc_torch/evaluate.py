"""Deprecated alias of :mod:`afnc_torch.sim.evaluate`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.sim`` (the public names) or ``afnc_torch.sim.evaluate``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .sim.evaluate import *  # noqa: F403
from .sim.evaluate import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.evaluate moved to afnc_torch.sim.evaluate (import from afnc_torch.sim); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
