"""The controller interface that :func:`afnc_torch.simulate` drives, and the two fixed baselines.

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

Here: :class:`Controller` (the interface and the PD-like term, tensors: ``act``; floats: ``act_float``),
:class:`PDController` (the PD-like term alone), :class:`InverseDynamicsController` (exact inverse-dynamics
feed-forward at the desired state, which knows M, Q and tau_d, plus the PD term), :func:`pd_gain_matrix`
and :func:`defined_in` (which class of an MRO defines a method: how the float path pairs ``act_float``
with ``act``). The learned controllers are in :mod:`.network` (eq. 11) and :mod:`.afnc`.
"""

from __future__ import annotations

from collections.abc import Callable
from operator import add, mul, sub
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..adaptive.lyapunov import companion_matrix

__all__ = [
    "Controller",
    "InverseDynamicsController",
    "PDController",
    "PD_READINGS",
    "defined_in",
    "pd_gain_matrix",
]

PD_READINGS = ("torque", "inverse_gain", "model")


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
        "_gain_rows", "_PB_cols", "_plan22", "_plan_wide",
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
