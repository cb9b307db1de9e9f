"""What a real arm's controller sees and what its actuators can give: measurement, saturation, events.

The plant integrates the true state and the metrics use it; the controller sees only the measurement
(issue 20). Per control step k (time t_k = k dt), for an arm with m joints and state [q, q']:

    reading   q_r = Delta round((q + n_q,k) / Delta)      Delta = 2 pi / counts_per_rev (no rounding when
                                                           counts_per_rev is None), n_q,k ~ N(0, q_noise^2)
              (a glitch at step k replaces q_r of one joint by NaN or adds an outlier to it)
    velocity  "sensor":     q'_r = q' + n_v,k,   n_v,k ~ N(0, qd_noise^2) (white)
              "difference": q'_r = (q_m,k - q_m,k-1) / dt, the backward difference of the accepted
                            measured positions (0 at k = 0)
    check     a reading is rejected when it is not finite or (``max_jump`` set) when a joint's q_r is
              farther than max_jump from the prediction q_m,k-1 + q'_m,k-1 dt; a rejected reading is
              replaced by that prediction (q'_m held) and counted. After ``hold_limit`` rejections in a
              row a finite reading is accepted again (a real jump, not a glitch).
    delay     the controller at step k gets the checked measurement of step k - delay (of step 0 before).

The noise comes from the configuration's own generator (``numpy.random.default_rng(seed)``), drawn for the
whole run at :meth:`Measurement.start`: a run is reproducible and independent of torch's seed. Actuation:
the torque applied is the commanded one clipped to [-limit_j, limit_j] per joint (:class:`Actuator`); the
record's torque is the applied one, and so is what the controller's learner is given. Events: a payload
step adds kg to the plant's ``me`` (link 2 plus payload, the family's payload parameter) at exactly the
given time (an integration step that straddles it is split there).

Configs (sections of :class:`~afnc_torch.sim.experiment.ReproduceConfig`): :class:`SensingConfig`,
:class:`ActuationConfig`, :class:`EventsConfig`; presets :data:`SENSING_PRESETS` ("ideal": the true
state, today's runs bit for bit; "realistic": 17-bit encoders, sigma_q 1e-4 rad, a velocity sensor with
0.01 rad/s white noise, readings farther than 0.05 rad from the prediction rejected).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = [
    "ActuationConfig",
    "Actuator",
    "EventsConfig",
    "Measurement",
    "SENSING_PRESETS",
    "SensingConfig",
    "VELOCITY_SOURCES",
    "sensing_preset",
]

VELOCITY_SOURCES = ("sensor", "difference")
GLITCH_KINDS = ("nan", "outlier")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclasses.dataclass
class SensingConfig:
    """The measurement model (see the module doc). The defaults are the ideal sensor: the true state.

    Attributes:
        counts_per_rev: encoder counts per revolution (None: no quantisation); 2**17 for a 17-bit encoder.
        q_noise: sigma of the Gaussian noise on q (rad), before the quantisation.
        velocity: "sensor" (q' + white noise of sigma ``qd_noise`` rad/s) or "difference" (the backward
            difference of the measured positions over one step).
        qd_noise: sigma of the velocity sensor's noise (rad/s); only with velocity "sensor".
        delay: control steps between the reading and the controller (0 or 1).
        seed: the noise generator's seed (numpy's default_rng).
        max_jump: rad; a reading farther than this from the prediction is rejected (None: only non-finite
            readings are).
        hold_limit: consecutive rejections after which a finite reading is accepted again.
    """

    counts_per_rev: int | None = None
    q_noise: float = 0.0
    velocity: str = "sensor"
    qd_noise: float = 0.0
    delay: int = 0
    seed: int = 0
    max_jump: float | None = None
    hold_limit: int = 10

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        c = self.counts_per_rev
        if c is not None and (not _int(c) or c < 2):
            raise ValueError(f"sensing.counts_per_rev must be an int >= 2 or null, got {c!r}")
        for name in ("q_noise", "qd_noise"):
            v = getattr(self, name)
            if not _number(v) or v < 0:
                raise ValueError(f"sensing.{name} must be a finite number >= 0, got {v!r}")
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(f"sensing.velocity must be one of {list(VELOCITY_SOURCES)}, "
                             f"got {self.velocity!r}")
        if not _int(self.delay) or self.delay not in (0, 1):
            raise ValueError(f"sensing.delay must be 0 or 1 (control steps), got {self.delay!r}")
        if not _int(self.seed) or self.seed < 0:
            raise ValueError(f"sensing.seed must be an int >= 0, got {self.seed!r}")
        mj = self.max_jump
        if mj is not None and (not _number(mj) or mj <= 0):
            raise ValueError(f"sensing.max_jump must be a positive number (rad) or null, got {mj!r}")
        if not _int(self.hold_limit) or self.hold_limit < 1:
            raise ValueError(f"sensing.hold_limit must be an int >= 1, got {self.hold_limit!r}")

    def velocity_noise(self, dt: float) -> float:
        """The standard deviation (rad/s) of the noise on each joint's measured velocity: ``qd_noise`` from
        the velocity sensor; for the backward difference of the measured positions, sqrt(2 (q_noise^2 +
        step^2 / 12)) / dt, step = 2 pi / counts_per_rev the encoder's quantum (its rounding error uniform
        over one step, independent of the noise: the usual model). The AFNC's learner sets its error floor
        from it (``AFNC(..., velocity_noise=)``)."""
        if self.velocity == "sensor":
            return float(self.qd_noise)
        step = 0.0 if self.counts_per_rev is None else 2 * math.pi / self.counts_per_rev
        return math.sqrt(2.0 * (self.q_noise ** 2 + step ** 2 / 12.0)) / float(dt)

    def is_ideal(self) -> bool:
        """True for the ideal sensor (the true state, no check): the loop then measures nothing."""
        return (self.counts_per_rev is None and self.q_noise == 0 and self.velocity == "sensor"
                and self.qd_noise == 0 and self.delay == 0 and self.max_jump is None)


#: named measurement models: ``afnc reproduce --sensing NAME`` / ``afnc tasks --sensing NAME``
SENSING_PRESETS: dict[str, dict[str, Any]] = {
    "ideal": {},
    "realistic": {"counts_per_rev": 2 ** 17, "q_noise": 1e-4, "velocity": "sensor", "qd_noise": 0.01,
                  "max_jump": 0.05},
    "noisy10": {"counts_per_rev": 2 ** 17, "q_noise": 1e-3, "velocity": "sensor", "qd_noise": 0.1,
                "max_jump": 0.05},
}


def sensing_preset(name: str, seed: int = 0) -> SensingConfig:
    """The :class:`SensingConfig` of a preset of :data:`SENSING_PRESETS` (ValueError for another name)."""
    if name not in SENSING_PRESETS:
        raise ValueError(f"unknown sensing preset {name!r}; choose one of {sorted(SENSING_PRESETS)}")
    return SensingConfig(seed=seed, **SENSING_PRESETS[name])


@dataclasses.dataclass
class ActuationConfig:
    """Torque saturation at the actuators: ``torque_limit`` m positive numbers (N m, per joint), "urdf"
    (the URDF joints' ``<limit effort=...>``) or None (no saturation)."""

    torque_limit: list | str | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, m: int | None = None) -> None:
        lim = self.torque_limit
        if lim is None or lim == "urdf":
            return
        if (not isinstance(lim, (list, tuple)) or not lim or not all(_number(v) and v > 0 for v in lim)
                or (m is not None and len(lim) != m)):
            want = f"{m} " if m is not None else ""
            raise ValueError(f"actuation.torque_limit must be {want}positive finite numbers (N m), 'urdf' or "
                             f"null, got {lim!r}")


@dataclasses.dataclass
class EventsConfig:
    """Events of a run.

    Attributes:
        payload: payload steps, each {"time": s, "kg": added mass}: the plant's ``me`` grows by kg at that
            time (kg < 0 removes mass; ``me`` must stay positive).
        glitches: sensor glitches, each {"time": s, "joint": j (0-based), "kind": "nan" | "outlier",
            "value": rad (outlier only: added to the reading)}: the reading of q_j at the step nearest
            to time.
    """

    payload: list = dataclasses.field(default_factory=list)
    glitches: list = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self, m: int | None = None) -> None:
        if not isinstance(self.payload, list):
            raise ValueError(f"events.payload must be a list of {{time, kg}}, got {self.payload!r}")
        for p in self.payload:
            if not isinstance(p, dict) or set(p) != {"time", "kg"} or not _number(p["time"]) \
                    or p["time"] < 0 or not _number(p["kg"]):
                raise ValueError("events.payload entries must be {\"time\": s >= 0, \"kg\": finite}, "
                                 f"got {p!r}")
        if not isinstance(self.glitches, list):
            raise ValueError(f"events.glitches must be a list, got {self.glitches!r}")
        for g in self.glitches:
            ok = isinstance(g, dict) and {"time", "joint", "kind"} <= set(g) <= {"time", "joint", "kind",
                                                                                 "value"}
            ok = ok and _number(g["time"]) and g["time"] >= 0 and _int(g["joint"]) and g["joint"] >= 0
            ok = ok and (m is None or g["joint"] < m) and g["kind"] in GLITCH_KINDS
            ok = ok and (g["kind"] == "nan" and "value" not in g
                         or g["kind"] == "outlier" and _number(g.get("value")) and g["value"] != 0)
            if not ok:
                raise ValueError("events.glitches entries must be {time: s >= 0, joint: 0-based int, kind: "
                                 f"'nan'}} or {{..., kind: 'outlier', value: rad != 0}}, got {g!r}")


class Measurement:
    """The measurement of one arm (B = 1), see the module doc: :meth:`start` once a run, then
    :meth:`measure` at every control step with the true state (m*n floats, n = 2) -> what the controller
    sees (m*n floats). ``rejected`` counts the rejected readings, ``rejected_steps`` lists their steps;
    ``readings`` holds the measured states handed out (a flat list, m*n per step)."""

    def __init__(self, config: SensingConfig, m: int, dt: float, glitches: list | None = None) -> None:
        config.validate()
        self.config = config
        self.m = int(m)
        self.dt = float(dt)
        self.glitches = [dict(g) for g in (glitches or [])]
        for g in self.glitches:
            if g["joint"] >= self.m:
                raise ValueError(f"events.glitches: joint {g['joint']} of an arm with {self.m} joints")
        self.rejected = 0
        self.rejected_steps: list[int] = []

    def start(self, T: int) -> None:
        """Draw the run's noise (T steps) and clear the state."""
        c, m = self.config, self.m
        rng = np.random.default_rng(c.seed)
        self._nq = (rng.standard_normal((T, m)) * c.q_noise).tolist() if c.q_noise > 0 else None
        self._nv = (rng.standard_normal((T, m)) * c.qd_noise).tolist() if (
            c.qd_noise > 0 and c.velocity == "sensor") else None
        self._delta = None if c.counts_per_rev is None else 2.0 * math.pi / c.counts_per_rev
        self._glitch = {}
        for g in self.glitches:
            k = int(round(g["time"] / self.dt))
            if 0 <= k < T:
                self._glitch.setdefault(k, []).append(g)
        self._last: list | None = None  # the last accepted measurement (q then q')
        self._run = 0  # rejections in a row
        self._queue: list = []
        self.rejected = 0
        self.rejected_steps = []
        self._fn2 = None  # (measure's function of this run for m = 2: made at its first call)

    def read(self, k: int, x: list) -> list:
        """The raw position reading q_r (m floats) of the true state x at step k: noise, quantisation,
        glitches (no check)."""
        m = self.m
        q = x[:m]
        nq = self._nq
        if nq is not None:
            q = [a + b for a, b in zip(q, nq[k])]
        d = self._delta
        if d is not None:
            floor = math.floor
            q = [d * floor(v / d + 0.5) if math.isfinite(v) else v for v in q]
        g = self._glitch.get(k)
        if g:
            q = list(q)
            for e in g:
                j = e["joint"]
                q[j] = math.nan if e["kind"] == "nan" else q[j] + float(e["value"])
        return q

    def measure(self, k: int, x: list) -> list:
        """What the controller sees at step k (m*n floats) of the true state x (m*n floats)."""
        if self.m == 2 and self.config.delay == 0 and self.config.velocity == "sensor":
            fn = self._fn2
            if fn is None:
                fn = self._fn2 = self._measure2_function()
            return fn(k, x)
        return self._measure(k, x)

    def step_function(self) -> Callable[[int, list], list]:
        """The function :meth:`measure` calls for this configuration, for the run :meth:`start` began (the
        loop calls it directly: one call a control step less)."""
        if self.m == 2 and self.config.delay == 0 and self.config.velocity == "sensor":
            return self._measure2_function()
        return self._measure

    def _measure2_function(self) -> Callable[[int, list], list]:
        """:meth:`_measure` for m = 2, velocity "sensor", no delay, written out as a function of this run
        (:meth:`start` first; this runs at every control step): the same operations, with the config's
        values, the run's noise, step and glitches read once (the measurement's state, the last reading
        and the rejections, stays on the instance, read and written at every call; tests/test_sensing.py
        checks it against :meth:`_measure`)."""
        nq, nv, d, glitch = self._nq, self._nv, self._delta, self._glitch
        mj, hold, dt = self.config.max_jump, self.config.hold_limit, self.dt
        isfinite, floor = math.isfinite, math.floor

        def measure2(k: int, x: list) -> list:
            q1, q2, w1, w2 = x
            if nq is not None:
                n1, n2 = nq[k]
                q1 += n1
                q2 += n2
            if d is not None:
                try:
                    q1 = d * floor(q1 / d + 0.5)
                except (ValueError, OverflowError):
                    pass
                try:
                    q2 = d * floor(q2 / d + 0.5)
                except (ValueError, OverflowError):
                    pass
            if k in glitch:
                q = [q1, q2]
                for e in glitch[k]:
                    j = e["joint"]
                    q[j] = math.nan if e["kind"] == "nan" else q[j] + float(e["value"])
                q1, q2 = q
            if nv is not None:
                n1, n2 = nv[k]
                w1 += n1
                w2 += n2
            last = self._last
            ok = isfinite(q1) and isfinite(q2) and isfinite(w1) and isfinite(w2)
            if last is None or not ok or mj is not None:
                if last is None:
                    return self._measure_general(k, [q1, q2], [w1, w2], ok)
                p1, p2 = last[0] + last[2] * dt, last[1] + last[3] * dt
                if ok and mj is not None:
                    ok = abs(q1 - p1) <= mj and abs(q2 - p2) <= mj
                if not ok:
                    finite = isfinite(q1) and isfinite(q2) and isfinite(w1) and isfinite(w2)
                    self._run += 1
                    self.rejected += 1
                    self.rejected_steps.append(k)
                    if self._run > hold and finite:
                        ok = True
                    else:
                        q1, q2, w1, w2 = p1, p2, last[2], last[3]
                if ok:
                    self._run = 0
            out = self._last = [q1, q2, w1, w2]
            return out

        return measure2

    def _measure(self, k: int, x: list) -> list:
        c, m = self.config, self.m
        q = self.read(k, x)
        last = self._last
        if c.velocity == "sensor":
            nv = self._nv
            v = x[m:2 * m] if nv is None else [a + b for a, b in zip(x[m:2 * m], nv[k])]
        else:
            v = None
        ok = all(map(math.isfinite, q)) and (v is None or all(map(math.isfinite, v)))
        if last is not None:
            dt = self.dt
            pred = [last[j] + last[m + j] * dt for j in range(m)]
            if ok and c.max_jump is not None:
                ok = all(abs(a - b) <= c.max_jump for a, b in zip(q, pred))
            if not ok:
                finite = all(map(math.isfinite, q)) and (v is None or all(map(math.isfinite, v)))
                self._run += 1
                self.rejected += 1
                self.rejected_steps.append(k)
                if self._run > c.hold_limit and finite:
                    ok = True  # a lasting change of the reading: accept it again
                else:
                    q, v = pred, last[m:2 * m]
            if ok:
                self._run = 0
            if v is None:
                v = [(a - b) / dt for a, b in zip(q, last[:m])]
        else:
            if not ok:  # the first reading: nothing to hold; zeros (counted)
                self.rejected += 1
                self.rejected_steps.append(k)
                q = [v_ if math.isfinite(v_) else 0.0 for v_ in q]
                v = [0.0] * m if v is None else [v_ if math.isfinite(v_) else 0.0 for v_ in v]
            elif v is None:
                v = [0.0] * m
        out = list(q) + list(v)
        self._last = out
        if c.delay:
            self._queue.append(out)
            if len(self._queue) > c.delay:
                return self._queue.pop(0)
            return self._queue[0]
        return out

    def _measure_general(self, k: int, q: list, v: list, ok: bool) -> list:
        """The first reading of :meth:`_measure2_function`'s function (nothing to hold: non-finite values
        become 0, counted)."""
        if not ok:
            self.rejected += 1
            self.rejected_steps.append(k)
            q = [a if math.isfinite(a) else 0.0 for a in q]
            v = [a if math.isfinite(a) else 0.0 for a in v]
        out = self._last = q + v
        return out

    def info(self) -> dict:
        """The record's entry: rejected readings (count and times)."""
        return {"rejected": self.rejected, "rejected_times": [k * self.dt for k in self.rejected_steps]}


class Actuator:
    """Per-joint torque saturation: :meth:`apply` (m floats) -> clipped (m floats); ``saturated`` counts
    the steps at which any joint was clipped."""

    def __init__(self, limits) -> None:
        lim = [float(v) for v in limits]
        if not lim or not all(math.isfinite(v) and v > 0 for v in lim):
            raise ValueError(f"torque limits must be positive finite numbers, got {limits!r}")
        self.limits = lim
        self.saturated = 0

    def apply(self, tau: list) -> list:
        out = []
        clipped = False
        for t, lim in zip(tau, self.limits):
            if t > lim:
                t, clipped = lim, True
            elif t < -lim:
                t, clipped = -lim, True
            out.append(t)
        self.saturated += clipped
        return out

    def info(self) -> dict:
        return {"limits": list(self.limits), "saturated_steps": self.saturated}


def urdf_effort_limits(path) -> list[float]:
    """The ``<limit effort=...>`` of the URDF's revolute/continuous joints, in file order (ValueError
    where a joint has none)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(str(path)).getroot()
    out = []
    for j in root.iter("joint"):
        if j.get("type") not in ("revolute", "continuous"):
            continue
        lim = j.find("limit")
        eff = None if lim is None else lim.get("effort")
        if eff is None:
            raise ValueError(f"actuation.torque_limit 'urdf': joint {j.get('name')!r} of {path} has no "
                             "<limit effort=...>")
        out.append(float(eff))
    return out
