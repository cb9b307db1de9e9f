"""The learner's per-sample fast path (spec §2.2 steps 1-2 and the RLS step of §2.6 for one sample).

What it holds:

- :class:`SampleArrays`: the learner's tensors as NumPy views on the CPU (else the tensors themselves),
  cached per structure, so that a sample's small operations skip torch's per-call cost;
- :meth:`FastPathMixin._evaluate`: md_j² (the distance criterion of §2.2 step 1) and the rule-major
  regressor Φ(x) of eq. (3) of one sample in those arrays;
- :class:`SampleBuffers`: the common path's buffers (recursive mode, first-order unnormalised
  consequents, CPU floats): the temporaries of ``_evaluate`` and of the RLS step written into them;
- the entry of one sample as Python floats (:meth:`FastPathMixin._fast_sample`, ``_fast_lists``: the
  validation of ``GFNNLearner._as_sample`` in fewer calls) and the "exponential" schedule inline
  (:meth:`FastPathMixin._thresholds_now`, the same floats as :data:`~afnc_torch.learning.config.SCHEDULES`).

The reference each must equal bit for bit: the learner's tensor path (``_use_numpy = False``,
``_fast_common = False``: ``_as_sample``, :meth:`GFNNLearner.thresholds`, ``rls_update_``), and for the
regressor the network's :func:`~afnc_torch.network.regressor_terms` (torch) and
:func:`~afnc_torch.network.regressor_cpu` (its NumPy variant, which the window regressor calls).
Tests: ``tests/test_learner_fast_path.py`` (``SampleBuffers.evaluate`` against ``_evaluate`` on random
shapes, ``_evaluate``'s tensor form against ``regressor_terms``, the RLS buffers, the inline schedule,
whole streams and a recorded closed loop with the fast path off and on, all bit for bit),
``tests/test_loop_fast_paths.py`` and ``tests/test_fast_paths.py`` (``_evaluate`` against the broadcast
product and eq. (3) written out in floats), ``tests/test_learning.py``
(``test_numpy_fast_path_equals_torch_path``).

Why ``_evaluate`` is its own copy of the regressor and does not call ``regressor_terms``/``regressor_cpu``:
the learner needs md² (for J and md_min) from the same evaluation as Φ, and those return Φ only; and its
NumPy form takes the sum over the inputs and exp in NumPy (one sample: a few NumPy calls, cheaper than
torch's), whose rounding is not torch's (measured: about 0.5 % of exp values and half of 7-term sums
differ in the last bit), so ``regressor_cpu`` (torch's sum and exp) would change the bits of every
recorded run; the tensor form is the arithmetic of ``regressor_terms`` with md² kept (tested equal).
``SampleBuffers.evaluate`` is the same operations as ``_evaluate``'s NumPy form in preallocated buffers
(``out=``).

``FastPathMixin`` is a mixin of :class:`~afnc_torch.learning.learner.GFNNLearner` (the class is split
to keep each file short; the methods read the learner's ``model``, ``config``, ``P``, ``_x``, ``_t``
and its caches, set in ``GFNNLearner.__init__``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..linalg import RLSWork
from .config import SCHEDULES

__all__ = ["FastPathMixin", "SampleArrays", "SampleBuffers", "tensor_of"]

# the registry's own "exponential" (a user who replaces the registry entry gets SCHEDULES' function)
_EXPONENTIAL = SCHEDULES["exponential"]


def tensor_of(values: list[float]) -> Tensor:
    """A float64 CPU tensor of a list of Python floats (exact: the learner's list samples, see
    ``GFNNLearner._fast_lists``)."""
    return torch.tensor(values, dtype=torch.float64)


class SampleArrays(NamedTuple):
    """The learner's per-sample state (``FastPathMixin._arrays``): ``key`` the tensors' pointers it was
    made from, ``xp`` the array module, the network's input offset and scale, centres and widths (u, r),
    the weight as (u*p, s), the covariance P, the sample store X, T and a terms buffer."""

    key: tuple
    xp: Any  # numpy (views of CPU tensors) or torch
    off: Any
    sc: Any
    C: Any
    S: Any
    W: Any  # (u*p, s) view of the weight
    P: Any
    Xw: Any
    Tw: Any
    terms: Any  # buffer [1, x_1..x_r]


_add_reduce, _divide, _exp, _multiply, _negative, _subtract = (
    np.add.reduce, np.divide, np.exp, np.multiply, np.negative, np.subtract)


class SampleBuffers:
    """Buffers of the learner's common path (recursive mode, NumPy views on the CPU, first-order and
    unnormalised consequents) for one :class:`SampleArrays` (one structure and one set of tensors): the
    temporaries of :meth:`GFNNLearner._evaluate` and of the RLS step written into them (``out=``), in the
    layout NumPy allocates (C-contiguous), so the same ufuncs and reductions give the same bits.

    Shapes: u rules, r inputs, p = r + 1 terms, s outputs; ``Phi`` (u*p,) is a flat view of ``Phi2``
    (u, p); ``xn`` (r,) is a view of ``terms`` (p,) = [1, xn]."""

    __slots__ = ("A", "terms", "xn", "D", "md2", "neg", "phi", "phicol", "Phi2", "Phi", "res", "rls")

    def __init__(self, A: SampleArrays, u: int, r: int, s: int) -> None:
        dt = A.C.dtype
        self.A = A
        self.terms = np.ones(r + 1, dtype=dt)
        self.xn = self.terms[1:]
        self.D = np.empty((u, r), dtype=dt)
        self.md2 = np.empty(u, dtype=dt)
        self.neg = np.empty(u, dtype=dt)
        self.phi = np.empty(u, dtype=dt)
        self.phicol = self.phi[:, None]  # (u, 1) view: phi[:, None] * terms is np.multiply.outer(phi, terms)
        self.Phi2 = np.empty((u, r + 1), dtype=dt)
        self.Phi = self.Phi2.reshape(-1)
        self.res = np.empty(s, dtype=dt)
        self.rls = RLSWork(u * (r + 1), s, dt)

    def evaluate(self, x, A: SampleArrays):
        """md_j^2 (u,) and Phi (u*p,) of one raw sample x (r,): :meth:`GFNNLearner._evaluate` (order 1,
        unnormalised, NumPy) in these buffers, the same operations in the same order."""
        xn, D, md2 = self.xn, self.D, self.md2
        # (out= passed by position: the same ufunc calls, without the keyword parsing)
        _divide(_subtract(x, A.off, xn), A.sc, xn)  # xn = (x - off) / sc, into terms[1:]
        _divide(_subtract(xn, A.C, D), A.S, D)  # d = (xn - C) / S
        _add_reduce(_multiply(D, D, D), 1, None, md2)  # (d * d).sum(1)
        _exp(_negative(md2, self.neg), self.phi)  # exp(-md2)
        _multiply(self.phicol, self.terms, self.Phi2)  # the outer product phi_j * terms
        return md2, self.Phi


class FastPathMixin:
    """The per-sample arrays, evaluation and float entry of :class:`GFNNLearner` (see the module)."""

    def _arrays(self) -> SampleArrays:
        """The per-sample state as arrays: numpy views of the tensors on the CPU (cheap small ops), else the
        tensors themselves. Cached until a tensor is replaced (structure edits, loads, ``.to()``)."""
        m = self.model
        P = self.P
        # direct dict access: nn.Module.__getattr__ is slow for a 1 kHz loop. Structure edits replace the
        # tensors (new pointers; the cached views keep the old storage alive, so no pointer is reused)
        key = (
            m._parameters["centers"].data_ptr(), m._buffers["widths"].data_ptr(),
            m._parameters["weight"].data_ptr(), self._x.data_ptr(), None if P is None else P.data_ptr(),
            self._use_numpy,
        )
        A = self._arrays_cache
        if A is not None and A.key == key:
            return A
        b, c = m._buffers, m._parameters["centers"]
        tensors = (b["input_offset"], b["input_scale"], c, m.sync_widths(),
                   m._parameters["weight"].detach().view(-1, m.out_features), P, self._x, self._t)
        if c.device.type == "cpu" and self._use_numpy:
            views = [None if v is None else v.detach().numpy() for v in tensors]
            A = SampleArrays(key, np, *views, np.ones(m.num_terms, dtype=views[0].dtype))
        else:
            A = SampleArrays(key, torch, *tensors, tensors[0].new_ones(m.num_terms))
        self._arrays_cache = A
        return A

    def _evaluate(self, x, A: SampleArrays):
        """md_j^2 (u,) and the rule-major regressor Phi(x) (u*p,) of one raw sample x (r,), as
        GFNN.regressor computes them, in the arrays of A (numpy on the CPU)."""
        m = self.model
        xn = (x - A.off) / A.sc
        d = (xn - A.C) / A.S
        md2 = (d * d).sum(1)
        phi = A.xp.exp(-md2)
        if m.normalize:
            phi = phi / max(float(phi.sum()), torch.finfo(m.centers.dtype).tiny)
        if m.order == 1:
            A.terms[1:] = xn
            if A.xp is np:  # (the same products as the broadcast, by one ufunc call)
                return md2, np.multiply.outer(phi, A.terms).reshape(-1)
            return md2, (phi[:, None] * A.terms[None, :]).reshape(-1)
        return md2, phi

    def _fast_sample(self, x: Any, t: Any) -> tuple[list[float], list[float]] | None:
        """x and t as lists of floats where both are CPU tensors of the network's (float) dtype, without
        grad, of shapes (r,) and (s,), and finite (what :meth:`_as_sample` checks, in fewer calls; the
        sample is then x and t themselves, as :meth:`_as_sample` returns them); else None (the general
        path, which raises the errors: nothing is changed before)."""
        if type(x) is list and type(t) is list:  # (Python floats: a float64 network's own values)
            return self._fast_lists(x, t)
        if not (isinstance(x, Tensor) and isinstance(t, Tensor)):
            return None
        m = self.model
        c = m._parameters["centers"]
        dt = c.dtype
        if (x.dtype is not dt or t.dtype is not dt or not (x.is_cpu and t.is_cpu and c.is_cpu)
                or x.requires_grad or t.requires_grad or (dt is not torch.float64 and dt is not torch.float32)
                or x.shape != (m.in_features,) or t.shape != (m.out_features,)):
            return None
        xl, tl = x.tolist(), t.tolist()
        # all finite iff their sum is (a NaN or inf makes the sum NaN or inf); a sum that overflows from
        # finite values only sends the sample to the general path, whose check is exact
        s = sum(xl, sum(tl))
        if s - s != 0.0:
            return None
        return xl, tl

    def _fast_lists(self, x: list, t: list) -> tuple[list[float], list[float]] | None:
        """:meth:`_fast_sample` for x and t given as lists of Python floats (a caller that computed the
        sample in floats, as the AFNC's float path does), for a float64 network on the CPU: the same
        values as the tensors ``torch.tensor(x, dtype=float64)`` would hold (float64 is exact for them),
        checked for length and finiteness as :meth:`_as_sample` checks them; else None (the general path,
        which converts them and raises its errors). Only lists of ``float`` (no ints, bools or strings:
        those take the general path's conversion)."""
        m = self.model
        c = m._parameters["centers"]
        if (c.dtype is not torch.float64 or not c.is_cpu or len(x) != m.in_features
                or len(t) != m.out_features):
            return None
        for v in x:
            if type(v) is not float:
                return None
        for v in t:
            if type(v) is not float:
                return None
        s = sum(x, sum(t))  # (finite iff the sum is, as in _fast_sample; an overflow takes the general path)
        if s - s != 0.0:
            return None
        return x, t

    def _thresholds_now(self, k: int) -> tuple[float, float, float]:
        """:meth:`thresholds` (k), the "exponential" schedule inline with d_max and d_min kept while ε_min
        and ε_max stay (the same floats: the same expressions on the same values)."""
        cfg = self.config
        if cfg.schedule != "exponential" or SCHEDULES["exponential"] is not _EXPONENTIAL:
            return self.thresholds(k)
        e1, e2 = cfg.eps_min, cfg.eps_max
        d = self._d_cache
        if d is None or d[0] != e1 or d[1] != e2:
            d = self._d_cache = (e1, e2, cfg.d_max, cfg.d_min)
        return max(cfg.e_max * cfg.beta**k, cfg.e_min), max(d[2] * cfg.gamma**k, d[3]), cfg.k_w

    def _fast_buffers(self, A: SampleArrays) -> SampleBuffers | None:
        """The :class:`SampleBuffers` of A (made once per A: after each structure edit), or None where A
        holds tensors (not NumPy views) or the store's dtype is not the network's."""
        F = self._fast_cache
        if F is None or F.A is not A:
            if A.xp is not np or A.Xw.dtype != A.C.dtype or A.Tw.dtype != A.C.dtype:
                return None
            m = self.model
            F = self._fast_cache = SampleBuffers(A, A.C.shape[0], m.in_features, m.out_features)
        return F
