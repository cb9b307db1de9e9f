"""The single-arm float paths of :class:`~afnc_torch.plants.SerialArm` (``simulate``'s one-arm loop): RK4 on
Python floats over one of two forward dynamics, beside the reference they equal.

The reference is ``SerialArm.step`` (RK4 of ``base.rk4`` over the ``rbd`` kernels on tensors, itself
``rk4_step`` of the arm: tests/test_serial_arm.py::test_step_equals_generic_rk4_and_other_integrators;
tests/test_serial_float.py::test_float_paths_equal_rk4_step). The backends:

- ``"generated"`` (:func:`generated_functions`): the arm's forward dynamics generated from the ``rbd``
  kernels as straight-line Python (``rbd_codegen.generate_forward_dynamics``), stepped by
  ``rbd_codegen.rk4_floats``; no dependency beyond the core install. Within 1e-12 relative of the tensor
  step (tests/test_serial_float.py::test_generated_rk4_step_equals_tensor_step).
- ``"pinocchio"`` (:func:`pinocchio_functions`): Pinocchio's ABA (``pin.aba``) per RK4 stage on a model
  built from the arm's own placements and inertias (:func:`pinocchio_model`); the faster, with
  ``afnc-torch[pinocchio]`` (tests/test_serial_pinocchio.py::test_float_path_equals_tensor_step).

:func:`backend_name` resolves ``"auto"`` (Pinocchio when installed, else the generated code). A module of
its own so that ``serial.py`` holds the arm's model and tensor dynamics; these functions take the arm's
numbers (the arm's methods gather them), not the arm.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from . import rbd_codegen

__all__ = ["BACKENDS", "backend_name", "has_pinocchio", "pinocchio_model", "pinocchio_functions",
           "generated_functions"]  # fmt: skip

#: the names ``SerialArm.float_backend`` takes
BACKENDS = ("auto", "generated", "pinocchio")


def has_pinocchio() -> bool:
    """Whether Pinocchio can be imported (``afnc-torch[pinocchio]``)."""
    try:
        import pinocchio  # noqa: F401
    except ImportError:
        return False
    return True


def backend_name(name: str) -> str:
    """The float path chosen for a ``float_backend`` name: "generated" or "pinocchio" ("auto": Pinocchio
    when installed, being the faster; ValueError for an unknown name)."""
    if name not in BACKENDS:
        raise ValueError(f"float_backend must be 'auto', 'generated' or 'pinocchio', got {name!r}")
    if name != "auto":
        return name
    return "pinocchio" if has_pinocchio() else "generated"


def pinocchio_model(axes, rotations, positions, prismatic, joint_names, mass, first, inertia, gravity):
    """A Pinocchio model (``pin.Model``) of a serial chain: per joint k its axis (3,), placement in the
    parent (rotation (3, 3), position (3,)), ``prismatic[k]`` and name; per body its mass, first moment
    (3,) and rotational inertia about the body origin (3, 3) (NumPy float64, the arm's ``rbd`` model with
    the payload merged in); ``gravity`` (3,). Needs Pinocchio."""
    import numpy as np
    import pinocchio as pin

    model = pin.Model()
    parent = 0
    for k in range(len(joint_names)):
        axis = axes[k]
        joint = (pin.JointModelPrismaticUnaligned(axis) if prismatic[k]
                 else pin.JointModelRevoluteUnaligned(axis))
        parent = model.addJoint(parent, joint, pin.SE3(rotations[k], positions[k]), joint_names[k])
        mk = float(mass[k])
        c = first[k] / mk
        ic = inertia[k] - mk * (float(c @ c) * np.eye(3) - np.outer(c, c))
        model.appendBodyToJoint(parent, pin.Inertia(mk, c, ic), pin.SE3.Identity())
    model.gravity.linear = gravity
    return model


def _check_terms(terms, m: int) -> None:
    if terms is not None and len(terms) != m:
        raise ValueError(f"the disturbance model has {len(terms)} outputs, the arm {m} joints")


def pinocchio_functions(model, m: int, viscous, coulomb, terms) -> tuple[Callable, Callable]:
    """``(step, acceleration)`` of one arm on Python floats over ``pin.aba`` on ``model``: ``viscous``,
    ``coulomb`` (m,) NumPy friction coefficients; ``terms`` None or the disturbance's ``float_terms()``
    (m (amplitude, omega, phase)). As ``SerialArm.float_functions`` documents them."""
    import numpy as np
    import pinocchio as pin

    data = model.createData()
    friction = bool(viscous.any() or coulomb.any())
    _check_terms(terms, m)
    aba, isfinite, sin = pin.aba, math.isfinite, math.sin

    def tau_at(u, t):
        if terms is None:
            return u
        return u - np.array([a * sin(w * t + ph) for a, w, ph in terms])

    def acc(q, v, r):
        if friction:
            r = r - viscous * v - coulomb * np.sign(v)
        return aba(model, data, q, v, r)

    def step(state, u, t, dt):
        if not all(map(isfinite, state)):
            raise ValueError("state contains NaN or infinite values")
        if not all(map(isfinite, u)):
            raise ValueError("u contains NaN or infinite values")
        x = np.asarray(state, dtype=float)
        u = np.asarray(u, dtype=float)
        r0, r1, r2 = tau_at(u, t), tau_at(u, t + 0.5 * dt), tau_at(u, t + dt)
        q, v = x[:m], x[m:]
        h = 0.5 * dt
        a1 = acc(q, v, r0)
        v2 = v + h * a1
        a2 = acc(q + h * v, v2, r1)
        v3 = v + h * a2
        a3 = acc(q + h * v2, v3, r1)
        v4 = v + dt * a3
        a4 = acc(q + dt * v3, v4, r2)
        s6 = dt / 6.0
        return np.concatenate(
            [q + s6 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)]
        ).tolist()

    def acceleration(state, u, t):
        x = np.asarray(state, dtype=float)
        return acc(x[:m], x[m:], tau_at(np.asarray(u, dtype=float), t)).tolist()

    return step, acceleration


def generated_functions(acc: Callable, m: int, terms) -> tuple[Callable, Callable]:
    """``(step, acceleration)`` of one arm on Python floats over the generated forward dynamics ``acc(q,
    qd, r) -> qdd`` (``rbd_codegen.GeneratedDynamics.acc``), RK4 by ``rbd_codegen.rk4_floats``; ``terms``
    as for :func:`pinocchio_functions`. As ``SerialArm.float_functions`` documents them."""
    rk4 = rbd_codegen.rk4_floats(acc, m)
    _check_terms(terms, m)
    isfinite, sin = math.isfinite, math.sin

    def tau_at(u, t):
        return [x - a * sin(w * t + ph) for x, (a, w, ph) in zip(u, terms)]

    def step(state, u, t, dt):
        if not all(map(isfinite, state)):
            raise ValueError("state contains NaN or infinite values")
        if not all(map(isfinite, u)):
            raise ValueError("u contains NaN or infinite values")
        if terms is None:
            return rk4(state, u, u, u, dt)
        r1 = tau_at(u, t + 0.5 * dt)
        return rk4(state, tau_at(u, t), r1, tau_at(u, t + dt), dt)

    def acceleration(state, u, t):
        r = u if terms is None else tau_at(u, t)
        try:
            return acc(state[:m], state[m:], r)
        except (ValueError, ZeroDivisionError):  # a math error (cos of inf): NaN, as the tensors give
            return [math.nan] * m

    return step, acceleration
