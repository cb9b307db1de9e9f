"""The single-arm float path of :class:`~afnc_torch.plants.SerialArm` without Pinocchio: the reference kernels
of ``rbd`` traced once into straight-line Python.

``rbd``'s forward dynamics (RNEA at q'' = 0, CRBA, elementwise Cholesky solve) is run once on symbolic
terms (:class:`Sym`) that record each operation instead of computing it. The model's constants are Python
floats, so the kernels fold them and skip the products with 0 and +-1 exactly as they do for tensors; the
recorded operations are then emitted as one Python function of floats,

    acc(q, qd, r) -> [q''_1, ..., q''_m]       q''= M^-1 (r - C qd - g - tau_f),  r = tau - tau_d

(math.cos / math.sin, float arithmetic, one assignment per value used more than once, single-use values
written inline, nothing computed that the outputs do not need), compiled with ``compile`` / ``exec``.
It performs the kernels' own float operations: equal bit for bit to ``rbd`` run on Python floats, and
to the tensor path (float64) within 3e-14 relative, torch's CPU kernels rounding some operations
differently (tests/test_serial_float.py: both, the latter held to 1e-12).

:func:`rk4_floats` advances one arm by classical RK4 over such an ``acc`` (the stage formulas of
``SerialArm.step`` and of the Pinocchio float path). ``SerialArm.float_functions`` caches the generated
function per arm (cleared by ``set_parameters``, a state-dict load, or a move).

:func:`generate_batched_forward_dynamics` emits the same trace as straight-line *tensor* code for B arms
sharing one set of parameters: one ``torch`` operation with ``out=`` per recorded term (a single-use
product fused into the ``addcmul`` / ``add(alpha=)`` that consumes it, as ``rbd`` does), written into a
workspace of (B,) registers reused by liveness (a register is freed after its value's last use, and the
operation's result never shares a register with its operands), so a call allocates only its (m, B)
result. ``SerialArm``'s batched forward dynamics uses it by default (``tensor_codegen``;
tests/test_serial_codegen.py holds it to the eager kernels within 1e-12 relative in float64).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import torch

from . import rbd

__all__ = [
    "Sym", "GeneratedDynamics", "generate_forward_dynamics", "rk4_floats", "BatchedDynamics",
    "generate_batched_forward_dynamics",
]  # fmt: skip


class Sym:
    """A symbolic scalar term: one recorded operation (``op`` on ``args``, floats or Syms) on a tape.

    Supports the arithmetic the ``rbd`` kernels apply to tensor terms (+, -, *, unary -) and, through
    ``__torch_function__``, ``torch.add(c, a, alpha=)``, ``torch.addcmul(c, a, b, value=)``,
    ``torch.rsqrt``, ``torch.cos`` and ``torch.sin``.
    """

    __slots__ = ("tape", "index", "op", "args")

    def __init__(self, tape: list, op: str, args: tuple) -> None:
        self.tape, self.op, self.args = tape, op, args
        self.index = len(tape)
        tape.append(self)

    def _new(self, op: str, *args) -> Sym:
        if op == "*":  # products with the constants +-1 (left by a fused multiply-add's coefficient)
            for i, a in enumerate(args):
                if isinstance(a, float) and (a == 1.0 or a == -1.0):
                    other = args[1 - i]
                    return other if a == 1.0 else other._new("neg", other)
        # one Sym per distinct operation (common subexpressions computed once; + and * commute exactly in
        # IEEE arithmetic, so their operands are put in one order)
        key = (op,) + tuple(a.index if isinstance(a, Sym) else ("c", a) for a in args)
        if op in ("+", "*"):
            key = (op,) + tuple(sorted(key[1:], key=repr))
        table = self.tape[0]
        hit = table.get(key)
        if hit is None:
            hit = table[key] = Sym(self.tape, op, args)
        return hit

    def __mul__(self, other):
        return self._new("*", self, _operand(other))

    def __rmul__(self, other):
        return self._new("*", _operand(other), self)

    def __add__(self, other):
        return self._new("+", self, _operand(other))

    def __radd__(self, other):
        return self._new("+", _operand(other), self)

    def __sub__(self, other):
        return self._new("-", self, _operand(other))

    def __rsub__(self, other):
        return self._new("-", _operand(other), self)

    def __neg__(self):
        return self._new("neg", self)

    def __bool__(self):  # a data-dependent branch in a kernel cannot be traced
        raise TypeError("a symbolic term has no truth value (the kernel branches on data)")

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.add:
            c, a = args
            return c + a * float(kwargs.get("alpha", 1.0))
        if func is torch.addcmul:
            c, a, b = args
            value = float(kwargs.get("value", 1.0))
            if value == 1.0:
                return c + a * b
            if value == -1.0:
                return c - a * b
            return c + a * b * value
        if func in (torch.rsqrt, torch.cos, torch.sin):
            (x,) = args
            return x._new({torch.rsqrt: "rsqrt", torch.cos: "cos", torch.sin: "sin"}[func], x)
        raise TypeError(f"symbolic tracing does not support {getattr(func, '__name__', func)}")


def _operand(x):
    if isinstance(x, Sym):
        return x
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"symbolic tracing got an operand of type {type(x).__name__}")
    return float(x)


def _new_tape() -> list:
    """A tape: its first entry the table of operations recorded (key -> Sym), then the Syms in order."""
    return [{}]


def _input(tape: list, name: str) -> Sym:
    return Sym(tape, "in", (name,))


def _literal(x: float) -> str:
    if not math.isfinite(x):
        raise ValueError(f"a model constant is not finite: {x}")
    return repr(float(x))


def _reachable(outputs: Sequence, *, count_outputs: bool) -> tuple[dict[int, Sym], dict[int, int]]:
    """The terms ``outputs`` depend on ({index: Sym}) and how often each is used as an argument (plus once
    per output where ``count_outputs``)."""
    reachable: dict[int, Sym] = {}
    uses: dict[int, int] = {}
    stack = [o for o in outputs if isinstance(o, Sym)]
    if count_outputs:
        for o in stack:
            uses[o.index] = uses.get(o.index, 0) + 1
    while stack:
        s = stack.pop()
        if s.index in reachable:
            continue
        reachable[s.index] = s
        for a in s.args:
            if isinstance(a, Sym):
                uses[a.index] = uses.get(a.index, 0) + 1
                stack.append(a)
    return reachable, uses


def _emit(outputs: Sequence, inputs: Sequence[str], prelude: Sequence[str], max_depth: int = 40) -> str:
    """Python source of ``def acc(q, qd, r)`` computing ``outputs`` (Syms or floats)."""
    reachable, uses = _reachable(outputs, count_outputs=True)
    text: dict[int, tuple[str, int]] = {}  # index -> (expression or name, inline depth)
    lines = list(prelude)
    funcs = {"rsqrt": "1.0 / sqrt", "cos": "cos", "sin": "sin"}

    def arg(a) -> tuple[str, int]:
        return (_literal(a), 0) if isinstance(a, float) else text[a.index]

    for index in sorted(reachable):
        s = reachable[index]
        if s.op == "in":
            text[index] = (s.args[0], 0)
            continue
        parts = [arg(a) for a in s.args]
        depth = 1 + max(d for _, d in parts)
        if s.op == "neg":
            expr = f"(-{parts[0][0]})"
        elif s.op in funcs:
            expr = f"({funcs[s.op]}({parts[0][0]}))"
        elif s.op == "sign":
            x = parts[0][0]
            expr = f"(1.0 if {x} > 0.0 else (-1.0 if {x} < 0.0 else 0.0))"
        else:
            expr = f"({parts[0][0]} {s.op} {parts[1][0]})"
        if uses.get(index, 0) == 1 and depth < max_depth and s.op != "sign":
            text[index] = (expr, depth)
        else:
            name = f"t{index}"
            lines.append(f"{name} = {expr}")
            text[index] = (name, 0)
    ret = ", ".join(arg(o)[0] if isinstance(o, Sym) else _literal(o) for o in outputs)
    body = "\n    ".join(lines)
    return f"def acc({', '.join(inputs)}):\n    {body}\n    return [{ret}]\n"


class GeneratedDynamics:
    """A compiled forward-dynamics function of one arm and its provenance.

    Attributes: ``acc`` (q, qd, r lists of m floats -> list of m floats; ValueError / ZeroDivisionError from
    math on a non-finite or singular stage, which :func:`rk4_floats` turns into NaN), ``source`` (the
    generated Python), ``operations`` (arithmetic operations in it), ``lines``, ``seconds`` (trace, emit and
    compile time).
    """

    def __init__(self, acc: Callable, source: str, operations: int, seconds: float) -> None:
        self.acc, self.source, self.operations, self.seconds = acc, source, operations, seconds
        self.lines = source.count("\n")

    def __repr__(self) -> str:
        return (f"GeneratedDynamics({self.lines} lines, {self.operations} operations, "
                f"{1e3 * self.seconds:.1f} ms to generate)")  # fmt: skip


def _trace(model: rbd.Model, viscous: Sequence[float], coulomb: Sequence[float]):
    """Trace the forward dynamics: (outputs (Syms or floats), prelude lines, revolute joints)."""
    m = model.m
    for k in range(m):
        if not (isinstance(model.mass[k], float) and all(isinstance(v, float) for v in model.first[k])):
            raise ValueError("the generated float path needs one set of parameters (floats, not per arm)")
    viscous = [float(v) for v in viscous] or [0.0] * m
    coulomb = [float(v) for v in coulomb] or [0.0] * m
    tape = _new_tape()
    q = [_input(tape, f"q{k}") for k in range(m)]
    qd = [_input(tape, f"v{k}") for k in range(m)]
    r = [_input(tape, f"r{k}") for k in range(m)]
    revolute = [k for k in range(m) if not model.prismatic[k]]
    cos = [_input(tape, f"c{k}") if k in revolute else None for k in range(m)]
    sin = [_input(tape, f"s{k}") if k in revolute else None for k in range(m)]
    prelude = [f"q{k} = q[{k}]" for k in range(m)]  # (unpacking a list by index: no iterator)
    prelude += [f"v{k} = qd[{k}]" for k in range(m)] + [f"r{k} = r[{k}]" for k in range(m)]
    prelude += [f"c{k} = cos(q{k})" for k in revolute] + [f"s{k} = sin(q{k})" for k in revolute]
    # the friction as the tensor path computes it: r - (viscous * qd + coulomb * sign(qd))
    rr = []
    for k in range(m):
        fr = 0.0
        if viscous[k] != 0.0:
            fr = qd[k] * viscous[k]
        if coulomb[k] != 0.0:
            sg = qd[k]._new("sign", qd[k]) * coulomb[k]
            fr = sg if isinstance(fr, float) else fr + sg
        rr.append(r[k] if isinstance(fr, float) else r[k] - fr)
    kin = rbd.kinematics(model, q, cos, sin)
    bias = rbd.rnea(model, kin, qd, None)
    rhs = [rbd.sub(rk, bk) for rk, bk in zip(rr, bias)]
    out = [rbd.force(x) for x in rbd.cholesky_solve(rbd.crba(model, kin), rhs)]
    return out, prelude, revolute


def generate_forward_dynamics(
    model: rbd.Model, viscous: Sequence[float] = (), coulomb: Sequence[float] = ()
) -> GeneratedDynamics:
    """Trace ``rbd``'s forward dynamics of ``model`` (all its constants Python floats: one set of
    parameters) with joint friction tau_f = viscous * qd + coulomb * sign(qd) (floats per joint, zeros
    skipped) and compile it (see the module docstring)."""
    t0 = time.perf_counter()
    out, prelude, _ = _trace(model, viscous, coulomb)
    m = model.m
    source = _emit(out, ["q", "qd", "r"], prelude)
    namespace = {"cos": math.cos, "sin": math.sin, "sqrt": math.sqrt}
    exec(compile(source, f"<SerialArm forward dynamics, {m} joints>", "exec"), namespace)
    operations = sum(source.count(op) for op in (" + ", " - ", " * ", " / ", "(-"))
    return GeneratedDynamics(namespace["acc"], source, operations, time.perf_counter() - t0)


def rk4_floats(acc: Callable, m: int) -> Callable:
    """One arm's classical RK4 step on Python floats over ``acc(q, qd, r) -> qdd``:

        step(state, r0, r1, r2, dt) -> state'      state [q, qd] (2m floats); r = tau - tau_d at the
                                                    stage times t, t + dt/2, t + dt (m floats each)

    k1 = f(x), k2 = f(x + dt/2 k1), k3 = f(x + dt/2 k2), k4 = f(x + dt k3), x' = x + dt/6 (k1 + 2 k2 + 2 k3
    + k4), the stages of ``SerialArm.step``; a math error in a stage (cos of inf, a singular mass matrix:
    the state is blowing up) gives NaN, as the tensor path does."""
    nan = [math.nan] * (2 * m)

    def step(state, r0, r1, r2, dt):
        q, v = state[:m], state[m:]
        h = 0.5 * dt
        try:
            a1 = acc(q, v, r0)
            v2 = [x + h * y for x, y in zip(v, a1)]
            a2 = acc([x + h * y for x, y in zip(q, v)], v2, r1)
            v3 = [x + h * y for x, y in zip(v, a2)]
            a3 = acc([x + h * y for x, y in zip(q, v2)], v3, r1)
            v4 = [x + dt * y for x, y in zip(v, a3)]
            a4 = acc([x + dt * y for x, y in zip(q, v3)], v4, r2)
        except (ValueError, ZeroDivisionError):
            return list(nan)
        s6 = dt / 6.0
        return [x + s6 * (b + 2.0 * c + 2.0 * d + e) for x, b, c, d, e in zip(q, v, v2, v3, v4)] + [
            x + s6 * (b + 2.0 * c + 2.0 * d + e) for x, b, c, d, e in zip(v, a1, a2, a3, a4)
        ]

    return step


class BatchedDynamics:
    """A generated forward-dynamics function of one arm over (B,) tensor rows, writing into a reused
    workspace (see :func:`generate_batched_forward_dynamics`).

    Attributes: ``fn(q, v, r, c, s, work, out)`` (q, v, r: m (B,) rows; c, s: the cos / sin rows of the
    revolute joints in ``revolute`` order, ``None`` elsewhere; ``work``: ``registers`` (B,) tensors;
    ``out``: m (B,) rows, written), ``source``, ``operations`` (tensor operations per call),
    ``registers``, ``seconds``.
    """

    def __init__(self, fn: Callable, source: str, operations: int, registers: int, seconds: float) -> None:
        self.fn, self.source, self.operations = fn, source, operations
        self.registers, self.seconds = registers, seconds

    def __repr__(self) -> str:
        return (f"BatchedDynamics({self.operations} tensor operations, {self.registers} registers, "
                f"{1e3 * self.seconds:.1f} ms to generate)")  # fmt: skip


def _batched_source(outputs: Sequence, m: int) -> tuple[str, int, int]:
    """Source of ``def acc(q, v, r, c, s, W, out)`` computing ``outputs`` with out= tensor operations on a
    workspace, registers reused by liveness; (source, operations, registers)."""
    reachable, uses = _reachable(outputs, count_outputs=False)
    out_of = {}
    for k, o in enumerate(outputs):
        if isinstance(o, Sym) and o.op != "in" and o.index not in out_of:
            out_of[o.index] = k
    # instructions: (dest Sym, kind, operands); a single-use product feeding + or - is fused into
    # addcmul / add(alpha=)
    fused: set[int] = set()
    instrs = []
    for index in sorted(reachable):
        s = reachable[index]
        if s.op == "in":
            continue
        args = list(s.args)
        kind = s.op
        if s.op in ("+", "-"):
            for j in (1, 0) if s.op == "+" else (1,):
                p = args[j]
                other = args[1 - j]
                if (isinstance(p, Sym) and p.op == "*" and uses.get(p.index) == 1 and p.index not in out_of
                        and isinstance(other, Sym)):  # fmt: skip
                    sign = 1.0 if s.op == "+" else -1.0
                    a, b = p.args
                    if isinstance(a, float):
                        a, b = b, a
                    if isinstance(b, float):
                        kind, args = "add_alpha", [other, a, sign * b]
                    else:
                        kind, args = "addcmul", [other, a, b, sign]
                    fused.add(p.index)
                    break
        instrs.append((s, kind, args))
    instrs = [ins for ins in instrs if ins[0].index not in fused]
    last: dict[int, int] = {}
    for pos, (_, _, args) in enumerate(instrs):
        for a in args:
            if isinstance(a, Sym):
                last[a.index] = pos
    names: dict[int, str] = {}
    for index, s in reachable.items():
        if s.op == "in":
            name = s.args[0]
            names[index] = f"{name[0]}[{name[1:]}]"
    free: list[int] = []
    count = 0
    lines = []

    def arg(a) -> str:
        return _literal(a) if isinstance(a, float) else names[a.index]

    for pos, (s, kind, args) in enumerate(instrs):
        if s.index in out_of:
            dest = f"out[{out_of[s.index]}]"
        else:
            reg = free.pop() if free else count
            count = max(count, reg + 1)
            dest = f"w{reg}"
        names[s.index] = dest
        a = [arg(x) for x in args]
        if kind == "*":
            if isinstance(args[0], float):
                a = a[::-1]
            lines.append(f"mul({a[0]}, {a[1]}, out={dest})")
        elif kind == "+":
            if isinstance(args[0], float):
                a = a[::-1]
            lines.append(f"add({a[0]}, {a[1]}, out={dest})")
        elif kind == "-":
            if isinstance(args[0], float):  # c - x = -(x - c) exactly
                lines.append(f"sub({a[1]}, {a[0]}, out={dest}).neg_()")
            else:
                lines.append(f"sub({a[0]}, {a[1]}, out={dest})")
        elif kind == "add_alpha":
            lines.append(f"add({a[0]}, {a[1]}, alpha={a[2]}, out={dest})")
        elif kind == "addcmul":
            lines.append(f"addcmul({a[0]}, {a[1]}, {a[2]}, value={a[3]}, out={dest})")
        elif kind in ("neg", "rsqrt", "cos", "sin", "sign"):
            lines.append(f"{kind}({a[0]}, out={dest})")
        else:  # pragma: no cover - the tape holds only the operations above
            raise TypeError(f"no batched form of the operation {kind!r}")
        for x in args:
            if isinstance(x, Sym) and last.get(x.index) == pos and names[x.index].startswith("w"):
                free.append(int(names[x.index][1:]))
    for k, o in enumerate(outputs):
        if isinstance(o, float):
            lines.append(f"out[{k}].fill_({_literal(o)})")
        elif out_of.get(o.index) != k:
            lines.append(f"out[{k}].copy_({names[o.index]})")
    unpack = f"({', '.join(f'w{i}' for i in range(count))},) = W\n    " if count else ""
    source = "def acc(q, v, r, c, s, W, out):\n    " + unpack + "\n    ".join(lines) + "\n    return out\n"
    return source, len(lines), count


def generate_batched_forward_dynamics(
    model: rbd.Model, viscous: Sequence[float] = (), coulomb: Sequence[float] = ()
) -> BatchedDynamics:
    """Trace ``rbd``'s forward dynamics of ``model`` (one set of parameters, as
    :func:`generate_forward_dynamics`) and emit it as straight-line tensor code: each recorded operation one
    ``torch`` call with ``out=`` into a workspace register (a register reused once its value is dead),
    a product used once fused into the following ``addcmul`` / ``add(alpha=)`` as the kernels do."""
    t0 = time.perf_counter()
    out, _, _ = _trace(model, viscous, coulomb)
    source, operations, registers = _batched_source(out, model.m)
    namespace = {
        "mul": torch.mul, "add": torch.add, "sub": torch.sub, "addcmul": torch.addcmul, "neg": torch.neg,
        "rsqrt": torch.rsqrt, "cos": torch.cos, "sin": torch.sin, "sign": torch.sign,
    }  # fmt: skip
    exec(compile(source, f"<SerialArm batched forward dynamics, {model.m} joints>", "exec"), namespace)
    return BatchedDynamics(namespace["acc"], source, operations, registers, time.perf_counter() - t0)
