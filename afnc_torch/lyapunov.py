"""Deprecated alias of :mod:`afnc_torch.adaptive.lyapunov`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.adaptive`` (the public names) or ``afnc_torch.adaptive.lyapunov``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .adaptive.lyapunov import *  # noqa: F403
from .adaptive.lyapunov import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.lyapunov moved to afnc_torch.adaptive.lyapunov (import from afnc_torch.adaptive); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
