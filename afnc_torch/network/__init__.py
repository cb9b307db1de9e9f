"""The G-FNN (eq. 3 and its rules): the module, its one regressor, optimiser tracking across rule edits."""

from .gfnn import GFNN, MATMUL_PAIRS, ResizeEvent, RuleTable, gfnn_forward, no_grad_fast, regressor_cpu

__all__ = [
    "GFNN",
    "MATMUL_PAIRS",
    "ResizeEvent",
    "RuleTable",
    "gfnn_forward",
    "no_grad_fast",
    "regressor_cpu",
]
