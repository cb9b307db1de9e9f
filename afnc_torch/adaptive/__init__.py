"""The adaptive law: eq. (14) rate, the projected step of eq. (17) and its kernels, P of eq. (15)."""

from .law import (
    CASE_NAMES,
    AdaptiveLaw,
    FactoredLawStep,
    LawStep,
    adaptive_law_rate,
    adaptive_law_step,
    projected_step,
    projected_step_factored,
)
from .lyapunov import companion_matrix, input_matrix, is_hurwitz, lyap

__all__ = [
    "lyap",
    "is_hurwitz",
    "companion_matrix",
    "input_matrix",
    "AdaptiveLaw",
    "LawStep",
    "adaptive_law_rate",
    "adaptive_law_step",
    "projected_step",
    "projected_step_factored",
    "FactoredLawStep",
    "CASE_NAMES",
]
