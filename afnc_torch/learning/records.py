"""What the G-FNN learner reports: the per-sample :class:`StepRecord` (spec §2.2: the case, the error and
distance criteria, the thresholds in force, the structure edits), :func:`case_counts` over a history, the
:class:`RuleChurnWarning` and its limits, and the version of the learner's state format.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from .config import CASES

__all__ = ["CHURN_EDITS", "CHURN_SPAN", "STATE_VERSION", "RuleChurnWarning", "StepRecord", "case_counts"]

STATE_VERSION = 1
# rule churn (see GFNNLearner._note_churn): this many rules both added and removed within CHURN_SPAN samples
CHURN_SPAN, CHURN_EDITS = 200, 20


class RuleChurnWarning(UserWarning):
    """The learner keeps adding and pruning rules (see
    :meth:`~afnc_torch.learning.learner.GFNNLearner.observe`)."""


@dataclasses.dataclass
class StepRecord:
    """What one :meth:`~afnc_torch.learning.learner.GFNNLearner.observe` call saw and did (never NaN).

    Attributes:
        k: 1-based index of the sample (N, samples seen including this one).
        case: "A", "B", "C" or "D" (spec §2.2), or "first" for the sample that created the first rule.
        error: e_k, the a-priori RMS error over outputs of this sample.
        md_min: the distance to the nearest rule before any edit (inf with no rules).
        nearest: index J of that rule before any edit (-1 with no rules).
        k_e, k_d, k_w: the thresholds and width factor in force.
        num_rules: u after the step.
        added: rules added (0 or 1). removed: rules removed (duplicate centre and pruned).
        widths_changed: whether case C changed any width of rule J.
        budget_full: case A found the rule budget (``max_rules``) full and added no rule.
    """

    k: int
    case: str
    error: float
    md_min: float
    nearest: int
    k_e: float
    k_d: float
    k_w: float
    num_rules: int
    added: int = 0
    removed: int = 0
    widths_changed: bool = False
    budget_full: bool = False

    @property
    def structure_changed(self) -> bool:
        """A rule was added, removed or reshaped (the AFNC's cue to re-take W(0))."""
        return bool(self.added or self.removed or self.widths_changed)


def case_counts(history: Sequence[StepRecord]) -> dict[str, int]:
    """How many samples of a history fell in each case A-D (the first sample counts in none)."""
    counts = dict.fromkeys(CASES, 0)
    for rec in history:
        if rec.case in counts:
            counts[rec.case] += 1
    return counts

