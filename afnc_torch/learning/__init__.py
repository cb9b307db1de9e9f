"""G-FNN learning (spec section 2: cases A-D, ERR pruning, width adjustment, least-squares consequents).

Modules: :mod:`.config` (:class:`GFNNConfig`, the schedules and width rules), :mod:`.records`
(:class:`StepRecord`, :func:`case_counts`, :class:`RuleChurnWarning`), :mod:`.learner` (the algorithm,
:class:`GFNNLearner`), :mod:`.window` (its stored samples, window regressor and refit) and :mod:`.fast`
(its per-sample fast path). The package exports the user-facing names; the mixins and buffers of
``window`` and ``fast`` are the learner's own parts.
"""

from .config import CASES, SCHEDULES, WIDTH_RULES, GFNNConfig
from .learner import GFNNLearner
from .records import RuleChurnWarning, StepRecord, case_counts

__all__ = [
    "CASES",
    "GFNNConfig",
    "GFNNLearner",
    "RuleChurnWarning",
    "SCHEDULES",
    "StepRecord",
    "WIDTH_RULES",
    "case_counts",
]
