"""Rigid-body dynamics kernels of :class:`~afnc_torch.plants.SerialArm`, written elementwise.

Every quantity is a scalar *term*: a Python float (a constant of the model, folded at trace time) or a
tensor of shape (B,) (one value per arm). A 3-vector is a tuple of 3 terms, a 3x3 matrix a tuple of 3 rows.
The helpers skip products with the constants 0 and +-1 and fuse a*b + c into one ``addcmul`` / ``add``,
so a joint about z with a placement rotated by 90 degrees costs a handful of (B,) operations, and each
operation is one contiguous kernel over the batch (no (B, 3) reductions). The same code runs on
Python floats (then it returns floats).

Algorithms (Featherstone, *Rigid Body Dynamics Algorithms*, 2008, ch. 5-6), in body coordinates; body k's
frame is the child frame of joint k, placed in body k-1 by (R_k(q_k), p_k(q_k)) with x_{k-1} = R x_k + p;
spatial motion (w, v) and force (n, f) at the body origin; body inertia (m, h = m c, I_o about the origin):

    I (w, v) = (I_o w + h x v,  m v + w x h)
    rnea:  (w, v, dw, dv)_k = X_k (.)_{k-1} + S_k qd_k, ... ;  f_k = I_k a_k + v_k x* I_k v_k ;
           f_{k-1} += X_k^T f_k ;  tau_k = S_k . f_k          (gravity as the base acceleration -g)
    crba:  composite inertias I^c_k = I_k + X_{k+1}^T I^c_{k+1} X_{k+1} ;  F = I^c_k S_k carried down:
           M_jk = S_j . X^T ... F
    forward dynamics: q'' = M^-1 (tau - C qd - g) by an elementwise Cholesky factorisation M = L L^T.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


class Neg:
    """-t for a tensor t, not computed: the sign is carried to the next sum, which absorbs it (a - t for
    a + Neg(t)), so that a negated product costs no kernel of its own. ``force`` computes it."""

    __slots__ = ("t",)

    def __init__(self, t: Tensor) -> None:
        self.t = t


Term = float | Tensor | Neg


def _split(x):
    """(sign, float or tensor) of a term."""
    if type(x) is Neg:
        return -1.0, x.t
    return 1.0, x


def _signed(sign: float, raw):
    if type(raw) is float:
        return sign * raw
    return raw if sign > 0 else Neg(raw)


def force(x: Term) -> float | Tensor:
    """The value of a term: a float or a tensor (a pending negation computed)."""
    return -x.t if type(x) is Neg else x


# ---- terms ---------------------------------------------------------------------------------------------
def mul(a: Term, b: Term) -> Term:
    sa, a = _split(a)
    sb, b = _split(b)
    s = sa * sb
    if type(a) is float:
        if a == 0.0:
            return 0.0
        if type(b) is float:
            return s * a * b
        a, b = b, a
    # a is a tensor now
    if type(b) is float:
        if b == 0.0:
            return 0.0
        if b == 1.0 or b == -1.0:
            return _signed(s * b, a)
        return a * (s * b)
    return _signed(s, a * b)


def _axpy(a: Term, b: Term, sign: float) -> Term:
    """a + sign * b."""
    sa, ra = _split(a)
    sb, rb = _split(b)
    sb *= sign
    if type(rb) is float and rb == 0.0:
        return a
    if type(ra) is float and ra == 0.0:
        return _signed(sb, rb)
    if type(ra) is float and type(rb) is float:
        return sa * ra + sb * rb
    if sa > 0:
        return ra + rb if sb > 0 else ra - rb
    return rb - ra if sb > 0 else Neg(ra + rb)


def add(a: Term, b: Term) -> Term:
    return _axpy(a, b, 1.0)


def sub(a: Term, b: Term) -> Term:
    return _axpy(a, b, -1.0)


def madd(acc: Term, a: Term, b: Term, sign: float = 1.0) -> Term:
    """acc + sign * a * b, one kernel where acc and a or b are tensors."""
    sa, a = _split(a)
    sb, b = _split(b)
    sign = sign * sa * sb
    if type(a) is float and type(b) is float:
        return _axpy(acc, sign * a * b, 1.0)
    if type(a) is float:
        a, b = b, a
    sc, c = _split(acc)
    # a is a tensor now
    if type(b) is float:
        if b == 0.0:
            return acc
        coef = sign * b
        if type(c) is float:
            if c == 0.0:
                return _signed(coef, a) if coef in (1.0, -1.0) else a * coef
            return a * coef + c
        if sc > 0:
            return torch.add(c, a, alpha=coef)
        return Neg(torch.add(c, a, alpha=-coef))
    if type(c) is float:
        if c == 0.0:
            return _signed(sign, a * b)
        return a * b + c if sign > 0 else c - a * b
    if sc > 0:
        return torch.addcmul(c, a, b, value=sign)
    return Neg(torch.addcmul(c, a, b, value=-sign))


def dot(u, v) -> Term:
    acc: Term = 0.0
    for a, b in zip(u, v):
        acc = madd(acc, a, b)
    return acc


def vadd(u, v):
    return tuple(add(a, b) for a, b in zip(u, v))


def vsub(u, v):
    return tuple(sub(a, b) for a, b in zip(u, v))


def vscale(s: Term, u):
    return tuple(mul(s, a) for a in u)


def cross(u, v):
    return (
        madd(mul(u[1], v[2]), u[2], v[1], -1.0),
        madd(mul(u[2], v[0]), u[0], v[2], -1.0),
        madd(mul(u[0], v[1]), u[1], v[0], -1.0),
    )


def cross_acc(acc, u, v):
    """acc + u x v (the products fused into the sums)."""
    return (
        madd(madd(acc[0], u[1], v[2]), u[2], v[1], -1.0),
        madd(madd(acc[1], u[2], v[0]), u[0], v[2], -1.0),
        madd(madd(acc[2], u[0], v[1]), u[1], v[0], -1.0),
    )


def matvec(r, x):
    """R x."""
    return tuple(dot(row, x) for row in r)


def matvec_acc(acc, r, x):
    """acc + R x."""
    out = []
    for a, row in zip(acc, r):
        for rij, xj in zip(row, x):
            a = madd(a, rij, xj)
        out.append(a)
    return tuple(out)


def matTvec(r, x):  # noqa: N802
    """R^T x."""
    return tuple(dot((r[0][j], r[1][j], r[2][j]), x) for j in range(3))


def matmul(a, b):
    return tuple(tuple(dot(a[i], (b[0][j], b[1][j], b[2][j])) for j in range(3)) for i in range(3))


def rotate_symmetric(r, s):
    """R S R^T for a symmetric S (the upper triangle computed, mirrored)."""
    t = matmul(r, s)
    out = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(i, 3):
            out[i][j] = out[j][i] = dot(t[i], r[j])
    return tuple(tuple(row) for row in out)


def snap(x: float) -> float:
    """A model constant with rounding noise of exact 0 and +-1 removed (|x| < 1e-14 -> 0, |x -+ 1| <
    1e-15 -> +-1; e.g. cos(pi/2) = 6e-17 from an rpy of pi/2), so that the helpers can skip it."""
    x = float(x)
    if abs(x) < 1e-14:
        return 0.0
    if abs(abs(x) - 1.0) < 1e-15:
        return math.copysign(1.0, x)
    return x


# ---- the model -------------------------------------------------------------------------------------------
class Model:
    """The arm's constants as terms: joint placements and axes (floats), body inertias (floats, or (B,)
    tensors for a per-arm payload), gravity (floats)."""

    def __init__(self, prismatic, axes, rotations, positions, mass, first, inertia, gravity) -> None:
        self.m = len(prismatic)
        self.prismatic = list(prismatic)
        self.axis = [tuple(snap(v) for v in a) for a in axes]
        self.r0, self.c0, self.c1, self.c2, self.p0, self.r0a = [], [], [], [], [], []
        for k in range(self.m):
            a = [float(v) for v in axes[k]]
            r0 = [[float(v) for v in row] for row in rotations[k]]
            outer = [[a[i] * a[j] for j in range(3)] for i in range(3)]
            skew = [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]
            eye = [[1.0 if i == j else 0.0 for j in range(3)] for i in range(3)]

            def prod(x, y):
                return tuple(
                    tuple(snap(math.fsum(x[i][t] * y[t][j] for t in range(3))) for j in range(3))
                    for i in range(3)
                )

            # Rodrigues: R0 Rot(a, q) = R0 a a^T + cos q R0 (1 - a a^T) + sin q R0 [a]x
            self.c0.append(prod(r0, outer))
            self.c1.append(prod(r0, [[eye[i][j] - outer[i][j] for j in range(3)] for i in range(3)]))
            self.c2.append(prod(r0, skew))
            self.r0.append(tuple(tuple(snap(v) for v in row) for row in r0))
            self.p0.append(tuple(snap(v) for v in positions[k]))
            self.r0a.append(tuple(snap(math.fsum(r0[i][t] * a[t] for t in range(3))) for i in range(3)))
        self.mass, self.first, self.inertia = mass, first, inertia  # lists of terms per body
        self.gravity = tuple(float(v) for v in gravity)


def kinematics(md: Model, q, cos=None, sin=None):
    """Per joint k: (R_k, p_k) placing body k in body k-1; q a list of m terms (``cos``, ``sin``: their
    cosines and sines if computed already, e.g. in one call over all joints)."""
    out = []
    for k in range(md.m):
        qk = q[k]
        if md.prismatic[k]:
            out.append((md.r0[k], tuple(madd(p, a, qk) for p, a in zip(md.p0[k], md.r0a[k]))))
            continue
        if cos is not None:
            c, s = cos[k], sin[k]
        elif isinstance(qk, Tensor):
            c, s = torch.cos(qk), torch.sin(qk)
        else:
            c, s = math.cos(qk), math.sin(qk)
        r = tuple(
            tuple(madd(madd(md.c0[k][i][j], c, md.c1[k][i][j]), s, md.c2[k][i][j]) for j in range(3))
            for i in range(3)
        )
        out.append((r, md.p0[k]))
    return out


def rnea(md: Model, kin, qd, qdd, gravity: bool = True) -> list:
    """tau = M qdd + C qd + g (qd / qdd None: left out; gravity False: g left out): a list of m terms."""
    zero = (0.0, 0.0, 0.0)
    w = v = dw = zero
    dv = tuple(-g for g in md.gravity) if gravity else zero
    forces = []
    for k, (r, p) in enumerate(kin):
        a = md.axis[k]
        # X_k: to body k's frame
        v = matTvec(r, cross_acc(v, w, p))
        dv = matTvec(r, cross_acc(dv, dw, p))
        w, dw = matTvec(r, w), matTvec(r, dw)
        if qd is not None:
            sq = vscale(qd[k], a)
            if md.prismatic[k]:
                dv = cross_acc(dv, w, sq)
                v = vadd(v, sq)
            else:
                dv = cross_acc(dv, v, sq)
                dw = cross_acc(dw, w, sq)
                w = vadd(w, sq)
        if qdd is not None:
            sa = vscale(qdd[k], a)
            if md.prismatic[k]:
                dv = vadd(dv, sa)
            else:
                dw = vadd(dw, sa)
        mass, h, io = md.mass[k], md.first[k], md.inertia[k]
        n = cross_acc(matvec(io, dw), h, dv)
        f = cross_acc(vscale(mass, dv), dw, h)
        if qd is not None:
            nv = cross_acc(matvec(io, w), h, v)
            fv = cross_acc(vscale(mass, v), w, h)
            n = cross_acc(cross_acc(n, w, nv), v, fv)
            f = cross_acc(f, w, fv)
        forces.append((n, f))
    tau = [None] * md.m
    n = f = zero
    for k in range(md.m - 1, -1, -1):
        nk, fk = forces[k]
        if k < md.m - 1:
            r, p = kin[k + 1]
            fp = matvec(r, f)
            n, f = cross_acc(matvec_acc(nk, r, n), p, fp), vadd(fk, fp)
        else:
            n, f = nk, fk
        tau[k] = dot(md.axis[k], f if md.prismatic[k] else n)
    return tau


def crba(md: Model, kin) -> list[list]:
    """M(q) by the composite-rigid-body algorithm: m x m nested lists of terms (symmetric)."""
    m = md.m
    out = [[None] * m for _ in range(m)]
    cm = ch = ci = None
    for k in range(m - 1, -1, -1):
        mass, h, io = md.mass[k], md.first[k], md.inertia[k]
        if cm is None:
            cm, ch, ci = mass, h, io
        else:  # the composite of bodies k+1.. moved into body k's frame, added
            r, p = kin[k + 1]
            h2 = matvec(r, ch)
            i2 = rotate_symmetric(r, ci)
            pp, ph = dot(p, p), dot(p, h2)
            new = [[None] * 3 for _ in range(3)]
            for i in range(3):
                for j in range(i, 3):
                    # I_o' = R I R^T + m (p.p 1 - p p^T) + 2 (p.h') 1 - p h'^T - h' p^T
                    x = add(io[i][j], i2[i][j])
                    x = madd(
                        x,
                        cm,
                        sub(pp, mul(p[i], p[j])) if i == j else mul(p[i], p[j]),
                        1.0 if i == j else -1.0,
                    )
                    if i == j:
                        x = madd(x, 2.0, ph)
                    x = madd(x, p[i], h2[j], -1.0)
                    x = madd(x, h2[i], p[j], -1.0)
                    new[i][j] = new[j][i] = x
            ci = tuple(tuple(row) for row in new)
            ch = vadd(h, vadd(h2, vscale(cm, p)))
            cm = add(mass, cm)
        a = md.axis[k]
        if md.prismatic[k]:
            n, f = cross(ch, a), vscale(cm, a)
            out[k][k] = dot(a, f)
        else:
            n, f = matvec(ci, a), cross(a, ch)
            out[k][k] = dot(a, n)
        for j in range(k - 1, -1, -1):  # carry the force down to body j
            r, p = kin[j + 1]
            f = matvec(r, f)
            n = cross_acc(matvec(r, n), p, f)
            out[k][j] = out[j][k] = dot(md.axis[j], f if md.prismatic[j] else n)
    return out


def cholesky_solve(mass: list[list], rhs: list) -> list:
    """x = M^-1 rhs by M = L L^T, elementwise (m x m terms, m terms)."""
    m = len(rhs)
    low = [[None] * m for _ in range(m)]
    inv = [None] * m
    for j in range(m):
        d = mass[j][j]
        for t in range(j):
            d = madd(d, low[j][t], low[j][t], -1.0)
        d = force(d)
        inv[j] = 1.0 / math.sqrt(d) if type(d) is float else torch.rsqrt(d)  # (a tensor or a traced term)
        for i in range(j + 1, m):
            x = mass[i][j]
            for t in range(j):
                x = madd(x, low[i][t], low[j][t], -1.0)
            low[i][j] = mul(x, inv[j])
    y = [None] * m
    for i in range(m):
        x = rhs[i]
        for t in range(i):
            x = madd(x, low[i][t], y[t], -1.0)
        y[i] = mul(x, inv[i])
    out = [None] * m
    for i in range(m - 1, -1, -1):
        x = y[i]
        for t in range(i + 1, m):
            x = madd(x, low[t][i], out[t], -1.0)
        out[i] = mul(x, inv[i])
    return out


def potential(md: Model, kin) -> Term:
    """V = -sum_k gravity . (m_k p_k + R_k h_k) in the base frame."""
    rot = pos = None
    total: Term = 0.0
    for k, (r, p) in enumerate(kin):
        if rot is None:
            rot, pos = r, p
        else:
            pos = vadd(pos, matvec(rot, p))
            rot = matmul(rot, r)
        c = vadd(vscale(md.mass[k], pos), matvec(rot, md.first[k]))
        total = sub(total, dot(md.gravity, c))
    return total
