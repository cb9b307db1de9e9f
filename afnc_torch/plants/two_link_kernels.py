"""The fast paths of the two-link arm's RK4 (eq. 25), beside the reference they equal.

The reference is the generic, differentiable ``rk4_step`` of ``plants/base.py`` over ``TwoLinkArm``'s
companion form, whose acceleration is :func:`accel_trig` (the closed-form 2x2 solve of eq. (25), the one
formula of the arm's q'' for tensors and floats alike: ``TwoLinkArm.acceleration`` calls it on tensors).
``TwoLinkArm.step``, ``float_functions`` and ``float_inverse_dynamics`` dispatch to:

- :func:`rk4_scalar` (one arm, B = 1, without autograd): :func:`rk4_floats` on Python floats;
- :func:`rk4_fused` / :func:`rk4_chunk` (many arms): in-place operations on preallocated contiguous
  buffers (:class:`Workspace`, scratch space, not state) in cache-sized chunks (:data:`CHUNK_BYTES`);
- :func:`float_functions`: ``simulate``'s single-arm float step, :func:`rk4_floats` written out;
- :func:`float_inverse_dynamics`: ``TwoLinkArm.inverse_dynamics`` on floats, bit for bit.

Each function's docstring names the test that holds it to its reference. A module of its own (not methods
of ``TwoLinkArm``) so that ``two_link.py`` reads as eq. (25) and its parameters; the arm hands these
functions its coefficients (floats or (B,) tensors), so nothing here knows the arm object.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from types import SimpleNamespace

import torch
from torch import Tensor

__all__ = [
    "accel_trig", "acc_floats", "rk4_floats", "rk4_scalar", "float_functions", "float_inverse_dynamics",
    "rk4_fused", "rk4_chunk", "Workspace", "CHUNK_BYTES",
]  # fmt: skip


def accel_trig(a1, a2, a3, a4, c, s, w1, w2, r1, r2):
    """Closed-form q'' = M^-1 (r - Q) of eq. (25), r = tau - tau_d, from c = cos q2 and s = sin q2: the one
    formula of the arm's acceleration, for Python floats and for tensors alike."""
    g = a3 * c + a4 * s
    h = a3 * s - a4 * c
    m12 = a2 + g
    m11 = a1 + 2.0 * g
    b1 = r1 + h * w2 * (2.0 * w1 + w2)
    b2 = r2 - h * w1 * w1
    det = m11 * a2 - m12 * m12
    return (a2 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det


def acc_floats(a1, a2, a3, a4, q2, w1, w2, r1, r2):
    """:func:`accel_trig` for one arm in Python floats (a non-finite q2, as in an RK4 stage of a state that
    is blowing up, gives NaN as the tensor formula does, not math's ValueError)."""
    try:
        c, s = math.cos(q2), math.sin(q2)
    except ValueError:  # cos(+-inf)
        c = s = math.nan
    return accel_trig(a1, a2, a3, a4, c, s, w1, w2, r1, r2)


def rk4_floats(co, values, r, dt: float) -> list[float]:
    """One RK4 step of eq. (25) for one arm in Python floats: coefficients a1..a4, state [q1, q2, qd1,
    qd2], r = tau - tau_d at the stage times (t, t + dt/2, t + dt) as three pairs."""
    a1, a2, a3, a4 = co
    q1, q2, w1, w2 = values
    h2 = 0.5 * dt
    try:
        acc, cos, sin = accel_trig, math.cos, math.sin  # (acc_floats, one call layer less per stage)
        k1a, k1b = acc(a1, a2, a3, a4, cos(q2), sin(q2), w1, w2, *r[0])
        v2a, v2b = w1 + h2 * k1a, w2 + h2 * k1b
        qs = q2 + h2 * w2
        k2a, k2b = acc(a1, a2, a3, a4, cos(qs), sin(qs), v2a, v2b, *r[1])
        v3a, v3b = w1 + h2 * k2a, w2 + h2 * k2b
        qs = q2 + h2 * v2b
        k3a, k3b = acc(a1, a2, a3, a4, cos(qs), sin(qs), v3a, v3b, *r[1])
        v4a, v4b = w1 + dt * k3a, w2 + dt * k3b
        qs = q2 + dt * v3b
        k4a, k4b = acc(a1, a2, a3, a4, cos(qs), sin(qs), v4a, v4b, *r[2])
    except ValueError:  # cos(+-inf) in a stage: the state is blowing up; NaN, as the tensor formula gives
        return [math.nan] * 4
    s6 = dt / 6.0
    return [
        q1 + s6 * (w1 + 2.0 * v2a + 2.0 * v3a + v4a),
        q2 + s6 * (w2 + 2.0 * v2b + 2.0 * v3b + v4b),
        w1 + s6 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a),
        w2 + s6 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b),
    ]



def rk4_scalar(co, state, u, t, dt, tau_d, model) -> Tensor:
    """RK4 for one arm (B = 1) in Python floats (the same arithmetic as ``rk4_step``, in float64): ``co``
    the arm's a1..a4 as floats, ``state`` (1, 4), ``u`` and ``tau_d`` (1, 2) tensors (``tau_d`` None: the
    state-independent ``model`` at the stage times, or none); returns (1, 4).

    Equals ``rk4_step`` of the arm to a few ulp (tests/test_plants.py:
    test_fused_step_in_chunks_and_generic_models[1], test_single_arm_rk4_is_fourth_order[step_B1])."""
    t = float(t) if not isinstance(t, Tensor) else float(t.reshape(()))
    dt = float(dt) if not isinstance(dt, Tensor) else float(dt.reshape(()))
    values, (u1, u2) = state.tolist()[0], u.tolist()[0]
    if not all(map(math.isfinite, values)):
        raise ValueError("state contains NaN or infinite values")
    if not (math.isfinite(u1) and math.isfinite(u2)):
        raise ValueError("u contains NaN or infinite values")
    if tau_d is not None:
        d1, d2 = tau_d.tolist()[0]
        if not (math.isfinite(d1) and math.isfinite(d2)):
            raise ValueError("tau_d contains NaN or infinite values")
        r = [(u1 - d1, u2 - d2)] * 3
    elif model is not None:
        times = (t, t + 0.5 * dt, t + dt)
        if hasattr(model, "evaluate_float"):
            dist = model.evaluate_float(*times)
        else:
            tt = torch.tensor(times, dtype=state.dtype, device=state.device)
            dist = model(tt, state.expand(3, 4)).reshape(3, 2).tolist()
        r = [(u1 - d1, u2 - d2) for d1, d2 in dist]
    else:
        r = [(u1, u2)] * 3
    out = rk4_floats(co, values, r, dt)
    return torch.tensor([out], dtype=state.dtype, device=state.device)


def float_functions(co, terms) -> tuple[Callable, Callable]:
    """``(step, acceleration)`` for one arm in Python floats (``TwoLinkArm.float_functions``): ``co`` the
    arm's a1..a4, ``terms`` None or the disturbance's ``float_terms()`` (two (amplitude, omega, phase)).

        step(state, u, t, dt) -> state'      RK4, u held over the step; ValueError on NaN or inf
        acceleration(state, u, t) -> [qdd1, qdd2]

    ``step`` is :func:`rk4_floats` with :func:`accel_trig` written out four times (the same operations in
    the same order, five calls a step fewer): bit for bit :func:`rk4_floats`
    (tests/test_loop_fast_paths.py::test_float_step_written_out_equals_rk4_floats) and ``rk4_step`` of the
    arm to a few ulp (tests/test_plants.py::test_float_functions_equal_step_and_acceleration).
    """
    sin, cos, isfinite = math.sin, math.cos, math.isfinite
    a1, a2, a3, a4 = co
    if terms is not None:  # (the disturbance's terms, read now: unpacked once, not at every step)
        (ea, wa, pa), (eb, wb, pb) = terms

    def step(state, u, t, dt):
        # rk4_floats with accel_trig written out four times (the same operations in the same order,
        # without five calls a step; tests/test_loop_fast_paths.py checks it bit for bit)
        total = sum(state)  # (all finite if the sum is: a NaN or inf makes it NaN or inf; else exact tests)
        if total - total != 0.0 and not all(map(isfinite, state)):
            raise ValueError("state contains NaN or infinite values")
        u1, u2 = u
        if not (isfinite(u1) and isfinite(u2)):
            raise ValueError("u contains NaN or infinite values")
        if terms is None:
            ra1 = rb1 = rc1 = u1
            ra2 = rb2 = rc2 = u2
        else:  # (the three stage times written out: the same operations as a comprehension over them)
            s1, s2 = t + 0.5 * dt, t + dt
            ra1, ra2 = u1 - ea * sin(wa * t + pa), u2 - eb * sin(wb * t + pb)
            rb1, rb2 = u1 - ea * sin(wa * s1 + pa), u2 - eb * sin(wb * s1 + pb)
            rc1, rc2 = u1 - ea * sin(wa * s2 + pa), u2 - eb * sin(wb * s2 + pb)
        q1, q2, w1, w2 = state
        h2 = 0.5 * dt
        try:
            c, s = cos(q2), sin(q2)
            g = a3 * c + a4 * s
            h = a3 * s - a4 * c
            m12 = a2 + g
            m11 = a1 + 2.0 * g
            b1 = ra1 + h * w2 * (2.0 * w1 + w2)
            b2 = ra2 - h * w1 * w1
            det = m11 * a2 - m12 * m12
            k1a, k1b = (a2 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det
            v2a, v2b = w1 + h2 * k1a, w2 + h2 * k1b
            qs = q2 + h2 * w2
            c, s = cos(qs), sin(qs)
            g = a3 * c + a4 * s
            h = a3 * s - a4 * c
            m12 = a2 + g
            m11 = a1 + 2.0 * g
            b1 = rb1 + h * v2b * (2.0 * v2a + v2b)
            b2 = rb2 - h * v2a * v2a
            det = m11 * a2 - m12 * m12
            k2a, k2b = (a2 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det
            v3a, v3b = w1 + h2 * k2a, w2 + h2 * k2b
            qs = q2 + h2 * v2b
            c, s = cos(qs), sin(qs)
            g = a3 * c + a4 * s
            h = a3 * s - a4 * c
            m12 = a2 + g
            m11 = a1 + 2.0 * g
            b1 = rb1 + h * v3b * (2.0 * v3a + v3b)
            b2 = rb2 - h * v3a * v3a
            det = m11 * a2 - m12 * m12
            k3a, k3b = (a2 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det
            v4a, v4b = w1 + dt * k3a, w2 + dt * k3b
            qs = q2 + dt * v3b
            c, s = cos(qs), sin(qs)
            g = a3 * c + a4 * s
            h = a3 * s - a4 * c
            m12 = a2 + g
            m11 = a1 + 2.0 * g
            b1 = rc1 + h * v4b * (2.0 * v4a + v4b)
            b2 = rc2 - h * v4a * v4a
            det = m11 * a2 - m12 * m12
            k4a, k4b = (a2 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det
        except ValueError:  # cos(+-inf) in a stage: the state is blowing up; NaN, as the tensor formula
            return [math.nan] * 4
        s6 = dt / 6.0
        return [
            q1 + s6 * (w1 + 2.0 * v2a + 2.0 * v3a + v4a),
            q2 + s6 * (w2 + 2.0 * v2b + 2.0 * v3b + v4b),
            w1 + s6 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a),
            w2 + s6 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b),
        ]

    def acceleration(state, u, t):
        r1, r2 = u
        if terms is not None:
            r1, r2 = r1 - ea * sin(wa * t + pa), r2 - eb * sin(wb * t + pb)
        return list(acc_floats(a1, a2, a3, a4, state[1], state[2], state[3], r1, r2))

    return step, acceleration


def float_inverse_dynamics(coefficients, tensor_form: Callable) -> Callable:
    """``TwoLinkArm.inverse_dynamics`` (without ``tau_d``) for one arm in Python floats, bit for bit
    (tests/test_loop_fast_paths.py::test_float_inverse_dynamics_equals_the_tensor_method_bit_for_bit):

        inverse(z) -> [tau1, tau2]      z = [q1, q2, qd1, qd2, qdd1, qdd2], six float64 values

    ``coefficients``: a1..a4 as floats; ``tensor_form``: the arm's ``inverse_dynamics`` (which a NaN or inf
    in z goes through, for its ValueError). cos q2 and sin q2 come from torch (one-element tensors, the
    kernels ``inverse_dynamics`` calls: torch's cos differs from the C library's ``math.cos`` in the last
    bit for about 0.2 % of arguments); the rest is the tensor formula's float64 arithmetic in its order
    (M(q) qdd summed from 0 as the small batched product does, then + Q(q, qd)).
    """
    a1, a2, a3, a4 = coefficients
    buf = torch.empty(2, dtype=torch.float64)  # [cos q2, sin q2], computed in place (the same kernels)
    ct, st = buf[0:1], buf[1:2]
    view = buf.numpy()
    isfinite = math.isfinite

    def inverse(z):
        q1, q2, w1, w2, d1, d2 = z
        if not all(map(isfinite, z)):  # the tensor method's error
            zt = torch.tensor([z], dtype=torch.float64)
            return tensor_form(zt[:, :2], zt[:, 2:4], zt[:, 4:])[0].tolist()
        view[0] = view[1] = q2
        ct.cos_()
        st.sin_()
        c, s = view.tolist()  # (through the NumPy view of the same memory: no torch call)
        g = a3 * c + a4 * s  # mass_matrix
        m12 = a2 + g
        m11 = a1 + 2.0 * g
        h = a3 * s - a4 * c  # bias
        return [0.0 + m11 * d1 + m12 * d2 + -h * w2 * (2.0 * w1 + w2),
                0.0 + m12 * d1 + a2 * d2 + h * w1 * w1]

    return inverse


def _axpy_(y: Tensor, x: Tensor, a) -> Tensor:
    """y += a * x in place, a a float or a tensor broadcastable to x."""
    if isinstance(a, Tensor):
        return y.addcmul_(x, a)
    return y.add_(x, alpha=a)


def _axpy(out: Tensor, y: Tensor, x: Tensor, a) -> Tensor:
    """out = y + a * x, a a float or a tensor broadcastable to x."""
    if isinstance(a, Tensor):
        return torch.addcmul(y, x, a, out=out)
    return torch.add(y, x, alpha=a, out=out)


class Workspace:
    """Preallocated contiguous rows of ``size`` elements for the fused RK4 kernel (scratch, not state)."""

    NAMES = ("q1", "q2", "w1", "w2", "psi", "psis", "w1s", "w2s", "g", "h", "m12", "tmp", "b1", "b2", "nd",
             "ka", "kb", "sqa", "sqb", "swa", "swb")  # fmt: skip

    def __init__(self, size: int, dtype: torch.dtype, device: torch.device) -> None:
        self.key = (size, dtype, device)
        self.block = torch.empty(len(self.NAMES), size, dtype=dtype, device=device)

    def rows(self, n: int) -> SimpleNamespace:
        """Views of the first n elements of each row."""
        return SimpleNamespace(**{name: row[:n] for name, row in zip(self.NAMES, self.block.unbind(0))})


#: elements per chunk of the fused kernel, by element size: its ~21 work rows stay in the L3 cache
CHUNK_BYTES = 256 * 1024


def rk4_fused(co, state, u, t, dt, tau_d, model, ws: Workspace | None) -> tuple[Tensor, Workspace]:
    """RK4 for many arms: in-place operations on preallocated contiguous buffers, in cache-sized chunks.

    ``co``: the constants of ``TwoLinkArm.coefficients_of`` (floats or (B,) tensors); ``ws``: the arm's
    scratch space from the last call (None: none yet). Returns (the (B, 4) transpose of a fresh (4, B)
    block, the workspace to keep). Column-major memory: interleaving the columns into row-major memory
    costs more than a whole RK4 stage on CPU; a column-major state also enters the next step without
    copies. Equals ``rk4_step`` of the arm to rounding (the operations are reordered: psi = q2 - delta,
    the closed-form solve; tests/test_plants.py::test_fused_step_in_chunks_and_generic_models and the
    other ``rk4_step`` comparisons there).
    """
    batch = state.shape[0]
    dt = dt.reshape(batch) if isinstance(dt, Tensor) else dt
    t = t.reshape(batch) if isinstance(t, Tensor) else t
    # r = tau - tau_d at the stage times (one (2, B) block, or three for a time-varying model)
    if model is not None:
        times = (t, t + dt * 0.5, t + dt)
        r = torch.empty(3, 2, batch, dtype=state.dtype, device=state.device)
        for i, tt in enumerate(times):
            d = model(tt, state).to(state.dtype).expand(batch, 2)
            torch.sub(u.t(), d.t(), out=r[i])
    else:
        r = torch.empty(1, 2, batch, dtype=state.dtype, device=state.device)
        if tau_d is not None:
            torch.sub(u.t(), tau_d.t(), out=r[0])
        else:
            r[0].copy_(u.t())
    out = torch.empty(4, batch, dtype=state.dtype, device=state.device)
    chunk = max(1024, CHUNK_BYTES // state.element_size())
    size = min(batch, chunk)
    if ws is None or ws.key != (size, state.dtype, state.device):
        ws = Workspace(size, state.dtype, state.device)
    contiguous_columns = state.stride(0) == 1
    for lo in range(0, batch, chunk):
        hi = min(batch, lo + chunk)

        def part(x, lo=lo, hi=hi):
            return x[..., lo:hi] if isinstance(x, Tensor) and x.dim() > 0 else x

        rk4_chunk(
            ws.rows(hi - lo),
            state[lo:hi],
            contiguous_columns,
            [part(ri) for ri in r],
            tuple(part(c) for c in co),
            part(dt),
            out[:, lo:hi],
        )
    return out.t(), ws


def rk4_chunk(ws, state, contiguous_columns, r, co, dt, out) -> None:
    """One RK4 step of eq. (25) for a chunk, written into ``out`` (4, n).

    ``r`` holds 1 or 3 (2, n) blocks of tau - tau_d (at t, t + dt/2, t + dt); ``co`` the constants of
    ``coefficients_of`` (floats or (n,) tensors).
    """
    if contiguous_columns:
        q1, q2, w1, w2 = state.unbind(1)
    else:
        q1, q2, w1, w2 = ws.q1, ws.q2, ws.w1, ws.w2
        for src, dst in zip(state.unbind(1), (q1, q2, w1, w2)):
            dst.copy_(src)
    a2 = co[1]
    radius, delta, kdet, na2, ia2 = co[4:]
    h2 = dt * 0.5
    r0, r_mid, r_end = (r[0], r[0], r[0]) if len(r) == 1 else r

    def accel(psis, w1s, w2s, rr, out1, out2) -> None:
        """(out1, out2) = M^-1 (r - Q) at q2 = psis + delta: 2 transcendental + 15 in-place ops."""
        g, h, m12, tmp, b1, b2, nd = ws.g, ws.h, ws.m12, ws.tmp, ws.b1, ws.b2, ws.nd
        torch.cos(psis, out=g)
        g.mul_(radius)  # g = a3 cos q2 + a4 sin q2
        torch.sin(psis, out=h)
        h.mul_(radius)  # h = a3 sin q2 - a4 cos q2
        torch.mul(g, g, out=nd)
        nd.sub_(kdet)  # nd = g^2 - a2 (a1 - a2) = -det M
        torch.add(g, a2, out=m12)  # M12 = a2 + g
        torch.add(w2s, w1s, alpha=2.0, out=tmp)
        tmp.mul_(w2s)
        torch.addcmul(rr[0], h, tmp, out=b1)  # b1 = r1 - Q1 = r1 + h w2 (2 w1 + w2)
        torch.mul(w1s, w1s, out=tmp)
        torch.addcmul(rr[1], h, tmp, value=-1.0, out=b2)  # b2 = r2 - Q2 = r2 - h w1^2
        torch.mul(m12, b2, out=out1)
        _axpy_(out1, b1, na2)
        out1.div_(nd)  # qdd1 = (a2 b1 - M12 b2) / det M
        torch.addcmul(b2, m12, out1, value=-1.0, out=out2)
        out2.mul_(ia2)  # qdd2 = (b2 - M12 qdd1) / a2 (second row of M qdd = b)

    psi = ws.psi
    torch.sub(q2, delta, out=psi)  # psi = q2 - delta; the stages advance psi like q2
    # stage 1: k1 -> (sqa, sqb)
    accel(psi, w1, w2, r0, ws.sqa, ws.sqb)
    # stage 2: q2 + h w2, w + h k1 -> (ka, kb); sw = k1 + 2 k2; sq = k1 + k2
    _axpy(ws.psis, psi, w2, h2)
    _axpy(ws.w1s, w1, ws.sqa, h2)
    _axpy(ws.w2s, w2, ws.sqb, h2)
    accel(ws.psis, ws.w1s, ws.w2s, r_mid, ws.ka, ws.kb)
    torch.add(ws.sqa, ws.ka, alpha=2.0, out=ws.swa)
    torch.add(ws.sqb, ws.kb, alpha=2.0, out=ws.swb)
    ws.sqa.add_(ws.ka)
    ws.sqb.add_(ws.kb)
    # stage 3: q2 + h w2_stage2, w + h k2
    _axpy(ws.psis, psi, ws.w2s, h2)
    _axpy(ws.w1s, w1, ws.ka, h2)
    _axpy(ws.w2s, w2, ws.kb, h2)
    accel(ws.psis, ws.w1s, ws.w2s, r_mid, ws.ka, ws.kb)
    _axpy_(ws.swa, ws.ka, 2.0)
    _axpy_(ws.swb, ws.kb, 2.0)
    ws.sqa.add_(ws.ka)
    ws.sqb.add_(ws.kb)
    # stage 4: q2 + dt w2_stage3, w + dt k3
    _axpy(ws.psis, psi, ws.w2s, dt)
    _axpy(ws.w1s, w1, ws.ka, dt)
    _axpy(ws.w2s, w2, ws.kb, dt)
    accel(ws.psis, ws.w1s, ws.w2s, r_end, ws.ka, ws.kb)
    ws.swa.add_(ws.ka)
    ws.swb.add_(ws.kb)
    # q+ = q + dt w + dt^2/6 (k1 + k2 + k3);  w+ = w + dt/6 (k1 + 2 k2 + 2 k3 + k4)
    dt2_6 = dt * dt / 6.0
    dt_6 = dt / 6.0
    o1, o2, o3, o4 = out.unbind(0)
    _axpy_(_axpy(o1, q1, w1, dt), ws.sqa, dt2_6)
    _axpy_(_axpy(o2, q2, w2, dt), ws.sqb, dt2_6)
    _axpy(o3, w1, ws.swa, dt_6)
    _axpy(o4, w2, ws.swb, dt_6)
