"""Deprecated alias of :mod:`afnc_torch.studies.tasks`.

The module moved there (issue 23: the package laid out in subpackages, docs/architecture.md). Import
from ``afnc_torch.studies`` (the public names) or ``afnc_torch.studies.tasks``; this alias re-exports
the public names (``__all__``) and warns on import.
"""

import warnings as _warnings

from .studies.tasks import *  # noqa: F403
from .studies.tasks import __all__  # noqa: F401

_warnings.warn(
    "afnc_torch.tasks moved to afnc_torch.studies.tasks (import from afnc_torch.studies); "
    "this alias will be removed in a later release",
    DeprecationWarning,
    stacklevel=2,
)
