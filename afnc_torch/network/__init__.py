"""The G-FNN (eq. 3 and its rules): the module, its one regressor, optimiser tracking across rule edits."""

from .gfnn import GFNN, ResizeEvent, RuleTable, gfnn_forward

__all__ = ["GFNN", "ResizeEvent", "RuleTable", "gfnn_forward"]
