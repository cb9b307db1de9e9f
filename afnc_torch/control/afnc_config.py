"""The AFNC's settings: :class:`AFNCConfig` (:meth:`AFNCConfig.recommended` the preset ``afnc reproduce``
uses), the learner settings chosen for the closed loop (:data:`DEFAULT_GFNN`) and the choices' names.
The controller that reads them is :class:`~afnc_torch.control.afnc.AFNC`."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from ..learning import GFNNConfig
from .base import PD_READINGS

__all__ = ["ACCELERATIONS", "AFNCConfig", "DEFAULT_GFNN", "PRIORS", "SAMPLE_POINTS", "W0_POLICIES"]

W0_POLICIES = ("on_structure_change", "every_sample", "learning_phase")
ACCELERATIONS = ("plant", "finite_difference", "filtered")
PRIORS = (None, "nominal")
SAMPLE_POINTS = ("actual", "desired")


#: the G-FNN learner settings chosen for the closed loop (documented in docs/reproduce.md): the ``gfnn`` of
#: :meth:`AFNCConfig.recommended` (``afnc_torch.sim.experiment.DEFAULT_GFNN`` is this dict)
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


@dataclasses.dataclass
class AFNCConfig:
    """Settings of :class:`AFNC` (spec §5); the G-FNN learner's own settings are a nested GFNNConfig.

    Attributes:
        pd: "torque" or "inverse_gain" (the two readings of the PD-like term of spec §5), or "model"
            (eq. 7 itself: u = W^T Phi([z; z_d'' + K e]), no separate PD term; measured to diverge when
            learned online, see docs/reproduce.md).
        kappa: adaptation gain of eq. (14). margin: radius factor on ||w_i(0)|| (1 = the paper's).
        Q_scale: Q = Q_scale * I in eq. (15).
        w0_policy: when the controller's W takes the learner's estimate as a new W(0) (and the radius is
            re-recorded): "on_structure_change" (a rule added, removed or reshaped), "every_sample" (at
            every learner sample: the law has no room to act; under the "filtered" reading, the default, a
            block whose sample follows skips its law step, which that sample would overwrite unread;
            docs/sensing.md) or "learning_phase" (as
            on_structure_change for the first ``learning_phase_s`` seconds, then the learner stops and the
            law alone adapts).
        learning_phase_s: length of the learning phase (only for "learning_phase").
        update_every: control steps per adaptive-law step (and per feed-forward block).
        learn_every: control steps per learner sample, a multiple of ``update_every`` (the learner is
            the costly part of the loop: about 2 ms per sample on the project machine).
        learn, adapt: switch the G-FNN learning and the adaptive law on or off (ablations).
        acceleration: the learner's z^(n): "plant" (the actual z^(n) from the plant model, the paper's
            idealisation: no real arm gives it), "finite_difference" (backward difference of the
            measured velocity) or "filtered" (no z^(n) from anywhere: a delayed, smoothed central
            difference, one filter applied to both sides of the dynamics, the measured velocity and the
            torque applied, the sample placed ``filter_steps`` steps back with the desired signals of
            that step; see ``AFNC._update_filtered`` and docs/sensing.md).
        filter_steps: N, the half-width (control steps) of the "filtered" reading's window (2N + 1 steps);
            None (the default): from the sensor, :data:`.sensor_rules.FILTER_STEPS_IDEAL` (10) where the
            controller is told it reads the true state (``AFNC(..., ideal_sensor=True)``, as
            ``experiment.build`` does under the ideal sensor), else :data:`.sensor_rules.FILTER_STEPS_NOISY`
            (20). The window averages the measurement noise and delays the sample by N steps: without
            noise only the delay is left
            (docs/sensing.md, "The filter's length follows the sensor").
        filter_degree: the degree (2 or 4) of the least-squares polynomial whose slope is that reading's
            acceleration (4: flatter in the band, more noise).
        learn_gate: learn only while max |e| (rad) is below this (inf: always).
        order: G-FNN consequent order (1: first-order TSK, the spec's default).
        gfnn: the learner's GFNNConfig as a dict (see :class:`~afnc_torch.GFNNConfig`).
        warm_p0: warm start only (a ``model`` given to :class:`AFNC`): the RLS covariance of the loaded
            rules' unknowns, P = warm_p0 * I (None: the learner's ``rls_p0``, as for new rules). A small
            value says "confidence in the trained W": the first samples refine it instead of replacing it.
        ff_limit: the learned feed-forward of joint j is saturated to +- ff_limit * tau_bar_j, tau_bar_j
            the peak |torque| of the controller's nominal arm along the desired path (``torque_scale``
            given to :class:`AFNC`); inf: no saturation.
        guard_ratio: the :class:`Supervisor`'s trip threshold after trial 2, as a ratio of the P-norm
            sqrt(e^T P e) to its peak under PD alone on the nominal arm in trial 2 (``pd_envelope`` given
            to :class:`AFNC`); inf: no supervisor.
        prior: None (the paper's: the G-FNN learns the whole inverse map) or "nominal" (the G-FNN
            learns the residual u - tau_nom(z) of the nominal arm's inverse dynamics tau_nom, which
            :class:`AFNC` gets as ``nominal=``, and the feed-forward is tau_nom(z_bar_d) + W^T Phi(z_bar_d)).
        sample_at: where the learner's sample is placed: "actual" (input z_bar, the measured state and
            acceleration, target the torque applied) or "desired" (input z_bar_d(t), target the torque
            applied shifted by the nominal model, u + tau_nom(z_bar_d) - tau_nom(z_bar): the time-dependent
            part of the dynamics, the disturbance, then lands on the path at the time it acted).
        model_gate: use the learned term only while it explains the recent samples better than no learned
            term: E_model <= E_zero, exponential averages (the learner's ``forgetting``) of the learner's
            a-priori squared error on each sample and of the squared target itself (what the prior alone,
            or zero torque without one, leaves); at a structure edit both restart from the new model's
            squared residual on the learner's window and the window's squared target, averaged with the
            same weights (forgetting^age, normalised). While
            closed the feed-forward is off, the prior's too: PD alone, the reference of the supervisor's
            guarantee (the prior alone can be worse than PD on an arm far from the nominal one). Not
            latched; no threshold to set. ``gated_samples`` counts the samples at which it was closed.
        memory_period: None (``gfnn["forgetting"]`` is the learner's forgetting per sample on any path) or
            the trial length T_ref (s) at which that forgetting holds (recommended: 1.0; an option in
            issue 22's third pass, the default again since the sixth session, docs/robots.md): on a path
            of period T (``period``
            given to :class:`AFNC`) the learner forgets lambda^(T_ref / T) per sample, so its memory is
            the same share of the path (a fifth of a trial at the recommended 0.95 and T_ref = 1 s) on a
            slow path as on the paper's 1 Hz one. Exactly ``forgetting`` when T = T_ref.
        memory_error: None, or the tracking error (rad, worse joint, averaged over the learner's memory)
            beyond which the learner's memory shortens, to half at twice it, for at most
            :func:`.learning_rules.flush_samples` samples in a row (180 at forgetting 0.95 and rls_p0
            1e4; then as configured until the arm tracks within it again) (recommended: 0.02;
            :class:`.learning_rules.TrackingMemory`, docs/sensing.md "After a change").
    """

    pd: str = "inverse_gain"
    kappa: float = 100.0
    margin: float = 1.0
    Q_scale: float = 1.0
    w0_policy: str = "on_structure_change"
    learning_phase_s: float = 3.0
    update_every: int = 10
    learn_every: int = 10
    learn: bool = True
    adapt: bool = True
    acceleration: str = "plant"
    filter_steps: int | None = None
    filter_degree: int = 2
    learn_gate: float = math.inf
    order: int = 1
    gfnn: dict = dataclasses.field(default_factory=dict)
    warm_p0: float | None = None
    ff_limit: float = 4.0
    guard_ratio: float = 1.0
    prior: str | None = None
    sample_at: str = "actual"
    model_gate: bool = False
    memory_period: float | None = None
    memory_error: float | None = None

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def recommended(cls) -> AFNCConfig:
        """The recommended configuration: the one ``afnc reproduce`` (``ReproduceConfig().afnc``) and the task
        studies use, measured on the paper's task and on the family of tasks (docs/reproduce.md). The
        class's own defaults, ``AFNCConfig()``, stay the paper's plain reading.

        Differs from ``AFNCConfig()`` in these fields (every other field is the default):

        * ``kappa`` = 14 (default 100): the adaptation gain tuned for the paper's payload and disturbance
          (docs/reproduce.md, the kappa grid); with W(0) re-taken at every sample the law acts only
          within the 10 ms between samples.
        * ``w0_policy`` = "every_sample" (default "on_structure_change"): the controller's W is the
          learner's latest estimate; with W(0) re-taken only at structure edits the law drifts W away
          from the learner's fit, and on other tasks of the family that drift diverges.
        * ``sample_at`` = "desired" (default "actual"): each learner sample placed on the desired path at
          the time it was taken, its target shifted by the URDF's nominal arm, so the disturbance (a
          function of time) lands where it acted (issue 11).
        * ``model_gate`` = True (default False): the learned term used only while it explains the recent
          samples better than none, else PD alone, the supervisor's reference (issue 11).
        * ``acceleration`` = "filtered" (default "plant"): no z^(n) read from the plant (no real arm gives
          it): a delayed, smoothed central difference of the measured velocity (issue 20,
          docs/sensing.md).
        * ``gfnn`` = :data:`DEFAULT_GFNN` (default {}: the GFNNConfig defaults): the learner's thresholds,
          forgetting 0.95, window, RLS and pruning settings chosen for the closed loop.
        * ``memory_period`` = 1.0 (default None): the learner's memory a fixed share of the trial (at 1 Hz
          the per-sample forgetting itself, bit for bit); again since the sixth session, with the error
          floor under noise (:mod:`.sensor_rules`): no fewer robot family tasks meet the claims under
          either sensing, none diverged (docs/robots.md, "The memory in periods, again").
        * ``memory_error`` = 0.02 (default None): the learner's memory shortens while the arm tracks worse
          than that (seventh session: the trial after a payload step, the cold start; docs/sensing.md).

        Returns a new config (its ``gfnn`` a copy of :data:`DEFAULT_GFNN`) each call.
        """
        return cls(kappa=14.0, margin=1.0, w0_policy="every_sample", sample_at="desired", model_gate=True,
                   acceleration="filtered", gfnn=dict(DEFAULT_GFNN), memory_period=1.0, memory_error=0.02)

    def validate(self) -> None:
        if self.pd not in PD_READINGS:
            raise ValueError(f"unknown pd reading {self.pd!r}; choose one of {list(PD_READINGS)}")
        if self.w0_policy not in W0_POLICIES:
            raise ValueError(f"unknown w0_policy {self.w0_policy!r}; choose one of {list(W0_POLICIES)}")
        if self.prior not in PRIORS:
            raise ValueError(f"unknown prior {self.prior!r}; choose None (null) or 'nominal'")
        if self.sample_at not in SAMPLE_POINTS:
            raise ValueError(f"unknown sample_at {self.sample_at!r}; choose one of {list(SAMPLE_POINTS)}")
        if self.acceleration not in ACCELERATIONS:
            raise ValueError(
                f"unknown acceleration {self.acceleration!r}; choose one of {list(ACCELERATIONS)}"
            )
        for name in ("kappa", "Q_scale", "margin", "learning_phase_s", "learn_gate", "warm_p0", "ff_limit",
                     "guard_ratio"):
            v = getattr(self, name)
            if v is None and name == "warm_p0":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name, unit in (("memory_period", "seconds"), ("memory_error", "radians")):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v > 0)):
                raise ValueError(f"{name} must be null or a positive finite number of {unit}, got {v!r}")
        if self.margin < 1:
            raise ValueError(f"margin must be >= 1, got {self.margin}")
        ue = self.update_every
        if isinstance(ue, bool) or not isinstance(ue, int) or ue < 1:
            raise ValueError(f"update_every must be a positive int, got {self.update_every!r}")
        le = self.learn_every
        if isinstance(le, bool) or not isinstance(le, int) or le < 1 or le % ue:
            raise ValueError(f"learn_every must be a positive multiple of update_every ({ue}), got {le!r}")
        fs = self.filter_steps
        if fs is not None and (isinstance(fs, bool) or not isinstance(fs, int) or not 1 <= fs <= 500):
            raise ValueError(f"filter_steps must be null or an int in 1..500, got {fs!r}")
        if self.filter_degree not in (2, 4):
            raise ValueError(f"filter_degree must be 2 or 4, got {self.filter_degree!r}")
        for name in ("learn", "adapt", "model_gate"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool")
        if self.order not in (0, 1):
            raise ValueError(f"order must be 0 or 1, got {self.order!r}")
        if not isinstance(self.gfnn, dict):
            raise TypeError("gfnn must be a dict of GFNNConfig fields")
        GFNNConfig.from_dict(dict(self.gfnn))  # validates the learner settings (unknown keys rejected)
