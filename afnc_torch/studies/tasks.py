"""A family of tasks near the paper's, and the controller run on many of them (``afnc tasks``).

The paper's section 5 is one task: the two-link arm with link 2 plus payload ``me`` = 2 kg, the ellipse
q_d1 = 1.5 sin(2 pi t), q_d2 = 0.7 cos(2 pi t), tau_d = (100, 50) sin(2 pi t) N m, from rest, ten 1-s
trials. A :class:`TaskFamily` gives ranges around it; :func:`draw_tasks` draws :class:`Task` s from a seed;
:func:`run_task` runs one controller on one task and returns a small dict of plain numbers;
:func:`run_tasks` runs many on any ``map``-like executor (a local process pool by default) and
:func:`summarize_tasks` gives the family's shares and quantiles. No logging here (see ``afnc_torch/cli``).

What a task changes, and what it keeps:

- the true plant: ``plant.me`` (link 2 plus payload), optionally ``plant.delta_e`` and ``plant.Ie``; the
  controller never reads them (the AFNC's nominal gain G_hat and everything it learns come from the URDF's
  nominal arm and the measured signals; only the exact-model row ``pd_exact_ff`` knows the true plant, by
  design: it is the limit);
- the ellipse amplitudes A1, A2 and its frequency f; a trial is one period 1/f and a run ``trials``
  periods; the disturbance keeps the paper's form tau_d = s (100, 50) sin(2 pi f t) N m, at the
  trajectory's frequency (as in the paper, where both are 1 Hz) and with a scale s per task;
- optionally the initial state: q(0), q'(0) offset by U[-h, h] per component (default from rest).

The paper's gains, trajectory shape, disturbance form and dt are not varied.

Claims (the paper's, per task; ``trials`` = 10 gives the paper's trial 10): the per-trial RMSE of both
joint angles is <= 0.05 rad in every trial from trial 3 on and <= 0.01 rad in the last trial. A task
*diverged* when |e| of either joint exceeds 0.5 rad anywhere after trial 2 (or the run left the finite
numbers).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "CLAIM_FROM_TRIAL",
    "CLAIM_FINAL",
    "CLAIM_TRACK",
    "DIVERGED_RAD",
    "Task",
    "TaskFamily",
    "draw_tasks",
    "robot_family",
    "run_task",
    "run_tasks",
    "summarize_tasks",
    "task_config",
    "task_flags",
]

#: the paper's claims: per-trial RMSE <= CLAIM_TRACK rad from trial CLAIM_FROM_TRIAL on, <= CLAIM_FINAL in
#: the last trial (trial 10)
CLAIM_TRACK = 0.05
CLAIM_FROM_TRIAL = 3
CLAIM_FINAL = 0.01
#: "within 0.05 rad from trial 5": the looser share the table also gives
TRACK_FROM_TRIAL = 5
#: a task diverged when |e| > DIVERGED_RAD anywhere after trial DIVERGED_AFTER_TRIAL
DIVERGED_RAD = 0.5
DIVERGED_AFTER_TRIAL = 2

_RANGES = ("me", "amplitude1", "amplitude2", "disturbance_scale", "frequency", "delta_e", "Ie")
_OPTIONAL = ("delta_e", "Ie", "initial_offset")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclasses.dataclass
class TaskFamily:
    """Ranges of the task parameters; each range is ``[low, high]`` (uniform; ``low == high`` fixes it).

    Attributes:
        me: link 2 plus payload (kg), ``plant.me`` (the URDF's nominal arm has 2 kg).
        amplitude1, amplitude2: ellipse amplitudes A1, A2 (rad). Default 1.5 U[0.6, 1.2] and 0.7 U[0.6, 1.2].
        disturbance_scale: s in tau_d = s (100, 50) sin(2 pi f t) N m.
        frequency: f (Hz) of the ellipse and the disturbance; a trial is one period 1/f.
        delta_e, Ie: optional ranges of ``plant.delta_e`` (rad) and ``plant.Ie`` (kg m^2) (None: the URDF's).
        initial_offset: optional half-widths [h_q1, h_q2, h_qd1, h_qd2]: the initial state is
            U[-h, h] per component (None: from rest, the paper's).
        trials: trials (periods) per task, >= 5; the claims' last trial is trial ``trials`` (the paper's 10).
        name: free text naming the family.
        joints, tip_payload, amplitude_scale: a robot's family (``afnc tasks --robot``, :func:`robot_family`;
            all None for the two-link arm): ``joints`` = m, ``tip_payload`` the range of the point mass (kg)
            at the tip, ``amplitude_scale`` the range of each joint's factor on the config's amplitude
            (drawn per joint); ``me``, ``amplitude1``, ``amplitude2``, ``delta_e``, ``Ie`` and
            ``initial_offset`` do not apply then (the arm starts at its pose, at rest).

    ``to_dict`` / ``from_dict`` round trip through JSON; ``from_dict`` rejects unknown keys.
    """

    me: list = dataclasses.field(default_factory=lambda: [1.0, 3.0])
    amplitude1: list = dataclasses.field(default_factory=lambda: [0.9, 1.8])
    amplitude2: list = dataclasses.field(default_factory=lambda: [0.42, 0.84])
    disturbance_scale: list = dataclasses.field(default_factory=lambda: [0.0, 1.5])
    frequency: list = dataclasses.field(default_factory=lambda: [1.0, 1.0])
    delta_e: list | None = None
    Ie: list | None = None  # noqa: N815 - the paper's name
    initial_offset: list | None = None
    trials: int = 10
    name: str = "near the paper's task (issue 11)"
    joints: int | None = None
    tip_payload: list | None = None
    amplitude_scale: list | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        for key in _RANGES:
            r = getattr(self, key)
            if r is None and key in _OPTIONAL:
                continue
            if not isinstance(r, (list, tuple)) or len(r) != 2 or not all(_number(v) for v in r):
                raise ValueError(f"task family: {key} must be a range [low, high] of two finite numbers, "
                                 f"got {r!r}")
            lo, hi = float(r[0]), float(r[1])
            if lo > hi:
                raise ValueError(f"task family: {key} range [{lo}, {hi}] has low > high")
            positive = key in ("me", "amplitude1", "amplitude2", "frequency", "Ie")
            if positive and lo <= 0:
                raise ValueError(f"task family: {key} must be > 0, got the range [{lo}, {hi}]")
            if key == "disturbance_scale" and lo < 0:
                raise ValueError(f"task family: disturbance_scale must be >= 0, got the range [{lo}, {hi}]")
        off = self.initial_offset
        if off is not None and (not isinstance(off, (list, tuple)) or len(off) != 4
                                or not all(_number(v) and v >= 0 for v in off)):
            raise ValueError("task family: initial_offset must be null or 4 non-negative half-widths "
                             f"[q1, q2, qd1, qd2], got {off!r}")
        tr = self.trials
        if isinstance(tr, bool) or not isinstance(tr, int) or tr < TRACK_FROM_TRIAL:
            raise ValueError(f"task family: trials must be an int >= {TRACK_FROM_TRIAL} (the claims are "
                             f"measured from trial {CLAIM_FROM_TRIAL} and {TRACK_FROM_TRIAL} on), got "
                             f"{self.trials!r}")
        if not isinstance(self.name, str):
            raise ValueError(f"task family: name must be a string, got {self.name!r}")
        robot = (self.joints, self.tip_payload, self.amplitude_scale)
        if any(v is not None for v in robot):
            j = self.joints
            if isinstance(j, bool) or not isinstance(j, int) or j < 1:
                raise ValueError(f"task family: joints must be a positive int (a robot's family), got {j!r}")
            for key in ("tip_payload", "amplitude_scale"):
                r = getattr(self, key)
                if not isinstance(r, (list, tuple)) or len(r) != 2 or not all(_number(v) for v in r) or (
                        float(r[0]) > float(r[1])):
                    raise ValueError(f"task family: {key} must be a range [low, high] (a robot's family), "
                                     f"got {r!r}")
            if float(self.tip_payload[0]) < 0 or float(self.amplitude_scale[0]) <= 0:
                raise ValueError("task family: tip_payload must be >= 0 and amplitude_scale > 0")
            if self.initial_offset is not None or self.delta_e is not None or self.Ie is not None:
                raise ValueError("task family: initial_offset, delta_e and Ie are the two-link arm's; a "
                                 "robot's family (joints set) takes none")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskFamily:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys raise ValueError."""
        if not isinstance(d, dict):
            raise ValueError(f"a task family must be a JSON object, got {type(d).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"task family: unknown key(s) {unknown}; known: {known}")
        out = cls(**{k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()})
        return out


@dataclasses.dataclass
class Task:
    """One task of a family: the parameters :func:`task_config` applies to a config.

    Attributes:
        index: position in the draw (task ``index`` of a seed is the same whatever the number drawn).
        me, amplitude ([A1, A2]), disturbance_scale, frequency: as in :class:`TaskFamily`.
        delta_e, Ie: None where the family leaves them at the URDF's values.
        initial_state: [q1, q2, qd1, qd2] at t = 0.
        trials: trials per run.
        tip_payload, amplitude_scale: a robot's task (None for the two-link arm; ``me`` and ``amplitude`` are
            None then): the tip payload (kg) and the factors on the config's amplitudes.
    """

    index: int
    me: float
    amplitude: list
    disturbance_scale: float
    frequency: float
    delta_e: float | None = None
    Ie: float | None = None  # noqa: N815 - the paper's name
    initial_state: list = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    trials: int = 10
    tip_payload: float | None = None
    amplitude_scale: list | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Task:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"task: unknown key(s) {unknown}")
        return cls(**d)

    @classmethod
    def paper(cls) -> Task:
        """The paper's own task (sec. 5)."""
        return cls(index=0, me=2.0, amplitude=[1.5, 0.7], disturbance_scale=1.0, frequency=1.0)


def draw_tasks(family: TaskFamily, n: int, seed: int) -> list[Task]:
    """``n`` tasks of ``family`` drawn from ``seed`` (deterministic; task i depends on (seed, i) only).

    Each task draws its own stream ``numpy.random.default_rng([seed, i])``, in the order me, A1, A2,
    disturbance scale, frequency, delta_e, Ie, initial offset (an absent optional range draws nothing).
    """
    if not isinstance(family, TaskFamily):
        raise TypeError(f"family must be a TaskFamily, got {type(family).__name__}")
    family.validate()
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    tasks = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])

        def u(r, rng=rng):
            lo, hi = float(r[0]), float(r[1])
            x = float(rng.uniform(0.0, 1.0))  # drawn even for a fixed range: the stream stays aligned
            return lo + (hi - lo) * x

        if family.joints is not None:  # a robot's: payload, one factor per joint, scale, frequency
            pl = u(family.tip_payload)
            factors = [u(family.amplitude_scale) for _ in range(family.joints)]
            scale, freq = u(family.disturbance_scale), u(family.frequency)
            tasks.append(Task(index=i, me=None, amplitude=None, disturbance_scale=scale, frequency=freq,
                              initial_state=None, trials=family.trials, tip_payload=pl,
                              amplitude_scale=factors))
            continue

        me, a1, a2 = u(family.me), u(family.amplitude1), u(family.amplitude2)
        scale, freq = u(family.disturbance_scale), u(family.frequency)
        de = u(family.delta_e) if family.delta_e is not None else None
        ie = u(family.Ie) if family.Ie is not None else None
        x0 = [0.0, 0.0, 0.0, 0.0]
        if family.initial_offset is not None:
            x0 = [u((-h, h)) for h in family.initial_offset]
        tasks.append(Task(index=i, me=me, amplitude=[a1, a2], disturbance_scale=scale, frequency=freq,
                          delta_e=de, Ie=ie, initial_state=x0, trials=family.trials))
    return tasks


def task_config(config, task: Task):
    """The :class:`~afnc_torch.sim.experiment.ReproduceConfig` of ``config`` on ``task``: the true plant
    (me, delta_e, Ie), the ellipse, the disturbance scale and frequency, the initial state, and the run
    length (``trials`` periods, one trial per period), and, with a measurement model, the sensor noise's
    seed (drawn from the config's ``sensing.seed`` and the task's index: each task its own noise). Every
    other setting is ``config``'s."""
    from ..sim.experiment import ReproduceConfig

    cfg = ReproduceConfig.from_dict(config.to_dict() if isinstance(config, ReproduceConfig) else config)
    period = 1.0 / float(task.frequency)
    if task.tip_payload is not None:  # a robot's task: the payload, the amplitudes scaled; the pose at rest
        if cfg.robot.name is None:
            raise ValueError("a robot's task (tip_payload set) needs a robot config (afnc tasks --robot)")
        if len(task.amplitude_scale) != len(cfg.trajectory.amplitude):
            raise ValueError(f"the task scales {len(task.amplitude_scale)} amplitudes, the config has "
                             f"{len(cfg.trajectory.amplitude)} joints")
        cfg.robot.payload = float(task.tip_payload)
        cfg.trajectory.amplitude = [float(a) * float(f) for a, f in zip(cfg.trajectory.amplitude,
                                                                         task.amplitude_scale)]
        cfg.trajectory.frequency = float(task.frequency)
        cfg.disturbance.frequency = float(task.frequency)
        cfg.disturbance.scale = float(task.disturbance_scale)
        cfg.trial_length = period
        cfg.duration = period * int(task.trials)
        cfg.validate()
        return cfg
    cfg.plant.me = float(task.me)
    if task.delta_e is not None:
        cfg.plant.delta_e = float(task.delta_e)
    if task.Ie is not None:
        cfg.plant.Ie = float(task.Ie)
    cfg.plant.initial_state = [float(v) for v in task.initial_state]
    cfg.trajectory.amplitude = [float(v) for v in task.amplitude]
    cfg.trajectory.frequency = float(task.frequency)
    cfg.disturbance.frequency = float(task.frequency)
    cfg.disturbance.scale = float(task.disturbance_scale)
    cfg.trial_length = period
    cfg.duration = period * int(task.trials)
    if not cfg.sensing.is_ideal() or cfg.events.glitches:
        # each task its own sensor noise: a stream of (the config's sensing seed, the task's index)
        rng = np.random.default_rng([int(cfg.sensing.seed), int(task.index)])
        cfg.sensing.seed = int(rng.integers(2 ** 31))
    cfg.validate()
    return cfg


def robot_family(config, *, trials: int = 10) -> TaskFamily:
    """The task family of a robot config (``afnc tasks --robot``; docs/robots.md): the payload from 0 to
    the robot's rated payload at the tip (``experiment.rated_payload_of``: ``robot.rated_payload``, else
    ``experiment.RATED_PAYLOAD``; 0 for an unrated URDF), each
    joint's amplitude x U[0.6, 1.2], the disturbance x U[0, 1.5], the frequency U[0.5, 1.5] Hz."""
    from ..sim.experiment import ReproduceConfig, rated_payload_of

    cfg = config if isinstance(config, ReproduceConfig) else ReproduceConfig.from_dict(config)
    if cfg.robot.name is None:
        raise ValueError("robot_family needs a robot config (experiment.robot_config)")
    rated = rated_payload_of(cfg)
    return TaskFamily(disturbance_scale=[0.0, 1.5], frequency=[0.5, 1.5], trials=trials,
                      name=f"{cfg.robot.name}: payload 0-{rated:g} kg, amplitudes x 0.6-1.2, disturbance "
                      "x 0-1.5, 0.5-1.5 Hz (issue 22)", joints=len(cfg.trajectory.amplitude),
                      tip_payload=[0.0, rated], amplitude_scale=[0.6, 1.2])


def load_init(path) -> tuple:
    """(model, learner state or None) of ``--init`` (:func:`~afnc_torch.checkpoints.load_init`)."""
    from ..checkpoints import load_init

    return load_init(path)


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def run_task(config, task: Task | dict, init=None, controller: str | None = None) -> dict[str, Any]:
    """One controller on one task: a pure function of its arguments (the run is deterministic).

    Args:
        config: a ReproduceConfig or its dict (the controller's settings; the task sets the plant,
            trajectory, disturbance, initial state and length, see :func:`task_config`).
        task: a :class:`Task` or its dict.
        init: None, a path (``--init MODEL``: an export or a ``.pt`` resume file) or a pair
            (GFNN, learner state dict or None): the AFNC's warm start.
        controller: a name of ``experiment.CONTROLLERS`` (None: the config's).

    Returns:
        a dict of plain floats, ints, bools and lists (JSON-ready; non-finite numbers as None):
        ``index``, ``task`` (the task's dict), ``controller``, ``trial_rmse`` {"q1": [trials], "q2":
        [trials]} (None for a trial the run did not reach or that is not finite), ``trial_max_error``
        (likewise), ``rules`` {"q50", "q90", "max", "final"} of the rule count over the blocks (None for a
        fixed controller), ``max_norm_over_bound`` (max over blocks and outputs of ||w_i|| / bound, None
        for a fixed controller), ``diverged`` (bool), ``diverged_at`` (s or None), ``meets_claims``,
        ``claim_track`` (<= 0.05 rad from trial 3), ``claim_final`` (<= 0.01 rad in the last trial),
        ``track_from_trial5`` (<= 0.05 rad from trial 5), ``guard_trip_time`` (s: when the AFNC's
        supervisor switched the learned term off, None if it did not or there is none), ``gated_samples``
        (learner samples at which the AFNC's model gate held the learned term off; None for other
        controllers), ``memory_shortened`` (learner samples with the AFNC's memory shortened,
        ``afnc.memory_error``; None without it), ``max_abs_torque`` (the peak |torque| applied per
        joint), ``sensing`` (the measurement's record, rejected readings: None for the ideal sensor),
        ``actuation`` (the limits and
        the steps at which they clipped: None without limits), ``wall_time_s``.
    """
    from ..sim.experiment import run

    task = Task.from_dict(task) if isinstance(task, dict) else task
    cfg = task_config(config, task)
    model = learner_state = None
    if isinstance(init, (str, os.PathLike)):
        model, learner_state = load_init(init)
    elif init is not None:
        model, learner_state = init
    t0 = time.perf_counter()
    rec, ctrl = run(cfg, controller, model=model, learner_state=learner_state)
    wall = time.perf_counter() - t0
    trials = int(task.trials)
    rmse = rec.trial_rmse[:, 0]  # (reached trials, m)
    emax = rec.trial_max[:, 0]
    m = rmse.shape[1]

    def per_trial(x):
        rows = [[_finite_or_none(float(v)) for v in row] for row in x.tolist()][:trials]
        if rec.diverged_at is not None:  # the last (partial) trial ended at the divergence: not a trial
            rows = rows[: int(rec.diverged_at * task.frequency + 1e-9)]
        rows += [[None] * m] * (trials - len(rows))
        return {f"q{j + 1}": [r[j] for r in rows] for j in range(m)}

    r, m = per_trial(rmse), per_trial(emax)
    flags = task_flags(r, m, rec.diverged_at)
    rules = None
    if rec.rules.numel():
        counts = rec.rules.double().numpy()
        rules = {"q50": float(np.quantile(counts, 0.5)), "q90": float(np.quantile(counts, 0.9)),
                 "max": int(counts.max()), "final": int(counts[-1])}
    ratio = rec.max_norm_ratio() if rec.w_norm.numel() else None
    return {
        "index": int(task.index),
        "task": task.to_dict(),
        "controller": getattr(ctrl, "name", str(controller)),
        "trial_rmse": r,
        "trial_max_error": m,
        "rules": rules,
        "max_norm_over_bound": None if ratio is None else _finite_or_none(ratio),
        **flags,
        "diverged_at": rec.diverged_at,
        "guard_trip_time": getattr(getattr(ctrl, "guard", None), "trip_time", None),
        "gated_samples": getattr(ctrl, "gated_samples", None),
        "max_abs_torque": [_finite_or_none(float(v)) for v in rec.torque[:, 0].abs().amax(0).tolist()],
        "memory_shortened": rec.info.get("memory_shortened"),
        "sensing": rec.info.get("sensing"),
        "actuation": rec.info.get("actuation"),
        "wall_time_s": wall,
    }


def task_flags(trial_rmse: dict, trial_max: dict, diverged_at: float | None = None) -> dict[str, bool]:
    """The claims of one run from its per-trial RMSE and max |e| ({"q1": [...], "q2": [...]}, one entry
    per trial, None for a trial not reached or not finite, which fails every bound):

    ``claim_track``: RMSE <= 0.05 rad on both joints in every trial from trial 3 on; ``claim_final``: <=
    0.01 rad in the last trial; ``meets_claims``: both; ``track_from_trial5``: <= 0.05 rad from trial 5
    on; ``diverged``: max |e| > 0.5 rad on either joint in any trial after trial 2, or ``diverged_at``
    set (the state left the finite numbers or exceeded 1e6).
    """
    joints = list(trial_rmse)  # q1, q2 (the two-link arm), ..., qm (an m-joint arm): every joint
    trials = len(trial_rmse["q1"]) if "q1" in trial_rmse else 0
    if (trials < TRACK_FROM_TRIAL or len(joints) < 2 or set(trial_max) != set(joints)
            or any(len(d[q]) != trials for d in (trial_rmse, trial_max) for q in joints)):
        raise ValueError(f"the claims need >= {TRACK_FROM_TRIAL} trials of every joint (q1, q2, ...), one "
                         "entry each")

    def val(v):
        return math.inf if v is None else v

    def all_within(d, lo_trial, limit):
        return all(val(d[q][t]) <= limit for q in joints for t in range(lo_trial - 1, trials))

    track = all_within(trial_rmse, CLAIM_FROM_TRIAL, CLAIM_TRACK)
    final = all(val(trial_rmse[q][trials - 1]) <= CLAIM_FINAL for q in joints)
    diverged = diverged_at is not None or any(
        val(trial_max[q][t]) > DIVERGED_RAD for q in joints
        for t in range(DIVERGED_AFTER_TRIAL, trials))
    return {"meets_claims": bool(track and final), "claim_track": bool(track), "claim_final": bool(final),
            "track_from_trial5": bool(all_within(trial_rmse, TRACK_FROM_TRIAL, CLAIM_TRACK)),
            "diverged": bool(diverged)}


def _run_packed(args: tuple) -> dict[str, Any]:
    """:func:`run_task` on one tuple (config dict, task dict, init, controller): what an executor maps.

    Runs with one torch thread wherever it runs (this process, a pool worker, a Dask worker with several
    threads): a reduction split over threads sums in another order, and a chaotic closed loop amplifies
    that ulp, so one thread is what makes a task's result independent of where it ran."""
    import threading

    import torch

    threads = torch.get_num_threads()
    if threads == 1:
        return run_task(*args)
    torch.set_num_threads(1)  # process-wide: in a worker's thread it stays (its tasks all want one)
    if threading.current_thread() is not threading.main_thread():
        return run_task(*args)
    try:
        return run_task(*args)
    finally:  # this process's own loop (workers=1): give the caller its threads back
        torch.set_num_threads(threads)


def worker_init() -> None:
    import torch

    torch.set_num_threads(1)


@contextlib.contextmanager
def _sigint_ignored():
    """SIGINT ignored in this block (main thread only; elsewhere a no-op): the worker processes spawned
    in it inherit the ignored signal (Python installs its KeyboardInterrupt handler only over the default
    one), so a terminal's Ctrl-C, sent to the whole process group, interrupts this process alone, which
    then ends its workers, instead of every worker printing a traceback."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def _headless_children():
    """``MUJOCO_GL=disable`` (unless set) in the environment that processes spawned in this block copy:
    the workers never render, and with MuJoCo installed, pytorch-kinematics' import would otherwise load
    MuJoCo's GL backend, whose glfw probe runs a Python subprocess of the worker's that outlives a
    terminated worker and prints a BrokenPipeError traceback of its own. This process's environment is
    restored on leaving."""
    if "MUJOCO_GL" in os.environ:
        yield
        return
    os.environ["MUJOCO_GL"] = "disable"
    try:
        yield
    finally:
        os.environ.pop("MUJOCO_GL", None)


def run_tasks(config, tasks: Sequence[Task], *, init=None, controller: str | None = None,
              map: Callable[[Callable, Iterable], Iterable] | None = None, workers: int | None = None,
              callback: Callable[[dict], None] | None = None) -> list[dict[str, Any]]:
    """:func:`run_task` on every task; the results in task order (deterministic whatever the executor).

    Args:
        config: a ReproduceConfig or its dict. tasks: from :func:`draw_tasks`.
        init, controller: as :func:`run_task` (``init`` is sent to every task: a path is the lightest).
        map: an executor's map, ``map(fn, items) -> iterable of fn(item)`` in any order (each result
            carries its ``index``), e.g. ``concurrent.futures.Executor.map`` or, for Dask,
            ``lambda fn, items: client.gather(client.map(fn, list(items)))``. ``fn`` is a picklable
            module-level function of one tuple. None: a local ``ProcessPoolExecutor`` with ``workers``
            processes (spawned, one torch thread each), or a plain loop in this process when
            ``workers == 1``.
        workers: processes of the default pool (None: ``os.cpu_count()``); ignored when ``map`` is given.
        callback: called with each result as it arrives (a progress bar).

    Returns:
        the list of result dicts, sorted by task index.
    """
    from ..sim.experiment import ReproduceConfig

    cfg = config.to_dict() if isinstance(config, ReproduceConfig) else dict(config)
    ReproduceConfig.from_dict(cfg)  # validate before any work starts
    if isinstance(init, os.PathLike):
        init = str(init)
    items = [(cfg, t.to_dict() if isinstance(t, Task) else dict(t), init, controller) for t in tasks]
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    results = []

    def collect(it):
        for res in it:
            results.append(res)
            if callback is not None:
                callback(res)

    if map is not None:
        collect(map(_run_packed, items))
    else:
        w = min(workers or os.cpu_count() or 1, len(items)) if items else 1
        if w == 1:
            collect(_run_packed(x) for x in items)
        else:
            import concurrent.futures as cf
            import multiprocessing

            ctx = multiprocessing.get_context("spawn")
            pool = cf.ProcessPoolExecutor(max_workers=w, mp_context=ctx, initializer=worker_init)
            try:
                with _sigint_ignored(), _headless_children():  # (the workers start at the submits)
                    futures = [pool.submit(_run_packed, x) for x in items]
                collect(f.result() for f in cf.as_completed(futures))
            except BaseException:  # Ctrl-C or a task's error: end the workers now, not after every task
                for proc in list((getattr(pool, "_processes", None) or {}).values()):
                    proc.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown()
    results.sort(key=lambda r: r["index"])
    return results


def _quantiles(values: list[float], qs=(0.1, 0.5, 0.9)) -> dict[str, float | None]:
    """Quantiles (None where not finite: a share of the values was a diverged run) and the max."""
    x = np.asarray([math.inf if v is None else v for v in values], dtype=float)
    out: dict[str, float | None] = {}
    for q in qs:  # a sample value (no interpolation, which an inf would turn into nan)
        v = float(np.quantile(x, q, method="inverted_cdf"))
        out[f"q{round(q * 100)}"] = _finite_or_none(v)
    out["max"] = _finite_or_none(float(x.max()))
    return out


def summarize_tasks(results: list[dict[str, Any]], worst: int = 5) -> dict[str, Any]:
    """The family's figures from :func:`run_task` results: the shares meeting the claims (``meets_claims``,
    ``track_from_trial5``, ``diverged``, as counts and fractions of ``n``), per-trial quantiles (q10, q50,
    q90, max over tasks) of the RMSE of the worse joint, quantiles of each task's peak and final rule
    count, the largest ||w_i||/bound over all tasks, and the ``worst`` tasks by last-trial RMSE (index,
    parameters, last-trial RMSE per joint). Non-finite values are None (standard JSON)."""
    n = len(results)
    if n == 0:
        raise ValueError("no results to summarize")
    trials = len(results[0]["trial_rmse"]["q1"])

    def worse(r, t):
        v = [d[t] for d in r["trial_rmse"].values()]
        return None if any(x is None for x in v) else max(v)

    def count(key):
        c = sum(bool(r[key]) for r in results)
        return {"count": c, "share": c / n}

    per_trial = [_quantiles([worse(r, t) for r in results]) for t in range(trials)]
    peak = [r["rules"]["max"] for r in results if r["rules"] is not None]
    final = [r["rules"]["final"] for r in results if r["rules"] is not None]
    ratios = [r["max_norm_over_bound"] for r in results if r["rules"] is not None]
    order = sorted(results, key=lambda r: -(math.inf if worse(r, trials - 1) is None
                                            else worse(r, trials - 1)))
    return {
        "n": n,
        "trials": trials,
        "meets_claims": count("meets_claims"),
        "track_from_trial5": count("track_from_trial5"),
        "diverged": count("diverged"),
        "claim_track": count("claim_track"),
        "claim_final": count("claim_final"),
        "trial_rmse_worse_joint": per_trial,
        "rules_max": _quantiles(peak) if peak else None,
        "rules_final": _quantiles(final) if final else None,
        "max_norm_over_bound": (None if any(v is None for v in ratios) else max(ratios)) if ratios else None,
        "worst": [{"index": r["index"], "task": r["task"], "last_trial_rmse":
                   [d[-1] for d in r["trial_rmse"].values()], "diverged": r["diverged"]}
                  for r in order[:worst]],
        "wall_time_s": {"sum": sum(r["wall_time_s"] for r in results),
                        "max": max(r["wall_time_s"] for r in results)},
    }
