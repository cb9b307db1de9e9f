"""The adaptive fuzzy neural controller (AFNC, eq. 11) and the baseline controllers, behind one interface.

Every controller is driven by :func:`afnc_torch.simulate` through three calls per control step k:

    tau = controller.act(k, state)                 # (B, m) torque from the state (B, m*n)
    if controller.needs_acceleration(k): qdd = plant acceleration at (state, tau, t_k)
    controller.update(k, state, tau, qdd)          # learning and adaptation (qdd may be None)

after ``controller.start(times, desired, dt)`` has handed over the whole desired trajectory: ``desired``
(T, 3m) = [z_d, z_d', z_d''] for the two-link arm (the G-FNN input z_bar_d of eq. 2, n = 2). Work that
depends only on the desired trajectory (the regressor Phi(z_bar_d) and the feed-forward W^T Phi) is done
once per block of ``update_every`` steps, so the per-step cost is a few tensor operations.

For one plant in float64 on the CPU, ``simulate`` drives the controllers through a float path instead:
``act_float(k, state_list) -> torque_list`` (the same arithmetic in Python floats) every step, and
``update`` only at the steps ``needs_update(k)`` names, through ``update_float`` (which builds the tensors
``update`` takes, or, in the AFNC's default reading, does the same work without them);
``supports_float_path()`` says whether a controller offers it (a subclass overriding ``act`` or
``update`` alone does not).

The PD-like term (spec §5): ``pd="torque"`` adds K e_vec to the torque as eq. (11) writes it;
``pd="inverse_gain"`` adds G_hat^-1 K e_vec as eqs. (7)-(10) do, with a constant nominal input gain G_hat
(for the arm G = M(q)^-1, and G_hat = M(q_nominal)^-1); ``pd="model"`` is eq. (7) itself, the inverse
model evaluated at the actual state and the commanded acceleration z_d^(n) + K e_vec. The Lyapunov
equation (15) is solved for A = companion(K, G_hat) (eq. 13) with ``torque`` and A = companion(K)
(eq. 12's Lambda, since G G_hat^-1 ~ I) otherwise; b_i are the columns of B = [0; G_hat].

Controllers: :class:`PDController` (the PD-like term alone), :class:`InverseDynamicsController` (exact
inverse-dynamics feed-forward at the desired state, which knows M, Q and tau_d, plus the PD term),
:class:`RBFController` (a fixed grid of Gaussian rules with the same adaptive law) and :class:`AFNC`.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from collections.abc import Callable
from operator import add, mul, sub
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..adaptive.law import AdaptiveLaw, fast_einsum
from ..adaptive.lyapunov import companion_matrix, input_matrix, lyap
from ..learning import GFNNConfig, GFNNLearner
from ..network import GFNN, MATMUL_PAIRS, no_grad_fast, regressor_cpu

__all__ = [
    "AFNC",
    "AFNCConfig",
    "Controller",
    "InverseDynamicsController",
    "PDController",
    "PD_READINGS",
    "RBFController",
    "Supervisor",
    "W0_POLICIES",
    "pd_gain_matrix",
]

PD_READINGS = ("torque", "inverse_gain", "model")
W0_POLICIES = ("on_structure_change", "every_sample", "learning_phase")
ACCELERATIONS = ("plant", "finite_difference", "filtered")
PRIORS = (None, "nominal")
SAMPLE_POINTS = ("actual", "desired")
#: the supervisor's limit on V in trials 1-2, in units of the peak V of PD alone on the nominal arm there:
#: the AFNC's own learning transient reaches up to 4.7 times that on healthy tasks of the family (issue 11,
#: docs/reproduce.md, "Never a runaway arm"); a learner gone wrong goes far beyond
EARLY_FACTOR = 10.0


def pd_gain_matrix(K2, K1, dtype=torch.float64, device=None) -> Tensor:
    """K = [K_2 K_1] (m, 2m) of eq. (7) from diagonal gains (sequences of m floats) or (m, m) matrices."""
    def mat(x):
        x = torch.as_tensor(x, dtype=dtype, device=device)
        return torch.diag(x) if x.ndim == 1 else x
    K2m, K1m = mat(K2), mat(K1)
    if K2m.ndim != 2 or K2m.shape != K1m.shape or K2m.shape[0] != K2m.shape[1]:
        raise ValueError(f"K2 and K1 must be m gains or (m, m) matrices of one size, got {tuple(K2m.shape)}, "
                         f"{tuple(K1m.shape)}")
    return torch.cat([K2m, K1m], dim=1)


def defined_in(cls: type, name: str) -> type | None:
    """The class of ``cls``'s MRO whose body defines attribute ``name``."""
    for c in cls.__mro__:
        if name in vars(c):
            return c
    return None


def _check_state(state: Tensor, mn: int) -> None:
    if not isinstance(state, Tensor) or state.ndim != 2 or state.shape[1] != mn:
        shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
        raise ValueError(f"state must have shape (B, {mn}), got {shape}")


class Controller(nn.Module):
    """The interface :func:`~afnc_torch.simulate` drives (see the module doc).

    Args:
        K: (m, m*n) gains [K_n ... K_1] of the PD-like term (for n = 2: [K_2 K_1]).
        pd: "torque" (eq. 11), "inverse_gain" (eqs. 7-10, through ``G_hat``) or "model" (eq. 7 with the
            inverse model evaluated at (z, z_d^(n) + K e); fixed controllers fall back to inverse_gain).
        G_hat: nominal input gain (m, m); needed for ``inverse_gain`` (identity when None).
    """

    name = "controller"

    #: plain attributes written once per control step or block (caches, the block's rows): set directly,
    #: without nn.Module.__setattr__'s registration checks (about 1.5 us a write); none is ever a
    #: Parameter, buffer or submodule
    _PLAIN_ATTRS = frozenset({
        "_k0", "_phi", "_ff", "_phi_t", "_phi_lazy", "_ff_t", "_ff_np", "_R", "_R_rows", "_ff_rows",
        "_last_case", "_last_record", "_phi_cache",
        "_phi_c0", "_phi_key", "_phi_cache_np", "_phi_np", "_prev_state", "_prev_tau", "_xd_rows",
        "_gain_rows", "_PB_cols", "_plan22",
        "_w_views", "_rate_buf", "_ff_limit_np", "_nominal_d_np",
        "_counts_view", "_zd_view", "syncs", "_nominal_float", "_e_model", "_e_zero", "_gate_open",
        "gated_samples", "_steps", "_filt",
    })

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._PLAIN_ATTRS:
            object.__setattr__(self, name, value)
        else:
            super().__setattr__(name, value)

    def __init__(self, K: Tensor, *, pd: str = "inverse_gain", G_hat: Tensor | None = None) -> None:
        super().__init__()
        if pd not in PD_READINGS:
            raise ValueError(f"unknown pd reading {pd!r}; choose one of {list(PD_READINGS)}")
        if not isinstance(K, Tensor) or K.ndim != 2 or K.shape[1] % K.shape[0]:
            raise ValueError("K must be a tensor of shape (m, m*n)")
        m, mn = K.shape
        if G_hat is None:
            G_hat = torch.eye(m, dtype=K.dtype, device=K.device)
        if not isinstance(G_hat, Tensor) or G_hat.shape != (m, m):
            raise ValueError(f"G_hat must be a ({m}, {m}) tensor")
        G_hat = G_hat.to(K.dtype)
        if not bool(torch.isfinite(G_hat).all()) or abs(float(torch.linalg.det(G_hat))) < 1e-12:
            raise ValueError("G_hat must be finite and invertible")
        self.m, self.n = m, mn // m
        self.pd = pd
        A = companion_matrix(K, G_hat if pd == "torque" else None)
        lam = torch.linalg.eigvals(A).real.max()
        if not bool(lam < 0):
            raise ValueError(
                f"the PD-like gains K give a non-Hurwitz error matrix A (max Re(eig) = {float(lam):.4g}); "
                "choose K with s^n + K_1 s^(n-1) + ... + K_n Hurwitz"
            )
        # tau_pd = e_vec @ pd_gain_T; for "model" the fallback while the network has no rules
        gain = K if pd == "torque" else torch.linalg.solve(G_hat, K)  # G_hat^-1 K
        self.register_buffer("K", K.clone())
        self.register_buffer("G_hat", G_hat.clone())
        self.register_buffer("A", A)
        self.register_buffer("pd_gain_T", gain.t().contiguous())  # (mn, m): tau_pd = e_vec @ pd_gain_T
        self.register_buffer("K_T", K.t().contiguous())  # (mn, m): K e_vec = e_vec @ K_T
        self._times: Tensor | None = None
        self._xd: Tensor | None = None
        self._zd: Tensor | None = None
        self._steps = 0  # (the rows of _zd)
        self.dt = 0.0

    def start(self, times: Tensor, desired: Tensor, dt: float) -> None:
        """Hand over the desired signals: times (T,), desired (T, (n+1) m) = [z_d, ..., z_d^(n)]."""
        mn = self.m * self.n
        if desired.ndim != 2 or desired.shape[1] != mn + self.m or desired.shape[0] != times.shape[0]:
            raise ValueError(f"desired must have shape (T, {mn + self.m}), got {tuple(desired.shape)}")
        self._times = times
        self._zd = desired
        self._steps = desired.shape[0]  # (T as an int: read at every control step by needs_update)
        self._xd = desired[:, :mn]
        self.dt = float(dt)
        self._xd_rows = None  # Python-float copies for the single-plant float path (built on first use)
        self._gain_rows = None

    def error(self, k: int, state: Tensor) -> Tensor:
        """e_vec = x_d - x (B, m*n) of eq. (6) at step k."""
        return self._xd[k] - state

    def act(self, k: int, state: Tensor) -> Tensor:
        """The torque (B, m) at step k."""
        return self.error(k, state) @ self.pd_gain_T

    def needs_acceleration(self, k: int) -> bool:
        """Whether :meth:`update` at step k wants the plant's actual z^(n)."""
        return False

    # ---- single-plant float path ----------------------------------------------------------------------
    # For one plant on the CPU in float64, :func:`~afnc_torch.simulate` runs the per-step work in Python
    # floats (a few microseconds instead of a few tensor operations of ~5 us each): ``act_float`` gives the
    # torque, and ``update`` is called (with tensors) only at the steps ``needs_update`` names.

    def supports_float_path(self) -> bool:
        """Whether ``simulate`` may drive this controller through :meth:`act_float` and
        :meth:`needs_update`: float64 on the CPU, a PD reading other than "model", and ``act_float`` /
        ``needs_update`` defined by the same classes as ``act`` / ``update`` (a subclass that overrides
        ``act`` or ``update`` alone falls back to the tensor path)."""
        cls = type(self)
        return (
            self.pd != "model"
            and self.K.dtype == torch.float64
            and self.K.device.type == "cpu"
            and defined_in(cls, "act") is defined_in(cls, "act_float")
            and defined_in(cls, "update") is defined_in(cls, "needs_update")
        )

    def needs_update(self, k: int) -> bool:
        """Whether :meth:`update` at step k does anything (the float path skips the other calls)."""
        return False

    def _float_error(self, k: int, state: list[float]) -> list[float]:
        """e_vec = x_d - x at step k in Python floats (the float copies are built on first use)."""
        if self._xd_rows is None:
            self._xd_rows = self._xd.tolist()
            self._gain_rows = self.pd_gain_T.t().tolist()  # (m, m*n)
        return list(map(sub, self._xd_rows[k], state))

    def _float_torque(self, e: list[float], ff: list[float] | None = None) -> list[float]:
        """The PD-like term of e (plus the feed-forward ``ff``, m floats) in Python floats."""
        pd = [sum(map(mul, row, e)) for row in self._gain_rows]  # (the products summed in order)
        return pd if ff is None else list(map(add, ff, pd))

    def act_float(self, k: int, state: list[float]) -> list[float]:
        """:meth:`act` for one plant in Python floats: ``state`` (m*n floats) -> the torque (m floats)."""
        return self._float_torque(self._float_error(k, state))

    def update(self, k: int, state: Tensor, tau: Tensor, qdd: Tensor | None) -> None:
        """Learning and adaptation after step k's torque (nothing for fixed controllers)."""

    def update_float(self, k: int, state: list[float], tau: list[float], t: float,
                     acceleration: Callable) -> None:
        """:meth:`update` for the float path at a step :meth:`needs_update` names: ``state`` (m*n floats),
        ``tau`` (m floats) and the plant's float ``acceleration(state, tau, t) -> m floats``, called only
        where :meth:`needs_acceleration` says so. This one builds the tensors and calls :meth:`update`
        (one row each, float64); a subclass may do the same work without them."""
        qdd = None
        if self.needs_acceleration(k):
            qdd = torch.from_numpy(np.array([acceleration(state, tau, t)], dtype=np.float64))
        self.update(k, torch.from_numpy(np.array([state], dtype=np.float64)),
                    torch.from_numpy(np.array([tau], dtype=np.float64)), qdd)

    def float_update(self) -> Callable | None:
        """The bound :meth:`update_float` where the class that defines :meth:`update` defines it too; None
        for a subclass that overrides ``update`` alone, or an instance whose ``update`` was replaced (a
        hook): its update is then called with tensors."""
        cls = type(self)
        if "update" in vars(self) or defined_in(cls, "update") is not defined_in(cls, "update_float"):
            return None
        return self.update_float

    def stats(self) -> dict[str, Any]:
        """Scalars for the record at the current block (rule count, weight norms, ...)."""
        return {}

    def num_parameters(self) -> int:
        """Adjustable parameters (0 for fixed controllers)."""
        return 0


class PDController(Controller):
    """The PD-like term alone: tau = K e_vec (``torque``) or G_hat^-1 K e_vec (``inverse_gain``)."""

    name = "pd"


class InverseDynamicsController(Controller):
    """PD plus the exact inverse-dynamics feed-forward at the desired state (knows M, Q and tau_d):

        tau = M(q_d) q_d'' + Q(q_d, q_d') + tau_d(t) + PD term;

    with ``pd="model"`` computed torque, eq. (7): tau = M(q) (q_d'' + K e) + Q(q, q') + tau_d(t).

    Args:
        inverse_dynamics: callable ``(q, qd, qdd, t) -> tau`` on (T, m) tensors and times (T,), e.g.
            built from ``TwoLinkArm.inverse_dynamics`` and the disturbance model.
        K, pd, G_hat: as :class:`Controller`.
    """

    name = "pd_exact_ff"

    def __init__(self, inverse_dynamics: Callable, K: Tensor, *, pd: str = "inverse_gain",
                 G_hat: Tensor | None = None) -> None:
        super().__init__(K, pd=pd, G_hat=G_hat)
        self.inverse_dynamics = inverse_dynamics
        self._ff: Tensor | None = None

    def start(self, times: Tensor, desired: Tensor, dt: float) -> None:
        super().start(times, desired, dt)
        m = self.m
        self._ff = self.inverse_dynamics(desired[:, :m], desired[:, m:2 * m], desired[:, 2 * m:], times)
        self._ff_rows = None

    def act_float(self, k: int, state: list[float]) -> list[float]:
        if self._ff_rows is None:
            self._ff_rows = self._ff.tolist()
        return self._float_torque(self._float_error(k, state), self._ff_rows[k])

    def act(self, k: int, state: Tensor) -> Tensor:
        e = self.error(k, state)
        if self.pd == "model":  # eq. (7): computed torque, the exact inverse model at (z, z_d'' + K e)
            m, mn = self.m, self.m * self.n
            v = self._zd[k, mn:] + e @ self.K_T
            return self.inverse_dynamics(state[:, :m], state[:, m:mn], v, self._times[k:k + 1])
        return self._ff[k] + e @ self.pd_gain_T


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
    initial state; ``v_early`` (until ``armed_from``, the end of trial 2) = :data:`EARLY_FACTOR` times the
    peak of its V over trials 1-2, ``v_late`` = ``guard_ratio**2`` times its peak over trial 2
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


_count_nonzero = np.count_nonzero


def _block_product(spec: str, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """A small float64 product of the block (``"ij,jk->ik"``: Phi W; ``"ji,jk->ik"``: Phi^T R) by NumPy's
    einsum, or None where any entry is zero (the caller then takes torch's product). Torch's CPU product of
    these shapes sums each entry's terms in order from the first, einsum from 0.0 (measured bit for bit on
    both kernel sets, tests/test_loop_fast_paths.py): the sums agree except for the sign of a zero sum
    (einsum's 0.0 + -0.0), so a result without zeros is torch's, bit for bit."""
    out = fast_einsum(spec, a, b)
    return out if _count_nonzero(out) == out.size else None


def _desired_regressor(net: GFNN, zd: Tensor, x: np.ndarray) -> Tensor | None:
    """Phi(z_bar_d) (n, N) of desired-trajectory rows zd (n, r) with subnormal entries (< 1e-150) zeroed,
    as ``net.regressor(zd).masked_fill(|.| < 1e-150, 0)`` computes it, through the NumPy variant of the
    regressor (the same bits, :func:`~afnc_torch.network.gfnn.regressor_cpu`) for float CPU tensors below the
    matrix-product branch; None where that does not apply (the caller takes ``net.regressor``). ``x``: the
    rows as a NumPy array, known finite."""
    c = net._parameters["centers"]
    if (not (zd.is_cpu and zd.dtype in (torch.float32, torch.float64) and zd.dtype == c.dtype)
            or net.normalize or zd.ndim != 2 or zd.shape[1] != net.in_features
            or zd.shape[0] * c.shape[0] >= MATMUL_PAIRS or c.requires_grad and torch.is_grad_enabled()):
        return None
    b = net._buffers
    xn = (x - b["input_offset"].numpy()) / b["input_scale"].numpy()
    phi = regressor_cpu(xn, c.detach().numpy(), net.sync_widths().numpy(), net.order)
    a = phi.numpy()
    a[np.abs(a) < 1e-150] = 0.0
    return phi


class AdaptiveNetworkController(Controller):
    """Shared machinery: tau = W^T Phi(z_bar_d) + PD, W adapted by the law (17) once per block."""

    def __init__(self, K: Tensor, *, pd: str, G_hat: Tensor | None, kappa: float, Q: Tensor | None,
                 margin: float, update_every: int, adapt: bool) -> None:
        super().__init__(K, pd=pd, G_hat=G_hat)
        if isinstance(update_every, bool) or not isinstance(update_every, int) or update_every < 1:
            raise ValueError(f"update_every must be a positive int, got {update_every!r}")
        mn = self.m * self.n
        Q = torch.eye(mn, dtype=K.dtype, device=K.device) if Q is None else Q.to(K.dtype)
        if Q.shape != (mn, mn):
            raise ValueError(f"Q must be ({mn}, {mn}), got {tuple(Q.shape)}")
        if not bool((torch.linalg.eigvalsh(0.5 * (Q + Q.t())) > 0).all()):
            raise ValueError("Q must be symmetric positive definite")
        P = lyap(self.A, Q)
        self.register_buffer("P", P)
        self.register_buffer("PB", P @ input_matrix(self.G_hat, self.n))
        self.kappa = float(kappa)
        self.margin = float(margin)
        self.update_every = update_every
        self.adapt = bool(adapt)
        self._k0 = -1
        # the block's regressor rows and feed-forward (the properties _phi and _ff): tensors, or made from
        # the float path's NumPy arrays when first read (that path needs no tensor per block)
        self._phi_t: Tensor | None = None
        self._phi_lazy: tuple | None = None  # (the regressor cache, the first row, the rows) or None
        self._ff_t: Tensor | None = None
        self._ff_np: np.ndarray | None = None
        self._R: Tensor | None = None
        self._R_rows: list | None = None  # the float path's e^T P b_i rows of the block
        self._phi_cache: Tensor | None = None
        self._phi_cache_np: tuple | None = None  # (the cache, its NumPy view: float64 on the CPU, else None)
        self._phi_np: np.ndarray | None = None  # (the block's rows of it, or None)
        self._phi_c0 = 0
        self._phi_key: tuple = ()
        self._ff_rows: list | None = None
        self._PB_cols: list | None = None
        self._plan22: tuple | None = None
        self._w_views: tuple | None = None  # the policy weight's views (_weight_views)
        self._rate_buf: tuple | None = None  # (the law's block rate buffer, its NumPy view)
        self._ff_limit_np: tuple | None = None  # (_ff_limit, its version, its NumPy view, the negated)
        self.law_cases = torch.zeros(4, self.m, dtype=torch.long)
        self._counts_view: tuple | None = None  # (law_cases, its NumPy view)
        self._zd_view: tuple | None = None  # (the desired trajectory, its NumPy view or None)
        self._last_case: Tensor | list | None = None  # case of eq. (17) per output at the last law step
        self._ff_limit: Tensor | None = None  # (m,) saturation of the learned feed-forward (None: none)
        self.guard: Supervisor | None = None  # the envelope supervisor (AFNC), None: none

    # the network the controller evaluates (its weight is adapted by self.law)
    policy: GFNN
    law: AdaptiveLaw

    @property
    def _phi(self) -> Tensor | None:
        """Phi(z_bar_d) (L, N) of the current block's steps (None: no rules), a view of the regressor
        cache."""
        phi = self._phi_t
        if phi is None and self._phi_lazy is not None:
            c, i, n = self._phi_lazy
            phi = self.__dict__["_phi_t"] = c[i:i + n]
        return phi

    @_phi.setter
    def _phi(self, value: Tensor | None) -> None:
        d = self.__dict__
        d["_phi_t"], d["_phi_lazy"] = value, None

    @property
    def _ff(self) -> Tensor | None:
        """The block's learned feed-forward W^T Phi (L, m) (saturated), a tensor (over the float path's
        NumPy array when that made it)."""
        ff = self._ff_t
        if ff is None and self._ff_np is not None:
            ff = self.__dict__["_ff_t"] = torch.from_numpy(self._ff_np)
        return ff

    @_ff.setter
    def _ff(self, value: Tensor | None) -> None:
        d = self.__dict__
        d["_ff_t"], d["_ff_np"], d["_ff_rows"] = value, None, None

    def _block(self, k: int) -> None:
        """Regressor and feed-forward for the block starting at step k (one batched call each)."""
        L = self.update_every
        d = self.__dict__  # (plain attributes written directly: this runs once per block, see _PLAIN_ATTRS)
        d["_k0"] = k
        rows = max(0, min(L, self._steps - k))  # (the block's steps: the rows of _zd[k:k + L])
        net = self._modules["policy"]  # (direct access: Module.__getattr__ is slow once per block)
        u = net._parameters["centers"].shape[0]
        if u and self.pd == "model":  # filled step by step in act (state dependent)
            d["_phi_t"], d["_phi_lazy"] = self._zd.new_zeros(rows, u * net.num_terms), None
            d["_ff_t"] = d["_ff_np"] = d["_phi_np"] = None
        elif u:
            views = self._weight_views()
            phi = pn = None
            c = self._regressor_rows(k, rows, tensor=False)  # (the cache; its block rows from i)
            i = k - self._phi_c0
            pc = self._phi_cache_np  # (the cache's NumPy view: float64 on the CPU, no autograd)
            wn = None if views is None or pc is None or pc[0] is not c or pc[1] is None else views[1]
            ff = None
            if wn is not None and wn.dtype == np.float64:
                d["_phi_t"], d["_phi_lazy"] = None, (c, i, rows)  # (the tensor rows where read: _phi)
                pn = d["_phi_np"] = pc[1][i:i + rows]
                ff = _block_product("ij,jk->ik", pn, wn)  # (Phi W: torch's bits, or None)
            else:
                d["_phi_np"] = None
            if ff is None:
                phi = c[i:i + rows]  # (L, N)
                d["_phi_t"], d["_phi_lazy"] = phi, None
                W = net._parameters["weight"].detach().view(-1, self.m) if views is None else views[0]
                ff = phi @ W  # (L, m)
                a = None
            else:
                a = ff  # (the product's NumPy array)
            lim = self._ff_limit
            if lim is not None:  # the saturation of the learned term (AFNC, ``ff_limit``)
                lims = None
                if a is not None or (ff.is_cpu and ff.dtype == torch.float64 and not ff.requires_grad):
                    lims = self._ff_limit_np
                    if lims is None or lims[0] is not lim or lims[1] != lim._version:
                        lims = None
                        if lim.is_cpu and lim.dtype == torch.float64:
                            lv = lim.numpy()
                            lims = self._ff_limit_np = (lim, lim._version, lv, -lv)
                if lims is not None:
                    if a is None:
                        a = ff.numpy()  # (the same elementwise minimum and maximum, in place in NumPy)
                    np.minimum(a, lims[2], out=a)
                    np.maximum(a, lims[3], out=a)
                else:
                    if not isinstance(ff, Tensor):  # (the NumPy product with a limit NumPy does not take)
                        ff = torch.from_numpy(ff)
                    ff = torch.maximum(torch.minimum(ff, lim), -lim)
            if a is not None and not isinstance(ff, Tensor):  # (NumPy: a tensor only where one reads _ff)
                d["_ff_t"], d["_ff_np"] = None, a
            else:
                d["_ff_t"], d["_ff_np"] = ff, None
        else:
            d["_phi_t"] = d["_phi_lazy"] = d["_phi_np"] = d["_ff_np"] = None
            d["_ff_t"] = self._zd.new_zeros(rows, self.m)
        d["_R"] = None  # the tensor path's e^T P b_i rows of the block, allocated by act on first use
        d["_R_rows"] = None
        d["_ff_rows"] = None

    def _R_block(self) -> Tensor:
        """The tensor path's (L, m) rows e^T P b_i of the block (zeros until act writes them)."""
        R = self._R
        if R is None:
            R = self._R = self._phi.new_zeros(self._phi.shape[0], self.m)
        return R

    def start(self, times: Tensor, desired: Tensor, dt: float) -> None:
        super().start(times, desired, dt)
        self._phi_cache = None  # a new desired trajectory
        self._PB_cols = None
        self._plan22 = None  # (act_float's constants, built at the first step; False: not m = n = 2)
        self._k0 = -1
        if self.guard is not None:
            self.guard.reset()

    #: control steps of Phi(z_bar_d) computed at once (the regressor depends only on the desired
    #: trajectory and the rules; recomputed when the rules or the input scaling change). Each row is
    #: computed on its own (the same bits for any chunk), as long as the chunk stays below the regressor's
    #: matrix-product branch (``gfnn.MATMUL_PAIRS`` sample-rule pairs): else as many steps as stay below
    #: it, at least ``regressor_chunk_small``. (1000 steps: a recomputation costs little more than one of
    #: 200, and the default loop's 50 a run become 10 plus one per rule change: ~1 us per step less.)
    regressor_chunk = 1000
    regressor_chunk_small = 50

    def _regressor_rows(self, k: int, n: int, tensor: bool = True) -> Tensor:
        """Phi(z_bar_d) (n, N) of steps k..k+n-1, from a cache of ``regressor_chunk`` steps (``tensor=False``:
        the cache itself, whose rows ``k - self._phi_c0`` on are these)."""
        net = self._modules["policy"]
        b = net._buffers  # (direct access: Module.__getattr__ is slow once per block)
        t0, t1, t2, t3 = net._parameters["centers"], net.sync_widths(), b["input_offset"], b["input_scale"]
        old = self._phi_key
        c = self._phi_cache
        if (c is None or k < self._phi_c0 or k + n > self._phi_c0 + c.shape[0] or len(old) != 8
                or not (t0 is old[0] and t1 is old[1] and t2 is old[2] and t3 is old[3])
                or t0._version != old[4] or t1._version != old[5] or t2._version != old[6]
                or t3._version != old[7]):
            key = (t0, t1, t2, t3, t0._version, t1._version, t2._version, t3._version)
            chunk = self.regressor_chunk
            if chunk * t0.shape[0] >= MATMUL_PAIRS:
                chunk = max(self.regressor_chunk_small, (MATMUL_PAIRS - 1) // t0.shape[0])
            rows = slice(k, k + max(n, chunk))
            zd = self._zd[rows]
            zv = self._zd_view
            if zv is None or zv[0] is not self._zd:  # the desired trajectory as NumPy, checked once a run
                z = self._zd
                ok = z.is_cpu and z.dtype in (torch.float32, torch.float64) and z.ndim == 2
                zv = self._zd_view = (z, z.numpy() if ok and bool(np.isfinite(z.numpy()).all()) else None)
            phi = None if zv[1] is None else _desired_regressor(net, zd, zv[1][rows])
            if phi is None:
                phi = net.regressor(zd)
                # far-away rules fire at subnormal levels, which slow every matmul by orders of magnitude
                phi = phi.masked_fill(phi.abs() < 1e-150, 0.0)
            self._phi_cache = c = phi
            self._phi_cache_np = (phi, phi.numpy() if phi.is_cpu and phi.dtype == torch.float64
                                  and not phi.requires_grad else None)
            self._phi_c0, self._phi_key = k, key
        if not tensor:
            return c
        i = k - self._phi_c0
        return c[i:i + n]

    def act(self, k: int, state: Tensor) -> Tensor:
        if k - self._k0 >= self.update_every or k < self._k0 or self._k0 < 0:
            self._block(k)
        i = k - self._k0
        e = self._xd[k] - state
        if self.pd == "model" and self._phi is not None:
            # eq. (7) with the learned inverse model: u = W^T Phi([z; z_d^(n) + K e]) (no separate PD term)
            mn = self.m * self.n
            x = torch.cat([state, self._zd[k:k + 1, mn:] + e @ self.K_T], dim=-1)
            phi = self.policy.regressor(x)
            self._phi[i] = phi[0]
            if self.adapt:
                self._R_block()[i] = (e @ self.PB)[0]
            return phi @ self.policy.weight.detach().view(-1, self.m)
        if self.adapt and self._phi is not None:
            self._R_block()[i] = (e @ self.PB)[0]  # e^T P b_i, for the law at the block's end
        ff = self._ff[i]
        if self.guard is not None:
            alpha = self.guard.alpha(k * self.dt, e[0].tolist())
            if alpha != 1.0:
                ff = ff * alpha
        return ff + e @ self.pd_gain_T

    def act_float(self, k: int, state: list[float]) -> list[float]:
        # (the arithmetic of _float_error and _float_torque, with the float copies and attributes read
        # once into locals: this runs at every control step)
        k0 = self._k0
        if k - k0 >= self.update_every or k < k0 or k0 < 0:
            self._block(k)
            k0 = self._k0
        plan = self._plan22
        if plan is None or (plan is not False and plan[0] is not self.guard):
            plan = self._plan22 = self._make_plan22() if self.m == 2 and self.n == 2 else False
        if plan is not False:
            return self._act_float_22(k, k0, state, plan)
        xd = self._xd_rows
        e = self._float_error(k, state) if xd is None else list(map(sub, xd[k], state))
        if self.adapt and (self._phi_lazy is not None or self._phi_t is not None):  # (rules: _phi, unmade)
            rows = self._R_rows
            if rows is None:
                rows = self._R_rows = []
            cols = self._PB_cols
            if cols is None:
                cols = self._PB_cols = self.PB.t().tolist()  # (m, m*n), once per run
            rows.append([sum(map(mul, col, e)) for col in cols])
        ffr = self._ff_rows
        if ffr is None:
            ffr = self._ff_rows = self._ff_np.tolist() if self._ff_np is not None else self._ff.tolist()
        ff = ffr[k - k0]
        guard = self.guard
        if guard is not None:
            alpha = guard.alpha(k * self.dt, e)
            if alpha != 1.0:
                ff = [f * alpha for f in ff]
        return list(map(add, ff, [sum(map(mul, row, e)) for row in self._gain_rows]))

    def _make_plan22(self) -> tuple:
        """The per-run constants of :meth:`_act_float_22` (m = n = 2): (the supervisor, the desired
        states' float rows, the columns of P B, the PD gain rows, the supervisor's P rows, flat)."""
        if self._xd_rows is None:
            self._xd_rows = self._xd.tolist()
            self._gain_rows = self.pd_gain_T.t().tolist()
        if self._PB_cols is None:
            self._PB_cols = self.PB.t().tolist()
        guard = self.guard
        flat = [v for rows in (self._PB_cols, self._gain_rows) for row in rows for v in row]
        P = None if guard is None else tuple(v for row in guard.P for v in row)
        return (guard, self._xd_rows, tuple(flat), P)

    def _act_float_22(self, k: int, k0: int, state: list[float], plan: tuple) -> list[float]:
        """:meth:`act_float` for m = n = 2 (the two-link arm), the same float arithmetic written out: every
        dot product of four terms summed from 0.0 left to right, as ``sum(map(mul, row, e))`` sums them
        (CPython before 3.12; from 3.12 ``sum`` compensates its rounding, this does not)."""
        guard, xd_rows, (a0, a1, a2, a3, b0, b1, b2, b3, g0, g1, g2, g3, h0, h1, h2, h3), P = plan
        d0, d1, d2, d3 = xd_rows[k]
        s0, s1, s2, s3 = state
        e0, e1, e2, e3 = d0 - s0, d1 - s1, d2 - s2, d3 - s3
        if self.adapt and (self._phi_lazy is not None or self._phi_t is not None):  # (rules: _phi, unmade)
            rows = self._R_rows
            if rows is None:
                rows = self.__dict__["_R_rows"] = []
            rows.append([0.0 + a0 * e0 + a1 * e1 + a2 * e2 + a3 * e3,
                         0.0 + b0 * e0 + b1 * e1 + b2 * e2 + b3 * e3])
        ffr = self._ff_rows
        if ffr is None:
            fa = self._ff_np  # (the block's NumPy product where the float path made one: no torch call)
            ffr = self.__dict__["_ff_rows"] = fa.tolist() if fa is not None else self._ff.tolist()
        f0, f1 = ffr[k - k0]
        if guard is not None:
            if guard.trip_time is None:  # Supervisor.alpha's V = e^T P e, the same sums
                p = P
                v = (0.0 + e0 * (0.0 + p[0] * e0 + p[1] * e1 + p[2] * e2 + p[3] * e3)
                     + e1 * (0.0 + p[4] * e0 + p[5] * e1 + p[6] * e2 + p[7] * e3)
                     + e2 * (0.0 + p[8] * e0 + p[9] * e1 + p[10] * e2 + p[11] * e3)
                     + e3 * (0.0 + p[12] * e0 + p[13] * e1 + p[14] * e2 + p[15] * e3))
                t = k * self.dt  # (Supervisor.alpha_of_value inline)
                if not v <= (guard.v_early if t < guard.armed_from else guard.v_late):
                    guard.trip_time = t
                    f0, f1 = f0 * 0.0, f1 * 0.0
            else:
                f0, f1 = f0 * 0.0, f1 * 0.0
        return [f0 + (0.0 + g0 * e0 + g1 * e1 + g2 * e2 + g3 * e3),
                f1 + (0.0 + h0 * e0 + h1 * e1 + h2 * e2 + h3 * e3)]

    def _adapt_block(self, k: int) -> None:
        """Integrate the law over the block just finished (steps k0..k): the mean rate times its length."""
        if not self.adapt or (self._phi_t is None and self._phi_lazy is None):  # (no rules: no law step)
            return
        n = k - self._k0 + 1
        rows = self._R_rows
        pn = self._phi_np if rows is not None else None
        cases = None
        if pn is not None:  # the float path filled the block's rows; a float64 CPU block (see _block)
            rows = rows if len(rows) == n else rows[:n]
            Rn = np.array(rows, dtype=np.float64)
            G = _block_product("ji,jk->ik", pn if pn.shape[0] == n else pn[:n], Rn)  # (Phi^T R)
            if G is None:  # (a zero entry: torch's product, for its sign of zero)
                phi = self._phi
                phi = phi if phi.shape[0] == n else phi[:n]
                G = (phi.t() @ torch.from_numpy(Rn)).numpy()
            buf = self._rate_buf  # (a torch-allocated buffer kept from block to block, as empty_like gives)
            if buf is None or buf[1].shape != G.shape:
                t = torch.empty(G.shape, dtype=torch.float64)
                buf = self.__dict__["_rate_buf"] = (t, t.numpy())
            rate = buf[1]
            np.multiply(self.kappa / n, G, out=rate)
            cases = self.law.step_block_numpy(rate, n * self.dt)  # (None: the law's general step)
        else:
            phi = self._phi
            phi = phi if phi.shape[0] == n else phi[:n]  # (the same view either way)
            if rows is not None:  # the float path filled the block's rows
                rows = rows if len(rows) == n else rows[:n]
                if phi.is_cpu and phi.dtype == torch.float64:  # (the values and layout of torch.tensor's)
                    R = torch.from_numpy(np.array(rows, dtype=np.float64))
                else:
                    R = torch.tensor(rows, dtype=phi.dtype, device=phi.device)
            else:
                R = self._R_block()[:n]
            G = phi.t() @ R
            if G.is_cpu and G.dtype == torch.float64 and not G.requires_grad:
                # the scaling in NumPy (the same products) into a tensor's memory, handed to the law as the
                # NumPy array it reads (no conversion there)
                buf = self._rate_buf
                if buf is None or buf[0].shape != G.shape:
                    t = torch.empty_like(G)
                    buf = self.__dict__["_rate_buf"] = (t, t.numpy())
                rate = buf[1]
                np.multiply(self.kappa / n, G.numpy(), out=rate)
                cases = self.law.step_block_numpy(rate, n * self.dt)  # (None: the law's general step)
            else:
                rate = (self.kappa / n) * G  # (N, m): mean of kappa Phi e^T P b_i
        if cases is None:
            case = self.law.step_block(None, None, n * self.dt, rate)  # (no Optimizer hook wrapper per block)
            cases = case.tolist()
        else:
            case = cases  # (ints: a tensor only where a record asks for one, see stats)
        counts = self._counts_view
        if counts is None or counts[0] is not self.law_cases:
            counts = self._counts_view = (self.law_cases, self.law_cases.numpy())
        counts = counts[1]  # (a CPU tensor: one NumPy increment per output)
        for j, c in enumerate(cases):
            counts[c, j] += 1
        self.__dict__["_last_case"] = case

    def _block_end(self, k: int) -> bool:
        return (k - self._k0 + 1) >= self.update_every or k + 1 >= self._steps

    def _weight_views(self) -> tuple | None:
        """(W (N, m) as a tensor view, its NumPy view or None off the CPU) of the policy's contiguous
        weight, cached while the Parameter keeps its storage and shape (``GFNN.copy_from`` copies into
        it); None for a non-contiguous weight."""
        p = self._modules["policy"]._parameters["weight"]
        c = self._w_views
        if c is None or c[0] is not p or c[1] != p.data_ptr() or c[2] != p.shape:
            if not p.is_contiguous():
                return None
            W = p.detach().view(-1, self.m)
            c = self._w_views = (p, p.data_ptr(), p.shape, W, W.numpy() if W.device.type == "cpu" else None)
        return c[3], c[4]

    def weight_norms(self) -> Tensor:
        """||w_i|| (m,) of the controller's W (a new tensor)."""
        views = self._weight_views()
        if views is not None and views[1] is not None:  # (the same memory and strides as the reshape below)
            w = views[1]
            rn = getattr(self.law, "reset_norm", None)  # (the norms of the law's last reset, and its bytes)
            if (rn is not None and rn[0] is self._modules["policy"]._parameters["weight"]
                    and rn[2].shape[0] == w.shape[1] and w.tobytes() == rn[1]):
                return torch.from_numpy(rn[2].copy())  # (the same bytes: the same sums, computed once)
            return torch.from_numpy(np.sqrt(fast_einsum("ns,ns->s", w, w)))
        W = self._modules["policy"]._parameters["weight"].detach()
        if W.device.type == "cpu":  # once per block: NumPy's small-array call is ~4x cheaper than torch's
            w = W.numpy().reshape(-1, self.m)  # (np.einsum's C routine without its wrapper: the same sums)
            return torch.from_numpy(np.sqrt(fast_einsum("ns,ns->s", w, w)))
        return W.flatten(0, 1).norm(dim=0)

    def stats(self) -> dict[str, Any]:
        net = self._modules["policy"]  # (direct access: Module.__getattr__ is slow once per block)
        st = self.law.state.get(net._parameters["weight"])
        bound = st["bound"] if st else torch.full((self.m,), float("nan"))
        case = self._last_case
        if case is None:
            case = torch.full((self.m,), -1, dtype=torch.long)
        elif not isinstance(case, Tensor):  # (the float path's cases as ints: the same values)
            case = torch.tensor(case, dtype=torch.long)
        self.__dict__["_last_case"] = None
        return {"rules": net._parameters["centers"].shape[0], "w_norm": self.weight_norms(),
                "bound": bound.clone(), "law_case": case}

    def block_values(self) -> tuple | None:
        """:meth:`stats` as Python values, for the float path's block record (no tensor per block): (rules,
        ||w_i|| (m floats), the radii (m floats), the law's cases (m ints, or None before the first step),
        the learner's case ("" without a learner)), the same values as ``stats()`` holds, with the same side
        effects (the last case and record are consumed); None where the weight is not a float64 CPU tensor
        (nothing consumed: the caller takes :meth:`stats`)."""
        net = self._modules["policy"]  # (direct access: Module.__getattr__ is slow once per block)
        w = net._parameters["weight"]
        views = self._weight_views()
        if views is None or views[1] is None or views[1].dtype != np.float64:
            return None
        st = self.law.state.get(w)
        if st:
            bound = st["bound"]
            bf = getattr(self.law, "bound_floats", None)  # (the radii as floats, kept by the law's reset)
            if bf is not None and bf[0] is bound and bf[1] == bound._version:
                bound = bf[2]
            else:
                bound = bound.tolist()
        else:
            bound = [math.nan] * self.m
        case = self._last_case
        if isinstance(case, Tensor):
            case = case.tolist()
        self.__dict__["_last_case"] = None
        v = views[1]
        rn = getattr(self.law, "reset_norm", None)  # (the norms of the law's last reset, and its bytes)
        if rn is not None and rn[0] is w and rn[2].shape[0] == v.shape[1] and v.tobytes() == rn[1]:
            norms = rn[2].tolist()  # (the same bytes: the same sums, computed once)
        else:
            norms = np.sqrt(fast_einsum("ns,ns->s", v, v)).tolist()
        return net._parameters["centers"].shape[0], norms, bound, case, ""

    def num_parameters(self) -> int:
        return self.policy.weight.numel()


class RBFController(AdaptiveNetworkController):
    """Baseline: a fixed grid of Gaussian rules with the same adaptive law (14)-(17).

    The rules sit on a regular grid over chosen inputs of z_bar (default the joint angles) and are
    flat (width ``1e6`` scaled units) along the others; their consequents are first order in all inputs
    (or constants with ``order=0``). W(0) = 0, so the radius of eq. (16) cannot be ||w_i(0)||: a fixed
    ``radius`` is used instead (Wang's projection with a user bound).

    Args:
        input_range: (mins, maxs) of the (n+1) m inputs; the network maps them onto [-1, 1].
        grid: points per gridded input; grid_inputs: their indices.
        width: Gaussian width on the grid in scaled units (default: the grid spacing).
        radius: bound on every ||w_i||.
    """

    name = "rbf_grid"

    def __init__(self, K: Tensor, input_range, *, grid: int = 5, grid_inputs=(0, 1),
                 width: float | None = None, order: int = 1, radius: float = 2000.0, pd: str = "inverse_gain",
                 G_hat: Tensor | None = None, kappa: float = 1000.0, Q: Tensor | None = None,
                 update_every: int = 10) -> None:
        super().__init__(K, pd=pd, G_hat=G_hat, kappa=kappa, Q=Q, margin=1.0, update_every=update_every,
                         adapt=True)
        r = (self.n + 1) * self.m
        if isinstance(grid, bool) or not isinstance(grid, int) or grid < 2:
            raise ValueError(f"grid must be an int >= 2, got {grid!r}")
        if radius <= 0:
            raise ValueError("radius must be > 0")
        dtype = K.dtype
        self.policy = GFNN(r, self.m, order=order, dtype=dtype, device=K.device)
        self.policy.set_input_range(*input_range)
        pts = torch.linspace(-1, 1, grid, dtype=dtype)
        mesh = torch.cartesian_prod(*[pts] * len(grid_inputs)).reshape(-1, len(grid_inputs))
        centers = torch.zeros(mesh.shape[0], r, dtype=dtype)
        widths = torch.full((mesh.shape[0], r), 1e6, dtype=dtype)
        w = float(2 / (grid - 1)) if width is None else float(width)
        for j, i in enumerate(grid_inputs):
            centers[:, i] = mesh[:, j]
            widths[:, i] = w
        self.policy.add_rules(centers, widths)
        self.law = AdaptiveLaw(self.policy, kappa=self.kappa, PB=self.PB, margin=1.0)
        self.law.reset_bounds()
        self.law.state[self.policy.weight]["bound"].fill_(float(radius))

    def needs_update(self, k: int) -> bool:
        return self._block_end(k)

    def update(self, k: int, state: Tensor, tau: Tensor, qdd: Tensor | None) -> None:
        if self._block_end(k):
            self._adapt_block(k)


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
            every learner sample: the law has no room to act) or "learning_phase" (as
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
        filter_steps: N, the half-width (control steps) of the "filtered" reading's window (2N + 1 steps).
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
    filter_steps: int = 20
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

    def __post_init__(self) -> None:
        self.validate()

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
        if self.margin < 1:
            raise ValueError(f"margin must be >= 1, got {self.margin}")
        ue = self.update_every
        if isinstance(ue, bool) or not isinstance(ue, int) or ue < 1:
            raise ValueError(f"update_every must be a positive int, got {self.update_every!r}")
        le = self.learn_every
        if isinstance(le, bool) or not isinstance(le, int) or le < 1 or le % ue:
            raise ValueError(f"learn_every must be a positive multiple of update_every ({ue}), got {le!r}")
        fs = self.filter_steps
        if isinstance(fs, bool) or not isinstance(fs, int) or not 1 <= fs <= 500:
            raise ValueError(f"filter_steps must be an int in 1..500, got {fs!r}")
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

    Only one plant (B = 1) per controller: the learner is sequential.
    """

    name = "afnc"

    def __init__(self, K: Tensor, G_hat: Tensor | None, config: AFNCConfig | None = None, *,
                 input_range=None, model: GFNN | None = None, learner_state: dict | None = None,
                 torque_scale=None, pd_envelope=None, period: float | None = None,
                 nominal: Callable | None = None) -> None:
        config = AFNCConfig() if config is None else config
        if not isinstance(config, AFNCConfig):
            raise TypeError(f"config must be an AFNCConfig, got {type(config).__name__}")
        config.validate()
        super().__init__(K, pd=config.pd, G_hat=G_hat, kappa=config.kappa,
                         Q=config.Q_scale * torch.eye(K.shape[1], dtype=K.dtype, device=K.device),
                         margin=config.margin, update_every=config.update_every, adapt=config.adapt)
        self.config = config
        r = (self.n + 1) * self.m
        gcfg = dict(config.gfnn)
        if input_range is not None:
            lo, hi = input_range
            gcfg["input_range"] = (tuple(float(v) for v in lo), tuple(float(v) for v in hi))
        gcfg.setdefault("consequents", "recursive")
        self.gfnn_config = GFNNConfig.from_dict(gcfg)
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
                self.learner.load_state_dict(_adopt_learner_state(self.learner, learner_state))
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
        self._e_model = self._e_zero = 0.0
        self._gate_open = True
        self._nominal_d = None
        self._nominal_float = False  # (the nominal arm's parameters read again at the first sample)
        if self.prior is not None or self.config.sample_at == "desired":
            self._nominal_d = self._nominal_at(desired)  # tau_nom(z_bar_d) along the whole path, once a run
        self._prior_ff = self._nominal_d if self.prior is not None else None
        self._filt = None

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
        centre of the least-squares quartic through 2N + 1 samples (:func:`_smoothing_kernels`: flat in
        the trajectory's band, sum w = 1), so that W applied to the step differences of q' is D q' =
        sum_j d_j q'_(c+j). The sample: ``sample_at="desired"``: input z_bar_d of step c, target
        tau_nom(z_bar_d(c)) + W r (the nominal prior: W r); ``"actual"``: input [q_c, q'_c, D q'] (measured),
        target tau_nom(input) + W r (the prior: W r)."""
        buf = self._filt
        if buf is None:
            N = self.config.filter_steps
            co = _two_link_coefficients(self.nominal) if self.m == self.n == 2 else None
            # the residuals as m columns (the kernel's dot products run along them), the states, the
            # previous step's (state, tau), the two-link coefficients, dt
            buf = self._filt = [[collections.deque(maxlen=2 * N) for _ in range(self.m)],
                                collections.deque(maxlen=2 * N), None, co, self.dt]
        cols, xs, prev, co, dt = buf
        if prev is not None:  # the residual of step k - 1, now that its velocity difference is known
            px, pt = prev
            if co is not None:  # the two-link arm's nominal inverse dynamics written out (floats)
                a1, a2, a3, a4 = co
                _, q2, w1, w2 = px
                d1, d2 = (state[2] - w1) / dt, (state[3] - w2) / dt
                c, s = math.cos(q2), math.sin(q2)
                g = a3 * c + a4 * s
                h = a3 * s - a4 * c
                m12 = a2 + g
                cols[0].append(pt[0] - (a1 + 2.0 * g) * d1 - m12 * d2 + h * w2 * (2.0 * w1 + w2))
                cols[1].append(pt[1] - m12 * d1 - a2 * d2 - h * w1 * w1)
            else:
                m, mn = self.m, self.m * self.n
                acc = [(a_ - b_) / dt for a_, b_ in zip(state[mn - m:mn], px[mn - m:mn])]
                nom = self._nominal_filter_row(px + acc)
                for col, r in zip(cols, [a_ - b_ for a_, b_ in zip(pt, nom)] if nom is not None else pt):
                    col.append(r)
            xs.append(px)
        buf[2] = (state, tau)
        if (k - self._k0 + 1) < self.update_every and k + 1 < self._steps:  # (not _block_end: every step)
            return
        self._filtered_sample(k, state)

    def _filtered_sample(self, k: int, state: list[float]) -> None:
        """The block end of :meth:`_update_filtered`: the law, then the learner's sample (see there)."""
        cols, xs = self._filt[0], self._filt[1]
        cfg = self.config
        N = cfg.filter_steps
        m, mn = self.m, self.m * self.n
        self._adapt_block(k)  # the law on the structure the block used
        if not (self._learning(k) and self._learn_now(k)) or len(xs) < 2 * N:
            return
        if cfg.learn_gate != math.inf and max(
                abs(a_ - b_) for a_, b_ in zip(self._xd_float(k), state[: self.m])) >= cfg.learn_gate:
            return
        d, w = _smoothing_kernels(N, self.dt, cfg.filter_degree)
        c = k - N  # cols/xs hold steps k - 2N..k - 1; the state at step c is xs[N]
        t = [sum(map(mul, w, col)) for col in cols]  # (sum_i w_i r_i, summed in order)
        if cfg.sample_at == "desired":
            x = self._zd[c].tolist()
            if self.prior is None and self.nominal is not None:
                nd = self._nominal_d_np
                if nd is None or nd[0] is not self._nominal_d:
                    dd = self._nominal_d
                    nd = self._nominal_d_np = (dd, dd.numpy(), dd.tolist())
                t = [a_ + b_ for a_, b_ in zip(t, nd[2][c])]
        else:
            vs = [row[mn - m:mn] for row in xs] + [state[mn - m:mn]]  # q' of steps c - N..c + N
            acc = [sum(dj * v[i] for dj, v in zip(d, vs)) for i in range(m)]
            x = list(xs[N]) + acc
            if self.prior is None:
                nom = self._nominal_filter_row(x)
                if nom is not None:
                    t = [a_ + b_ for a_, b_ in zip(t, nom)]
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

    def _xd_float(self, k: int) -> list[float]:
        if self._xd_rows is None:
            self._xd_rows = self._xd.tolist()
            self._gain_rows = self.pd_gain_T.t().tolist()
        return self._xd_rows[k][: self.m]

    def _block(self, k: int) -> None:
        super()._block(k)
        if not self._gate_open:  # the model gate: PD alone, the reference of the guarantee (no prior either)
            self._ff = torch.zeros_like(self._ff)
        elif self._prior_ff is not None:  # the nominal arm's torque on the desired path (not saturated)
            self._ff = self._ff + self._prior_ff[k:k + self._ff.shape[0]]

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
            self._observe(state + list(acceleration(state, tau, t)), tau, k)

    def _nominal_at(self, z: Tensor) -> Tensor:
        """tau_nom of rows z (T, 3m) = [q, q', q''] -> (T, m), in z's dtype."""
        m = self.m
        return self.nominal(z[:, :m], z[:, m:2 * m], z[:, 2 * m:]).to(z)

    def _nominal_function(self) -> Callable | None:
        """The nominal model's float form (:func:`_float_nominal`, found once a run), or None."""
        fn = self._nominal_float
        if fn is False:
            fn = self._nominal_float = _float_nominal(self.nominal)
        return fn

    def _nominal_floats(self, x: Tensor | list[float]) -> list[float] | None:
        """tau_nom of one sample x (3m,) as m floats, ``_nominal_at(x[None])[0]`` bit for bit, through the
        nominal arm's float inverse dynamics (:func:`_float_nominal`) for a float64 CPU sample (or its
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
                elif t is None:
                    sq = float(torch.tensor(tl, dtype=torch.float64).square().mean())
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


@functools.lru_cache(maxsize=16)
def _smoothing_kernels(n: int, dt: float, degree: int = 4) -> tuple[tuple, tuple]:
    """The "filtered" reading's kernels for half-width n (see ``AFNC._update_filtered``): (d_j, j = -n..n:
    the derivative at the centre of the least-squares polynomial of ``degree`` through 2n + 1 samples,
    in 1/s; exact on polynomials of that degree), (w_i, i = -n..n-1: the kernel on the step differences
    that d is, w_i = dt sum_(j > i) d_j, sum 1)."""
    j = np.arange(-n, n + 1, dtype=np.float64)
    V = np.vander(j, degree + 1, increasing=True)  # (2n+1, degree+1)
    row = np.linalg.pinv(V)[1]  # the fit's linear coefficient: the slope at the centre per unit step
    d = row / dt
    w = np.cumsum(d[::-1])[::-1][1:] * dt  # w_i = dt sum_(j > i) d_j, i = -n..n-1
    return tuple(d.tolist()), tuple(w.tolist())


def _two_link_coefficients(nominal: Callable | None) -> tuple | None:
    """(a1, a2, a3, a4) of a nominal model that is a two-link arm's own ``inverse_dynamics`` (as
    :func:`_float_nominal` finds it; unbatched float64 coefficients), else None."""
    if _float_nominal(nominal) is None:
        return None
    owner = nominal.__self__
    co = getattr(owner, "coefficients", None)
    if co is None or co.dim() != 1 or co.shape[0] < 4 or not hasattr(owner, "coefficients_of"):
        return None
    return tuple(float(v) for v in owner.coefficients_of(co, 1)[:4])


def _float_nominal(nominal: Callable | None) -> Callable | None:
    """The float form ``z (3m floats) -> tau (m floats)`` of a nominal inverse dynamics that is an arm's
    own ``inverse_dynamics`` method (bound, defined by the same class as the arm's
    ``float_inverse_dynamics``, unbatched float64 parameters); None for any other callable."""
    owner, func = getattr(nominal, "__self__", None), getattr(nominal, "__func__", None)
    if owner is None or getattr(nominal, "__name__", None) != "inverse_dynamics":
        return None
    cls = type(owner)
    home = defined_in(cls, "inverse_dynamics")
    if home is None or func is not vars(home)["inverse_dynamics"] or home is not defined_in(
            cls, "float_inverse_dynamics"):
        return None
    try:
        return owner.float_inverse_dynamics()
    except ValueError:  # batched or non-float64 parameters
        return None


def _adopt_learner_state(learner: GFNNLearner, state: dict) -> dict:
    """A saved learner state re-packed for ``learner`` (its own config, window size and input range):
    the covariance and the sample count as saved, the most recent samples of the saved window in order.

    Raises:
        ValueError: not a learner state, or a covariance that does not fit the learner's network.
    """
    if not isinstance(state, dict) or not {"data_x", "data_t", "count", "pos", "P", "num_seen"} <= set(state):
        raise ValueError("learner_state is not a GFNNLearner state dict")
    if learner.config.consequents != "recursive":
        raise ValueError("learner_state needs the recursive learner (gfnn.consequents='recursive')")
    own = learner.state_dict()
    X, T = torch.as_tensor(state["data_x"]), torch.as_tensor(state["data_t"])
    count, pos = int(state["count"]), int(state["pos"])
    if X.ndim != 2 or X.shape[1] != own["data_x"].shape[1] or T.shape != (X.shape[0], own["data_t"].shape[1]):
        raise ValueError(f"learner_state holds samples of shape {tuple(X.shape)}, {tuple(T.shape)}; the "
                         f"learner needs (n, {own['data_x'].shape[1]}), (n, {own['data_t'].shape[1]})")
    if not 0 <= count <= X.shape[0]:
        raise ValueError(f"learner_state count {count} does not fit its {X.shape[0]} stored samples")
    saved_recursive = dict(state.get("config") or {}).get("consequents", "recursive") == "recursive"
    if saved_recursive and count == X.shape[0]:  # a full ring: oldest sample at pos
        order = torch.arange(count).add(pos).remainder(count)
    else:
        order = torch.arange(count)
    X, T = X[order], T[order]
    window = learner.config.window
    n = min(count, window)
    out = dict(own)
    out["data_x"] = own["data_x"].new_zeros(own["data_x"].shape)
    out["data_t"] = own["data_t"].new_zeros(own["data_t"].shape)
    out["data_x"][:n] = X[count - n:].to(out["data_x"])
    out["data_t"][:n] = T[count - n:].to(out["data_t"])
    out["count"], out["pos"] = n, n % window
    out["num_seen"] = int(state["num_seen"])
    out["P"] = None if state["P"] is None else torch.as_tensor(state["P"])
    return out
