"""The AFNC's envelope supervisor: the learned feed-forward switched off (latched) the first time the
error's Lyapunov function V = e^T P e (P of eq. 15) exceeds a limit computed from PD alone on the nominal
arm (docs/reproduce.md, "Never a runaway arm")."""

from __future__ import annotations

import math
from operator import mul

from torch import Tensor

__all__ = ["EARLY_FACTOR", "Supervisor"]

#: the supervisor's limit on V in trials 1-2, in units of the peak V of PD alone on the nominal arm there:
#: the AFNC's own learning transient reaches up to 4.7 times that on healthy tasks of the family (issue 11,
#: docs/reproduce.md, "Never a runaway arm"); a learner gone wrong goes far beyond
EARLY_FACTOR = 10.0


class Supervisor:
    """The envelope supervisor of the AFNC: the closed loop stays bounded whatever the learner does.

    The learned feed-forward W^T Phi(z_bar_d) enters the torque scaled by alpha (the PD-like term never
    is). The supervisor watches the error's Lyapunov function V = e_vec^T P e_vec (P of eq. 15, the
    controller's own) at every step. alpha = 1 until a *trip*, the first step where V exceeds the limit;
    from then on alpha = 0 for the rest of the run (latched: the fallback a control engineer resets by
    hand): the arm is under PD alone, and its error returns to PD's own envelope (the difference from PD's
    periodic error decays, A being Hurwitz). With the AFNC's ``ff_limit`` (the learned term saturated to a
    multiple of the nominal arm's torque on the desired path) the error before a trip is bounded too.

    The limits come from what the controller can compute (``experiment.nominal_references``): PD alone on
    the controller's *nominal* arm (the URDF's, without disturbance) along the desired path from the
    initial state, and for a robot with a rated payload also on that arm carrying it (the larger
    peaks); ``v_early`` (until ``armed_from``, the end of trial 2) = :data:`EARLY_FACTOR` times the peak
    of its V over trials 1-2, ``v_late`` = ``guard_ratio**2`` times its peak over trial 2
    (docs/reproduce.md, "Never a runaway arm"). ``trip_time``: None or the time of the trip.

    Args:
        P: (mn, mn) the Lyapunov matrix. v_early, v_late: the limits on V. period: seconds of a trial.
        armed_from: seconds from which ``v_late`` applies (default 2 periods).
    """

    def __init__(self, P, v_early: float, v_late: float, period: float,
                 armed_from: float | None = None) -> None:
        self.P = [[float(v) for v in row] for row in (P.tolist() if isinstance(P, Tensor) else P)]
        for name, v in (("v_early", v_early), ("v_late", v_late), ("period", period)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"the supervisor's {name} must be a positive finite number, got {v!r}")
        self.v_early, self.v_late = float(v_early), float(v_late)
        self.period = float(period)
        self.armed_from = 2.0 * self.period if armed_from is None else float(armed_from)
        self.reset()

    def reset(self) -> None:
        """Forget the trip (a new run)."""
        self.trip_time: float | None = None

    @property
    def tripped(self) -> bool:
        return self.trip_time is not None

    def value(self, e: list[float]) -> float:
        """V = e^T P e of the error vector e (m*n floats)."""
        # (the same products summed in the same order as the nested sums over zip, without generators)
        return sum(map(mul, e, [sum(map(mul, row, e)) for row in self.P]))

    def limit(self, t: float) -> float:
        """The limit on V at time t: ``v_early`` before ``armed_from``, ``v_late`` from then on."""
        return self.v_early if t < self.armed_from else self.v_late

    def alpha_of_value(self, t: float, v: float) -> float:
        """:meth:`alpha` given V = e^T P e at time t (already computed; the supervisor not tripped)."""
        if not v <= (self.v_early if t < self.armed_from else self.v_late):
            self.trip_time = t
            return 0.0
        return 1.0

    def alpha(self, t: float, e: list[float]) -> float:
        """The feed-forward's scale at time t given the error vector e (m*n floats): 1, or 0 from the trip
        on (the first step where V exceeds the limit, or is not finite)."""
        if self.trip_time is not None:
            return 0.0
        # (value(e) and limit(t), inline: once per control step)
        v = sum(map(mul, e, [sum(map(mul, row, e)) for row in self.P]))
        if not v <= (self.v_early if t < self.armed_from else self.v_late):
            self.trip_time = t
            return 0.0
        return 1.0
