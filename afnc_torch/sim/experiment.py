"""The paper's section-5 experiment as one configuration: plant, trajectory, disturbance, gains, controller.

:class:`ReproduceConfig` holds every setting of ``afnc reproduce`` (nested dataclasses, saved with
``asdict`` as ``config.json`` and reloadable with :meth:`ReproduceConfig.from_dict`, which rejects unknown
keys); :func:`apply_override` implements ``--set a.b=value``. :func:`build` turns a config into the plant,
the trajectory and a controller, and :func:`run` simulates it. No logging here (see ``afnc_torch/cli``).

Another arm (``afnc reproduce --robot``): :func:`robot_config` derives the same experiment for any
:class:`~afnc_torch.plants.SerialArm` by one rule (the ``robot`` section; docs/robots.md).

Fixed by the paper (defaults; changing them is not a way to meet a target): the two-link arm from
``models/two_link.urdf`` from zero initial state, q_d1 = 1.5 sin(2 pi t), q_d2 = 0.7 cos(2 pi t),
tau_d = (100, 50) sin(2 pi t) N m, K2 = diag(25, 25), K1 = diag(7, 7).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import torch

from .. import jsonio
from ..adaptive.lyapunov import lyap
from ..control import (
    AFNC,
    DEFAULT_GFNN,
    AFNCConfig,
    InverseDynamicsController,
    PDController,
    RBFController,
    pd_gain_matrix,
)
from ..plants import TwoLinkArm
from ..sensing import ActuationConfig, Actuator, EventsConfig, Measurement, SensingConfig, urdf_effort_limits
from ..trajectories import Disturbance, EllipseTrajectory, SumOfSines
from .nominal import FloatNominal, balanced_payload
from .simulate import SimulationRecord, desired_signals, simulate

__all__ = [
    "CONTROLLERS", "DEFAULT_GFNN", "PRESETS", "WARM_START", "ReproduceConfig", "apply_override", "build",
    "RATED_PAYLOAD", "RobotConfig", "nominal_references", "rated_payload_of", "nominal_payload_of",
    "robot_config", "run", "run_models",
]

#: what ``afnc reproduce --init MODEL`` adds to the config before the user's ``--set`` (which overrides
#: it): a trained model is the whole inverse map (offline.py fits u, not a residual). The learner then
#: continues as in the cold start (samples on the desired path, forgetting, refits): measured on 24 family
#: tasks, 24 meet both claims, against 0 with the warm-start settings of issue 6 (learn gate 0.05 rad,
#: warm_p0 0.03, no forgetting, no pruning or reshaping; docs/offline.md, "Warm start"). One learner
#: setting differs (issue 12, second pass): the error threshold e_min = 4 N m, the loaded model's own
#: accuracy (the default ``afnc train-inverse`` is trained to <= 2 % of the RMS torque, ~200 N m on
#: joint 1), so that the learner adds rules for what the model does not know, not for its residual error
#: between its narrow rules (with the cold start's 1.6 N m, the shipped model's 11 rules saw ~500 rule
#: additions and prunings in 1000 samples and plateaus of 0.01-0.02 rad on 3 of 24 tasks; 2.5 and 4 N m:
#: 24 / 24 meet the claims, 8 N m: 24 / 24 but later convergence)
WARM_START: tuple[str, ...] = (
    "afnc.prior=null",
    "afnc.gfnn.e_min=4.0",
)


@dataclasses.dataclass
class PlantConfig:
    """The arm (eq. 25). Overrides of the URDF's parameters (None: the URDF value); ``me`` is link 2 plus
    payload. ``initial_state`` [q1, q2, qd1, qd2] (the paper's zeros)."""

    m1: float | None = None
    lc1: float | None = None
    I1: float | None = None  # noqa: N815 - the paper's name
    me: float | None = None
    lce: float | None = None
    delta_e: float | None = None
    Ie: float | None = None  # noqa: N815 - the paper's name
    integrator: str = "rk4"
    initial_state: list = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])


@dataclasses.dataclass
class TrajectoryConfig:
    """The desired ellipse: q_d1 = A1 sin(2 pi f t), q_d2 = A2 cos(2 pi f t)."""

    amplitude: list = dataclasses.field(default_factory=lambda: [1.5, 0.7])
    frequency: float = 1.0


@dataclasses.dataclass
class DisturbanceConfig:
    """tau_d = scale * amplitude * sin(2 pi f t) N m."""

    amplitude: list = dataclasses.field(default_factory=lambda: [100.0, 50.0])
    frequency: float = 1.0
    scale: float = 1.0


@dataclasses.dataclass
class GainsConfig:
    """The PD-like gains K = [K2 K1] (diagonals) and the nominal input gain G_hat.

    ``nominal_gain``: "nominal" (G_hat = M(q_nominal)^-1 of the URDF arm, q2 = ``nominal_q2``) or
    "identity"."""

    K2: list = dataclasses.field(default_factory=lambda: [25.0, 25.0])  # noqa: N815
    K1: list = dataclasses.field(default_factory=lambda: [7.0, 7.0])  # noqa: N815
    nominal_gain: str = "nominal"
    nominal_q2: float = math.pi / 2


@dataclasses.dataclass
class RBFConfig:
    """The fixed-grid Gaussian baseline of ``afnc compare`` (same adaptive law)."""

    grid: int = 5
    grid_inputs: list = dataclasses.field(default_factory=lambda: [0, 1])
    order: int = 1
    radius: float = 2000.0
    kappa: float = 300.0


@dataclasses.dataclass
class RobotConfig:
    """The arm, when it is not the paper's two-link arm of eq. (25) (docs/robots.md).

    Attributes:
        name: None (the paper's two-link arm, ``plant`` and ``gains.nominal_q2`` apply), a shipped robot
            (``afnc robots``: panda, ur5, so101, two_link) or the path of a URDF file: a
            :class:`~afnc_torch.plants.SerialArm`. :func:`robot_config` fills the rest of the config for
            it by the rules of docs/robots.md.
        base, tip: the chain's base and tip links (None: the shipped robot's, or the URDF's root and only
            leaf).
        payload: kg, a point mass at the tip link's origin on the true plant (the controller never knows
            it; its nominal arm is the URDF's, with ``nominal_payload``).
        rated_payload: kg, the payload the arm is rated for (what the controller may know: a datasheet
            figure; it sizes the supervisor's envelope, :func:`nominal_references`); None: the shipped
            robot's :data:`RATED_PAYLOAD`, 0 for another URDF.
        nominal_payload: kg at the tip of the nominal arm that moves the AFNC's learner samples to the
            desired path (``afnc.sample_at="desired"``) and is its prior; None: derived from the rating
            (:func:`nominal_payload_of`; docs/robots.md, "The nominal arm's payload").
        nominal_pose: (m,) rad, the centre of the desired path and the initial pose; G_hat = M(pose)^-1 of
            the nominal arm (None: the midpoint of the position limits, 0 where unbounded).
        phase: (m,) rad, the phase of each joint's sinusoid q_d,j = pose_j + A_j sin(2 pi f t + phase_j)
            (None: 0, pi/2, 0, pi/2, ...: the paper's sin / cos).
        engine: what steps the true plant: "torch" (SerialArm's RK4; Pinocchio's ABA on the float path)
            or "mujoco" (:class:`~afnc_torch.plants.mujoco_arm.MujocoArm`: MuJoCo's RK4 on the same URDF,
            ``--plant mujoco``); the controller's nominal model is the URDF's torch dynamics either way.
    """

    name: str | None = None
    base: str | None = None
    tip: str | None = None
    payload: float = 0.0
    rated_payload: float | None = None
    nominal_payload: float | None = None
    nominal_pose: list | None = None
    phase: list | None = None
    engine: str = "torch"


#: the rated payloads (kg) the task families draw up to: Franka Panda 3 kg (Franka's datasheet), UR5 5 kg
#: (Universal Robots' datasheet), SO-101 0.25 kg (an assumption: the STS3215 servos' arm has no rating;
#: a few hundred grams is what its builders quote)
RATED_PAYLOAD: dict[str, float] = {"panda": 3.0, "ur5": 5.0, "so101": 0.25, "two_link": 1.0}

#: home poses of the shipped robots (rad), where the midpoint of the limits is not one (the UR5's midpoint
#: is the arm stretched out horizontally; its home pose points the arm up)
HOME_POSES: dict[str, list[float]] = {
    "panda": [0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4],  # Franka's "ready"
    "ur5": [0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0],
}

#: the PD rule: the paper's natural frequency and damping (K2 = 25 = OMEGA**2, K1 = 7 = 2 ZETA OMEGA)
OMEGA, ZETA = 5.0, 0.7


@dataclasses.dataclass
class ReproduceConfig:
    """Every setting of ``afnc reproduce`` (see the module doc).

    Attributes:
        duration, dt: seconds; the control (and integration) step. trial_length: seconds per trial.
        seed: torch's seed (the run is deterministic; kept for reruns with randomised settings).
        input_range_factor: the learner's input range is +-factor times the desired trajectory's peak
            angle, velocity and acceleration per joint.
        input_range_weights: per-input multipliers on the AFNC learner's range, in the order [q1, q2,
            q1', q2', q1'', q2''] (None: all 1). The default [1, 10, 1, 10, 10, 10] de-emphasises joint 2
            and the accelerations in the G-FNN's distance metric and its min-norm consequent fits, so the
            disturbance (a function of the trajectory's phase) is attributed to the phase carried by
            (q1, q1') rather than to q2, whose learning iteration does not contract (a single-frequency
            fixed-point analysis gives |lambda| 0.61 with all weights 1, 0.31 with joint 2 at 1/1;
            docs/reproduce.md, "Input metric"). The RBF baseline's grid does not use them.
        input_range_source: "path" (the default): the ranges above, from the desired path's peaks;
            "limits" (a robot only): the angles' range the URDF's position limits, the velocities' its
            velocity limits, the accelerations' the path's (a URDF has no acceleration limits), each times
            ``input_range_weights`` about its centre (issue 22 item 1: measured against "path" in
            docs/robots.md, "Choices the dimension forces").
        controller: "afnc", "pd", "pd_exact_ff" or "rbf_grid".
        sensing, actuation, events: the measurement model, the torque limits and the run's events
            (payload steps, sensor glitches) of :mod:`afnc_torch.sensing`; the defaults are the ideal
            sensor (the true state), no limits and no events: the paper's runs.
    """

    duration: float = 10.0
    dt: float = 0.001
    trial_length: float = 1.0
    seed: int = 0
    input_range_factor: float = 1.2
    input_range_weights: list | None = dataclasses.field(
        default_factory=lambda: [1.0, 10.0, 1.0, 10.0, 10.0, 10.0]
    )
    input_range_source: str = "path"
    controller: str = "afnc"
    plant: PlantConfig = dataclasses.field(default_factory=PlantConfig)
    trajectory: TrajectoryConfig = dataclasses.field(default_factory=TrajectoryConfig)
    disturbance: DisturbanceConfig = dataclasses.field(default_factory=DisturbanceConfig)
    gains: GainsConfig = dataclasses.field(default_factory=GainsConfig)
    afnc: AFNCConfig = dataclasses.field(default_factory=AFNCConfig.recommended)
    rbf: RBFConfig = dataclasses.field(default_factory=RBFConfig)
    sensing: SensingConfig = dataclasses.field(default_factory=SensingConfig)
    actuation: ActuationConfig = dataclasses.field(default_factory=ActuationConfig)
    events: EventsConfig = dataclasses.field(default_factory=EventsConfig)
    robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        for name in ("duration", "dt", "trial_length", "input_range_factor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if int(round(self.duration / self.dt)) < 1:  # as simulate counts its steps
            raise ValueError(f"duration {self.duration} is shorter than one step of dt = {self.dt}")
        if int(round(self.trial_length / self.dt)) < 1:
            raise ValueError(f"trial_length {self.trial_length} is shorter than one step of dt = {self.dt}")
        if self.input_range_source not in INPUT_RANGE_SOURCES:
            raise ValueError(f"input_range_source must be one of {list(INPUT_RANGE_SOURCES)}, got "
                             f"{self.input_range_source!r}")
        if self.input_range_source == "limits" and self.robot.name is None:
            raise ValueError('input_range_source "limits" needs a robot\'s joint limits (--robot); the '
                             "paper's arm has none")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose one of {sorted(CONTROLLERS)}")
        m = len(self.trajectory.amplitude)
        if len(self.plant.initial_state) != 2 * m or not all(
            isinstance(v, (int, float)) and math.isfinite(v) for v in self.plant.initial_state
        ):
            raise ValueError(f"plant.initial_state must be {2 * m} finite numbers ([q, qd] of the {m} joints "
                             f"of trajectory.amplitude), got {self.plant.initial_state}")
        for name in ("disturbance.amplitude", "gains.K2", "gains.K1", "robot.nominal_pose", "robot.phase"):
            sec, key = name.split(".")
            v = getattr(getattr(self, sec), key)
            if v is None and sec == "robot":
                continue
            if not isinstance(v, (list, tuple)) or len(v) != m:
                raise ValueError(f"{name} must be {m} numbers (one per joint of trajectory.amplitude), "
                                 f"got {v!r}")
        r = self.robot
        if r.name is not None and not isinstance(r.name, str):
            raise ValueError(f"robot.name must be null, a robot name or a URDF path, got {r.name!r}")
        if r.engine not in ("torch", "mujoco"):
            raise ValueError(f"robot.engine must be torch or mujoco, got {r.engine!r}")
        if r.engine == "mujoco" and r.name is None:
            raise ValueError("robot.engine mujoco (--plant mujoco) needs a robot (--robot NAME|PATH.urdf)")
        for name in ("payload", "rated_payload", "nominal_payload"):
            v = getattr(r, name)
            if (v is not None or name == "payload") and (isinstance(v, bool) or not isinstance(
                    v, (int, float)) or not (math.isfinite(v) and v >= 0)):
                null = " null or" if name != "payload" else ""
                raise ValueError(f"robot.{name} must be{null} a finite number >= 0 (kg), got {v!r}")
        if self.gains.nominal_gain not in ("nominal", "identity"):
            raise ValueError(f"gains.nominal_gain must be nominal or identity, got {self.gains.nominal_gain}")
        wts = self.input_range_weights
        n_in = 3 * len(self.trajectory.amplitude)
        def positive(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0

        if wts is not None and (not isinstance(wts, (list, tuple)) or len(wts) != n_in
                                or not all(positive(v) for v in wts)):
            raise ValueError(f"input_range_weights must be {n_in} positive numbers (or null), got {wts!r}")
        self.afnc.validate()
        m = len(self.trajectory.amplitude)
        for name, cls in (("sensing", SensingConfig), ("actuation", ActuationConfig),
                          ("events", EventsConfig)):
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        self.sensing.validate()
        self.actuation.validate(m)
        self.events.validate(m)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ReproduceConfig:
        """Inverse of :meth:`to_dict`; unknown keys (at any level) raise ValueError.

        The strings "Infinity", "-Infinity" and "NaN" are taken as those floats: config.json is standard
        JSON, written by :func:`afnc_torch.jsonio.write_json` (``afnc.learn_gate`` is inf by default)."""
        return _from_dict(cls, jsonio.decode(d), "")


def _from_dict(cls, d, path: str):
    if not isinstance(d, dict):
        raise TypeError(f"config section {path or '<root>'} must be a dict, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        where = f" in {path}" if path else ""
        raise ValueError(f"unknown config key(s){where}: {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for name, value in d.items():
        sub = _SECTIONS.get((cls, name))
        kwargs[name] = _from_dict(sub, value, f"{path}{name}.") if sub is not None else value
    return cls(**kwargs)


_SECTIONS: dict = {}


def _register_sections() -> None:
    for f in ("plant", "trajectory", "disturbance", "gains", "afnc", "rbf", "sensing", "actuation", "events",
              "robot"):
        _SECTIONS[(ReproduceConfig, f)] = {
            "plant": PlantConfig, "trajectory": TrajectoryConfig, "disturbance": DisturbanceConfig,
            "gains": GainsConfig, "afnc": AFNCConfig, "rbf": RBFConfig, "sensing": SensingConfig,
            "actuation": ActuationConfig, "events": EventsConfig, "robot": RobotConfig,
        }[f]


_register_sections()


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        low = text.strip().lower()
        if low in ("inf", "+inf", "infinity"):
            return math.inf
        if low in ("true", "false"):
            return low == "true"
        if low in ("none", "null"):
            return None
        return text


def apply_override(config: ReproduceConfig, assignment: str) -> ReproduceConfig:
    """A new config with one ``key.path=value`` applied (value parsed as JSON, else a string).

    Nested dataclass fields and dict entries (``afnc.gfnn.e_min=10``) are reachable; an unknown key
    raises ValueError naming it. The result is validated.
    """
    if "=" not in assignment:
        raise ValueError(f"--set expects key=value, got {assignment!r}")
    key, text = assignment.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ValueError(f"bad key {key!r}")
    d = config.to_dict()

    def known(node, i):  # the keys at that level, as full key paths (what --config's error lists)
        return sorted(".".join([*parts[:i], k]) for k in node)

    node = d
    for i, p in enumerate(parts[:-1]):
        if not isinstance(node, dict) or p not in node:
            where = f"; known: {known(node, i)}" if isinstance(node, dict) else ""
            raise ValueError(f"unknown config key {'.'.join(parts[: i + 1])!r}{where}")
        node = node[p]
    last = parts[-1]
    if not isinstance(node, dict):
        raise ValueError(f"config key {'.'.join(parts[:-1])!r} is not a section")
    is_gfnn = parts[:-1] == ["afnc", "gfnn"]
    if last not in node and not is_gfnn:
        raise ValueError(f"unknown config key {key!r}; known: {known(node, len(parts) - 1)}")
    node[last] = _parse_value(text)
    return ReproduceConfig.from_dict(d)


CONTROLLERS = ("afnc", "pd", "pd_exact_ff", "rbf_grid")
#: where the learner's input ranges come from (``ReproduceConfig.input_range_source``)
INPUT_RANGE_SOURCES = ("path", "limits")

#: named controller settings (``--preset NAME``, applied before ``--set``). "paper": the paper's reading
#: of the AFNC, in which the adaptive law (17) acts: the learner's samples at the measured state (z_bar,
#: the torque applied), W(0) taken from the learner only when its structure changes, the law stepping
#: every ``update_every`` control steps in between (under the defaults, ``w0_policy="every_sample"``
#: re-takes W(0) at every learner sample and the law's steps are overwritten: it is inert there;
#: docs/sensing.md)
PRESETS: dict[str, tuple[str, ...]] = {
    "paper": ("afnc.sample_at=actual", "afnc.w0_policy=on_structure_change", "afnc.adapt=true"),
}


def input_range(cfg: ReproduceConfig, *, weighted: bool = False) -> tuple[list, list]:
    """(mins, maxs) of the G-FNN's inputs [q, q', q''] in rad, rad/s, rad/s^2: +-``input_range_factor``
    times the desired trajectory's peaks (times ``input_range_weights`` when ``weighted``, the range
    the AFNC's learner scales by)."""
    return input_range_of(cfg, weighted=weighted)


def input_range_of(cfg: ReproduceConfig, dtype=torch.float64, *, weighted: bool = False):
    amp = torch.tensor([float(a) for a in cfg.trajectory.amplitude], dtype=dtype)
    w = 2 * math.pi * float(cfg.trajectory.frequency)
    peak = torch.cat([amp, amp * w, amp * w * w]) * cfg.input_range_factor
    m = amp.shape[0]
    centre = torch.zeros_like(peak)
    if cfg.robot.name is not None:
        # a robot's path is centred on its nominal pose: the angles' range is centred there too
        centre[:m] = torch.tensor(nominal_pose_of(cfg), dtype=dtype)
    if cfg.input_range_source == "limits":  # the URDF's position and velocity limits (validate: a robot)
        lim = load_arm(cfg).limits
        lo, hi = (torch.tensor([float(v) for v in x], dtype=dtype) for x in (lim.lower, lim.upper))
        centre[:m] = (lo + hi) / 2
        peak[:m] = (hi - lo) / 2
        peak[m:2 * m] = torch.tensor([float(v) for v in lim.velocity], dtype=dtype)
    if weighted and cfg.input_range_weights is not None:
        peak = peak * torch.as_tensor([float(v) for v in cfg.input_range_weights], dtype=dtype)
    if cfg.robot.name is None:
        return (-peak).tolist(), peak.tolist()
    return (centre - peak).tolist(), (centre + peak).tolist()


#: the paper's disturbance relative to the nominal arm's peak path torque: tau_d = (100, 50) N m against
#: tau_bar = (337.5, 130.8) N m on the two-link arm (ratios 0.30, 0.38): a robot's tau_d,j = RHO tau_bar_j
DISTURBANCE_RATIO = 1.0 / 3.0
#: the two-link arm's |tau_bar| (N m): a robot's learner thresholds (e_max, e_min) are the defaults times
#: |tau_bar_robot| / this (the learner's error is the norm over the joints' torques)
TWO_LINK_TORQUE_NORM = math.hypot(337.5062916432065, 130.82003248151625)


def load_arm(cfg: ReproduceConfig, *, payload: float = 0.0, disturbance=None, integrator: str = "rk4"):
    """The :class:`~afnc_torch.plants.SerialArm` of ``cfg.robot`` (a shipped name or a URDF path), with a
    point-mass payload (kg, a float or (B,) per arm) at the tip."""
    from pathlib import Path

    from ..plants import SerialArm
    from ..plants.serial import ROBOTS

    r = cfg.robot
    links = {k: v for k, v in (("base_link", r.base), ("tip_link", r.tip)) if v is not None}
    kwargs = dict(disturbance=disturbance, integrator=integrator, **links)
    if isinstance(payload, torch.Tensor):  # per arm, (B,) kg (afnc evaluate --robot)
        kwargs["payload"] = {"mass": payload}
    elif payload:
        kwargs["payload"] = {"mass": float(payload)}
    if r.name in ROBOTS:
        return SerialArm.from_name(r.name, **kwargs)
    if not Path(r.name).is_file():
        shipped = ", ".join(sorted(ROBOTS))
        raise ValueError(f"unknown robot {r.name!r}: neither a shipped robot ({shipped}) nor a URDF file")
    return SerialArm(r.name, kwargs.pop("base_link", None), kwargs.pop("tip_link", None), **kwargs)


def _default_pose(name: str | None, arm) -> list[float]:
    """A robot's nominal pose: its home pose (:data:`HOME_POSES`) or the midpoint of its position limits
    (0 where a joint is unbounded)."""
    if name in HOME_POSES and len(HOME_POSES[name]) == arm.dof:
        return list(HOME_POSES[name])
    lo, hi = arm.limits.lower, arm.limits.upper
    return [0.5 * (a + b) if math.isfinite(a) and math.isfinite(b) else 0.0 for a, b in zip(lo, hi)]


def nominal_pose_of(cfg: ReproduceConfig) -> list[float]:
    r = cfg.robot
    if r.nominal_pose is not None:
        return [float(v) for v in r.nominal_pose]
    return _default_pose(r.name, load_arm(cfg))


def desired_trajectory(cfg: ReproduceConfig):
    """The desired path: the paper's ellipse, or a robot's per-joint sinusoids about its nominal pose."""
    if cfg.robot.name is None:
        return EllipseTrajectory(cfg.trajectory.amplitude, cfg.trajectory.frequency)
    m = len(cfg.trajectory.amplitude)
    phase = cfg.robot.phase if cfg.robot.phase is not None else [(j % 2) * math.pi / 2 for j in range(m)]
    return SumOfSines([[float(a) for a in cfg.trajectory.amplitude]], float(cfg.trajectory.frequency),
                      [[float(p) for p in phase]], nominal_pose_of(cfg))


def _robot_parts(cfg: ReproduceConfig, dist):
    """(true plant, nominal arm, G_hat) of a robot config: the true plant carries the payload and the
    disturbance; the nominal arm is the URDF's alone."""
    plant = load_arm(cfg, payload=cfg.robot.payload, disturbance=dist, integrator=cfg.plant.integrator)
    m = plant.dof
    if cfg.robot.engine == "mujoco":
        from ..plants.mujoco_arm import MujocoArm

        plant = MujocoArm(load_arm(cfg), payload=cfg.robot.payload, disturbance=dist)
    if len(cfg.trajectory.amplitude) != m:
        raise ValueError(f"trajectory.amplitude has {len(cfg.trajectory.amplitude)} entries, the robot "
                         f"{cfg.robot.name!r} has {m} joints (plant.initial_state needs {2 * m})")
    nominal = load_arm(cfg)
    dtype = torch.float64
    if cfg.gains.nominal_gain == "identity":
        G_hat = torch.eye(m, dtype=dtype)
    else:
        G_hat = torch.linalg.inv(nominal.mass_matrix(torch.tensor([nominal_pose_of(cfg)], dtype=dtype))[0])
    return plant, nominal, G_hat


def build(cfg: ReproduceConfig, controller: str | None = None, *, model=None, learner_state=None):
    """(plant, trajectory, controller) for a config; ``controller`` overrides ``cfg.controller``.

    ``model`` (a GFNN) and ``learner_state`` (its learner's ``state_dict``) warm-start the AFNC (see
    :class:`~afnc_torch.AFNC`); :data:`WARM_START` lists the settings ``afnc reproduce --init`` adds."""
    cfg.validate()
    name = cfg.controller if controller is None else controller
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}")
    dtype = torch.float64
    p = cfg.plant
    dist = Disturbance(cfg.disturbance.amplitude, cfg.disturbance.frequency, scale=cfg.disturbance.scale)
    nominal_arm = None
    if cfg.robot.name is not None:
        plant, nominal_arm, G_hat = _robot_parts(cfg, dist)
    else:
        overrides = {k: getattr(p, k) for k in ("m1", "lc1", "I1", "me", "lce", "delta_e", "Ie")
                     if getattr(p, k) is not None}
        plant = TwoLinkArm(disturbance=dist, integrator=p.integrator, **overrides)
    traj = desired_trajectory(cfg)
    m = plant.m
    K = pd_gain_matrix(cfg.gains.K2, cfg.gains.K1, dtype=dtype)
    if nominal_arm is None and cfg.gains.nominal_gain == "identity":
        G_hat = torch.eye(2, dtype=dtype)
    elif nominal_arm is None:
        # the nominal arm is the URDF's (no payload override): the controller does not know the true plant
        nominal = TwoLinkArm()
        qn = torch.tensor([[0.0, float(cfg.gains.nominal_q2)]], dtype=dtype)
        G_hat = torch.linalg.inv(nominal.mass_matrix(qn)[0])
    pd = cfg.afnc.pd
    if name == "pd":
        ctrl = PDController(K, pd=pd, G_hat=G_hat)
    elif name == "pd_exact_ff":
        def inverse_dynamics(q, qd, qdd, t):
            return plant.inverse_dynamics(q, qd, qdd, dist(t))
        ctrl = InverseDynamicsController(inverse_dynamics, K, pd=pd, G_hat=G_hat)
    elif name == "rbf_grid":
        r = cfg.rbf
        ctrl = RBFController(K, input_range_of(cfg), grid=r.grid, grid_inputs=tuple(r.grid_inputs),
                             order=r.order, radius=r.radius, pd=pd, G_hat=G_hat, kappa=r.kappa,
                             Q=cfg.afnc.Q_scale * torch.eye(2 * m, dtype=dtype),
                             update_every=cfg.afnc.update_every)
    else:
        scale, envelope = nominal_references(cfg, K, G_hat)
        # the URDF's arm (a robot's with its nominal payload at the tip), no disturbance: never the true plant
        if nominal_arm is not None and (p_nom := nominal_payload_of(cfg)):
            nominal_arm = load_arm(cfg, payload=p_nom)
        nominal = (TwoLinkArm().inverse_dynamics if nominal_arm is None
                   else FloatNominal(nominal_arm).inverse_dynamics)
        ctrl = AFNC(K, G_hat, cfg.afnc, input_range=input_range_of(cfg, weighted=True), model=model,
                    learner_state=learner_state, torque_scale=scale, pd_envelope=envelope,
                    period=cfg.trial_length, nominal=nominal, ideal_sensor=cfg.sensing.is_ideal(),
                    velocity_noise=cfg.sensing.velocity_noise(cfg.dt))
    return plant, traj, ctrl


def nominal_references(cfg: ReproduceConfig, K, G_hat) -> tuple[list[float], list[float]]:
    """What the controller can know before it runs, from the URDF's nominal arm (never the true plant,
    never the disturbance) and the desired path: (tau_bar (m floats), [V_12, V_2]).

    tau_bar_j: the peak |torque_j| of the nominal inverse dynamics along one period of the desired path
    (the AFNC's ``ff_limit`` unit). PD alone (the same PD-like term) runs on the nominal arm without
    disturbance over two periods from the initial state, and for a robot with a rated payload
    (:func:`rated_payload_of`) once more with that payload at the tip; V_12, V_2: the
    peaks of V = e_vec^T P e_vec (P of eq. 15 for the AFNC's Q) of those runs over trials 1-2 and over
    trial 2 (the larger of the two runs'; the AFNC's supervisor limits: docs/robots.md, "The supervisor's
    envelope")."""

    dtype = torch.float64
    nominal = TwoLinkArm() if cfg.robot.name is None else load_arm(cfg)  # the URDF's: no payload, disturbance
    traj = desired_trajectory(cfg)
    m = nominal.m
    period = float(cfg.trial_length)
    n = max(2, int(round(period / cfg.dt)))
    times = torch.arange(n, dtype=dtype) * cfg.dt
    d = desired_signals(traj, times)
    tau = nominal.inverse_dynamics(d[:, :m], d[:, m:2 * m], d[:, 2 * m:], torch.zeros(n, m, dtype=dtype))
    scale = tau.abs().amax(0).clamp_min(1e-6).tolist()
    x0 = torch.tensor([cfg.plant.initial_state], dtype=dtype)
    pd = PDController(K, pd=cfg.afnc.pd if cfg.afnc.pd != "model" else "inverse_gain", G_hat=G_hat)
    P = lyap(pd.A, cfg.afnc.Q_scale * torch.eye(K.shape[1], dtype=dtype))
    arms = [nominal]
    rated = rated_payload_of(cfg)
    if rated > 0:  # the arm the datasheet allows at its worst: the URDF's with the rated payload at the tip
        arms.append(load_arm(cfg, payload=rated))
    envelope = [0.0, 0.0]
    for arm in arms:
        rec = simulate(arm, pd, traj, 2 * n * cfg.dt, cfg.dt, initial_state=x0)
        e = rec.error[:, 0]
        V = torch.einsum("ti,ij,tj->t", e, P, e)
        env = [float(V.max()), float(V[n:].max()) if V.shape[0] > n else float(V.max())]
        envelope = [max(a, b) for a, b in zip(envelope, env)]
    return scale, envelope


def rated_payload_of(cfg: ReproduceConfig) -> float:
    """The payload (kg, at the tip) the arm is rated for: ``cfg.robot.rated_payload``, else the shipped
    robot's :data:`RATED_PAYLOAD` (0 for another URDF; 0 for the paper's arm, its URDF holds its 2 kg)."""
    r = cfg.robot
    if r.name is None:
        return 0.0
    return float(r.rated_payload if r.rated_payload is not None else RATED_PAYLOAD.get(r.name, 0.0))


def nominal_payload_of(cfg: ReproduceConfig) -> float:
    """The payload (kg) at the tip of the AFNC's nominal arm: ``robot.nominal_payload``, else the one that
    balances its inertia error over the rating at the nominal pose
    (:func:`~afnc_torch.sim.nominal.balanced_payload`); 0 for the paper's arm or an unrated one."""
    r, rated = cfg.robot, rated_payload_of(cfg)
    if r.name is None or r.nominal_payload is not None or rated == 0:
        return float(r.nominal_payload or 0.0) if r.name is not None else 0.0
    q = torch.tensor([nominal_pose_of(cfg)], dtype=torch.float64)
    M0, MR = (load_arm(cfg, payload=p).mass_matrix(q)[0] for p in (0.0, rated))
    return balanced_payload(M0, MR, rated)


#: the peak nominal path torque a robot's default path may need, as a share of each joint's effort limit
#: (at the family's largest amplitude and frequency, x 1.2 and 1.5 Hz, with the rated payload)
EFFORT_SHARE = 0.8
#: the default path's largest amplitude (rad) and its share of a joint's velocity limit at 1 Hz
MAX_AMPLITUDE = 0.5
VELOCITY_SHARE = 0.5


def gravity_stiffness(arm, M_pd, q) -> float:
    """The gravity's largest negative stiffness at the poses ``q`` ((T, m)) as the PD sees it (in
    acceleration units through ``M_pd``, the PD's mass matrix): max over the poses of the largest
    eigenvalue of -M_pd^-1 dg/dq of ``arm`` (0 where gravity stiffens every pose)."""
    jac = torch.autograd.functional.jacobian(lambda x: arm.gravity_torque(x).sum(0), q)  # (m, T, m)
    hess = jac.permute(1, 0, 2)
    hess = 0.5 * (hess + hess.transpose(1, 2))  # dg/dq is the potential's Hessian: symmetric
    lam = torch.linalg.eigvals(-torch.linalg.solve(M_pd.expand_as(hess), hess)).real.amax()
    return max(0.0, float(lam))


def robot_config(robot: str, base: str | None = None, tip: str | None = None, *,
                 payload: float | None = None) -> ReproduceConfig:
    """The paper's experiment on another arm (``afnc reproduce --robot``): the defaults of
    :class:`ReproduceConfig` with everything the dimension and the arm set derived by one rule for every
    robot (docs/robots.md):

    - nominal pose: the robot's home pose or the midpoint of its position limits; the arm starts there at
      rest; G_hat = M(pose)^-1 of the nominal (URDF) arm, K2 = omega^2 I, K1 = 2 zeta omega I (zeta = 0.7,
      in acceleration units: the PD torque is M(pose) (K2 e + K1 e')), omega^2 = OMEGA^2 + max(2 lambda_g,
      lambda_path): lambda_g the gravity's negative stiffness at the pose (nominal arm), lambda_path its
      largest on the family's largest path with the rated payload (:func:`gravity_stiffness`);
    - the path q_d,j = pose_j + A_j sin(2 pi t + phase_j) at 1 Hz, phases 0, pi/2, 0, ... (the paper's
      sin / cos), A_j = min(MAX_AMPLITUDE, 0.8 of the room to the nearer position limit / 1.2,
      VELOCITY_SHARE of the velocity limit / 2 pi), all shrunk by 0.9 until the nominal arm with the rated
      payload stays within EFFORT_SHARE of each effort limit at the family's 1.2 A and 1.5 Hz;
    - tau_d,j = DISTURBANCE_RATIO tau_bar_j (tau_bar: the nominal arm's peak path torque), 1 Hz;
    - payload: half the rated payload (:data:`RATED_PAYLOAD`, 0 for an unrated URDF) unless given;
    - the learner: the defaults' error thresholds e_max, e_min times |tau_bar| / |tau_bar| of the two-link
      arm; input weights 1 on joint 1's angle and velocity, 10 on every other input (the paper's
      [1, 10, 1, 10, 10, 10] for m = 2).

    Raises:
        ValueError: an unknown robot, bad links, or an arm whose gravity torque at the pose alone
            exceeds the effort limits.
    """
    cfg = ReproduceConfig()
    cfg.robot = RobotConfig(name=str(robot), base=base, tip=tip)
    arm = load_arm(cfg)
    m = arm.dof
    name = cfg.robot.name
    pose = _default_pose(name, arm)
    lo, hi, vel, eff = arm.limits.lower, arm.limits.upper, arm.limits.velocity, arm.limits.effort
    amp = []
    for j in range(m):
        room = min(pose[j] - lo[j], hi[j] - pose[j])
        a = min(MAX_AMPLITUDE, 0.8 * room / 1.2, VELOCITY_SHARE * vel[j] / (2 * math.pi))
        if not a > 0:
            raise ValueError(f"joint {arm.joint_names[j]!r}: its pose {pose[j]:.4g} leaves no room inside "
                             f"the limits [{lo[j]:.4g}, {hi[j]:.4g}]")
        amp.append(a)
    rated = RATED_PAYLOAD.get(name, 0.0)
    heavy = load_arm(cfg, payload=rated) if rated else arm
    phase = [(j % 2) * math.pi / 2 for j in range(m)]
    dtype = torch.float64
    times = torch.arange(1000, dtype=dtype) / 1000.0 / 1.5

    def peak(arm_, scale: float, f: float) -> list[float]:
        tr = SumOfSines([[scale * a for a in amp]], f, [phase], pose)
        d = desired_signals(tr, times)
        return arm_.inverse_dynamics(d[:, :m], d[:, m:2 * m], d[:, 2 * m:]).abs().amax(0).tolist()

    for _ in range(40):
        if all(t <= EFFORT_SHARE * e for t, e in zip(peak(heavy, 1.2, 1.5), eff)):
            break
        amp = [0.9 * a for a in amp]
    else:
        raise ValueError(f"robot {name!r}: the torque at its pose {pose} exceeds {EFFORT_SHARE} of the "
                         f"effort limits {list(eff)} whatever the amplitude")
    cfg.trajectory.amplitude = amp
    cfg.trajectory.frequency = 1.0
    cfg.robot.nominal_pose = pose
    cfg.robot.phase = phase
    cfg.robot.payload = 0.5 * rated if payload is None else float(payload)
    cfg.plant.initial_state = list(pose) + [0.0] * m
    # the gravity's negative stiffness at the pose, in acceleration units: lambda_g = the largest eigenvalue
    # of -M^-1 dg/dq of the nominal arm (0 for the paper's horizontal arm); omega^2 = OMEGA^2 + 2 lambda_g
    # keeps the linearised PD loop at the pose as stiff as the paper's (with a margin for the payload)
    q0 = torch.tensor(pose, dtype=dtype)
    M0 = arm.mass_matrix(q0[None])[0]
    jac = torch.autograd.functional.jacobian(lambda q: arm.gravity_torque(q[None])[0], q0)
    lam_g = max(0.0, float(torch.linalg.eigvals(-torch.linalg.solve(M0, jac)).real.max()))
    # ... and at every point of the family's largest path (x 1.2 A) with the rated payload, through the PD's
    # M(pose): lambda_path = max_t of the largest eigenvalue of -M(pose)^-1 dg_rated/dq (q_d(t)); the loop
    # linearised there keeps at least the paper's stiffness, omega^2 - lambda_path >= OMEGA^2 (a path far
    # from the pose, or a payload heavy for the arm, meets a stiffer gravity than the pose's)
    wide = SumOfSines([[1.2 * a for a in amp]], 1.0, [phase], pose)
    on_path = desired_signals(wide, torch.arange(200, dtype=dtype) / 200)[:, :m]
    lam_path = gravity_stiffness(heavy, M0, on_path)
    omega = math.sqrt(OMEGA ** 2 + max(2.0 * lam_g, lam_path))
    cfg.gains.K2, cfg.gains.K1 = [omega ** 2] * m, [2 * ZETA * omega] * m
    cfg.input_range_weights = [1.0] + [10.0] * (m - 1) + [1.0] + [10.0] * (m - 1) + [10.0] * m
    cfg.disturbance.frequency = 1.0
    cfg.disturbance.amplitude = [0.0] * m
    cfg.validate()
    times = torch.arange(1000, dtype=dtype) / 1000.0
    d = desired_signals(desired_trajectory(cfg), times)
    tau_bar = arm.inverse_dynamics(d[:, :m], d[:, m:2 * m], d[:, 2 * m:]).abs().amax(0)
    cfg.disturbance.amplitude = [DISTURBANCE_RATIO * float(t) for t in tau_bar]
    ratio = float(tau_bar.norm()) / TWO_LINK_TORQUE_NORM
    g = cfg.afnc.gfnn
    g["e_max"], g["e_min"] = DEFAULT_GFNN["e_max"] * ratio, DEFAULT_GFNN["e_min"] * ratio
    cfg.validate()
    return cfg


def run(cfg: ReproduceConfig, controller: str | None = None, *, callback=None, model=None,
        learner_state=None, on_build=None, trial_callback=None,
        callback_every: int = 100) -> tuple[SimulationRecord, Any]:
    """Build and simulate; returns (record, controller).

    ``callback(k, total)`` is simulate's progress callback, every ``callback_every`` steps (the CLI's
    structure snapshots pass ``afnc.update_every``: at every block, where the record's block statistics
    are taken, so both carry the same times); ``on_build(controller)``, if given, is called
    once the controller is built, before the first step (e.g. to watch its network);
    ``trial_callback(i, rmse)`` is simulate's per-trial hook (which may stop the run early)."""
    torch.manual_seed(int(cfg.seed))
    plant, traj, ctrl = build(cfg, controller, model=model, learner_state=learner_state)
    if on_build is not None:
        on_build(ctrl)
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    measurement, actuator, events = run_models(cfg, plant)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0, trial_length=cfg.trial_length,
                   callback=callback, callback_every=callback_every, trial_callback=trial_callback,
                   measurement=measurement, actuator=actuator, plant_events=events)
    return rec, ctrl


def _payload_step(kg: float):
    def add(plant, kg=kg):
        plant.set_parameters(me=float(plant.me) + kg)
    return add


def run_models(cfg: ReproduceConfig, plant) -> tuple:
    """(measurement or None, actuator or None, plant events) of a config for :func:`simulate`: None
    and [] for the ideal sensor, no limits and no events (the loop is then today's, bit for bit)."""
    m = len(cfg.trajectory.amplitude)
    s = cfg.sensing
    measurement = None
    if not s.is_ideal() or cfg.events.glitches:
        measurement = Measurement(s, m, cfg.dt, glitches=cfg.events.glitches)
    lim = cfg.actuation.torque_limit
    actuator = None
    if lim == "urdf":
        arm = getattr(plant, "arm", plant)  # (a MujocoArm: its SerialArm's URDF)
        actuator = Actuator(urdf_effort_limits(arm.urdf))
    elif lim is not None:
        actuator = Actuator(lim)
    if not hasattr(plant, "me"):  # a robot (SerialArm, MujocoArm): no link-2-plus-payload parameter
        if cfg.events.payload:
            raise ValueError("events.payload changes the two-link arm's me; a robot's payload is "
                             "robot.payload")
        return measurement, actuator, []
    me = float(plant.me)
    for p in sorted(cfg.events.payload, key=lambda p: p["time"]):
        me += float(p["kg"])
        if me <= 0:
            raise ValueError(f"events.payload: me would be {me} kg after the step at {p['time']} s "
                             "(must stay positive)")
    events = [(float(p["time"]), _payload_step(float(p["kg"]))) for p in cfg.events.payload]
    return measurement, actuator, events
