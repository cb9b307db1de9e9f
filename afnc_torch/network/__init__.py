"""The G-FNN (eq. 3 and its rules): the module, its one regressor, optimiser tracking across rule edits.

- ``regressor.py``: eq. (3)'s regressor, the reference :func:`regressor_terms` (with its parts
  :func:`sq_distances`, :func:`firing_strengths`, :func:`tsk_terms`) and its fast forms
  (:func:`regressor_cpu`, :func:`gfnn_forward`, the matrix-product branch from :data:`MATMUL_PAIRS`), the
  widths helper :func:`exact_exp` and the fast paths' :func:`no_grad_fast`; imports nothing from the
  package.
- ``gfnn.py``: :class:`GFNN` (the ``nn.Module``: rules, evaluation, rule edits, loading),
  :class:`ResizeEvent`, :class:`RuleTable`.
- ``tracking.py``: GFNN's optimiser tracking across rule edits (a mixin) and the global optimiser step
  hooks; ``state_format.py``: GFNN's state-dict format (a mixin: version, validation, format 1).

Imports run regressor <- tracking <- gfnn and state_format <- gfnn; nothing here imports the rest of the
package. The mixins are GFNN's parts, not re-exported (import them from their modules).
"""

from importlib import import_module as _import_module

from .gfnn import *  # noqa: F403
from .regressor import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [name for _m in ("gfnn", "regressor") for name in _import_module(f"{__name__}.{_m}").__all__]
