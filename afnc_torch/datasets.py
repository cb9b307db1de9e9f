"""Deprecated alias of :mod:`afnc_torch.offline.datasets`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.offline`` (the public names) or ``afnc_torch.offline.datasets``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .offline.datasets import *  # noqa: F403
from .offline.datasets import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.datasets moved to afnc_torch.offline.datasets (import from afnc_torch.offline); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
