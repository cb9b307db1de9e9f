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

import functools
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
    # (each friction term only where it is not zero: subtracting 0 * v changes no finite value)
    vis = viscous if viscous.any() else None
    cou = coulomb if coulomb.any() else None
    _check_terms(terms, m)
    aba, isfinite, sin, sign = pin.aba, math.isfinite, math.sin, np.sign

    def tau_at(u, t):
        if terms is None:
            return np.array(u, dtype=float)
        return np.array([x - a * sin(w * t + ph) for x, (a, w, ph) in zip(u, terms)], dtype=float)

    # the disturbance's joints share one (omega, phase) (the robot configs' tau_d: one frequency, no
    # phase): one sine per time, times each amplitude (the same argument, so the same sine; x - a s in NumPy
    # the same two IEEE operations as in floats)
    shared = terms is not None and len({(w, ph) for _, w, ph in terms}) == 1
    if shared:
        amp = np.array([a for a, _, _ in terms], dtype=float)
        w_, ph_ = terms[0][1], terms[0][2]

    # the three stage torques (at t, t + dt / 2 and t + dt) as the rows of one buffer R, written in place each
    # step (np.multiply / np.subtract with out=: the same IEEE operations per element as u - s_i * amp, the
    # outer product and the subtraction written before), with fixed row views: no array made per step
    R = np.empty((3, m))
    Rrows = (R[0], R[1], R[2])
    if shared:
        Sc = np.empty((3, 1))  # (the three sines as a column: Sc * amp is np.multiply.outer(sines, amp))

    def taus(u, t, dt):  # (tau_at at t, t + dt / 2 and t + dt: the rows of one array)
        if terms is None:
            r = np.array(u, dtype=float)
            return r, r, r
        t1, t2 = t + 0.5 * dt, t + dt
        if shared:
            Sc[0, 0], Sc[1, 0], Sc[2, 0] = sin(w_ * t + ph_), sin(w_ * t1 + ph_), sin(w_ * t2 + ph_)
            sub(u, mul(Sc, amp, out=R), out=R)  # (u as float64: np.subtract converts the list as np.array)
            return Rrows
        return np.array([[x - a * sin(w * t + ph) for x, (a, w, ph) in zip(u, terms)],
                         [x - a * sin(w * t1 + ph) for x, (a, w, ph) in zip(u, terms)],
                         [x - a * sin(w * t2 + ph) for x, (a, w, ph) in zip(u, terms)]], dtype=float)

    if vis is None and cou is None:
        acc = functools.partial(aba, model, data)
    else:
        def acc(q, v, r):
            if vis is not None:
                r = r - vis * v
            if cou is not None:
                r = r - cou * sign(v)
            return aba(model, data, q, v, r)

    try:  # (NumPy's C einsum without the Python wrapper's argument parsing: the same kernel)
        from numpy._core.multiarray import c_einsum as einsum
    except ImportError:  # pragma: no cover - NumPy < 2
        einsum = np.einsum
    # one buffer B (4, 3m) whose row i is [q_i, v_i, a_i]: the stage state X_i = [q_i, v_i] is B[i, :2m] and
    # its slope K_i = [v_i, a_i] is B[i, m:], so writing X_i also writes K_i's velocity half (no copy per
    # stage) and ABA's result goes straight into K_i's second half. X_1 = B[0, :2m] holds the state itself.
    # The RK4 weights: einsum("i,ij->j") sums K's rows in order, K1 + 2 K2 + 2 K3 + K4 as written out (each
    # product by 1 or 2 is exact), in one call instead of six (K a strided view of B: the same sums,
    # tests/test_serial_pinocchio.py checks the step against the per-stage form bit for bit)
    B = np.empty((4, 3 * m))
    X, K = B[0, :2 * m], B[:, m:]
    Xn = [B[i, :2 * m] for i in range(4)]  # (X_1..X_4)
    Kr = [B[i, m:] for i in range(4)]  # (K_1..K_4)
    Q = [B[i, :m] for i in range(4)]
    V = [B[i, m:2 * m] for i in range(4)]
    A = [B[i, 2 * m:] for i in range(4)]
    weights = np.array([1.0, 2.0, 2.0, 1.0])
    hK = np.empty(2 * m)
    mul, add, sub = np.multiply, np.add, np.subtract

    def step(state, u, t, dt):
        # RK4 on the whole state X = [q, v] (stage slopes K = [v_stage, a_stage]): elementwise the same
        # operations as the q and v halves stepped apart
        total = sum(state)  # (all finite if the sum is: a NaN or inf makes it NaN or inf; else exact tests)
        if total - total != 0.0 and not all(map(isfinite, state)):
            raise ValueError("state contains NaN or infinite values")
        total = sum(u)
        if total - total != 0.0 and not all(map(isfinite, u)):
            raise ValueError("u contains NaN or infinite values")
        X[:] = state  # (the same float64 values as np.array(state))
        r0, r1, r2 = taus(u, t, dt)
        h = 0.5 * dt
        A[0][:] = acc(Q[0], V[0], r0)
        add(X, mul(Kr[0], h, out=hK), out=Xn[1])  # X_2 = X + h K_1
        A[1][:] = acc(Q[1], V[1], r1)
        add(X, mul(Kr[1], h, out=hK), out=Xn[2])  # X_3 = X + h K_2
        A[2][:] = acc(Q[2], V[2], r1)
        add(X, mul(Kr[2], dt, out=hK), out=Xn[3])  # X_4 = X + dt K_3
        A[3][:] = acc(Q[3], V[3], r2)
        E = einsum("i,ij->j", weights, K)
        add(X, mul(E, dt / 6.0, out=E), out=E)  # (X + (dt / 6) * E in place: the same two operations)
        return E.tolist()

    def acceleration(state, u, t):
        x = np.asarray(state, dtype=float)
        return acc(x[:m], x[m:], tau_at(u, t)).tolist()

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
