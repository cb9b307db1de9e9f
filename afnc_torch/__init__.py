"""afnc-torch: G-FNN online identification and adaptive fuzzy neural control (AFNC) in PyTorch.

The public API. Everything else in the package is an implementation detail.
"""

from importlib.metadata import PackageNotFoundError, version

from .checkpoints import CheckpointError, export_model, load_checkpoint, load_model, resume, save_checkpoint
from .evaluate import PopulationConfig, evaluate_population
from .gfnn import GFNN
from .learning import GFNNConfig, GFNNLearner, StepRecord
from .offline import ExcitationConfig, FineTuneConfig, TrainConfig, train_inverse
from .plants import INTEGRATORS, CompanionSystem, TwoLinkArm
from .trajectories import Disturbance, EllipseTrajectory, SumOfSines

try:
    __version__ = version("afnc-torch")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0"

__all__ = [
    "GFNN",
    "GFNNConfig",
    "GFNNLearner",
    "StepRecord",
    "CompanionSystem",
    "INTEGRATORS",
    "TwoLinkArm",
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
    "PopulationConfig",
    "evaluate_population",
    "__version__",
]
