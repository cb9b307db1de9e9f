"""Deprecated alias of :mod:`afnc_torch.offline.refinement`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.offline`` (the public names) or ``afnc_torch.offline.refinement``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .offline.refinement import *  # noqa: F403
from .offline.refinement import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.refinement moved to afnc_torch.offline.refinement (import from afnc_torch.offline); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
