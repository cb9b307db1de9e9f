"""The adaptive law: eq. (14) rate, the projected step of eq. (17) and its kernels, P of eq. (15).

Modules: :mod:`.kernels` (the functional kernels of eqs. 14 and 17, the reference ``projected_step`` and its
NumPy and factored forms behind one dispatch), :mod:`.law` (``AdaptiveLaw``, the Optimizer over a G-FNN's
weight that calls them), :mod:`.lyapunov` (eq. 15's P and the matrices of eqs. 12-13).
"""

from .kernels import (
    CASE_NAMES,
    FactoredLawStep,
    LawStep,
    adaptive_law_rate,
    adaptive_law_step,
    fast_einsum,
    projected_step,
    projected_step_,
    projected_step_factored,
)
from .law import AdaptiveLaw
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
    "fast_einsum",
    "projected_step",
    "projected_step_",
    "projected_step_factored",
    "FactoredLawStep",
    "CASE_NAMES",
]
