"""Deprecated alias of :mod:`afnc_torch.network.gfnn`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.network`` (the public names) or ``afnc_torch.network.gfnn``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .network.gfnn import *  # noqa: F403
from .network.gfnn import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.gfnn moved to afnc_torch.network.gfnn (import from afnc_torch.network); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
