"""Offline inverse models: excitation data (``excitation``), batched training (``training``), refinement
(``refinement``), datasets (``datasets``). Imports run excitation <- training -> refinement (no cycle); the
chunked least squares both fit with is ``linalg.ChunkedLeastSquares`` (re-exported here)."""

from ..linalg import ChunkedLeastSquares
from .datasets import (
    DATASETS,
    Dataset,
    dsi_plant,
    dsi_reference,
    jang_grid,
    load_table,
    mackey_glass_delay,
    mackey_glass_discrete,
    mackey_glass_series,
)
from .excitation import (
    ExcitationConfig,
    ellipse_data,
    excitation_chunks,
    robot_excitation_chunks,
    robot_path_data,
)
from .refinement import RefineConfig, RefineResult, refine
from .training import (
    DEFAULT_EXCITATION,
    DEFAULT_REFINE,
    FineTuneConfig,
    TrainConfig,
    TrainResult,
    check_enough_pairs,
    default_gfnn_config,
    default_train_config,
    finetune,
    fit_consequents,
    learn_structure,
    num_parameters,
    robot_gfnn_config,
    torque_rms,
    torque_rmse,
    train_inverse,
)

__all__ = [
    "DATASETS",
    "Dataset",
    "dsi_plant",
    "dsi_reference",
    "jang_grid",
    "load_table",
    "mackey_glass_delay",
    "mackey_glass_discrete",
    "mackey_glass_series",
    "RefineConfig",
    "RefineResult",
    "refine",
    "ExcitationConfig",
    "FineTuneConfig",
    "TrainConfig",
    "TrainResult",
    "ChunkedLeastSquares",
    "excitation_chunks",
    "learn_structure",
    "fit_consequents",
    "check_enough_pairs",
    "num_parameters",
    "DEFAULT_EXCITATION",
    "DEFAULT_REFINE",
    "default_train_config",
    "torque_rms",
    "torque_rmse",
    "ellipse_data",
    "finetune",
    "train_inverse",
    "robot_excitation_chunks",
    "robot_path_data",
    "robot_gfnn_config",
    "default_gfnn_config",
]
