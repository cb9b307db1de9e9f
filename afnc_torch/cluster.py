"""Deprecated alias of :mod:`afnc_torch.studies.cluster`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.studies`` (the public names) or ``afnc_torch.studies.cluster``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .studies.cluster import *  # noqa: F403
from .studies.cluster import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.cluster moved to afnc_torch.studies.cluster (import from afnc_torch.studies); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
