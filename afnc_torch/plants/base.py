"""Companion-form MIMO systems (eq. 1) and the fixed-step integrators that advance them.

A system of the class of eq. (1) of Gao & Er,

    z^(n) = F(z) + G(z) u + D,        u, z in R^m,

is described by its ``order`` n, its number of inputs/outputs ``m`` and the batched maps ``F`` and ``G``.
The state vector is batch first and stacks the output and its first n-1 derivatives:

    state: (B, n*m) = [z, z', ..., z^(n-1)]        (for the arm: [q1, q2, qd1, qd2])

``D`` enters through an exogenous disturbance input ``w`` (B, m) in the system's own units and the map
``D(z, w)``; the base class takes ``w`` as D itself, the two-link arm takes a joint torque tau_d and maps it
to D = -M^-1 tau_d (eq. 25). When no ``w`` is passed, the system's ``disturbance`` model, a callable
``w = disturbance(t, state)``, supplies it (none: D = 0).

Integrators live in the registry ``INTEGRATORS`` (name -> function ``fn(system, state, u, t, dt, w)``):
``"rk4"`` (classical Runge-Kutta, the default) and ``"semi_implicit_euler"`` (the highest derivative first,
then each lower derivative from the updated one above it; symplectic Euler for n = 2). The input ``u`` is
held over the step (zero-order hold); a passed ``w`` is held too, a disturbance model is evaluated at each
stage time. ``t`` and ``dt`` are floats or tensors of shape () or (B,) (per-system time and step).
:func:`rk4` is the one tensor form of the RK4 tableau (``rk4_step`` and ``SerialArm.step`` run it); every
faster RK4 of a plant (``two_link_kernels``, ``serial_float``, ``rbd_codegen``) is tested against
``rk4_step`` of that plant.

:class:`ArmSystem` is the base of the arms (n = 2, state [q, q']): the code ``TwoLinkArm`` and
``SerialArm`` share (input checks, state split, q'' as the highest derivative, kinetic energy).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

__all__ = ["CompanionSystem", "ArmSystem", "INTEGRATORS", "rk4", "rk4_step", "semi_implicit_euler_step"]

TimeLike = float | Tensor


def as_time(value: TimeLike, name: str, batch: int, like: Tensor, positive: bool = False) -> float | Tensor:
    """Validate a time or step: a finite float or a tensor of shape () or (B,); returns a float or (B, 1)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, Tensor)):
        raise TypeError(f"{name} must be a float or a tensor of shape () or (B,), got {type(value).__name__}")
    if isinstance(value, Tensor):
        if value.dim() > 1 or (value.dim() == 1 and value.shape[0] != batch):
            raise ValueError(f"{name} must have shape () or (B,) = ({batch},), got {tuple(value.shape)}")
        if value.is_complex() or not value.is_floating_point():
            value = value.to(like.dtype)
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} must be finite")
        if positive and not bool((value > 0).all()):
            raise ValueError(f"{name} must be positive")
        if value.dim() == 0:
            return float(value)
        return value.to(dtype=like.dtype, device=like.device).unsqueeze(-1)
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    if positive and value <= 0:
        raise ValueError(f"{name} must be positive, got {value}")
    return value


def check_finite(x: Tensor, name: str) -> None:
    # one reduction; a non-finite sum of finite entries (overflow) is confirmed element-wise
    if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


class CompanionSystem(nn.Module):
    """Base class for batched systems of eq. (1): z^(n) = F(z) + G(z) u + D.

    Subclasses set ``order`` (n) and ``m`` and implement ``F`` and ``G``; they may override
    ``highest_derivative`` with a fused closed form and ``D`` to map their disturbance input to D.

    Shapes: state (B, n*m) = [z, z', ..., z^(n-1)] (batch first); u, w (B, m) (or (m,), shared by all B);
    F (B, m); G (B, m, m). Time ``t`` and step ``dt``: float, or tensor () or (B,).

    Args:
        integrator: default integrator name, a key of ``INTEGRATORS``.
        disturbance: optional callable ``w = disturbance(t, state)`` returning (B, m), used when ``step``
            or ``derivative`` gets no ``w``. ``t`` is passed as a float or a (B,) tensor; the result must
            broadcast to (B, m).
    """

    order: int = 1
    m: int = 1

    def __init__(self, *, integrator: str = "rk4", disturbance: Callable | None = None) -> None:
        super().__init__()
        if integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {integrator!r}; choose from {sorted(INTEGRATORS)}")
        if disturbance is not None and not callable(disturbance):
            raise TypeError("disturbance must be callable as disturbance(t, state) or None")
        self.integrator = integrator
        self.disturbance = disturbance

    @property
    def state_dim(self) -> int:
        """n * m, the width of the state vector."""
        return self.order * self.m

    # ---- the maps of eq. (1) ------------------------------------------------------------------------
    def F(self, state: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """F(z) of eq. (1): (B, n*m) -> (B, m)."""
        raise NotImplementedError

    def G(self, state: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """G(z) of eq. (1): (B, n*m) -> (B, m, m), invertible on the operating region."""
        raise NotImplementedError

    def D(self, state: Tensor, w: Tensor) -> Tensor:  # noqa: N802 - the paper's name
        """D of eq. (1) from the disturbance input ``w`` (B, m); the base class takes w as D itself."""
        return w

    def highest_derivative(self, state: Tensor, u: Tensor, w: Tensor | None = None) -> Tensor:
        """z^(n) = F(z) + G(z) u + D(z, w), eq. (1): (B, n*m), (B, m), (B, m) or None -> (B, m)."""
        out = self.F(state) + (self.G(state) @ u.unsqueeze(-1)).squeeze(-1)
        if w is not None:
            out = out + self.D(state, w)
        return out

    def derivative(self, state: Tensor, u: Tensor, t: TimeLike = 0.0, w: Tensor | None = None) -> Tensor:
        """d(state)/dt = [z', ..., z^(n-1), z^(n)]: (B, n*m) -> (B, n*m).

        Without ``w`` the system's ``disturbance(t, state)`` model is used (none: D = 0).
        """
        if w is None:
            w = self.disturbance_input(t, state)
        top = self.highest_derivative(state, u, w)
        return torch.cat([state[:, self.m :], top], dim=-1)

    def disturbance_input(self, t: TimeLike, state: Tensor) -> Tensor | None:
        """The disturbance model's w(t, state) as (B, m), or None without a model.

        ``t``: float or tensor (), (B,) or (B, 1); the model receives a float or a (B,) tensor.
        """
        if self.disturbance is None:
            return None
        if isinstance(t, Tensor) and t.dim() == 2:
            t = t.squeeze(-1)
        w = self.disturbance(t, state)
        if not isinstance(w, Tensor):
            raise TypeError(f"the disturbance model returned {type(w).__name__}, expected a tensor")
        return w.to(state.dtype).expand(state.shape[0], self.m)

    # ---- time stepping -------------------------------------------------------------------------------
    def _check_inputs(
        self, state: Tensor, u: Tensor, w: Tensor | None, wname: str = "w", finite: bool = True
    ):
        """Shapes, dtypes and devices (and, with ``finite``, NaN/inf) of step inputs; returns (B, u, w)."""
        if not isinstance(state, Tensor):
            raise TypeError(
                f"state must be a tensor of shape (B, {self.state_dim}), got {type(state).__name__}"
            )
        if not state.is_floating_point():
            raise TypeError(f"state must be a floating-point tensor, got {state.dtype}")
        if state.dim() != 2 or state.shape[1] != self.state_dim:
            raise ValueError(
                f"state must have shape (B, {self.state_dim}) = [z, ..., z^(n-1)], got {tuple(state.shape)}"
            )
        batch = state.shape[0]
        u = self._check_input(u, "u", state, finite)
        if w is not None:
            w = self._check_input(w, wname, state, finite)
        if finite:
            check_finite(state, "state")
        return batch, u, w

    def _check_input(self, x, name: str, state: Tensor, finite: bool = True) -> Tensor:
        batch = state.shape[0]
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a tensor of shape (B, {self.m}), got {type(x).__name__}")
        if x.dtype != state.dtype:
            raise TypeError(f"{name} has dtype {x.dtype} but the state has {state.dtype}")
        if x.device != state.device:
            raise ValueError(f"{name} is on {x.device} but the state is on {state.device}")
        if x.dim() == 1 and x.shape[0] == self.m:
            x = x.expand(batch, self.m)
        elif x.dim() != 2 or x.shape[1] != self.m or x.shape[0] not in (1, batch):
            raise ValueError(
                f"{name} must have shape (B, {self.m}) = ({batch}, {self.m}), got {tuple(x.shape)}"
            )
        elif x.shape[0] != batch:
            x = x.expand(batch, self.m)
        if finite:
            check_finite(x, name)
        return x

    def step(
        self,
        state: Tensor,
        u: Tensor,
        t: TimeLike,
        dt: TimeLike,
        w: Tensor | None = None,
        *,
        method: str | None = None,
    ) -> Tensor:
        """Advance the state by one fixed step: (B, n*m) -> (B, n*m).

        Args:
            state: (B, n*m) = [z, ..., z^(n-1)].
            u: (B, m) input, held over the step.
            t: time at the start of the step, float or (B,).
            dt: step, positive float or (B,).
            w: optional disturbance input (B, m) held over the step; None uses the ``disturbance`` model.
            method: integrator name (default: ``self.integrator``).
        """
        fn = self._integrator(method)
        _, u, w, t, dt = self._step_inputs(state, u, w, t, dt)
        return fn(self, state, u, t, dt, w)

    def _step_inputs(self, state: Tensor, u: Tensor, w: Tensor | None, t: TimeLike, dt: TimeLike,
                     wname: str = "w", finite: bool = True):
        """The checks of every ``step`` (this class's and the arms'): :meth:`_check_inputs`, then ``t`` and
        ``dt`` through :func:`as_time`; returns (B, u, w, t, dt)."""
        batch, u, w = self._check_inputs(state, u, w, wname, finite)
        return batch, u, w, as_time(t, "t", batch, state), as_time(dt, "dt", batch, state, positive=True)

    def _integrator(self, method: str | None):
        name = self.integrator if method is None else method
        try:
            return INTEGRATORS[name]
        except KeyError:
            raise ValueError(f"unknown integrator {name!r}; choose from {sorted(INTEGRATORS)}") from None


class ArmSystem(CompanionSystem):
    """A rigid arm as a system of eq. (1) with n = 2: state (B, 2m) = [q, q'], z^(n) = q'' from the arm's
    forward dynamics ``acceleration(q, qd, tau, tau_d)`` (eq. 25 for ``TwoLinkArm``, the Newton-Euler
    equations for ``SerialArm``). What every arm shares sits here: the joint-input check, the state
    split, q'' as the highest derivative, the kinetic energy from ``mass_matrix``.

    Subclasses set ``m`` and implement ``acceleration`` and ``mass_matrix``; ``state_layout`` names the
    state's entries in error messages.
    """

    order: int = 2
    state_layout: str = "[q, qd]"

    def _check_joint(self, name: str, x, like: Tensor | None = None) -> Tensor:
        """A joint-space input (B, m): a finite floating tensor, with ``like``'s batch, dtype and device."""
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a tensor of shape (B, {self.m}), got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")
        if x.dim() != 2 or x.shape[1] != self.m:
            raise ValueError(f"{name} must have shape (B, {self.m}), got {tuple(x.shape)}")
        if like is not None:
            if x.shape[0] != like.shape[0]:
                raise ValueError(f"{name} has batch {x.shape[0]} but q has {like.shape[0]}")
            if x.dtype != like.dtype:
                raise TypeError(f"{name} has dtype {x.dtype} but q has {like.dtype}")
            if x.device != like.device:
                raise ValueError(f"{name} is on {x.device} but q is on {like.device}")
        check_finite(x, name)
        return x

    def _split_state(self, state: Tensor) -> tuple[Tensor, Tensor]:
        m = self.m
        if not isinstance(state, Tensor) or state.dim() != 2 or state.shape[1] != 2 * m:
            shape = tuple(state.shape) if isinstance(state, Tensor) else type(state).__name__
            raise ValueError(f"state must have shape (B, {2 * m}) = {self.state_layout}, got {shape}")
        return state[:, :m], state[:, m:]

    def acceleration(self, q: Tensor, qd: Tensor, tau: Tensor, tau_d: Tensor | None = None) -> Tensor:
        """q'' = M(q)^-1 (tau - tau_d - bias): (B, m) each -> (B, m)."""
        raise NotImplementedError

    def mass_matrix(self, q: Tensor) -> Tensor:
        """M(q): (B, m) -> (B, m, m), symmetric positive definite."""
        raise NotImplementedError

    def highest_derivative(self, state: Tensor, u: Tensor, w: Tensor | None = None) -> Tensor:
        """q'' = F + G tau + D (eq. 1), fused: (B, 2m), (B, m), (B, m) or None -> (B, m)."""
        q, qd = self._split_state(state)
        return self.acceleration(q, qd, u, w)

    def kinetic_energy(self, q: Tensor, qd: Tensor) -> Tensor:
        """T = 1/2 qd^T M(q) qd: (B, m), (B, m) -> (B,)."""
        self._check_joint("q", q)
        self._check_joint("qd", qd, q)
        return 0.5 * torch.einsum("bi,bij,bj->b", qd, self.mass_matrix(q), qd)


def rk4(f: Callable, state: Tensor, t, dt) -> Tensor:
    """The classical fourth-order Runge-Kutta tableau over ``f(x, t) -> dx/dt`` (the one place it is
    written for tensors: :func:`rk4_step` and ``SerialArm.step`` run it):

        k1 = f(x, t), k2 = f(x + dt/2 k1, t + dt/2), k3 = f(x + dt/2 k2, t + dt/2), k4 = f(x + dt k3, t + dt)
        x' = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)

    ``t`` and ``dt`` are floats or (B, 1) tensors. Differentiable (autograd) in all tensor inputs.
    """
    h = dt * 0.5
    k1 = f(state, t)
    k2 = f(state + h * k1, t + h)
    k3 = f(state + h * k2, t + h)
    k4 = f(state + dt * k3, t + dt)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_step(system: CompanionSystem, state: Tensor, u: Tensor, t, dt, w: Tensor | None = None) -> Tensor:
    """Classical fourth-order Runge-Kutta step (:func:`rk4`) of ``system.derivative`` (u and a given w
    held): the reference every fast RK4 path of a plant is tested against.

    ``t`` and ``dt`` are floats or (B, 1) tensors. Differentiable (autograd) in all tensor inputs.
    """
    return rk4(lambda x, tt: system.derivative(x, u, tt, w), state, t, dt)


def semi_implicit_euler_step(
    system: CompanionSystem, state: Tensor, u: Tensor, t, dt, w: Tensor | None = None
) -> Tensor:
    """Semi-implicit (symplectic for n = 2) Euler: z^(n-1) first from z^(n)(state), then each lower
    derivative z^(k) += dt * z^(k+1)_new, down to z. First order; one evaluation of the dynamics."""
    m, n = system.m, system.order
    if w is None:
        w = system.disturbance_input(t, state)
    top = system.highest_derivative(state, u, w)
    blocks = list(state.split(m, dim=-1))
    new = [None] * n
    new[n - 1] = blocks[n - 1] + dt * top
    for k in range(n - 2, -1, -1):
        new[k] = blocks[k] + dt * new[k + 1]
    return torch.cat(new, dim=-1)


INTEGRATORS: dict[str, Callable] = {
    "rk4": rk4_step,
    "semi_implicit_euler": semi_implicit_euler_step,
}
