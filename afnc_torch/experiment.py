"""The paper's section-5 experiment as one configuration: plant, trajectory, disturbance, gains, controller.

:class:`ReproduceConfig` holds every setting of ``afnc reproduce`` (nested dataclasses, saved with
``asdict`` as ``config.json`` and reloadable with :meth:`ReproduceConfig.from_dict`, which rejects unknown
keys); :func:`apply_override` implements ``--set a.b=value``. :func:`build` turns a config into the plant,
the trajectory and a controller, and :func:`run` simulates it. No logging here (see ``afnc_torch/cli``).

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

from . import jsonio
from .control import AFNC, AFNCConfig, InverseDynamicsController, PDController, RBFController, pd_gain_matrix
from .lyapunov import lyap
from .plants import TwoLinkArm
from .sensing import ActuationConfig, Actuator, EventsConfig, Measurement, SensingConfig, urdf_effort_limits
from .simulate import SimulationRecord, desired_signals, simulate
from .trajectories import Disturbance, EllipseTrajectory

__all__ = [
    "CONTROLLERS",
    "DEFAULT_GFNN",
    "PRESETS",
    "WARM_START",
    "ReproduceConfig",
    "apply_override",
    "build",
    "nominal_references",
    "run",
    "run_models",
]

#: the G-FNN learner settings chosen for the closed loop (documented in docs/reproduce.md)
DEFAULT_GFNN: dict[str, Any] = {
    "e_max": 110.0,
    "e_min": 1.6,
    "eps_min": 0.5,
    "eps_max": 0.6,
    "k_overlap": 2.0,
    "k_mf": 0.3,
    "k_err": 0.0015,
    "schedule": "exponential",
    "beta": 0.95,
    "gamma": 0.99,
    "k_w": 0.95,
    "consequents": "recursive",
    # RLS forgetting (issue 11): a sample placed on the desired path (afnc.sample_at) is shifted by the
    # nominal model, whose error grows with the tracking error at the time; forgetting 0.95 per sample
    # (a memory of about 0.2 s) discards the samples taken while the arm tracked worse (docs/reproduce.md)
    "forgetting": 0.95,
    "window": 350,
    "scale_inputs": True,
    "rls_p0": 1e4,
    "rls_refit": True,
    "max_rules": 12,
    "prune_underdetermined": True,
    "first_rule_regressor": "standard",
    # the ERR from the Cholesky factor of the window's Gram matrix (Householder QR where that is
    # ill-conditioned) instead of the reference's column-by-column Gram-Schmidt: the same pruning and
    # width decisions on this task (identical per-trial RMSE) at a fraction of the cost per structure edit
    "err_method": "cholesky",
}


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
    controller: str = "afnc"
    plant: PlantConfig = dataclasses.field(default_factory=PlantConfig)
    trajectory: TrajectoryConfig = dataclasses.field(default_factory=TrajectoryConfig)
    disturbance: DisturbanceConfig = dataclasses.field(default_factory=DisturbanceConfig)
    gains: GainsConfig = dataclasses.field(default_factory=GainsConfig)
    afnc: AFNCConfig = dataclasses.field(
        default_factory=lambda: AFNCConfig(kappa=14.0, margin=1.0, w0_policy="every_sample",
                                           sample_at="desired", model_gate=True, acceleration="filtered",
                                           gfnn=dict(DEFAULT_GFNN))
    )
    rbf: RBFConfig = dataclasses.field(default_factory=RBFConfig)
    sensing: SensingConfig = dataclasses.field(default_factory=SensingConfig)
    actuation: ActuationConfig = dataclasses.field(default_factory=ActuationConfig)
    events: EventsConfig = dataclasses.field(default_factory=EventsConfig)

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
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose one of {sorted(CONTROLLERS)}")
        if len(self.plant.initial_state) != 4 or not all(
            isinstance(v, (int, float)) and math.isfinite(v) for v in self.plant.initial_state
        ):
            raise ValueError(f"plant.initial_state must be 4 finite numbers, got {self.plant.initial_state}")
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
    for f in ("plant", "trajectory", "disturbance", "gains", "afnc", "rbf", "sensing", "actuation", "events"):
        _SECTIONS[(ReproduceConfig, f)] = {
            "plant": PlantConfig, "trajectory": TrajectoryConfig, "disturbance": DisturbanceConfig,
            "gains": GainsConfig, "afnc": AFNCConfig, "rbf": RBFConfig, "sensing": SensingConfig,
            "actuation": ActuationConfig, "events": EventsConfig,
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
    return _input_range(cfg, weighted=weighted)


def _input_range(cfg: ReproduceConfig, dtype=torch.float64, *, weighted: bool = False):
    amp = torch.tensor([float(a) for a in cfg.trajectory.amplitude], dtype=dtype)
    w = 2 * math.pi * float(cfg.trajectory.frequency)
    peak = torch.cat([amp, amp * w, amp * w * w]) * cfg.input_range_factor
    if weighted and cfg.input_range_weights is not None:
        peak = peak * torch.as_tensor([float(v) for v in cfg.input_range_weights], dtype=dtype)
    return (-peak).tolist(), peak.tolist()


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
    overrides = {k: getattr(p, k) for k in ("m1", "lc1", "I1", "me", "lce", "delta_e", "Ie")
                 if getattr(p, k) is not None}
    dist = Disturbance(cfg.disturbance.amplitude, cfg.disturbance.frequency, scale=cfg.disturbance.scale)
    plant = TwoLinkArm(disturbance=dist, integrator=p.integrator, **overrides)
    traj = EllipseTrajectory(cfg.trajectory.amplitude, cfg.trajectory.frequency)
    K = pd_gain_matrix(cfg.gains.K2, cfg.gains.K1, dtype=dtype)
    if cfg.gains.nominal_gain == "identity":
        G_hat = torch.eye(2, dtype=dtype)
    else:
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
        ctrl = RBFController(K, _input_range(cfg), grid=r.grid, grid_inputs=tuple(r.grid_inputs),
                             order=r.order, radius=r.radius, pd=pd, G_hat=G_hat, kappa=r.kappa,
                             Q=cfg.afnc.Q_scale * torch.eye(4, dtype=dtype),
                             update_every=cfg.afnc.update_every)
    else:
        scale, envelope = nominal_references(cfg, K, G_hat)
        nominal = TwoLinkArm().inverse_dynamics  # the URDF's arm, no disturbance: never the true plant
        ctrl = AFNC(K, G_hat, cfg.afnc, input_range=_input_range(cfg, weighted=True), model=model,
                    learner_state=learner_state, torque_scale=scale, pd_envelope=envelope,
                    period=cfg.trial_length, nominal=nominal)
    return plant, traj, ctrl


def nominal_references(cfg: ReproduceConfig, K, G_hat) -> tuple[list[float], list[float]]:
    """What the controller can know before it runs, from the URDF's nominal arm (never the true plant,
    never the disturbance) and the desired path: (tau_bar (m floats), [V_12, V_2]).

    tau_bar_j: the peak |torque_j| of the nominal inverse dynamics along one period of the desired path
    (the AFNC's ``ff_limit`` unit). PD alone (the same PD-like term) runs on the nominal
    arm without disturbance over the second period from the configured initial state; V_12, V_2: the
    peaks of V = e_vec^T P e_vec (P of eq. 15 for the AFNC's Q) of that run over trials 1-2 and over trial
    2 (the AFNC's supervisor limits)."""

    dtype = torch.float64
    nominal = TwoLinkArm()  # the URDF's arm: no payload override, no disturbance
    traj = EllipseTrajectory(cfg.trajectory.amplitude, cfg.trajectory.frequency)
    period = float(cfg.trial_length)
    n = max(2, int(round(period / cfg.dt)))
    times = torch.arange(n, dtype=dtype) * cfg.dt
    d = desired_signals(traj, times)
    tau = nominal.inverse_dynamics(d[:, :2], d[:, 2:4], d[:, 4:6], torch.zeros(n, 2, dtype=dtype))
    scale = tau.abs().amax(0).clamp_min(1e-6).tolist()
    x0 = torch.tensor([cfg.plant.initial_state], dtype=dtype)
    pd = PDController(K, pd=cfg.afnc.pd if cfg.afnc.pd != "model" else "inverse_gain", G_hat=G_hat)
    rec = simulate(nominal, pd, traj, 2 * n * cfg.dt, cfg.dt, initial_state=x0)
    P = lyap(pd.A, cfg.afnc.Q_scale * torch.eye(K.shape[1], dtype=dtype))
    e = rec.error[:, 0]
    V = torch.einsum("ti,ij,tj->t", e, P, e)
    envelope = [float(V.max()), float(V[n:].max()) if V.shape[0] > n else float(V.max())]
    return scale, envelope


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
        actuator = Actuator(urdf_effort_limits(plant.urdf))
    elif lim is not None:
        actuator = Actuator(lim)
    me = float(plant.me)
    for p in sorted(cfg.events.payload, key=lambda p: p["time"]):
        me += float(p["kg"])
        if me <= 0:
            raise ValueError(f"events.payload: me would be {me} kg after the step at {p['time']} s "
                             "(must stay positive)")
    events = [(float(p["time"]), _payload_step(float(p["kg"]))) for p in cfg.events.payload]
    return measurement, actuator, events
