"""Desired trajectories with analytic derivatives, excitation signals and the paper's disturbance (sec. 5).

All three are sums of sines, so every derivative is analytic:
d^k/dt^k [A sin(w t + p)] = A w^k sin(w t + p + k pi/2).

- ``SumOfSines``: q(t) = offset + sum_k A_k sin(2 pi f_k t + p_k), per joint, optionally one set per arm
  (batched); ``SumOfSines.random`` draws excitation signals within position, velocity and acceleration
  bounds (guaranteed through the triangle inequality: sum |A| <= r, sum |A| w <= v, sum |A| w^2 <= a).
- ``EllipseTrajectory``: the paper's q_d1 = 1.5 sin(2 pi t), q_d2 = 0.7 cos(2 pi t) (an ellipse in the
  q1-q2 plane).
- ``Disturbance``: tau_d = A sin(2 pi f t + p), by default the paper's tau_d1 = 100 sin(2 pi t),
  tau_d2 = 50 sin(2 pi t) N m; ``Disturbance.none()`` for none; per-arm amplitude scale for Monte Carlo.

Time ``t``: a float or a tensor of any shape S. Unbatched signals give S + (m,); signals with B arms
broadcast S against (B,) (t of shape (), (B,) or (T, B)), giving broadcast(S, (B,)) + (m,).
Buffers are float64 by default; results take a floating tensor ``t``'s dtype (or the buffers' dtype).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["SumOfSines", "EllipseTrajectory", "Disturbance"]

_TWO_PI = 2.0 * math.pi


def _tensor(value, name: str, dtype, device) -> Tensor:
    if isinstance(value, bool):
        raise TypeError(f"{name} must be a number, a sequence or a tensor, got bool")
    try:
        t = torch.as_tensor(value, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"{name} must be a number, a sequence or a tensor ({exc})") from None
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite")
    return t.detach().clone()


def _frequency_and_phase(frequency, phase, amp: Tensor, dtype, device) -> tuple[Tensor, Tensor]:
    """Frequency and phase as tensors broadcast to the amplitude's shape (copies); frequency >= 0."""
    freq, ph = _tensor(frequency, "frequency", dtype, device), _tensor(phase, "phase", dtype, device)
    try:
        freq = torch.broadcast_to(freq, amp.shape).clone()
        ph = torch.broadcast_to(ph, amp.shape).clone()
    except RuntimeError:
        raise ValueError(
            f"frequency {tuple(freq.shape)} and phase {tuple(ph.shape)} must broadcast to amplitude "
            f"{tuple(amp.shape)}"
        ) from None
    if bool((freq < 0).any()):
        raise ValueError("frequency must be non-negative")
    return freq, ph


def _time(t, like: Tensor) -> Tensor:
    if isinstance(t, bool) or not isinstance(t, (int, float, Tensor)):
        raise TypeError(f"t must be a float or a tensor, got {type(t).__name__}")
    if isinstance(t, Tensor):
        if not t.is_floating_point():
            t = t.to(like.dtype)
        return t.to(device=like.device)
    return torch.tensor(float(t), dtype=like.dtype, device=like.device)


class SumOfSines(nn.Module):
    """q(t) = offset + sum_k amplitude_k sin(2 pi frequency_k t + phase_k), per output, batched.

    Args:
        amplitude: (K, m) or (B, K, m) (K terms, m outputs, optionally B arms).
        frequency: in Hz, broadcastable to ``amplitude``; non-negative.
        phase: in radians, broadcastable to ``amplitude``.
        offset: (m,) or (B, m), broadcastable to the output.
        dtype, device: of the buffers (default float64, CPU).

    Buffers: ``amplitude``, ``frequency``, ``phase`` (all the shape of ``amplitude``), ``offset`` ([B,] m).
    """

    def __init__(self, amplitude, frequency, phase=0.0, offset=0.0, *, dtype=torch.float64, device=None):
        super().__init__()
        amp = _tensor(amplitude, "amplitude", dtype, device)
        if amp.dim() not in (2, 3) or amp.shape[-1] < 1 or amp.shape[-2] < 1:
            raise ValueError(f"amplitude must have shape (K, m) or (B, K, m), got {tuple(amp.shape)}")
        freq, ph = _frequency_and_phase(frequency, phase, amp, dtype, device)
        off = _tensor(offset, "offset", dtype, device)
        out_shape = amp.shape[:-2] + amp.shape[-1:]
        try:
            off = torch.broadcast_to(off, out_shape).clone()
        except RuntimeError:
            raise ValueError(f"offset {tuple(off.shape)} must broadcast to {tuple(out_shape)}") from None
        self.register_buffer("amplitude", amp)
        self.register_buffer("frequency", freq)
        self.register_buffer("phase", ph)
        self.register_buffer("offset", off)

    @property
    def m(self) -> int:
        """Number of outputs."""
        return self.amplitude.shape[-1]

    @property
    def batch_size(self) -> int | None:
        """B for a batched signal, None otherwise."""
        return self.amplitude.shape[0] if self.amplitude.dim() == 3 else None

    def derivatives(self, t, order: int = 2) -> list[Tensor]:
        """[q, q', ..., q^(order)] at time ``t``, each broadcast(t.shape, [B]) + (m,) (see module doc)."""
        if isinstance(order, bool) or not isinstance(order, int) or order < 0:
            raise ValueError(f"order must be a non-negative int, got {order!r}")
        tt = _time(t, self.amplitude)
        dtype = tt.dtype
        amp, omega = self.amplitude.to(dtype), self.frequency.to(dtype) * _TWO_PI
        phase, offset = self.phase.to(dtype), self.offset.to(dtype)
        if self.batch_size is not None and tt.dim() > 0 and tt.shape[-1] not in (1, self.batch_size):
            raise ValueError(
                f"t of shape {tuple(tt.shape)} does not broadcast against the {self.batch_size} arms"
            )
        arg = omega * tt[..., None, None] + phase  # (..., [B,] K, m)
        s, c = torch.sin(arg), torch.cos(arg)
        cycle = (s, c, -s, -c)
        out = []
        weight = amp
        for k in range(order + 1):
            value = (weight * cycle[k % 4]).sum(-2)
            out.append(value + offset if k == 0 else value)
            weight = weight * omega
        return out

    def forward(self, t, order: int = 2) -> tuple[Tensor, ...]:
        """(q, q', ..., q^(order)) at time ``t``; see ``derivatives``."""
        return tuple(self.derivatives(t, order))

    def bounds(self) -> tuple[Tensor, Tensor, Tensor]:
        """Guaranteed bounds ([B,] m) on |q - offset|, |q'| and |q''|: sum |A|, sum |A| w, sum |A| w^2."""
        a, w = self.amplitude.abs(), self.frequency * _TWO_PI
        return a.sum(-2), (a * w).sum(-2), (a * w * w).sum(-2)

    @classmethod
    def random(
        cls,
        batch: int,
        m: int = 2,
        *,
        terms: int = 3,
        position: float | Sequence | Tensor = 1.0,
        center: float | Sequence | Tensor = 0.0,
        velocity: float | Sequence | Tensor = 3.0,
        acceleration: float | Sequence | Tensor = 20.0,
        frequency: tuple[float, float] = (0.1, 1.5),
        generator: torch.Generator | None = None,
        dtype=torch.float64,
        device=None,
    ) -> SumOfSines:
        """Random excitation: B signals of ``terms`` sines per output within the given bounds.

        Args:
            batch: B, the number of signals (one per arm).
            m: outputs per signal.
            terms: K sines per output; frequencies uniform in ``frequency`` (Hz), phases uniform in [0, 2 pi).
            position: half-range r (float or (m,)): |q - center| <= r.
            center: the position range's centre (float or (m,)), the signals' offset.
            velocity, acceleration: bounds on |q'| and |q''| (float or (m,)), positive.
            generator: torch.Generator for reproducible draws.

        The amplitudes (uniform in [0.2, 1], then scaled per signal and output by the largest factor that
        keeps all three sums within their bounds) make the bounds hold for all t.
        """
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive int, got {batch!r}")
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"m must be a positive int, got {m!r}")
        if isinstance(terms, bool) or not isinstance(terms, int) or terms < 1:
            raise ValueError(f"terms must be a positive int, got {terms!r}")
        f_lo, f_hi = (float(v) for v in frequency)
        if not 0 < f_lo <= f_hi or not math.isfinite(f_hi):
            raise ValueError(f"frequency must be a range 0 < low <= high, got {frequency}")
        half = torch.broadcast_to(_tensor(position, "position", dtype, device), (m,))
        center = torch.broadcast_to(_tensor(center, "center", dtype, device), (m,))
        vel = torch.broadcast_to(_tensor(velocity, "velocity", dtype, device), (m,))
        acc = torch.broadcast_to(_tensor(acceleration, "acceleration", dtype, device), (m,))
        for name, v in (("position half-range", half), ("velocity", vel), ("acceleration", acc)):
            if not bool((v > 0).all()):
                raise ValueError(f"{name} bounds must be positive, got {v.tolist()}")
        shape = (batch, terms, m)
        kw = dict(generator=generator, dtype=dtype, device=device)
        freq = f_lo + (f_hi - f_lo) * torch.rand(shape, **kw)
        phase = _TWO_PI * torch.rand(shape, **kw)
        raw = 0.2 + 0.8 * torch.rand(shape, **kw)
        w = _TWO_PI * freq
        scale = torch.minimum(
            torch.minimum(half / raw.sum(-2), vel / (raw * w).sum(-2)), acc / (raw * w * w).sum(-2)
        )
        amp = raw * scale.unsqueeze(-2)
        return cls(amp, freq, phase, center.expand(batch, m), dtype=dtype, device=device)


class EllipseTrajectory(SumOfSines):
    """The paper's desired trajectory (sec. 5): q_d1 = A1 sin(2 pi f t), q_d2 = A2 cos(2 pi f t).

    Defaults A = (1.5, 0.7) rad, f = 1 Hz. Call it for (q_d, qd_d, qdd_d) (each (..., 2)) or use
    ``derivatives(t, order)`` for higher derivatives.
    """

    def __init__(self, amplitude=(1.5, 0.7), frequency: float = 1.0, *, dtype=torch.float64, device=None):
        amp = _tensor(amplitude, "amplitude", dtype, device)
        if amp.shape != (2,):
            raise ValueError(f"amplitude must be a pair (A1, A2), got shape {tuple(amp.shape)}")
        super().__init__(amp.reshape(1, 2), frequency, [[0.0, math.pi / 2]], dtype=dtype, device=device)


class Disturbance(nn.Module):
    """Disturbance torque tau_d = scale * amplitude * sin(2 pi frequency t + phase) (sec. 5).

    Defaults are the paper's: tau_d1 = 100 sin(2 pi t), tau_d2 = 50 sin(2 pi t) N m.

    Args:
        amplitude: (m,) or (B, m) in N m.
        frequency: Hz, broadcastable to ``amplitude``.
        phase: radians, broadcastable to ``amplitude``.
        scale: float or (B,) factor on the amplitude (e.g. 0..1.5 per arm for Monte Carlo).

    ``forward(t, state=None)``: t float, () or (B,) -> (m,) or (B, m) (dtype of ``state``, else of a
    floating ``t``, else float64). State independent (``depends_on_state = False``), so the arm's fused
    step can use it.
    """

    depends_on_state = False

    def __init__(
        self,
        amplitude=(100.0, 50.0),
        frequency=1.0,
        phase=0.0,
        *,
        scale=1.0,
        dtype=torch.float64,
        device=None,
    ):
        super().__init__()
        amp = _tensor(amplitude, "amplitude", dtype, device)
        if amp.dim() not in (1, 2):
            raise ValueError(f"amplitude must have shape (m,) or (B, m), got {tuple(amp.shape)}")
        sc = _tensor(scale, "scale", dtype, device)
        if sc.dim() > 1:
            raise ValueError(f"scale must be a float or have shape (B,), got {tuple(sc.shape)}")
        if sc.dim() == 1:
            amp = amp * sc.unsqueeze(-1)
        else:
            amp = amp * sc
        freq, ph = _frequency_and_phase(frequency, phase, amp, dtype, device)
        self.register_buffer("amplitude", amp.contiguous())
        self.register_buffer("frequency", freq)
        self.register_buffer("phase", ph)
        self._floats = None

    @classmethod
    def none(cls, m: int = 2, *, dtype=torch.float64, device=None) -> Disturbance:
        """No disturbance: zero amplitude for m outputs."""
        return cls([0.0] * m, 0.0, dtype=dtype, device=device)

    @property
    def m(self) -> int:
        return self.amplitude.shape[-1]

    @property
    def batch_size(self) -> int | None:
        return self.amplitude.shape[0] if self.amplitude.dim() == 2 else None

    def forward(self, t, state: Tensor | None = None) -> Tensor:
        like = self.amplitude
        if state is not None:
            like = state
        elif isinstance(t, Tensor) and t.is_floating_point():
            like = t
        tt = _time(t, like).to(like.dtype)
        if tt.dim() > 1:
            raise ValueError(f"t must be a float or have shape (B,), got {tuple(tt.shape)}")
        amp = self.amplitude.to(like.dtype)
        arg = (self.frequency.to(like.dtype) * _TWO_PI) * tt.unsqueeze(-1) + self.phase.to(like.dtype)
        return amp * torch.sin(arg)

    def float_terms(self) -> list[tuple[float, float, float]]:
        """The model as Python floats, one (amplitude, 2 pi frequency, phase) per output: tau_d_i(t) =
        a_i sin(w_i t + p_i). Needs an unbatched disturbance (B in (None, 1))."""
        if self.batch_size not in (None, 1):
            raise ValueError(
                f"evaluate_float needs an unbatched disturbance, this one has B = {self.batch_size}"
            )
        amp, freq, phase = self.amplitude, self.frequency, self.phase
        # cached while the buffers are the same objects at the same versions (the cache holds them, so an
        # address cannot be reused by a new tensor)
        key = (amp, amp._version, freq, freq._version, phase, phase._version)
        cached = self._floats
        stale = cached is None or any(
            a is not b if isinstance(a, Tensor) else a != b for a, b in zip(cached[0], key)
        )
        if stale:
            rows = [x.reshape(-1).tolist() for x in (amp, freq, phase)]
            self._floats = cached = (key, [(a, _TWO_PI * f, p) for a, f, p in zip(*rows)])
        return cached[1]

    def evaluate_float(self, *times: float) -> list[list[float]]:
        """tau_d at each of ``times`` for one arm, in Python floats (the arm's single-arm fast path).

        Returns one list of m floats per time. Needs an unbatched disturbance (B in (None, 1)).
        """
        terms = self.float_terms()
        sin = math.sin
        return [[a * sin(w * t + p) for a, w, p in terms] for t in times]
