"""afnc-torch: G-FNN online identification and adaptive fuzzy neural control (AFNC) in PyTorch.

The public API. Everything else in the package is an implementation detail.
"""

from ._version import __version__
from .adaptive import AdaptiveLaw, adaptive_law_step, lyap, projected_step, projected_step_factored
from .checkpoints import CheckpointError, export_model, load_checkpoint, load_model, resume, save_checkpoint
from .control import AFNC, AFNCConfig, InverseDynamicsController, PDController, RBFController
from .learning import GFNNConfig, GFNNLearner, RuleChurnWarning, StepRecord
from .network import GFNN, RuleTable
from .offline import (
    ExcitationConfig,
    FineTuneConfig,
    RefineConfig,
    RefineResult,
    TrainConfig,
    refine,
    train_inverse,
)
from .plants import INTEGRATORS, CompanionSystem, SerialArm, TwoLinkArm
from .sensing import ActuationConfig, Actuator, EventsConfig, Measurement, SensingConfig, sensing_preset
from .sim import (
    PopulationConfig,
    ReproduceConfig,
    RobotPopulationConfig,
    SimulationRecord,
    StopSimulation,
    evaluate_population,
    simulate,
)
from .studies import Task, TaskFamily, draw_tasks, run_task, run_tasks, summarize_tasks
from .trajectories import Disturbance, EllipseTrajectory, SumOfSines

__all__ = [
    "GFNN",
    "RuleTable",
    "GFNNConfig",
    "GFNNLearner",
    "StepRecord",
    "RuleChurnWarning",
    "CompanionSystem",
    "INTEGRATORS",
    "TwoLinkArm",
    "SerialArm",
    "Disturbance",
    "EllipseTrajectory",
    "SumOfSines",
    "CheckpointError",
    "export_model",
    "load_model",
    "save_checkpoint",
    "load_checkpoint",
    "resume",
    "ExcitationConfig",
    "FineTuneConfig",
    "TrainConfig",
    "train_inverse",
    "refine",
    "RefineConfig",
    "RefineResult",
    "PopulationConfig",
    "RobotPopulationConfig",
    "evaluate_population",
    "AdaptiveLaw",
    "adaptive_law_step",
    "projected_step",
    "projected_step_factored",
    "lyap",
    "AFNC",
    "AFNCConfig",
    "PDController",
    "InverseDynamicsController",
    "RBFController",
    "simulate",
    "SimulationRecord",
    "StopSimulation",
    "ReproduceConfig",
    "SensingConfig",
    "ActuationConfig",
    "EventsConfig",
    "Measurement",
    "Actuator",
    "sensing_preset",
    "Task",
    "TaskFamily",
    "draw_tasks",
    "run_task",
    "run_tasks",
    "summarize_tasks",
    "__version__",
]
