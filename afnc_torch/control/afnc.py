"""The adaptive fuzzy neural controller (AFNC, eq. 11 with the G-FNN learned online).

:class:`AFNC`; its settings, :class:`AFNCConfig` (:meth:`AFNCConfig.recommended` the preset ``afnc
reproduce`` uses), are in :mod:`.afnc_config` (re-exported here). Eq. (11)'s arithmetic is the shared
:class:`~afnc_torch.control.network.AdaptiveNetworkController`'s; here are the learner's samples (the
acceleration readings, the nominal prior and shift, the model gate) and the W(0) policy. What it prepares
once per run for the float path is in :mod:`.float_plan`.
"""

from __future__ import annotations

import collections
import functools
import math
from collections.abc import Callable
from operator import add, mul, sub
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..adaptive import AdaptiveLaw, fast_einsum
from ..learning import GFNNConfig, GFNNLearner
from ..network import GFNN, no_grad_fast
from . import learning_rules, sensor_rules
from .afnc_config import DEFAULT_GFNN, W0_POLICIES, AFNCConfig
from .base import Controller
from .float_plan import adopt_learner_state, float_nominal, smoothing_kernels, two_link_coefficients
from .network import AdaptiveNetworkController
from .supervisor import EARLY_FACTOR, Supervisor

__all__ = ["AFNC", "AFNCConfig", "DEFAULT_GFNN", "W0_POLICIES"]

_cos, _sin = math.cos, math.sin  # (one global look-up each in the per-step residual)

@functools.lru_cache(maxsize=16)
def _kernel_array(w: tuple) -> np.ndarray:
    """A smoothing kernel's floats as a read-only float64 array (one per kernel)."""
    a = np.array(w, dtype=np.float64)
    a.flags.writeable = False
    return a


class AFNC(AdaptiveNetworkController):
    """The adaptive fuzzy neural controller of eq. (11): tau = W^T Phi(z_bar_d) + K e (or G_hat^-1 K e).

    A G-FNN learner (:class:`~afnc_torch.GFNNLearner`, recursive least squares) learns the inverse map
    z_bar -> u online from what the plant does: the actual (z, z', z'') and the torque applied, one sample
    every ``update_every`` control steps. The controller evaluates its own copy of the network at the
    desired z_bar_d; its weights W follow the adaptive law (17) between the moments the W(0) policy
    names, when they take the learner's estimate (and the law re-records its radii ||w_i(0)||).

    Args:
        K: (m, 2m) = [K_2 K_1]. G_hat: nominal input gain (m, m) (for the arm, M(q_nominal)^-1).
        config: :class:`AFNCConfig`. input_range: (mins, maxs) of the 3m inputs (the learner's range,
            used for scaling when ``gfnn["scale_inputs"]``).
        model: optional initial network (warm start); copied into the learner's network, whose RLS
            covariance for the loaded rules is ``config.warm_p0 * I`` when that is set.
        learner_state: optional ``GFNNLearner.state_dict()`` saved with ``model`` (a ``.pt`` resume file,
            :func:`~afnc_torch.checkpoints.save_checkpoint`): the learner continues from its covariance,
            its window of recent samples (the most recent ``window`` of them) and its sample count, under
            this controller's learner settings (``config.gfnn``) and input range. Needs ``model``.
        torque_scale: (m,) tau_bar, the nominal arm's peak |torque| per joint along the desired path
            (``experiment.build`` computes it from the URDF arm): with ``config.ff_limit``, the saturation
            of the learned feed-forward. None: no saturation.
        pd_envelope: (V_12, V_2), the peaks of V = e_vec^T P e_vec of PD alone on the nominal arm along the
            desired path over trials 1-2 and over trial 2, and ``period`` (s) the trial length: with
            ``config.guard_ratio``, the :class:`Supervisor` (``self.guard``). None: no supervisor.
            ``period`` also scales the learner's forgetting with ``config.memory_period``.
        ideal_sensor: the controller reads the true state (``experiment.build`` passes
            ``sensing.is_ideal()``): the "filtered" reading's window is then N = 10, else 20, where
            ``config.filter_steps`` is None (:mod:`.sensor_rules`).
        velocity_noise: sigma (rad/s) of the noise on each measured joint velocity
            (``SensingConfig.velocity_noise(dt)``; 0: exact). Under the "filtered" reading the learner's
            e_min is raised at :meth:`start` to :func:`.sensor_rules.noise_floor` (twice the error the
            noise alone gives the target; ``self.noise_floor``), at most e_max.

    Only one plant (B = 1) per controller: the learner is sequential.
    """

    name = "afnc"

    def __init__(self, K: Tensor, G_hat: Tensor | None, config: AFNCConfig | None = None, *,
                 input_range=None, model: GFNN | None = None, learner_state: dict | None = None,
                 torque_scale=None, pd_envelope=None, period: float | None = None,
                 nominal: Callable | None = None, ideal_sensor: bool = False,
                 velocity_noise: float = 0.0) -> None:
        config = AFNCConfig() if config is None else config
        if not isinstance(config, AFNCConfig):
            raise TypeError(f"config must be an AFNCConfig, got {type(config).__name__}")
        config.validate()
        if not isinstance(ideal_sensor, bool):
            raise TypeError(f"ideal_sensor must be a bool, got {type(ideal_sensor).__name__}")
        if isinstance(velocity_noise, bool) or not isinstance(velocity_noise, (int, float)) or not (
                math.isfinite(velocity_noise) and velocity_noise >= 0):
            raise ValueError(f"velocity_noise must be a finite number >= 0 (rad/s), got {velocity_noise!r}")
        super().__init__(K, pd=config.pd, G_hat=G_hat, kappa=config.kappa,
                         Q=config.Q_scale * torch.eye(K.shape[1], dtype=K.dtype, device=K.device),
                         margin=config.margin, update_every=config.update_every, adapt=config.adapt)
        self.config = config
        #: N of the "filtered" reading: the config's, else the sensor's (see AFNCConfig.filter_steps)
        self.filter_steps = config.filter_steps if config.filter_steps is not None else (
            sensor_rules.FILTER_STEPS_IDEAL if ideal_sensor else sensor_rules.FILTER_STEPS_NOISY)
        r = (self.n + 1) * self.m
        gcfg = dict(config.gfnn)
        if input_range is not None:
            lo, hi = input_range
            gcfg["input_range"] = (tuple(float(v) for v in lo), tuple(float(v) for v in hi))
        gcfg.setdefault("consequents", "recursive")
        if config.acceleration == "filtered":  # one width shrink per rule and filter window, on an error
            # sustained over the learner's memory (learning_rules, docs/sensing.md)
            gcfg.setdefault("width_every", learning_rules.width_every(self.filter_steps, config.learn_every))
            gcfg.setdefault("width_evidence", "memory")
        #: the velocity reading's noise sigma (rad/s) and the learner's error floor (N m) it sets at
        #: :meth:`start`, once dt is known: NOISE_MULTIPLE times target_noise (0: an exact velocity, or a
        #: reading other than "filtered"); the learner's e_min is then max(the config's e_min, the floor),
        #: not past e_max
        self.velocity_noise = float(velocity_noise)
        self.noise_floor = 0.0
        if period is not None and (isinstance(period, bool) or not isinstance(period, (int, float))
                                   or not (math.isfinite(period) and period > 0)):
            raise ValueError(f"period must be a positive finite number of seconds, got {period!r}")
        if config.memory_period is not None and period is not None:
            # the memory a fixed share of the path: lambda^(T_ref / T) per sample (exactly lambda at T_ref)
            lam = float(gcfg.get("forgetting", GFNNConfig.forgetting))
            gcfg["forgetting"] = lam ** (float(config.memory_period) / float(period))
        self.gfnn_config = GFNNConfig.from_dict(gcfg)
        self._e_min_config = self.gfnn_config.e_min  # (the e_min the noise floor raises: see start)
        self.memory = None if config.memory_error is None else learning_rules.TrackingMemory(
            self.gfnn_config.forgetting, config.memory_error,  # (the learner's forgetting: _sample_memory)
            self.gfnn_config.rls_p0)
        if self.gfnn_config.input_range is None:
            raise ValueError("the AFNC's learner needs an input_range (gfnn.input_range or input_range=)")
        dtype, device = K.dtype, K.device
        self.model = GFNN(r, self.m, order=config.order, dtype=dtype, device=device)
        self.policy = GFNN(r, self.m, order=config.order, dtype=dtype, device=device)
        # its rules come and go by design (samples forgotten within the window; the record counts every
        # edit): no RuleChurnWarning from inside the control loop
        self.learner = GFNNLearner(self.model, self.gfnn_config, warn_churn=False)
        if model is not None:
            if not isinstance(model, GFNN) or model.in_features != r or model.out_features != self.m:
                raise ValueError(f"model must be a GFNN with {r} inputs and {self.m} outputs")
            self.model.load_state_dict(model.state_dict())
            if learner_state is not None:
                self.learner.load_state_dict(adopt_learner_state(self.learner, learner_state))
            elif config.warm_p0 is not None and self.learner.P is not None:
                P = torch.zeros_like(self.learner.P)
                P.diagonal().fill_(config.warm_p0)
                self.learner.P = P
        elif learner_state is not None:
            raise ValueError("learner_state needs the model it was saved with (model=)")
        self.law = AdaptiveLaw(self.policy, kappa=config.kappa, PB=self.PB, margin=config.margin)
        if torque_scale is not None and math.isfinite(config.ff_limit):
            scale = torch.as_tensor(torque_scale, dtype=dtype, device=device).reshape(-1)
            if scale.shape != (self.m,) or not bool((torch.isfinite(scale) & (scale > 0)).all()):
                raise ValueError(f"torque_scale must be {self.m} positive finite numbers, got "
                                 f"{torque_scale!r}")
            self._ff_limit = config.ff_limit * scale
        if pd_envelope is not None and math.isfinite(config.guard_ratio):
            if period is None or len(pd_envelope) != 2:
                raise ValueError("pd_envelope must be (the peak V of PD alone over trials 1-2, its peak over "
                                 "trial 2), with the trial length period=")
            v12, v2 = (float(v) for v in pd_envelope)
            self.guard = Supervisor(self.P, max(EARLY_FACTOR * v12, config.guard_ratio ** 2 * v2),
                                    config.guard_ratio ** 2 * v2, period)
        if (config.prior == "nominal" or config.sample_at == "desired") and nominal is None:
            raise ValueError("prior 'nominal' and sample_at 'desired' need nominal= (the nominal arm's "
                             "inverse dynamics (q, qd, qdd) -> tau)")
        self.nominal = nominal
        self._nominal_float = False  # the float form of nominal (None: none), found on first use
        self._nominal_d_np: tuple | None = None  # (_nominal_d, its NumPy view)
        self.prior = nominal if config.prior == "nominal" else None
        self._prior_ff: Tensor | None = None
        self._nominal_d: Tensor | None = None
        self._e_model = self._e_zero = 0.0  # the model gate's averages
        self._gate_open = True
        self.gated_samples = 0
        self._sync_policy()
        self.learner_cases = {"first": 0, "A": 0, "B": 0, "C": 0, "D": 0}
        self.syncs = 0
        self._prev_state: Tensor | None = None
        self._prev_tau: Tensor | None = None
        self._last_record = None

    def _sync_policy(self) -> None:
        """W(0) := the learner's estimate (structure and weights); the law records its radii. (No no_grad
        of its own: copy_from and reset_bounds, its tensor work, run under it.)"""
        law = self.law
        resets = getattr(law, "load_resets", None)
        mods = self._modules  # (direct access: Module.__getattr__ is slow once per block)
        # a "load" event: the law (attached to the policy) resets bounds
        mods["policy"].copy_from(mods["model"])
        if resets is None or law.load_resets == resets or len(law.param_groups) != 1 \
                or len(law.param_groups[0]["params"]) != 1:
            law.reset_bounds()  # (not reset by the event: the first sync, when the law has no state yet)
        self.__dict__["_k0"] = -1  # the block cache is stale

    def needs_acceleration(self, k: int) -> bool:
        return self._learning(k) and self.config.acceleration == "plant" and self._learn_now(k)

    def start(self, times: Tensor, desired: Tensor, dt: float) -> None:
        super().start(times, desired, dt)
        self._set_noise_floor(float(dt), desired)
        if self.memory is not None:
            self.memory.reset()
            self.learner.config.forgetting = self.memory.base
        self._e_model = self._e_zero = 0.0
        self._gate_open = True
        self._nominal_d = None
        self._nominal_float = False  # (the nominal arm's parameters read again at the first sample)
        if self.prior is not None or self.config.sample_at == "desired":
            self._nominal_d = self._nominal_at(desired)  # tau_nom(z_bar_d) along the whole path, once a run
        self._prior_ff = self._nominal_d if self.prior is not None else None
        self._filt = None

    def _set_noise_floor(self, dt: float, desired: Tensor) -> None:
        """The learner's e_min from the velocity noise at control step ``dt`` (see ``noise_floor``): the
        learner's and ``gfnn_config``'s e_min = max(the config's, :func:`.sensor_rules.noise_floor`) with the
        nominal inertia on the desired path (:func:`.sensor_rules.path_inertia`), at most e_max; with no
        noise, or a reading other than "filtered", the config's e_min (unchanged)."""
        floor = 0.0
        if self.velocity_noise > 0 and self.config.acceleration == "filtered":
            M = sensor_rules.path_inertia(self.nominal, self.G_hat, desired, self.m)
            floor = sensor_rules.noise_floor(self.velocity_noise, self.filter_steps,
                                             self.config.filter_degree, dt, M)
        self.noise_floor = floor
        e_min = max(self._e_min_config, min(floor, self.gfnn_config.e_max))
        self.gfnn_config.e_min = e_min
        self.learner.config.e_min = e_min

    def _update_filtered(self, k: int, state: list[float], tau: list[float], t: float | None = None,
                         acceleration: Callable | None = None) -> None:
        """:meth:`update` of the "filtered" reading (floats; ``t`` and ``acceleration``, unused, make it the
        float path's ``update_float`` itself, see :meth:`float_update`): a delayed, smoothed central
        difference, one filter on both sides of the dynamics. At every step the previous step's residual
        r_i = tau_i - tau_nom(q_i, q'_i, a_i) is kept, a_i = (q'_(i+1) - q'_i) / dt the measured velocity's
        step difference over step i (the torque tau_i is held over that step; tau_nom the nominal arm's
        inverse dynamics, zero without one; tau_nom is linear in a_i, so no differentiated noise survives
        the filter below). At a learner step k the sample is centred at c = k - N (N = ``filter_steps``):
        W r = sum_(i = -N..N-1) w_i r_(c+i), the kernel w_i = dt sum_(j > i) d_j of d, the derivative at the
        centre of the least-squares quartic through 2N + 1 samples (:func:`smoothing_kernels`: flat in
        the trajectory's band, sum w = 1), so that W applied to the step differences of q' is D q' =
        sum_j d_j q'_(c+j). The sample: ``sample_at="desired"``: input z_bar_d of step c, target
        tau_nom(z_bar_d(c)) + W r (the nominal prior: W r); ``"actual"``: input [q_c, q'_c, D q'] (measured),
        target tau_nom(input) + W r (the prior: W r)."""
        buf = self._filt
        if buf is None:
            N = self.filter_steps
            co = two_link_coefficients(self.nominal) if self.m == self.n == 2 else None
            wide = self.m >= self.wide_from and co is None
            # the residuals as m columns (the kernel's dot products run along them; for m >= wide_from
            # one deque of m-float rows, whose stack the kernel's einsum reads), the states, the previous
            # step's (state, tau), the two-link coefficients, dt, wide, the nominal model's float form
            res = collections.deque(maxlen=2 * N) if wide else [
                collections.deque(maxlen=2 * N) for _ in range(self.m)]
            fn = self._nominal_function() if wide and self.nominal is not None else None
            # (with the nominal model's array form, the residual in arrays: the previous state as an array,
            # its finiteness and views; for the two-link arm its coefficients and the columns' appends)
            two = None if co is None else (*co, res[0].append, res[1].append)
            buf = self._filt = [res, collections.deque(maxlen=2 * N), None, co, self.dt, wide, fn,
                                getattr(fn, "arrays", None), None, two]
        cols, xs, prev, co, dt, wide, fn, fa, last, two = buf  # (one unpacking: no slice made per step)
        if fa is not None:
            sa = self.__dict__.get("_state_array")  # (this step's array of the state, made by act_float)
            x = sa[2] if sa is not None and sa[0] == k and sa[1] is state else np.array(state,
                                                                                        dtype=np.float64)
            f = sum(state)  # (all finite if the sum is, as the learner's sample check; else the exact test)
            m, mn = self.m, self.m * self.n
            S = (x, f - f == 0.0 or all(map(math.isfinite, state)), x[:m], x[m:mn])  # (q, q' views: kept)
        if prev is not None:  # the residual of step k - 1, now that its velocity difference is known
            px, pt = prev
            if co is not None:  # the two-link arm's nominal inverse dynamics written out (floats)
                a1, a2, a3, a4, append0, append1 = two
                _, q2, w1, w2 = px
                d1, d2 = (state[2] - w1) / dt, (state[3] - w2) / dt
                c, s = _cos(q2), _sin(q2)
                g = a3 * c + a4 * s
                h = a3 * s - a4 * c
                m12 = a2 + g
                append0(pt[0] - (a1 + 2.0 * g) * d1 - m12 * d2 + h * w2 * (2.0 * w1 + w2))
                append1(pt[1] - m12 * d1 - a2 * d2 - h * w1 * w1)
            elif fa is not None:  # (the lines below in arrays: the same elementwise operations and RNEA)
                _, ok, pq, pv = last  # (the previous state's finiteness and its q, q' views)
                if not (ok and S[1]):
                    raise ValueError("the nominal model's sample contains NaN or inf")
                acc = (S[3] - pv) / dt
                cols.append(np.subtract(pt, fa(pq, pv, acc)))  # (pt as float64: as np.array(pt) converts it)
            else:
                m, mn = self.m, self.m * self.n
                acc = [(a_ - b_) / dt for a_, b_ in zip(state[mn - m:mn], px[mn - m:mn])]
                nom = fn(px + acc) if fn is not None else self._nominal_filter_row(px + acc)
                r = list(map(sub, pt, nom)) if nom is not None else pt
                if wide:
                    cols.append(r)
                else:
                    for col, v in zip(cols, r):
                        col.append(v)
            xs.append(px)
        buf[2] = (state, tau)
        if fa is not None:
            buf[8] = S
        if (k - self._k0 + 1) < self.update_every and k + 1 < self._steps:  # (not _block_end: every step)
            return
        self._filtered_sample(k, state)

    def _filtered_sample(self, k: int, state: list[float]) -> None:
        """The block end of :meth:`_update_filtered`: the law, then the learner's sample (see there)."""
        cols, xs = self._filt[0], self._filt[1]
        cfg = self.config
        N = self.filter_steps
        m, mn = self.m, self.m * self.n
        sample = (self._learning(k) and self._learn_now(k) and len(xs) >= 2 * N
                  and (cfg.learn_gate == math.inf or max(abs(a_ - b_) for a_, b_ in zip(
                      self._xd_float(k), state[: self.m])) < cfg.learn_gate))
        if not (sample and cfg.w0_policy == "every_sample"):
            # the law on the structure the block used; under "every_sample" a block whose sample follows
            # takes no law step: that sample re-takes W(0) from the learner before any torque reads the
            # policy's weights, so the step's result would be overwritten unread (the run is the same bit
            # for bit; the block's recorded law case is -1, no step)
            self._adapt_block(k)
        if not sample:
            return
        d, w = smoothing_kernels(N, self.dt, cfg.filter_degree)
        c = k - N  # cols/xs hold steps k - 2N..k - 1; the state at step c is xs[N]
        if self._filt[5]:  # (the rows' stack: einsum sums each column in order, as the sums below)
            t = fast_einsum("i,ij->j", _kernel_array(w), np.array(cols, dtype=np.float64)).tolist()
        else:
            t = [sum(map(mul, w, col)) for col in cols]  # (sum_i w_i r_i, summed in order)
        if cfg.sample_at == "desired":
            zv = self._zd_view  # (the desired trajectory's NumPy view where the regressor cache made one)
            x = zv[1][c].tolist() if zv is not None and zv[0] is self._zd and zv[1] is not None \
                else self._zd[c].tolist()
            if self.prior is None and self.nominal is not None:
                nd = self._nominal_d_np
                if nd is None or nd[0] is not self._nominal_d:
                    dd = self._nominal_d
                    nd = self._nominal_d_np = (dd, dd.numpy(), dd.tolist())
                t = list(map(add, t, nd[2][c]))  # (the same additions, without a comprehension frame)
        else:
            vs = [row[mn - m:mn] for row in xs] + [state[mn - m:mn]]  # q' of steps c - N..c + N
            acc = [sum(dj * v[i] for dj, v in zip(d, vs)) for i in range(m)]
            x = list(xs[N]) + acc
            if self.prior is None:
                nom = self._nominal_filter_row(x)
                if nom is not None:
                    t = [a_ + b_ for a_, b_ in zip(t, nom)]
        if self.memory is not None:
            self._sample_memory(k, state)
        lrn = self.learner
        if "observe" in lrn.__dict__ or type(lrn).observe is not GFNNLearner.observe:  # a hook: tensors
            rec = lrn.observe(torch.tensor(x, dtype=self.K.dtype), torch.tensor(t, dtype=self.K.dtype))
        else:
            rec = lrn.observe(x, t)  # (Python floats: the learner's list entry)
        self._after_sample(rec, None, t)

    def _nominal_filter_row(self, x: list[float]) -> list[float] | None:
        """tau_nom(x) as m floats for the "filtered" reading (None without a nominal model)."""
        if self.nominal is None:
            return None
        nom = self._nominal_floats(x)
        if nom is None:
            nom = self._nominal_at(torch.tensor([x], dtype=torch.float64))[0].tolist()
        return nom

    def _sample_memory(self, k: int, state: list[float]) -> None:
        """The learner's forgetting for the sample at step k from the worse joint's |e| (``memory_error``)."""
        e = max(abs(a_ - b_) for a_, b_ in zip(self._xd_float(k), state[: self.m]))
        self.learner.config.forgetting = self.memory.forgetting(e)

    def _xd_float(self, k: int) -> list[float]:
        if self._xd_rows is None:
            self._xd_rows = self._xd.tolist()
            self._gain_rows = self.pd_gain_T.t().tolist()
        return self._xd_rows[k][: self.m]

    def _learn_now(self, k: int) -> bool:
        return self._block_end(k) and (k + 1) % self.config.learn_every == 0

    def _learning(self, k: int) -> bool:
        cfg = self.config
        if not cfg.learn:
            return False
        return not (cfg.w0_policy == "learning_phase" and k * self.dt >= cfg.learning_phase_s)

    def act(self, k: int, state: Tensor) -> Tensor:
        if state.shape[0] != 1:
            raise ValueError(f"the AFNC controls one plant (B = 1), got a state of batch {state.shape[0]}")
        return super().act(k, state)

    # defined here because act is (the B = 1 check): supports_float_path pairs the two by class (the base's
    # function itself, without a call through super() at every step)
    act_float = AdaptiveNetworkController.act_float

    def needs_update(self, k: int) -> bool:
        # the finite-difference reading keeps the previous step's state: every step then (_block_end inline:
        # this runs at every control step)
        return (self.config.acceleration != "plant" or (k - self._k0 + 1) >= self.update_every
                or k + 1 >= self._steps)

    @no_grad_fast
    def update(self, k: int, state: Tensor, tau: Tensor, qdd: Tensor | None) -> None:
        cfg = self.config
        if cfg.acceleration == "filtered":
            return self._update_filtered(k, state[0].tolist(), tau[0].tolist())
        fd = cfg.acceleration == "finite_difference"
        if not self._block_end(k):
            if fd:
                self._prev_state, self._prev_tau = state, tau
            return
        self._adapt_block(k)  # the law on the structure the block used
        if self._learning(k) and self._learn_now(k):
            gate = cfg.learn_gate
            if gate == math.inf or float((self._xd[k, : self.m] - state[0, : self.m]).abs().max()) < gate:
                if self.memory is not None:
                    self._sample_memory(k, state[0].tolist())
                n = self.n * self.m
                if fd:
                    if self._prev_state is not None:
                        prev = self._prev_state
                        acc = (state[0, n - self.m:n] - prev[0, n - self.m:n]) / self.dt
                        self._observe(torch.cat([prev[0], acc]), self._prev_tau[0], k - 1)
                else:
                    if qdd is None:
                        raise ValueError("AFNC.update needs the plant's acceleration (qdd) at this step")
                    if (cfg.sample_at == "desired" and state.dtype == tau.dtype == qdd.dtype == torch.float64
                            and state.is_cpu and tau.is_cpu and self._nominal_function() is not None):
                        # (the sample z_bar only feeds the float nominal model: Python floats, no tensor)
                        qv = qdd.tolist()[0] if qdd.shape == (1, self.m) else qdd.reshape(-1).tolist()
                        self._observe(state[0].tolist() + qv, tau[0], k)
                    else:
                        self._observe(torch.cat([state[0], qdd.reshape(-1)]), tau[0], k)
        if fd:
            self._prev_state, self._prev_tau = state, tau

    def float_update(self) -> Callable | None:
        """The base's :meth:`float_update`; for the "filtered" reading under no_grad (as ``simulate`` runs)
        :meth:`_update_filtered` itself, the call :meth:`update_float` makes at every control step."""
        fn = super().float_update()
        if (fn is not None and self.config.acceleration == "filtered" and "update_float" not in vars(self)
                and not torch.is_grad_enabled()):
            return self._update_filtered
        return fn

    @no_grad_fast
    def update_float(self, k: int, state: list[float], tau: list[float], t: float,
                     acceleration: Callable) -> None:
        """:meth:`update` on the float path without tensors for the sample (the default reading: the
        plant's acceleration, no learn gate, samples on the desired path through a float nominal model,
        float64 on the CPU); any other configuration through the tensors (``Controller.update_float``)."""
        cfg = self.config
        if cfg.acceleration == "filtered":
            return self._update_filtered(k, state, tau)
        K = self._buffers["K"]  # (direct access: Module.__getattr__ is slow once per block)
        if (cfg.acceleration != "plant" or cfg.learn_gate != math.inf or cfg.sample_at != "desired"
                or K.dtype != torch.float64 or not K.is_cpu or self._nominal_function() is None):
            return Controller.update_float(self, k, state, tau, t, acceleration)
        if not self._block_end(k):
            return
        self._adapt_block(k)  # the law on the structure the block used
        if self._learning(k) and self._learn_now(k):
            if self.memory is not None:
                self._sample_memory(k, state)
            self._observe(state + list(acceleration(state, tau, t)), tau, k)

    def _nominal_at(self, z: Tensor) -> Tensor:
        """tau_nom of rows z (T, 3m) = [q, q', q''] -> (T, m), in z's dtype."""
        m = self.m
        return self.nominal(z[:, :m], z[:, m:2 * m], z[:, 2 * m:]).to(z)

    def _nominal_function(self) -> Callable | None:
        """The nominal model's float form (:func:`float_nominal`, found once a run), or None."""
        fn = self._nominal_float
        if fn is False:
            fn = self._nominal_float = float_nominal(self.nominal)
        return fn

    def _nominal_floats(self, x: Tensor | list[float]) -> list[float] | None:
        """tau_nom of one sample x (3m,) as m floats, ``_nominal_at(x[None])[0]`` bit for bit, through the
        nominal arm's float inverse dynamics (:func:`float_nominal`) for a float64 CPU sample (or its
        3m Python floats); None where that does not apply."""
        fn = self._nominal_function()
        if fn is None:
            return None
        if isinstance(x, Tensor):
            if x.dtype != torch.float64 or not x.is_cpu:
                return None
            x = x.tolist()
        return fn(x)

    def _nominal_row(self, x: Tensor) -> Tensor:
        """tau_nom of one sample x (3m,) -> (m,): ``_nominal_at(x[None])[0]`` bit for bit (the float form
        where :meth:`_nominal_floats` applies)."""
        out = self._nominal_floats(x)
        if out is None:
            return self._nominal_at(x[None])[0]
        return torch.from_numpy(np.array(out, dtype=np.float64))

    def _observe(self, x: Tensor | list[float], t: Tensor | list[float], k: int) -> None:
        """One learner sample from z_bar = x (3m,) and the torque t (m,) applied at step k: tensors, or
        (x, or both from :meth:`update_float`) Python floats where only the float nominal model reads x
        (``sample_at="desired"``)."""
        tn = None  # the target as a NumPy array on the CPU fast path (float64)
        tl = None  # (and as floats, where computed in floats)
        if self.config.sample_at == "desired":
            floats = isinstance(t, list)  # (update_float: the torque as floats, for the float nominal model)
            nom = self._nominal_floats(x) if floats or (t.dtype == torch.float64 and t.is_cpu) else None
            if nom is not None:  # the same elementwise float64 sums in NumPy
                nd = self._nominal_d_np
                if nd is None or nd[0] is not self._nominal_d:
                    d = self._nominal_d
                    nd = self._nominal_d_np = (d, d.numpy(), d.tolist())  # (once a run)
                if floats and self.prior is None:  # (t + shift) - nom in floats: the same two IEEE operations
                    tl = [a + b - c for a, b, c in zip(t, nd[2][k], nom)]
                    zv = self._zd_view  # (the desired trajectory's NumPy view, set with the regressor cache)
                    lrn = self.learner
                    if (zv is not None and zv[0] is self._zd and zv[1] is not None
                            and zv[1].dtype == np.float64 and "observe" not in lrn.__dict__
                            and type(lrn).observe is GFNNLearner.observe):
                        # the sample as floats through the learner's own observe (a hook on the instance
                        # gets the tensors below): the values of _zd[k] and the target, without making them
                        return self._after_sample(lrn.observe(zv[1][k].tolist(), tl), None, tl)
                    tn = np.array(tl, dtype=np.float64)
                else:
                    if floats:
                        tn = np.array(t, dtype=np.float64)
                    else:
                        tn = t.numpy() + nd[1][k] if self.prior is None else t.numpy().copy()
                    np.subtract(tn, nom, out=tn)
                t = torch.from_numpy(tn)
            else:
                if self.prior is None:  # (with the prior, its tau_nom(z_bar_d) cancels the shift's)
                    t = t + self._nominal_d[k]
                t = t - self._nominal_row(x)
            x = self._zd[k]
        elif self.prior is not None:  # the learner's target: what the nominal model does not explain
            t = t - self._nominal_row(x)
        rec = self.learner.observe(x, t)  # (the learner's public entry: callers may hook it)
        self._after_sample(rec, t, tl if tl is not None else (tn.tolist() if tn is not None else None))

    def _after_sample(self, rec, t: Tensor | None, tl: list[float] | None) -> None:
        """The model gate's averages, the record and the W(0) sync after the learner's sample ``rec``: t the
        learner's target (m,) as a tensor, or its floats ``tl`` (m = 2: the same mean of two squares)."""
        m = self.m
        if self.config.model_gate:
            lam = self.learner.config.forgetting
            if rec.structure_changed and self.model.num_rules:
                # a new structure: the old model's record says nothing of it; judge it on the window, each
                # sample weighted as the averages (and the refit) weigh it: lam^age
                lrn = self.learner
                _, T = lrn.window_data()
                res = T - lrn.window_regressor() @ self.model.weight.detach().view(-1, m)
                w = lrn.window_weights()
                w = w / w.sum()
                self._e_model = float(w @ res.square().mean(1))
                self._e_zero = float(w @ T.square().mean(1))
            else:
                e_model = lam * self._e_model + (1.0 - lam) * rec.error ** 2
                if tl is not None and m == 2:  # torch's mean of two squares: (a a + b b) / 2, bit for bit
                    a, b = tl
                    sq = (a * a + b * b) / 2
                elif t is None:  # (m floats: their mean square in order; torch's mean sums 5 or more
                    # terms in another order, so past 4 joints the average may differ from it in the last
                    # bits: the gate compares two such averages, not bits)
                    sq = sum([v * v for v in tl]) / m
                else:
                    sq = float(t.square().mean())
                d = self.__dict__  # (plain attributes written directly, once per sample)
                d["_e_model"] = e_model
                d["_e_zero"] = lam * self._e_zero + (1.0 - lam) * sq
            is_open = self._e_model <= self._e_zero
            if is_open != self._gate_open:
                self._gate_open = is_open
                self._k0 = -1  # the block's feed-forward is stale
            self.__dict__["gated_samples"] += not is_open
        self.__dict__["_last_record"] = rec
        self.learner_cases[rec.case] = self.learner_cases.get(rec.case, 0) + 1
        policy = self.config.w0_policy
        mods = self._modules
        if policy == "every_sample" or rec.structure_changed or mods["policy"]._parameters[
                "centers"].shape[0] != mods["model"]._parameters["centers"].shape[0]:
            self._sync_policy()
            self.__dict__["syncs"] += 1

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        out["learner_rules"] = self._modules["model"]._parameters["centers"].shape[0]
        rec = self._last_record
        self.__dict__["_last_record"] = None
        out["learner_case"] = rec.case if rec is not None else ""
        return out

    def block_values(self) -> tuple | None:
        """The base's :meth:`block_values` with the learner's case of the block (consumed, as ``stats``)."""
        v = super().block_values()
        if v is None:
            return None
        rec = self._last_record
        self.__dict__["_last_record"] = None
        return v[:4] + (rec.case if rec is not None else "",)
