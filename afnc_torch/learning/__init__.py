"""G-FNN learning (spec: cases A-D, ERR pruning, width adjustment, least-squares consequents)."""

from .learner import (
    CASES,
    SCHEDULES,
    WIDTH_RULES,
    GFNNConfig,
    GFNNLearner,
    RuleChurnWarning,
    StepRecord,
    case_counts,
)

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
