"""Offline inverse-model training from many simulated arms (paper eq. 2: z_bar -> u).

The G-FNN learns the arm's inverse dynamics u = Omega(z_bar), z_bar = [q; q'; q''] (paper eq. 2, spec §5),
from what simulated plants do under exciting motions. Everything streams in chunks, so memory stays
bounded whatever the number of arms and the duration:

1. **Data** (``excitation.py``: :func:`excitation_chunks`, :func:`robot_excitation_chunks`): B arms at
   once, each following its own exciting motion; every ``record_every`` steps each arm gives one pair
   (z_bar, tau). The generator is a pure function of the config (its seed), so a second pass re-simulates
   the same data instead of storing it.
2. **Structure** (:func:`learn_structure`): the G-FNN algorithm (spec §2, :class:`GFNNLearner`) runs over a
   stream of ``structure_samples`` pairs drawn uniformly from all chunks.
3. **Consequents** (:func:`fit_consequents`): least squares over *all* data, the regressor of each chunk
   folded into a running QR factor, then solved once by the project's solver
   (:class:`afnc_torch.linalg.ChunkedLeastSquares`, :func:`afnc_torch.linalg.lstsq`).
4. **Evaluation** (:func:`torque_rmse`): torque RMSE per joint on held-out trajectories (another seed) and
   on the paper's ellipse (desired z_bar_d and the torque the arm needs there, with the training data's
   disturbance).
5. **Fine-tune** (:func:`finetune`): the same structure trained by gradient descent (a torch optimiser
   through autograd, :func:`afnc_torch.network.gfnn_forward`) on the same batched data, for comparison with
   least squares; either the consequents alone or centres, widths and consequents.

6. **Refinement** (optional, ``refinement.py``): the hybrid refinement of the least-squares model.

:func:`train_inverse` runs the pipeline. Library code: returns records, logs nothing. A ``callback(stage,
done, total, info)`` reports progress.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from ..learning import GFNNConfig, GFNNLearner
from ..linalg import ChunkedLeastSquares
from ..network import GFNN, gfnn_forward
from .excitation import (
    ExcitationConfig,
    ellipse_data,
    excitation_chunks,
    robot_excitation_chunks,
    robot_path_data,
)
from .refinement import RefineConfig, refine

__all__ = [
    "FineTuneConfig",
    "TrainConfig",
    "TrainResult",
    "learn_structure",
    "fit_consequents",
    "check_enough_pairs",
    "num_parameters",
    "DEFAULT_EXCITATION",
    "DEFAULT_REFINE",
    "default_train_config",
    "torque_rms",
    "torque_rmse",
    "finetune",
    "train_inverse",
    "robot_gfnn_config",
    "default_gfnn_config",
]

Callback = Callable[[str, int, int, dict], None]


# ---------------------------------------------------------------------------------------------- configs
@dataclasses.dataclass
class FineTuneConfig:
    """Gradient-descent fine-tune of a fixed structure (:func:`finetune`).

    Attributes:
        params: "weights" (consequents only: the least-squares problem, solved by gradients) or "all"
            (centres, log-widths and consequents).
        init: "ls" (start from the least-squares consequents) or "zeros".
        optimizer: a key of :data:`OPTIMIZERS`.
        lr: learning rate. epochs: passes over the data. batch_size: samples per step.
        seed: minibatch shuffling.
    """

    params: str = "all"
    init: str = "ls"
    optimizer: str = "adam"
    lr: float = 3e-3
    epochs: int = 3
    batch_size: int = 4096
    seed: int = 0

    def __post_init__(self) -> None:
        if self.params not in ("weights", "all"):
            raise ValueError(f"FineTuneConfig.params must be 'weights' or 'all', got {self.params!r}")
        if self.init not in ("ls", "zeros"):
            raise ValueError(f"FineTuneConfig.init must be 'ls' or 'zeros', got {self.init!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown optimizer {self.optimizer!r}; choose from {sorted(OPTIMIZERS)}")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0):
            raise ValueError(f"FineTuneConfig.lr must be > 0, got {self.lr!r}")
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"FineTuneConfig.{name} must be a positive int, got {v!r}")


OPTIMIZERS: dict[str, Callable[..., torch.optim.Optimizer]] = {
    "adam": torch.optim.Adam,
    "sgd": torch.optim.SGD,
    "lbfgs": torch.optim.LBFGS,
}


def default_gfnn_config(excitation: ExcitationConfig, **overrides) -> GFNNConfig:
    """G-FNN parameters for the arm's inverse model (inputs scaled to [-1, 1], thresholds in Nm)."""
    kw: dict[str, Any] = dict(
        schedule="exponential", e_max=60.0, e_min=6.0, beta=0.998, gamma=0.998, k_w=0.95,
        eps_min=0.5, eps_max=0.8, k_overlap=6.0, k_mf=0.3, k_err=1e-3,
        consequents="recursive", window=150, forgetting=1.0, lstsq="minnorm",
        input_range=excitation.input_range(), scale_inputs=True, max_rules=20,
        prune_underdetermined=True, first_rule_regressor="standard",
        rls_refit=False,  # plain RLS, as the shipped model was trained (GFNNConfig's default is the refit)
    )
    kw.update(overrides)
    return GFNNConfig(**kw)


@dataclasses.dataclass
class TrainConfig:
    """Everything :func:`train_inverse` does; saved with ``asdict`` into the model card.

    Attributes:
        excitation: the training data. heldout: the held-out data (another seed).
        gfnn: :class:`GFNNConfig` fields as a dict (None: :func:`default_gfnn_config`).
        structure_samples: pairs streamed through the structure learning.
        lstsq: "minnorm" or "basic" for the final least squares. ridge: Tikhonov term (>= 0) on the
            consequents, in the units of Phi^T Phi.
        finetune: None for no gradient fine-tune.
        refine: None, or :class:`~afnc_torch.offline.RefineConfig` fields as a dict: after the least squares,
            the hybrid refinement (:func:`afnc_torch.refine`) of the exported model, streamed over the
            training data, with early stopping on ``validation``.
        validation: the refinement's validation data (a seed of its own; not the held-out data, which
            stays unseen by every choice).
        normalize: the G-FNN's output normalisation (spec §1; must match the network it warm-starts).
        dtype: "float32" or "float64" for learning (the export keeps it).
        joint_scaling: "auto" (a robot: "path_rms"; the paper's arm: "none", its recipe as it was),
            "none", or "path_rms": every stage (structure, least squares, refinement, fine-tune) learns
            each joint's torque divided by its RMS on the robot's nominal path (one period), so that the
            learner's error criterion and the refinement's loss weigh each joint's relative error alike
            (the held-out target is per joint, % of each joint's RMS torque); e_max, e_min are then in
            those units (the two-link defaults over the two-link arm's RMS torque norm,
            :data:`TWO_LINK_PATH_RMS`). The exported model and the learner's window are in N m again
            (the consequents times the scale: the same model).
    """

    excitation: ExcitationConfig = dataclasses.field(default_factory=ExcitationConfig)
    heldout: ExcitationConfig = dataclasses.field(
        default_factory=lambda: ExcitationConfig(arms=64, duration=4.0, seed=12345)
    )
    gfnn: dict[str, Any] | None = None
    structure_samples: int = 2000
    lstsq: str = "minnorm"
    ridge: float = 1e-6
    finetune: FineTuneConfig | None = dataclasses.field(default_factory=FineTuneConfig)
    refine: dict[str, Any] | None = None
    validation: ExcitationConfig = dataclasses.field(
        default_factory=lambda: ExcitationConfig(arms=16, duration=4.0, seed=777)
    )
    normalize: bool = False
    dtype: str = "float64"
    joint_scaling: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.excitation, dict):
            self.excitation = ExcitationConfig(**self.excitation)
        if isinstance(self.heldout, dict):
            self.heldout = ExcitationConfig(**self.heldout)
        if isinstance(self.finetune, dict):
            self.finetune = FineTuneConfig(**self.finetune)
        if isinstance(self.validation, dict):
            self.validation = ExcitationConfig(**self.validation)
        if self.refine is not None:
            if not isinstance(self.refine, dict):
                raise ValueError("refine must be a dict of RefineConfig fields or None")
            RefineConfig(**self.refine)  # validates
        if isinstance(self.structure_samples, bool) or not isinstance(self.structure_samples, int) \
                or self.structure_samples < 1:
            raise ValueError(f"structure_samples must be a positive int, got {self.structure_samples!r}")
        if not (isinstance(self.ridge, (int, float)) and self.ridge >= 0):
            raise ValueError(f"ridge must be >= 0, got {self.ridge!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.joint_scaling not in JOINT_SCALINGS:
            raise ValueError(f"joint_scaling must be one of {JOINT_SCALINGS}, got {self.joint_scaling!r}")
        self.gfnn_config()  # validates

    def gfnn_config(self) -> GFNNConfig:
        base = dataclasses.asdict(default_gfnn_config(self.excitation))
        base.update(self.gfnn or {})
        return GFNNConfig.from_dict(base)

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)


#: the excitation of the default ``afnc train-inverse`` (the shipped ``models/two_link_inverse``, issue
#: 12's second pass): every arm on an ellipse of the task family (the paper's amplitudes times U[0.6, 1.2]
#: per joint, ``afnc tasks``) plus a random sum of sines within 10 % of the bounds, on the URDF's nominal
#: arm, without disturbance: the pairs are then exactly the arm's inverse dynamics, a function of z_bar
#: (the disturbance of a task is not, and is left to the online learner)
#: the values of ``TrainConfig.joint_scaling``
JOINT_SCALINGS = ("auto", "none", "path_rms")
#: the paper's arm's torque on its nominal path (the ellipse, no disturbance), RMS over time and over its two
#: joints (N m): ``torque_rms(ellipse_data())`` = (217.96, 87.68) N m; the unit that maps its thresholds
#: e_max, e_min onto a robot's scaled torques (tests/test_offline_robot.py checks it)
TWO_LINK_PATH_RMS = 166.1246219328062

DEFAULT_EXCITATION: dict[str, Any] = {"task_arms": 1.0, "task_amplitude": (0.6, 1.2), "disturbance": 0.0}
#: the hybrid refinement of the default ``afnc train-inverse`` (least squares alone reaches about 7 % of
#: the RMS torque with the G-FNN's 11 rules; 60 refinement epochs about 1-2 %, docs/offline.md)
DEFAULT_REFINE: dict[str, Any] = {"epochs": 60, "lr": 1e-3, "batch_size": 1024, "patience": 10,
                                  "ridge": 1e-6}


def default_train_config() -> TrainConfig:
    """The :class:`TrainConfig` of the default ``afnc train-inverse`` (the shipped model's recipe):
    :data:`DEFAULT_EXCITATION` for the training, held-out and validation data (each its own seed),
    :data:`DEFAULT_REFINE`, no gradient fine-tune. ``TrainConfig()`` itself keeps the library's plain
    defaults (generic arms over the whole box, least squares alone, the GD fine-tune for comparison)."""
    base = TrainConfig()
    return TrainConfig(
        excitation=ExcitationConfig(**{**dataclasses.asdict(base.excitation), **DEFAULT_EXCITATION}),
        heldout=ExcitationConfig(**{**dataclasses.asdict(base.heldout), **DEFAULT_EXCITATION}),
        validation=ExcitationConfig(**{**dataclasses.asdict(base.validation), **DEFAULT_EXCITATION}),
        refine=dict(DEFAULT_REFINE), finetune=None,
    )


def num_parameters(model: GFNN) -> int:
    """Every trainable number of the network: centres and widths (u, r) each and consequents (u, p, s)."""
    return sum(p.numel() for p in (model.centers, model.log_widths, model.weight))


def check_enough_pairs(model: GFNN, num_pairs: int) -> None:
    """Refuse to train a model from fewer (input, target) pairs than it has parameters (every pair gives
    s equations, but fewer pairs than unknowns is an under-determined fit that only memorises).

    Raises:
        ValueError: with the counts and what to change.
    """
    n = num_parameters(model)
    if num_pairs < n:
        u, r, ps = model.num_rules, model.in_features, model.num_terms * model.out_features
        raise ValueError(
            f"{num_pairs} training pairs are fewer than the model's {n} parameters ({u} rules x ({r} centres "
            f"+ {r} widths + {ps} consequents)): simulate more data (more arms, a longer duration) or allow "
            "fewer rules (--max-rules)"
        )


def fit_consequents(model: GFNN, chunks, *, mode: str = "minnorm", ridge: float = 0.0,
                    callback: Callback | None = None) -> dict:
    """Least squares of the consequents W (eq. 3) over all chunks, the structure fixed; sets
    ``model.weight``. Returns {"rows", "train_rmse" (s,) list}."""
    u, p, s = model.weight.shape
    ls = ChunkedLeastSquares(u * p, s, ridge=ridge, dtype=torch.float64, device=model.centers.device)
    with torch.no_grad():
        for i, (x, t) in enumerate(chunks):
            ls.add(model.regressor(x.to(model.centers.dtype)).double(), t.double())
            if callback:
                callback("least_squares", i + 1, -1, {"rows": ls.num_rows})
        W = ls.solve(mode)
        model.weight.copy_(W.view(u, p, s).to(model.weight.dtype))
    return {"rows": ls.num_rows, "train_rmse": ls.residual_rms(W).tolist()}


# ---------------------------------------------------------------------------------------------- structure
#: up to this many pairs, the structure sample is ``randperm(total)[:keep]`` (as every model trained
#: before arm groups drew it, so their configs reproduce them); above it, Floyd's algorithm draws the
#: same kind of sample (``keep`` distinct indices, uniform) in memory O(keep) instead of O(total).
EXACT_SELECTION_MAX = 2**21


def _choose(total: int, keep: int, g: torch.Generator, exact_max: int | None = None) -> Tensor:
    """``keep`` distinct indices in [0, total), uniformly at random, sorted (int64)."""
    if total <= (EXACT_SELECTION_MAX if exact_max is None else exact_max):
        return torch.randperm(total, generator=g)[:keep].sort().values
    # Floyd (Bentley & Floyd 1987): for j = total - keep .. total - 1 pick t in [0, j]; take j if t is taken
    draws = (torch.rand(keep, generator=g, dtype=torch.float64)
             * torch.arange(total - keep + 1, total + 1, dtype=torch.float64)).long().tolist()
    taken: set[int] = set()
    for j, t in zip(range(total - keep, total), draws):
        t = min(t, j)  # guard the float rounding of rand * (j + 1)
        taken.add(j if t in taken else t)
    return torch.tensor(sorted(taken), dtype=torch.long)


def learn_structure(
    model: GFNN,
    config: GFNNConfig,
    chunks,
    num_samples: int,
    total_samples: int,
    *,
    seed: int = 0,
    callback: Callback | None = None,
) -> tuple[GFNNLearner, dict]:
    """Run the G-FNN algorithm (spec §2) over ``num_samples`` pairs drawn uniformly from the chunks.

    Args:
        chunks: an iterable of (x, t) chunks holding ``total_samples`` pairs in all.
    Returns:
        (learner, info) with info = {"samples", "rules", "cases", "rules_over_samples"}.
    """
    g = torch.Generator().manual_seed(seed)
    keep = max(1, min(num_samples, total_samples))
    chosen = _choose(total_samples, keep, g)
    picked_x, picked_t, start = [], [], 0
    for x, t in chunks:
        n = x.shape[0]
        lo, hi = torch.searchsorted(chosen, torch.tensor([start, start + n]))
        idx = chosen[lo:hi] - start
        picked_x.append(x[idx])
        picked_t.append(t[idx])
        start += n
    X, T = torch.cat(picked_x), torch.cat(picked_t)
    order = torch.randperm(X.shape[0], generator=g)  # interleave arms and times
    X, T = X[order].to(model.centers.dtype), T[order].to(model.centers.dtype)
    learner = GFNNLearner(model, config)

    def progress(i, n, rec):
        if callback and (i % 50 == 0 or i == n):
            callback("structure", i, n, {"rules": rec.num_rules, "error": rec.error})

    history = learner.fit(X, T, progress=progress)
    cases = {c: 0 for c in "ABCD"}
    for rec in history:
        if rec.case in cases:
            cases[rec.case] += 1
    rules = [rec.num_rules for rec in history]
    return learner, {"samples": len(history), "rules": model.num_rules, "cases": cases,
                     "rules_over_samples": rules}


# ---------------------------------------------------------------------------------------------- metrics
def _rms_per_joint(chunks, residual: Callable[[Tensor, Tensor], Tensor]) -> list[float]:
    """sqrt(mean over all rows of residual(x, t)^2) per column, over (x, t) chunks (or one (x, t) pair),
    accumulated in float64 chunk by chunk."""
    if isinstance(chunks, tuple) and len(chunks) == 2 and isinstance(chunks[0], Tensor):
        chunks = [chunks]
    sq, n = None, 0
    with torch.no_grad():
        for x, t in chunks:
            e = residual(x, t).double().square().sum(0)
            sq = e if sq is None else sq + e
            n += x.shape[0]
    return (sq / max(n, 1)).sqrt().tolist()


def torque_rmse(model: GFNN, chunks) -> list[float]:
    """Torque RMSE per joint (Nm) of the model over (x, tau) chunks (or one (x, tau) pair)."""
    dtype = model.centers.dtype
    return _rms_per_joint(chunks, lambda x, t: model(x.to(dtype)) - t.to(dtype))


def torque_rms(chunks) -> list[float]:
    """RMS of the torque per joint (Nm) over (x, tau) chunks (or one (x, tau) pair): the scale of
    :func:`torque_rmse` (a model's relative error is rmse / rms)."""
    return _rms_per_joint(chunks, lambda x, t: t)


# ---------------------------------------------------------------------------------------------- fine-tune
def finetune(
    model: GFNN,
    chunks_fn: Callable[[], Any],
    config: FineTuneConfig,
    *,
    callback: Callback | None = None,
) -> dict:
    """Gradient-descent training of a fixed structure on streamed data; edits ``model`` in place.

    The loss is the mean squared torque error (Nm^2) over a minibatch; the graph runs through
    :func:`~afnc_torch.network.gfnn_forward`, so with ``params="all"`` centres and widths (as log-widths, so
    they stay positive) move too. ``chunks_fn()`` must return a fresh iterable of (x, tau) chunks (one
    epoch); each chunk is shuffled and cut into minibatches.

    Returns:
        {"steps", "loss" (per-step list), "seconds"}.
    """
    if config.init == "zeros":
        with torch.no_grad():
            model.weight.zero_()
    centers = model.centers.detach().clone().requires_grad_(config.params == "all")
    log_w = model.widths.detach().log().requires_grad_(config.params == "all")
    weight = model.weight.detach().clone().requires_grad_(True)
    params = [weight] + ([centers, log_w] if config.params == "all" else [])
    opt = OPTIMIZERS[config.optimizer](params, lr=config.lr)
    g = torch.Generator().manual_seed(config.seed)
    losses: list[float] = []
    t0 = time.perf_counter()
    step = 0
    for epoch in range(config.epochs):
        for x, t in chunks_fn():
            x = model.scale_input(x.to(model.centers.dtype))
            t = t.to(model.centers.dtype)
            perm = torch.randperm(x.shape[0], generator=g)
            for b in range(0, x.shape[0], config.batch_size):
                idx = perm[b : b + config.batch_size]
                xb, tb = x[idx], t[idx]

                def closure(xb=xb, tb=tb):
                    opt.zero_grad()
                    y = gfnn_forward(xb, centers, log_w.exp(), weight, order=model.order,
                                     normalize=model.normalize)
                    loss = (y - tb).square().sum(-1).mean()
                    loss.backward()
                    return loss

                loss = opt.step(closure)
                losses.append(float(loss.detach()))
                step += 1
                if callback and step % 20 == 0:
                    callback("finetune", step, -1, {"loss": losses[-1], "epoch": epoch})
    with torch.no_grad():
        model.weight.copy_(weight)
        if config.params == "all":
            model.centers.copy_(centers)
            model.widths.copy_(log_w.exp())
    return {"steps": step, "loss": losses, "seconds": time.perf_counter() - t0}


# ---------------------------------------------------------------------------------------------- pipeline
def _reporting(it, total: int, name: str, callback: Callback):
    callback("data", 0, total, {"pass": name})
    done = 0
    for x, t in it:
        yield x, t
        done += x.shape[0]
        callback("data", done, total, {"pass": name})


@dataclasses.dataclass
class TrainResult:
    """What :func:`train_inverse` returns.

    Attributes:
        model: the least-squares model (structure from the G-FNN algorithm, consequents by LS).
        learner: the learner after structure learning (its state goes into a resume file).
        finetuned: a copy of the model fine-tuned by gradient descent (None without fine-tune).
        metrics: torque RMSE per joint (Nm) for each model on training, held-out and ellipse data (the
            ellipse with the training data's disturbance),
            rule count, sample counts and timings.
        structure: the structure-learning record (rules over samples, case counts).
        finetune_history: the fine-tune's loss per step.
    """

    model: GFNN
    learner: GFNNLearner
    finetuned: GFNN | None
    metrics: dict[str, Any]
    structure: dict[str, Any]
    finetune_history: dict[str, Any] | None


def joint_scale(config: TrainConfig, robot, dtype=torch.float64) -> Tensor | None:
    """The per-joint scale of ``config.joint_scaling`` (see :class:`TrainConfig`): each joint's RMS torque
    on the robot's nominal path (m,), or None (no scaling: "none", or "auto" for the paper's arm)."""
    mode = config.joint_scaling
    if mode == "none" or (mode == "auto" and robot is None):
        return None
    if robot is None:
        raise ValueError('joint_scaling="path_rms" needs a robot (the paper\'s arm trains unscaled)')
    from .excitation import robot_path_data

    _, tau = robot_path_data(robot, dtype=dtype)
    scale = tau.square().mean(0).sqrt()
    if not bool((scale > 0).all()):
        raise ValueError(f"a joint has no torque on the nominal path (RMS {scale.tolist()}): it cannot be "
                         "scaled; use joint_scaling='none'")
    return scale


@torch.no_grad()
def _unscale(model: GFNN, scale: Tensor) -> None:
    """A network learnt on torques / scale made the network of the torques: its consequents (u, p, s) times
    the scale per output (the output is linear in them, with or without normalisation)."""
    model.weight.mul_(scale.to(model.weight.dtype))


def robot_gfnn_config(config: TrainConfig, robot) -> GFNNConfig:
    """The G-FNN parameters of :func:`train_inverse` on a robot: ``config.gfnn_config()`` with the input
    range of the AFNC on that config (``experiment.input_range_of``: pose +- 1.2 A, +- 1.2 A w,
    +- 1.2 A w^2) and e_max, e_min times the robot config's threshold factor (its ``afnc.gfnn.e_max`` /
    the default's: |tau_bar| / |tau_bar| of the two-link arm)."""
    from ..sim.experiment import DEFAULT_GFNN, input_range_of

    gcfg = config.gfnn_config()
    if joint_scale(config, robot) is not None:  # (thresholds in units of each joint's path RMS torque)
        ratio = 1.0 / TWO_LINK_PATH_RMS
    else:
        ratio = float(robot.afnc.gfnn["e_max"]) / DEFAULT_GFNN["e_max"]
    return dataclasses.replace(gcfg, input_range=tuple(tuple(v) for v in input_range_of(robot)),
                               e_max=gcfg.e_max * ratio, e_min=gcfg.e_min * ratio)


def train_inverse(config: TrainConfig, *, plant=None, callback: Callback | None = None,
                  robot=None) -> TrainResult:
    """The offline pipeline: simulate, learn the structure, least squares over all data, evaluate,
    optionally fine-tune by gradient descent (see the module docstring).

    ``robot``: None (the two-link arm), or a robot config (``experiment.robot_config``): the data are
    :func:`robot_excitation_chunks` (the robot's family paths, the nominal arm's exact torque), the
    network has 3m inputs and m outputs, its input range is the AFNC's for that config (the path's
    pose +- 1.2 A, ...) and its error thresholds e_max, e_min are scaled by the robot config's factor
    (its ``afnc.gfnn.e_max`` / the default's); the metrics' "ellipse" entries are one period of the
    robot's nominal path (:func:`robot_path_data`)."""
    dtype = config.torch_dtype
    exc, held = config.excitation, config.heldout
    gcfg = config.gfnn_config()
    timings = {}
    if robot is not None:
        if plant is not None:
            raise ValueError("train_inverse takes plant or robot, not both")
        gcfg = robot_gfnn_config(config, robot)
    scale = joint_scale(config, robot, dtype)  # (m,) or None: the torques each stage learns are tau / scale

    def source(cfg):
        if robot is not None:
            it = robot_excitation_chunks(robot, cfg, dtype=dtype)
            return it if scale is None else ((x, t / scale.to(t.dtype)) for x, t in it)
        return excitation_chunks(cfg, plant=plant, dtype=dtype)

    def rmse(net, data):  # the torque RMSE per joint in N m (of the scaled model on scaled data: times scale)
        e = torque_rmse(net, data)
        return e if scale is None else [v * float(c) for v, c in zip(e, scale)]

    def chunks(cfg=exc, name=None):
        """A fresh pass over the simulated data; with ``name``, reported as callback("data", pairs done,
        pairs in all, {"pass": name}) after every chunk (0 before the first)."""
        it = source(cfg)
        return it if callback is None or name is None else _reporting(it, cfg.num_samples, name, callback)

    m = 2 if robot is None else len(robot.trajectory.amplitude)
    model = GFNN(3 * m, m, normalize=config.normalize, dtype=dtype)
    t0 = time.perf_counter()
    learner, structure = learn_structure(model, gcfg, chunks(name="structure sample"),
                                         config.structure_samples, exc.num_samples, seed=exc.seed,
                                         callback=callback)
    timings["structure_s"] = time.perf_counter() - t0
    check_enough_pairs(model, exc.num_samples)
    t0 = time.perf_counter()
    ls = fit_consequents(model, chunks(name="least squares"), mode=config.lstsq, ridge=config.ridge)
    timings["least_squares_s"] = time.perf_counter() - t0
    held_data = list(source(held) if robot is not None else excitation_chunks(held, plant=None, dtype=dtype))
    ellipse = (robot_path_data(robot, dtype=dtype) if robot is not None
               else ellipse_data(disturbance=exc.disturbance, dtype=dtype))
    if scale is not None:
        ellipse = (ellipse[0], ellipse[1] / scale.to(ellipse[1].dtype))
    metrics: dict[str, Any] = {
        "rules": model.num_rules,
        "train_samples": ls["rows"],
        "heldout_samples": sum(x.shape[0] for x, _ in held_data),
        "ellipse_disturbance": exc.disturbance,
        "least_squares": {
            "train_rmse": ls["train_rmse"],
            "heldout_rmse": rmse(model, held_data),
            "ellipse_rmse": rmse(model, ellipse),
        },
    }
    if config.refine is not None:
        rcfg = RefineConfig(**config.refine)
        val_data = list(source(config.validation))  # small: kept
        t0 = time.perf_counter()

        def report(epoch, info):
            if callback:
                callback("refine", epoch, rcfg.epochs, info)

        res = refine(model, lambda: chunks(name="refine"), None, epochs=rcfg.epochs,
                     validation=lambda: val_data, config=rcfg, callback=report)
        timings["refine_s"] = time.perf_counter() - t0
        metrics["refine"] = {
            "epochs": res.epochs, "best_epoch": res.best_epoch, "stopped_early": res.stopped_early,
            "val_rmse": res.val_rmse, "pairs_per_second": res.pairs_per_second,
            "seconds_per_epoch": res.seconds / max(res.epochs, 1),
            "train_rmse": rmse(model, chunks(name="refined: train RMSE")),
            "heldout_rmse": rmse(model, held_data),
            "ellipse_rmse": rmse(model, ellipse),
        }
    finetuned, ft_hist = None, None
    if config.finetune is not None:
        import copy

        finetuned = copy.deepcopy(model)
        t0 = time.perf_counter()
        ft_hist = finetune(finetuned, lambda: chunks(name="finetune"), config.finetune, callback=callback)
        timings["finetune_s"] = time.perf_counter() - t0
        metrics["finetune"] = {
            "params": config.finetune.params,
            "init": config.finetune.init,
            "steps": ft_hist["steps"],
            "train_rmse": rmse(finetuned, chunks(name="finetuned: train RMSE")),
            "heldout_rmse": rmse(finetuned, held_data),
            "ellipse_rmse": rmse(finetuned, ellipse),
        }
    # the exported model (refined when refine ran) against the torque's scale: issue 12's 2 % target
    final = metrics["refine"] if "refine" in metrics else metrics["least_squares"]
    rms = {"heldout": torque_rms(held_data), "ellipse": torque_rms(ellipse)}
    if scale is not None:  # the models and the learner's window back in N m; the scales of the metrics too
        for net in (model, finetuned):
            if net is not None:
                _unscale(net, scale)
        st = learner.state_dict()
        st["data_t"] = st["data_t"] * scale.to(st["data_t"].dtype)
        learner.load_state_dict(st)
        rms = {k: [v * float(c) for v, c in zip(r, scale)] for k, r in rms.items()}
        metrics["joint_scale"] = scale.tolist()
    metrics["exported"] = {
        "stage": "refine" if "refine" in metrics else "least_squares",
        "heldout_rms_torque": rms["heldout"], "ellipse_rms_torque": rms["ellipse"],
        "heldout_percent": [100.0 * e / r for e, r in zip(final["heldout_rmse"], rms["heldout"])],
        "ellipse_percent": [100.0 * e / r for e, r in zip(final["ellipse_rmse"], rms["ellipse"])],
    }
    metrics["timings"] = timings
    return TrainResult(model, learner, finetuned, metrics, structure, ft_hist)
