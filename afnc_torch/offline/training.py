"""Offline inverse-model training from many simulated arms (paper eq. 2: z_bar -> u).

The G-FNN learns the arm's inverse dynamics u = Omega(z_bar), z_bar = [q; q'; q''] (paper eq. 2, spec §5),
from what simulated plants do under exciting motions. Everything streams in chunks, so memory stays
bounded whatever the number of arms and the duration:

1. **Data** (:func:`excitation_chunks`): B arms at once (the batched plant, RK4), each following its own
   random sum of sines within joint, velocity and acceleration bounds, stabilised by a PD law (plus the
   nominal inverse-dynamics feedforward by default), with or without the paper's disturbance. Every
   ``record_every`` steps each arm gives one pair (z_bar, tau): its actual q, q' and q'' (from the plant's
   own acceleration, eq. 25) and the torque applied. The generator is a pure function of the config (its
   seed), so a second pass re-simulates the same data instead of storing it.
2. **Structure** (:func:`learn_structure`): the G-FNN algorithm (spec §2, :class:`GFNNLearner`) runs over a
   stream of ``structure_samples`` pairs drawn uniformly from all chunks.
3. **Consequents** (:class:`ChunkedLeastSquares`): least squares over *all* data, the regressor of each
   chunk folded into a running QR factor, then solved once by the project's solver
   (:func:`afnc_torch.linalg.lstsq`).
4. **Evaluation** (:func:`torque_rmse`): torque RMSE per joint on held-out trajectories (another seed) and
   on the paper's ellipse (desired z_bar_d and the torque the arm needs there, with the training data's
   disturbance).
5. **Fine-tune** (:func:`finetune`): the same structure trained by gradient descent (a torch optimiser
   through autograd, :func:`afnc_torch.network.gfnn_forward`) on the same batched data, for comparison with
   least squares; either the consequents alone or centres, widths and consequents.

Library code: returns records, logs nothing. A ``callback(stage, done, total, info)`` reports progress.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor

from ..learning import GFNNConfig, GFNNLearner
from ..linalg import lstsq
from ..network.gfnn import GFNN, gfnn_forward

__all__ = [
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

Callback = Callable[[str, int, int, dict], None]


# ---------------------------------------------------------------------------------------------- configs
@dataclasses.dataclass
class ExcitationConfig:
    """How the training (or held-out) data are simulated; saved with ``asdict``.

    Attributes:
        arms: B, arms simulated (in groups of ``arm_chunk``).
        duration: seconds simulated per arm.
        dt: integration and control step (s).
        record_every: one (z_bar, tau) pair per arm every this many steps.
        chunk_steps: steps simulated per chunk (memory: arm_chunk * chunk_steps / record_every pairs).
        q_max, qd_max, qdd_max: per-joint bounds (rad, rad/s, rad/s^2) of the desired motions; the
            defaults cover the paper's ellipse (|q''_d1| <= 1.5 (2 pi)^2 = 59 rad/s^2).
        num_sines: sines per joint in each random sum.
        f_min, f_max: their frequency band (Hz).
        kp, kd: the stabilising PD gains (per joint).
        feedforward: add the simulated arm's inverse dynamics at the desired motion (computed torque,
            the disturbance included) to the PD torque, so the arms move close to the desired (bounded)
            motions; the PD term corrects the rest. The recorded pairs are the actual motion and the
            torque applied either way.
        disturbance: amplitude of the paper's tau_d as a fraction (0: none, 1: the paper's 100 / 50 Nm).
        task_arms: fraction of the arms that follow the paper's ellipse plus a random sum of sines within
            ``task_perturbation`` times the bounds (0: all arms generic). With the disturbance on, these
            arms show the model the disturbance as the AFNC meets it on the path (phase-locked with
            the ellipse, so a function of z_bar there).
        task_perturbation: scale of those arms' perturbation, relative to the bounds.
        task_amplitude: (lo, hi): each task arm's ellipse amplitudes are the paper's (1.5, 0.7) rad times
            factors drawn U[lo, hi] per arm and joint (the task family's ranges, ``afnc tasks``: (0.6,
            1.2)); (1.0, 1.0), the default, is the paper's ellipse itself (as every model before issue
            12's second pass was trained). The factors are drawn after the sines, so (1.0, 1.0) leaves
            the stream of an older card unchanged.
        disturbance_arms: "all" (every arm feels the disturbance) or "task" (the task arms only: the
            generic arms then show the disturbance-free dynamics over the whole box).
        seed: the random sums of sines (and nothing else: the simulation is deterministic).
        arm_chunk: arms simulated at once (a group; memory: arm_chunk * chunk_steps, whatever ``arms``);
            the data do not depend on it (up to rounding), only the memory and the speed do.
    """

    arms: int = 512
    duration: float = 4.0
    dt: float = 1e-3
    record_every: int = 10
    chunk_steps: int = 500
    q_max: tuple[float, float] = (2.0, 1.2)
    qd_max: tuple[float, float] = (10.0, 5.0)
    qdd_max: tuple[float, float] = (65.0, 32.0)
    num_sines: int = 2
    f_min: float = 0.3
    f_max: float = 1.5
    kp: tuple[float, float] = (400.0, 400.0)
    kd: tuple[float, float] = (40.0, 40.0)
    feedforward: bool = True
    disturbance: float = 0.0
    task_arms: float = 0.0
    task_perturbation: float = 0.1
    task_amplitude: tuple[float, float] = (1.0, 1.0)
    disturbance_arms: str = "all"
    seed: int = 0
    arm_chunk: int = 1024

    def __post_init__(self) -> None:
        for name in ("arms", "record_every", "chunk_steps", "num_sines", "arm_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ExcitationConfig.{name} must be a positive int, got {v!r}")
        for name in ("duration", "dt", "f_min", "f_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not math.isfinite(v):
                raise ValueError(f"ExcitationConfig.{name} must be a positive number, got {v!r}")
        if self.f_min > self.f_max:
            raise ValueError(f"ExcitationConfig needs f_min <= f_max, got {self.f_min}, {self.f_max}")
        for name in ("q_max", "qd_max", "qdd_max", "kp", "kd"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or not all(x > 0 and math.isfinite(x) for x in v):
                raise ValueError(f"ExcitationConfig.{name} must be two positive numbers, got {v!r}")
            setattr(self, name, v)
        if not (isinstance(self.disturbance, (int, float)) and self.disturbance >= 0):
            raise ValueError(f"ExcitationConfig.disturbance must be >= 0, got {self.disturbance!r}")
        if not (isinstance(self.task_arms, (int, float)) and 0 <= self.task_arms <= 1):
            raise ValueError(f"ExcitationConfig.task_arms must be in [0, 1], got {self.task_arms!r}")
        if not (isinstance(self.task_perturbation, (int, float)) and self.task_perturbation > 0):
            raise ValueError(f"ExcitationConfig.task_perturbation must be > 0, got {self.task_perturbation}")
        amp = tuple(float(x) for x in self.task_amplitude) if isinstance(self.task_amplitude, (list, tuple)) \
            else ()
        if len(amp) != 2 or not all(math.isfinite(x) and x > 0 for x in amp) or amp[0] > amp[1]:
            raise ValueError(f"ExcitationConfig.task_amplitude must be (lo, hi) with 0 < lo <= hi, got "
                             f"{self.task_amplitude!r}")
        self.task_amplitude = amp
        if self.disturbance_arms not in ("all", "task"):
            raise ValueError(f"ExcitationConfig.disturbance_arms must be 'all' or 'task', got "
                             f"{self.disturbance_arms!r}")
        if self.chunk_steps % self.record_every:
            raise ValueError("ExcitationConfig.chunk_steps must be a multiple of record_every")

    @property
    def num_steps(self) -> int:
        steps = int(round(self.duration / self.dt)) // self.record_every * self.record_every
        return max(self.record_every, steps)

    def arm_groups(self) -> list[tuple[int, int]]:
        """The arm ranges (lo, hi) simulated together, ``arm_chunk`` arms each (the last may be fewer)."""
        return [(lo, min(lo + self.arm_chunk, self.arms)) for lo in range(0, self.arms, self.arm_chunk)]

    @property
    def num_chunks(self) -> int:
        """Chunks :func:`excitation_chunks` yields: windows of ``chunk_steps`` times arm groups."""
        return -(-self.num_steps // self.chunk_steps) * -(-self.arms // self.arm_chunk)

    @property
    def num_samples(self) -> int:
        """Pairs (z_bar, tau) the config yields: arms * num_steps / record_every."""
        return self.arms * (self.num_steps // self.record_every)

    def input_range(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The bounds as the G-FNN's input range over z_bar = [q1, q2, q1', q2', q1'', q2'']."""
        hi = self.q_max + self.qd_max + self.qdd_max
        return tuple(-x for x in hi), hi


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
        refine: None, or :class:`~afnc_torch.refine.RefineConfig` fields as a dict: after the least squares,
            the hybrid refinement (:func:`afnc_torch.refine`) of the exported model, streamed over the
            training data, with early stopping on ``validation``.
        validation: the refinement's validation data (a seed of its own; not the held-out data, which
            stays unseen by every choice).
        normalize: the G-FNN's output normalisation (spec §1; must match the network it warm-starts).
        dtype: "float32" or "float64" for learning (the export keeps it).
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
            from .refinement import RefineConfig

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


# ---------------------------------------------------------------------------------------------- data
def _excitation_signal(cfg: ExcitationConfig, dtype, device, groups=None):
    """The desired motions of the B arms, a callable t (T, 1) or float -> (q, q', q''), each (T, B, 2);
    with ``groups`` (a list of arm ranges (lo, hi)), one such callable per group, for arms lo..hi-1 alone
    (the same motions as those arms' columns of the whole: the random draws are made once for all arms).

    The first B - n_task arms follow random sums of sines within the bounds; the last n_task =
    round(task_arms * B) follow the paper's ellipse (its amplitudes times factors U[task_amplitude] per
    arm and joint) plus a random sum of sines within ``task_perturbation`` times the bounds (the task's
    trajectory, perturbed).
    """
    from ..trajectories import EllipseTrajectory, SumOfSines

    g = torch.Generator().manual_seed(cfg.seed)
    n_task = int(round(cfg.task_arms * cfg.arms))
    n_gen = cfg.arms - n_task

    def sines(n, scale):
        return SumOfSines.random(
            n, 2, terms=cfg.num_sines, position=[scale * v for v in cfg.q_max],
            velocity=[scale * v for v in cfg.qd_max], acceleration=[scale * v for v in cfg.qdd_max],
            frequency=(cfg.f_min, cfg.f_max), generator=g, dtype=dtype,
        ).to(device)

    generic = sines(n_gen, 1.0) if n_task < cfg.arms else None
    perturb = sines(n_task, cfg.task_perturbation) if n_task else None
    ellipse = EllipseTrajectory(dtype=dtype, device=device) if n_task else None
    lo_a, hi_a = cfg.task_amplitude
    if n_task and (lo_a, hi_a) != (1.0, 1.0):  # per-arm amplitudes: (n_task, 1, 2), one term per joint
        factor = lo_a + (hi_a - lo_a) * torch.rand(n_task, 1, 2, generator=g, dtype=dtype)
        ellipse = SumOfSines(ellipse.amplitude.cpu() * factor, ellipse.frequency[None].cpu(),
                             ellipse.phase[None].cpu(), dtype=dtype).to(device)

    def part(s, lo, hi):  # arms lo..hi-1 of a batched SumOfSines (None if empty)
        if s is None or hi <= lo:
            return None
        if lo == 0 and hi == s.batch_size:
            return s
        return SumOfSines(s.amplitude[lo:hi], s.frequency[lo:hi], s.phase[lo:hi], s.offset[lo:hi],
                          dtype=dtype, device=device)

    def signal(lo, hi):
        gen = part(generic, lo, min(hi, n_gen))
        pert = part(perturb, max(lo, n_gen) - n_gen, hi - n_gen)
        if pert is None:
            return gen

        def traj(t):
            parts = []
            if gen is not None:
                parts.append(gen(t))
            e = ellipse(t) if ellipse.batch_size is None else \
                part(ellipse, max(lo, n_gen) - n_gen, hi - n_gen)(t)
            parts.append(tuple(a + b for a, b in zip(e, pert(t))))  # e (..., 1 or b, 2) for t (..., 1)
            return tuple(torch.cat(x, -2) for x in zip(*parts))

        return traj

    if groups is None:
        return signal(0, cfg.arms)
    return [signal(lo, hi) for lo, hi in groups]


def _disturbance(scale, dtype, device):
    from ..trajectories import Disturbance

    return Disturbance(scale=scale, dtype=dtype, device=device)


def _plant(device, plant=None):
    from ..plants import TwoLinkArm

    return (TwoLinkArm() if plant is None else plant).to(device=device)


def _plant_groups(arm, groups):
    """One plant per arm group: the plant itself when its parameters are shared, else a copy holding the
    group's per-arm parameters."""
    if getattr(arm, "batch_size", None) is None:
        return [arm] * len(groups)
    if arm.batch_size != groups[-1][1]:
        raise ValueError(f"the plant has per-arm parameters for {arm.batch_size} arms; the excitation "
                         f"simulates {groups[-1][1]}")
    if len(groups) == 1:
        return [arm]
    import copy

    from ..plants.two_link import OVERRIDABLE

    per_arm = {k: v for k, v in arm.physical_parameters().items() if k in OVERRIDABLE and v.dim() == 1}
    out = []
    for lo, hi in groups:
        sub = copy.deepcopy(arm)
        sub.set_parameters(**{k: v[lo:hi] for k, v in per_arm.items()})
        out.append(sub)
    return out


def excitation_chunks(
    cfg: ExcitationConfig, *, plant=None, dtype: torch.dtype = torch.float64, device=None
) -> Iterator[tuple[Tensor, Tensor]]:
    """Simulate ``cfg.arms`` arms and yield the recorded pairs chunk by chunk.

    The arms are simulated in groups of ``cfg.arm_chunk`` (all at once when ``arm_chunk >= arms``): for
    each window of ``chunk_steps`` steps, each group in turn, so that a chunk holds one group's window and
    the memory a chunk needs is bounded by the group size, whatever the number of arms. The stream is the
    same, pair for pair and in the same order, as with all arms in one group (within a window the pairs
    are arm-major, and the groups are consecutive arm ranges), up to the rounding of the batched kernels
    (a group of one arm takes the plant's scalar path).

    Args:
        cfg: the excitation.
        plant: a :class:`~afnc_torch.plants.TwoLinkArm` (possibly with per-arm parameters for
            ``cfg.arms`` arms); default the paper's arm.
    Yields:
        (x, tau): x (n, 6) = [q1, q2, q1', q2', q1'', q2''] actual, tau (n, 2) applied torque, n =
        group size * chunk_steps / record_every (less in the last window). Arm-major within a chunk;
        ``cfg.num_chunks`` chunks in all.
    """
    dist = _disturbance(cfg.disturbance, dtype, device) if cfg.disturbance > 0 else None
    n_task = int(round(cfg.task_arms * cfg.arms))
    groups = cfg.arm_groups()
    # which arms feel the disturbance: (B, 1) mask, all arms or the task arms only
    felt = torch.ones(cfg.arms, 1, dtype=dtype, device=device)
    if cfg.disturbance_arms == "task":
        felt[: cfg.arms - n_task] = 0.0
    arms = _plant_groups(_plant(device, plant), groups)
    trajs = _excitation_signal(cfg, dtype, device, groups)
    kp = torch.tensor(cfg.kp, dtype=dtype, device=device)
    kd = torch.tensor(cfg.kd, dtype=dtype, device=device)
    dt = cfg.dt
    # start on the desired motion: q(0) = q_d(0), q'(0) = q'_d(0)
    t0 = torch.zeros(1, dtype=dtype, device=device).unsqueeze(-1)
    states = []
    for traj in trajs:
        q0, qd0, _ = traj(t0)
        states.append(torch.cat([q0[0], qd0[0]], -1).to(dtype))
    total = cfg.num_steps
    k = 0
    while k < total:
        steps = min(cfg.chunk_steps, total - k)
        t = (k + torch.arange(steps, dtype=dtype, device=device)) * dt
        for gi, ((lo, hi), arm, traj) in enumerate(zip(groups, arms, trajs)):
            # the group's desired motions, feedforward and disturbance over the window at once: (T, b, 2)
            q_d, qd_d, qdd_d = traj(t.unsqueeze(-1))
            tau_d = None if dist is None else dist(t).unsqueeze(1) * felt[lo:hi]  # (T, b, 2)
            ff = None
            if cfg.feedforward:  # the simulated arm's exact computed torque at the desired motion
                w = None if tau_d is None else tau_d.flatten(0, 1)
                if getattr(arm, "batch_size", None) is None:
                    ff = arm.inverse_dynamics(q_d.flatten(0, 1), qd_d.flatten(0, 1), qdd_d.flatten(0, 1), w)
                    ff = ff.view(q_d.shape)
                else:  # per-arm parameters: one step at a time
                    ff = torch.stack([arm.inverse_dynamics(q_d[j], qd_d[j], qdd_d[j],
                                                           None if tau_d is None else tau_d[j])
                                      for j in range(steps)])
            state = states[gi]
            xs, taus = [], []
            for j in range(steps):
                q, qdot = state[:, :2], state[:, 2:]
                tau = kp * (q_d[j] - q) + kd * (qd_d[j] - qdot)
                if ff is not None:
                    tau = tau + ff[j]
                w = None if tau_d is None else tau_d[j]
                if j % cfg.record_every == 0:
                    qdd = arm.acceleration(q, qdot, tau, w)
                    xs.append(torch.cat([q, qdot, qdd], -1))
                    taus.append(tau)
                state = arm.step(state, tau, (k + j) * dt, dt, w)  # tau and tau_d held over the step
            states[gi] = state
            del q_d, qd_d, qdd_d, tau_d, ff
            yield torch.stack(xs, 1).reshape(-1, 6), torch.stack(taus, 1).reshape(-1, 2)
        k += steps


def ellipse_data(
    duration: float = 1.0, dt: float = 1e-3, *, disturbance: float = 0.0, plant=None,
    dtype: torch.dtype = torch.float64, device=None,
) -> tuple[Tensor, Tensor]:
    """The paper's ellipse as inverse-model data: z_bar_d (n, 6) and the torque (n, 2) the arm needs
    there (eq. 25), with ``disturbance`` times the paper's tau_d(t) (0: none); n = duration / dt."""
    from ..trajectories import EllipseTrajectory

    arm = _plant(device, plant)
    t = torch.arange(int(round(duration / dt)), dtype=dtype, device=device) * dt
    q, qd, qdd = EllipseTrajectory(dtype=dtype, device=device)(t)
    tau_d = _disturbance(disturbance, dtype, device)(t) if disturbance > 0 else None
    return torch.cat([q, qd, qdd], -1), arm.inverse_dynamics(q, qd, qdd, tau_d)


def robot_excitation_chunks(
    robot, cfg: ExcitationConfig, *, dtype: torch.dtype = torch.float64, device=None
) -> Iterator[tuple[Tensor, Tensor]]:
    """Inverse-model pairs of a robot (``afnc train-inverse --robot``), chunk by chunk, without a closed
    loop: each of ``cfg.arms`` arms follows a path of the robot's task family (``tasks.robot_family``:
    q_j = pose_j + f_a,j A_j sin(2 pi f t + phase_j), f_a,j ~ U[``cfg.task_amplitude``] per arm and
    joint, f ~ U[0.5, 1.5] Hz per arm) plus a random sum of ``cfg.num_sines`` sines per joint within
    ``cfg.task_perturbation`` times the path's peaks (1.2 A, 1.2 A w_max, 1.2 A w_max^2 at 1.5 Hz;
    frequencies U[f_min, f_max]); the torque is the nominal (URDF) arm's inverse dynamics there
    (SerialArm's RNEA, batched; no payload, no disturbance: the pairs are exactly a function of z_bar).
    ``cfg``'s q_max, qd_max, qdd_max, kp, kd, feedforward, disturbance are not used.

    Args:
        robot: a robot config (``experiment.robot_config``).
        cfg: arms, duration, dt, record_every, chunk_steps, arm_chunk, task_amplitude,
            task_perturbation, num_sines, f_min, f_max, seed.
    Yields:
        (x, tau): x (n, 3m) = [q, q', q''], tau (n, m) N m, arm-major within a chunk; ``cfg.num_chunks``
        chunks, ``cfg.num_samples`` pairs in all.
    """
    from ..sim.experiment import load_arm, nominal_pose_of
    from ..trajectories import SumOfSines

    if robot.robot.name is None:
        raise ValueError("robot_excitation_chunks needs a robot config (experiment.robot_config)")
    arm = load_arm(robot)
    m = arm.dof
    amp = torch.tensor([float(a) for a in robot.trajectory.amplitude], dtype=torch.float64)
    m_phase = robot.robot.phase
    if m_phase is None:
        m_phase = [(j % 2) * math.pi / 2 for j in range(m)]
    g = torch.Generator().manual_seed(cfg.seed)
    B = cfg.arms
    lo_a, hi_a = cfg.task_amplitude
    factor = lo_a + (hi_a - lo_a) * torch.rand(B, 1, m, generator=g, dtype=torch.float64)
    freq = 0.5 + torch.rand(B, 1, 1, generator=g, dtype=torch.float64)
    base = SumOfSines(amp * factor, freq.expand(B, 1, m), torch.tensor(m_phase, dtype=torch.float64)
                      .expand(B, 1, m),
                      torch.tensor(nominal_pose_of(robot), dtype=torch.float64).expand(B, m),
                      dtype=dtype, device=device)
    w = 2 * math.pi * 1.5
    peak = 1.2 * amp * cfg.task_perturbation
    pert = SumOfSines.random(B, m, terms=cfg.num_sines, position=peak.tolist(), velocity=(peak * w).tolist(),
                             acceleration=(peak * w * w).tolist(), frequency=(cfg.f_min, cfg.f_max),
                             generator=g, dtype=dtype).to(device)
    every = cfg.record_every
    total = cfg.num_steps // every  # samples per arm
    per_chunk = cfg.chunk_steps // every
    for k in range(0, total, per_chunk):
        t = (k + torch.arange(min(per_chunk, total - k), dtype=dtype, device=device)) * (every * cfg.dt)
        for lo, hi in cfg.arm_groups():
            parts = []
            for sig in (base, pert):
                sub = SumOfSines(sig.amplitude[lo:hi], sig.frequency[lo:hi], sig.phase[lo:hi],
                                 sig.offset[lo:hi], dtype=dtype, device=device)
                parts.append(sub(t.unsqueeze(-1)))  # each (T, b, m)
            q, qd, qdd = (a.add(b).transpose(0, 1).reshape(-1, m) for a, b in zip(*parts))
            yield torch.cat([q, qd, qdd], -1), arm.inverse_dynamics(q, qd, qdd)


def robot_path_data(robot, *, dtype: torch.dtype = torch.float64, device=None) -> tuple[Tensor, Tensor]:
    """One period of a robot's nominal path (its config's trajectory, 1 ms steps) as inverse-model data:
    z_bar_d (n, 3m) and the nominal arm's torque (n, m) there (no payload, no disturbance)."""
    from ..sim.experiment import desired_trajectory, load_arm

    period = 1.0 / float(robot.trajectory.frequency)
    t = torch.arange(int(round(period / 1e-3)), dtype=dtype, device=device) * 1e-3
    q, qd, qdd = (x.to(dtype) for x in desired_trajectory(robot).to(device=device)(t))
    return torch.cat([q, qd, qdd], -1), load_arm(robot).inverse_dynamics(q, qd, qdd)


# ---------------------------------------------------------------------------------------------- least squares
class ChunkedLeastSquares:
    """Least squares over data that arrive in chunks, in bounded memory (a running QR factor).

    For chunks (A_k, B_k) the problem min ||A X - B|| over the stacked rows is the same as
    min ||R X - C|| with R (n, n) upper triangular and C (n, s) from the QR factorisation of the stack;
    :meth:`add` folds each chunk into (R, C) by one QR of [R; A_k] (better conditioned than accumulating
    the normal equations A^T A). :meth:`solve` hands (R, C) to :func:`afnc_torch.linalg.lstsq`, whose
    minimum-norm or basic solution of the small system equals that of the full one.

    Args:
        num_unknowns: n, columns of A. num_outputs: s, columns of B.
        ridge: optional Tikhonov term lambda >= 0: minimises ||A X - B||^2 + lambda ||X||^2.
    """

    def __init__(self, num_unknowns: int, num_outputs: int, *, ridge: float = 0.0,
                 dtype: torch.dtype = torch.float64, device=None) -> None:
        if num_unknowns < 0 or num_outputs < 1:
            raise ValueError("ChunkedLeastSquares needs num_unknowns >= 0 and num_outputs >= 1")
        if not ridge >= 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        self.n, self.s, self.ridge = num_unknowns, num_outputs, float(ridge)
        kw = {"dtype": dtype, "device": device}
        self.R = torch.zeros(0, num_unknowns, **kw)
        self.C = torch.zeros(0, num_outputs, **kw)
        self.num_rows = 0
        self.target_sq = torch.zeros(num_outputs, **kw)

    def add(self, A: Tensor, B: Tensor) -> None:
        """Fold rows A (m, n), B (m, s) in."""
        if A.ndim != 2 or A.shape[1] != self.n or B.shape != (A.shape[0], self.s):
            raise ValueError(f"chunk shapes {tuple(A.shape)}, {tuple(B.shape)}; expected (m, {self.n}), "
                             f"(m, {self.s})")
        if not (bool(torch.isfinite(A).all()) and bool(torch.isfinite(B).all())):
            raise ValueError("chunk contains NaN or inf")
        A = A.to(self.R.dtype)
        B = B.to(self.R.dtype)
        Q, R = torch.linalg.qr(torch.cat([self.R, A]), mode="reduced")
        self.C = Q.mT @ torch.cat([self.C, B])
        self.R = R
        self.num_rows += A.shape[0]
        self.target_sq += B.square().sum(0)

    def solve(self, mode: str = "minnorm") -> Tensor:
        """X (n, s), the least-squares solution over every row added (``mode`` as in ``linalg.lstsq``)."""
        R, C = self.R, self.C
        if self.ridge > 0:
            R = torch.cat([R, math.sqrt(self.ridge) * torch.eye(self.n, dtype=R.dtype, device=R.device)])
            C = torch.cat([C, C.new_zeros(self.n, self.s)])
        return lstsq(R, C, mode)

    def residual_rms(self, X: Tensor) -> Tensor:
        """RMS (s,) of A X - B over the rows added, from the factor alone:
        ||AX - B||^2 = ||RX - C||^2 + (||B||^2 - ||C||^2)."""
        res = (self.R @ X - self.C).square().sum(0) + (self.target_sq - self.C.square().sum(0)).clamp_min(0)
        return (res / max(self.num_rows, 1)).sqrt()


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


def robot_gfnn_config(config: TrainConfig, robot) -> GFNNConfig:
    """The G-FNN parameters of :func:`train_inverse` on a robot: ``config.gfnn_config()`` with the input
    range of the AFNC on that config (``experiment.input_range_of``: pose +- 1.2 A, +- 1.2 A w,
    +- 1.2 A w^2) and e_max, e_min times the robot config's threshold factor (its ``afnc.gfnn.e_max`` /
    the default's: |tau_bar| / |tau_bar| of the two-link arm)."""
    from ..sim.experiment import DEFAULT_GFNN, input_range_of

    gcfg = config.gfnn_config()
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

    def source(cfg):
        if robot is not None:
            return robot_excitation_chunks(robot, cfg, dtype=dtype)
        return excitation_chunks(cfg, plant=plant, dtype=dtype)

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
    metrics: dict[str, Any] = {
        "rules": model.num_rules,
        "train_samples": ls["rows"],
        "heldout_samples": sum(x.shape[0] for x, _ in held_data),
        "ellipse_disturbance": exc.disturbance,
        "least_squares": {
            "train_rmse": ls["train_rmse"],
            "heldout_rmse": torque_rmse(model, held_data),
            "ellipse_rmse": torque_rmse(model, ellipse),
        },
    }
    if config.refine is not None:
        from .refinement import RefineConfig, refine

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
            "train_rmse": torque_rmse(model, chunks(name="refined: train RMSE")),
            "heldout_rmse": torque_rmse(model, held_data),
            "ellipse_rmse": torque_rmse(model, ellipse),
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
            "train_rmse": torque_rmse(finetuned, chunks(name="finetuned: train RMSE")),
            "heldout_rmse": torque_rmse(finetuned, held_data),
            "ellipse_rmse": torque_rmse(finetuned, ellipse),
        }
    # the exported model (refined when refine ran) against the torque's scale: issue 12's 2 % target
    final = metrics["refine"] if "refine" in metrics else metrics["least_squares"]
    rms = {"heldout": torque_rms(held_data), "ellipse": torque_rms(ellipse)}
    metrics["exported"] = {
        "stage": "refine" if "refine" in metrics else "least_squares",
        "heldout_rms_torque": rms["heldout"], "ellipse_rms_torque": rms["ellipse"],
        "heldout_percent": [100.0 * e / r for e, r in zip(final["heldout_rmse"], rms["heldout"])],
        "ellipse_percent": [100.0 * e / r for e, r in zip(final["ellipse_rmse"], rms["ellipse"])],
    }
    metrics["timings"] = timings
    return TrainResult(model, learner, finetuned, metrics, structure, ft_hist)
