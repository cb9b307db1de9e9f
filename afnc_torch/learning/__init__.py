"""G-FNN learning (spec section 2: cases A-D, ERR pruning, width adjustment, least-squares consequents).

Modules: :mod:`.config` (:class:`GFNNConfig`, the schedules and width rules), :mod:`.records`
(:class:`StepRecord`, :func:`case_counts`, :class:`RuleChurnWarning`), :mod:`.learner` (the algorithm,
:class:`GFNNLearner`), :mod:`.window` (its stored samples, window regressor and refit) and :mod:`.fast`
(its per-sample fast path). The package exports the user-facing names; the mixins and buffers of
``window`` and ``fast`` are the learner's own parts.
"""

from importlib import import_module as _import_module

from .config import *  # noqa: F403
from .learner import *  # noqa: F403
from .records import *  # noqa: F403

# the public names of each module (its __all__), so a name made public there is exported here too
__all__ = [
    name for _m in ("config", "learner", "records") for name in _import_module(f"{__name__}.{_m}").__all__
]
