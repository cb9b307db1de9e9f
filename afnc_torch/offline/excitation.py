"""Excitation data for the offline inverse model (paper eq. 2: z_bar -> u): simulated arms under exciting
motions, streamed in chunks, and the paths the models are evaluated on.

- :class:`ExcitationConfig`: how the data are simulated (arms, duration, bounds, PD gains, disturbance,
  task arms on the paper's ellipse, arm groups); saved with ``asdict``.
- :func:`excitation_chunks`: B two-link arms at once (the batched plant of eq. 25, RK4), each following
  its own random sum of sines within joint, velocity and acceleration bounds, stabilised by a PD law (plus
  the nominal inverse-dynamics feedforward by default), with or without the paper's disturbance; every
  ``record_every`` steps each arm gives one pair (z_bar, tau): its actual q, q' and q'' (the plant's own
  acceleration) and the torque applied. A pure function of the config (its seed), so a second pass
  re-simulates the same data instead of storing it.
- :func:`ellipse_data`: the paper's ellipse as (z_bar_d, tau) pairs.
- :func:`robot_excitation_chunks`, :func:`robot_path_data`: the same for a robot config (``SerialArm``'s
  RNEA on the task family's paths, no closed loop).

``training.py`` learns from these streams. Library code: returns data, logs nothing.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import torch
from torch import Tensor

__all__ = [
    "ExcitationConfig",
    "excitation_chunks",
    "ellipse_data",
    "robot_excitation_chunks",
    "robot_nominal_arm",
    "robot_path_data",
]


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
    frequencies U[f_min, f_max]); the torque is the AFNC's nominal arm's inverse dynamics there
    (:func:`robot_nominal_arm`: the URDF's with the config's nominal payload at the tip; SerialArm's RNEA,
    batched; no disturbance: the pairs are exactly a function of z_bar).
    ``cfg``'s q_max, qd_max, qdd_max, kp, kd, feedforward, disturbance are not used.

    Args:
        robot: a robot config (``experiment.robot_config``).
        cfg: arms, duration, dt, record_every, chunk_steps, arm_chunk, task_amplitude,
            task_perturbation, num_sines, f_min, f_max, seed.
    Yields:
        (x, tau): x (n, 3m) = [q, q', q''], tau (n, m) N m, arm-major within a chunk; ``cfg.num_chunks``
        chunks, ``cfg.num_samples`` pairs in all.
    """
    from ..sim.experiment import nominal_pose_of
    from ..trajectories import SumOfSines

    if robot.robot.name is None:
        raise ValueError("robot_excitation_chunks needs a robot config (experiment.robot_config)")
    arm = robot_nominal_arm(robot)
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


def robot_nominal_arm(robot):
    """The arm an offline model of a robot learns: the AFNC's nominal arm (``experiment.build``), i.e. the
    URDF's with ``experiment.nominal_payload_of(robot)`` kg at the tip (the balanced nominal payload of a
    rated robot, 0 for an unrated URDF), no disturbance. So a warm start (``afnc reproduce --init``)
    begins from the dynamics the cold start's learner shifts its samples with, not from the empty arm."""
    from ..sim.experiment import load_arm, nominal_payload_of

    return load_arm(robot, payload=nominal_payload_of(robot))


def robot_path_data(robot, *, dtype: torch.dtype = torch.float64, device=None) -> tuple[Tensor, Tensor]:
    """One period of a robot's nominal path (its config's trajectory, 1 ms steps) as inverse-model data:
    z_bar_d (n, 3m) and the nominal arm's torque (n, m) there (:func:`robot_nominal_arm`: its nominal
    payload, no disturbance)."""
    from ..sim.experiment import desired_trajectory

    period = 1.0 / float(robot.trajectory.frequency)
    t = torch.arange(int(round(period / 1e-3)), dtype=dtype, device=device) * 1e-3
    q, qd, qdd = (x.to(dtype) for x in desired_trajectory(robot).to(device=device)(t))
    return torch.cat([q, qd, qdd], -1), robot_nominal_arm(robot).inverse_dynamics(q, qd, qdd)
