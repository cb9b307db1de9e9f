"""The learner's stored samples and what is computed over them (spec §2.5, §2.6): the sample store (all
samples seen in batch mode, a ring window of ``window`` samples in recursive mode), the window regressor
Φ (n, u·p) of eq. (3) over those samples, kept across samples and edited by rows and columns, the
forgetting weights of the window and the refit of W and P after a structure edit (``rls_refit``).

The window regressor's reference is the network's :meth:`~afnc_torch.network.gfnn.GFNN.regressor`: every
row and column is computed by :func:`~afnc_torch.network.regressor_terms` or its NumPy variant
:func:`~afnc_torch.network.regressor_cpu` (the same bits), so the kept Φ equals a recomputation bit
for bit (``tests/test_fast_paths.py::test_partial_regressors_equal_the_full_regressor_bit_for_bit``,
``tests/test_loop_fast_paths.py``). The refit's NumPy steps (``_fast_edits``) equal its torch steps
(``tests/test_loop_fast_paths.py``).

:meth:`WindowMixin.window_data`, :meth:`WindowMixin.window_regressor` and
:meth:`WindowMixin.window_weights` are the interface of the AFNC's model gate
(:mod:`afnc_torch.control.afnc`).

``WindowMixin`` is a mixin of :class:`~afnc_torch.learning.learner.GFNNLearner` (the class is split to
keep each file short; the methods read the learner's ``model``, ``config``, ``num_seen``, ``P``, the
store ``_x``, ``_t``, ``_count``, ``_pos`` and the kept regressor ``_phi_window``, set in
``GFNNLearner.__init__``, and its ``_arrays`` of :class:`~afnc_torch.learning.fast.FastPathMixin`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from ..network import MATMUL_PAIRS, regressor_cpu, regressor_terms
from .fast import SampleArrays

__all__ = ["WindowMixin"]


def _snapshot(tensors: Sequence[Tensor]) -> tuple:
    """The values of tensors, to tell later whether they changed without a version bump (an edit through
    ``.data``): for contiguous CPU floats a NumPy view of the tensor and its bytes now (cheap to compare),
    else a clone. Compare with :func:`_snapshot_same` only while the tensors are the same objects with the
    same storage (the caller's key)."""
    out = []
    for t in tensors:
        if t.is_cpu and t.dtype in (torch.float32, torch.float64) and t.is_contiguous():
            v = t.detach().numpy()
            out.append((v, v.tobytes()))
        else:
            out.append((None, t.detach().clone()))
    return tuple(out)


def _snapshot_same(snap: tuple, tensors: Sequence[Tensor]) -> bool:
    """Whether tensors hold the values of their :func:`_snapshot` (bit for bit for the viewed ones)."""
    for (view, value), t in zip(snap, tensors):
        if view is not None:
            if view.tobytes() != value:
                return False
        elif not torch.equal(value, t.detach()):
            return False
    return True



class WindowMixin:
    """The sample store, the kept window regressor and the refit of :class:`GFNNLearner` (see the module)."""

    def _store(self, x: Tensor, t: Tensor, A: SampleArrays | None = None) -> None:
        if self.config.consequents == "recursive":
            if A is not None:  # numpy views of the window on the CPU (the fast path); x, t numpy too
                A.Xw[self._pos] = x
                A.Tw[self._pos] = t
            else:
                self._x[self._pos] = x
                self._t[self._pos] = t
            self._pos = (self._pos + 1) % self.config.window
            self._count = min(self._count + 1, self.config.window)
            return
        if self._count == self._x.shape[0]:
            cap = max(64, 2 * self._count)
            nx = self._x.new_empty(cap, self._x.shape[1])
            nt = self._t.new_empty(cap, self._t.shape[1])
            nx[: self._count] = self._x[: self._count]
            nt[: self._count] = self._t[: self._count]
            self._x, self._t = nx, nt
        self._x[self._count] = x
        self._t[self._count] = t
        self._count += 1

    def window_data(self) -> tuple[Tensor, Tensor]:
        """The stored samples (all seen, or the window), X (n, r) and T (n, s), in slot order: views of the
        store, not copies (read only).

        The interface of the AFNC's model gate (:mod:`afnc_torch.control.afnc`), with
        :meth:`window_regressor` (its rows are these samples) and :meth:`window_weights`; n is the stored
        count (at most ``window`` in recursive mode), r, s the network's inputs and outputs."""
        return self._x[: self._count], self._t[: self._count]

    # The window regressor Phi (n, u*p) of the stored samples is kept across samples: row i belongs to
    # stored slot i, so a new sample makes one row stale (recomputed when Phi is next read), and the
    # learner's own structure edits update the columns they touch (a width change: rule J's columns; an
    # added rule: its columns appended; removed rules: their columns dropped). Every row and column is
    # computed by the arithmetic of GFNN.regressor, row by row and column by column as a full
    # recomputation computes it, so the kept Phi equals a recomputation bit for bit; anything else (an
    # edit by someone else, a load, new scaling, normalised firing) replaces the premise tensors or is
    # caught by the key and recomputes all of it.
    def _window_key(self) -> tuple:
        """What the kept Phi depends on besides the stored samples: the premise tensors (object,
        version, storage) and the sample store."""
        m = self.model
        b = m._buffers
        c, w, o, sc, x = m._parameters["centers"], b["widths"], b["input_offset"], b["input_scale"], self._x
        return ((c, c._version, c.data_ptr()), (w, w._version, w.data_ptr()), (o, o._version, o.data_ptr()),
                (sc, sc._version, sc.data_ptr()), (x, x.data_ptr()))

    def _window_valid(self) -> bool:
        """Whether the kept Phi can be brought up to date (rules and scaling unchanged since, at most
        ``window - 1`` samples stored since in recursive mode; the stored slots intact)."""
        c = self._phi_window
        if c is None:
            return False
        key = self._window_key()
        if len(c[0]) != len(key) or not all(a[0] is b[0] and a[1:] == b[1:] for a, b in zip(c[0], key)):
            return False
        if not _snapshot_same(c[3], self._premises()):
            return False
        stale = self.num_seen - c[1]
        n = self._count
        if stale < 0 or stale >= n or c[2].shape[0] > n or self.model.normalize:
            return False
        if self.config.consequents != "recursive" and c[2].shape[0] + stale != n:
            return False
        return n * self.model.num_rules < MATMUL_PAIRS  # (the full computation's branch, row by row)

    def _part_regressor(self, rows: slice, rules: slice):
        """Phi of the stored samples ``rows`` (of the store ``_x``) for the rules ``rules``, as
        GFNN.regressor computes it: a NumPy array on CPU floats (the NumPy variant of the regressor: the
        same bits), else a tensor."""
        m = self.model
        b = m._buffers
        S = m.sync_widths()
        X = self._x
        if X.is_cpu and X.dtype in (torch.float32, torch.float64) and not m.normalize:
            A = self._arrays() if self._use_numpy else None  # (its NumPy views: no conversions per call)
            if A is None:
                A = SampleArrays(None, np, b["input_offset"].numpy(), b["input_scale"].numpy(),
                            m._parameters["centers"].detach().numpy(), S.numpy(), None, None, X.numpy(), None,
                            None)
            xn = (A.Xw[rows] - A.off) / A.sc
            return regressor_cpu(xn, A.C[rules], A.S[rules], m.order, as_numpy=True)
        off, sc = b["input_offset"], b["input_scale"]
        return regressor_terms((X[rows] - off) / sc, m._parameters["centers"][rules].detach(), S[rules],
                               m.order, m.normalize)

    @staticmethod
    def _write(Phi: Tensor, index, value) -> None:
        """Phi[index] = value (value a NumPy array from :meth:`_part_regressor`, or a tensor)."""
        if isinstance(value, np.ndarray):
            Phi.numpy()[index] = value  # (a copy either way; NumPy's is cheaper on a few rows)
        else:
            Phi[index] = value

    def _premises(self) -> tuple:
        m = self.model
        b = m._buffers
        return (m._parameters["centers"], b["widths"], b["input_offset"], b["input_scale"])

    def _window_set(self, seen: int, Phi: Tensor) -> None:
        """Keep Phi, current as of sample ``seen``, with its key and a copy of the premises' values (an edit
        that bypasses the version counters, e.g. through ``.data``, is caught by the values)."""
        self._phi_window = (self._window_key(), seen, Phi, _snapshot(self._premises()))

    def _window_keep(self, Phi: Tensor) -> None:
        self._window_set(self.num_seen, Phi)

    def window_regressor(self) -> Tensor:
        """Phi (n, u*p) of the stored samples for the current rules, rule-major (see the comment above:
        kept across samples, bit-identical to a recomputation of ``GFNN.regressor``).

        The interface of the AFNC's model gate, with :meth:`window_data`: row i is the regressor of stored
        sample i (X[i] of ``window_data()``), so ``T - Phi @ W.view(-1, s)`` is the window's residual
        (n, s) under weights W (u, p, s), p = r + 1 (order 1) or 1. The tensor is the learner's kept
        one: read it, do not write it."""
        m = self.model
        X = self.window_data()[0]
        if not self._window_valid():
            Phi = m.regressor(X)
            self._window_keep(Phi)
            return Phi
        _, seen, Phi, _ = self._phi_window
        stale = self.num_seen - seen
        if stale == 0:
            return Phi
        n = X.shape[0]
        if Phi.shape[0] < n:  # the store grew (appends only): new rows at the end, all stale
            grown = Phi.new_empty(n, Phi.shape[1])
            grown[: Phi.shape[0]] = Phi
            Phi = grown
        if self.config.consequents == "recursive":
            W = self.config.window
            last = (self._pos - 1) % W
        else:
            last = n - 1
        first = last - stale + 1
        everyone = slice(None)
        for a, b in ((first, last + 1),) if first >= 0 else ((0, last + 1), (n + first, n)):
            self._write(Phi, slice(a, b), self._part_regressor(slice(a, b), everyone))
        self._window_keep(Phi)
        return Phi

    def _update_window_rule(self, J: int) -> None:
        """After rule J's widths changed: its columns of the kept window regressor, recomputed (the same
        arithmetic as GFNN.regressor, so the result equals a full recomputation bit for bit)."""
        c = self._phi_window
        m = self.model
        if c is None or m.normalize:  # normalised: every column depends on every rule, recompute all
            self._phi_window = None
            return
        p = m.num_terms
        Phi = c[2]  # in place: no one else holds it (the ERR took a transposed copy)
        # (rows stored since Phi was last current, if any, are recomputed when it is read)
        self._write(Phi, (slice(None), slice(J * p, (J + 1) * p)),
                    self._part_regressor(slice(0, Phi.shape[0]), slice(J, J + 1)))
        self._window_set(c[1], Phi)

    def _window_added(self, valid: bool, num: int) -> None:
        """After the learner appended ``num`` rules: their columns of the kept Phi (``valid``: the kept Phi
        could be brought up to date before the edit)."""
        c = self._phi_window
        m = self.model
        if not valid or c is None or m.normalize or c[2].shape[0] * m.num_rules >= MATMUL_PAIRS:
            self._phi_window = None
            return
        Phi = c[2]
        new = self._part_regressor(slice(0, Phi.shape[0]), slice(m.num_rules - num, None))
        new = torch.from_numpy(new) if isinstance(new, np.ndarray) else new
        self._window_set(c[1], torch.cat([Phi, new], dim=1))

    def _window_removed(self, valid: bool, keep: Tensor) -> None:
        """After the learner removed the rules where ``keep`` (old u,) is False: their columns dropped."""
        c = self._phi_window
        m = self.model
        if not valid or c is None or m.normalize:
            self._phi_window = None
            return
        Phi = c[2]
        Phi = Phi.view(Phi.shape[0], keep.shape[0], -1)[:, keep].flatten(1)
        self._window_set(c[1], Phi)

    def window_weights(self) -> Tensor:
        """forgetting^age (n,) of the stored samples in slot order (recursive mode: age 0 for the newest, at
        slot ``pos - 1`` of the ring; n = the stored count): how the recursion weighs each of them now.
        Part of the model gate's interface (see :meth:`window_data`), aligned with its rows."""
        X, _ = self.window_data()
        n = X.shape[0]
        # the weights are a function of these values alone: the last result is kept for them, and a copy of
        # it returned (a structure edit's refit and the AFNC's model gate read them at the same sample; the
        # same operations on the same values would give the same bits)
        key = (self._pos, n, self.config.window, self.config.forgetting, X.dtype, X.device)
        kept = self.__dict__.get("_weights_kept")
        if kept is not None and kept[0] == key:
            return kept[1].clone()
        age = (self._pos - 1 - torch.arange(n, device=X.device)).remainder(self.config.window)
        lam = torch.full((n,), self.config.forgetting, dtype=X.dtype, device=X.device)
        out = torch.pow(lam, age.to(X.dtype))
        self.__dict__["_weights_kept"] = (key, out.clone())
        return out

    def _refit_window(self) -> None:
        """After a structure edit (``rls_refit``): W and P from the regularised least squares over the window,
        W = (ΦᵀΛΦ + I/p0)⁻¹ ΦᵀΛT, P = (ΦᵀΛΦ + I/p0)⁻¹, Λ = diag(forgetting^age) (``refit_weights``
        "forgetting"; I for "uniform" or no forgetting): as RLS from W = 0, P = p0·I over the window gives
        (whose prior term would have decayed to forgetting^n / p0; kept at 1/p0, a fresh unknown's)."""
        m = self.model
        X, T = self.window_data()
        Phi = self.window_regressor()
        if self.config.forgetting < 1.0 and self.config.refit_weights == "forgetting":
            # the samples weighted as the RLS's forgetting weighs them, so a refit does not bring back what
            # the recursion had forgotten (issue 11)
            wts = self.window_weights()
            G = (Phi * wts[:, None]).T @ Phi
            T = wts[:, None] * T
        else:
            G = Phi.T @ Phi
        cpu = (self._fast_edits and G.is_cpu and G.dtype in (torch.float32, torch.float64)
               and not G.requires_grad)
        if cpu:  # the elementwise steps in NumPy (the same IEEE operations), on tensors of torch's allocation
            G.numpy().reshape(-1)[:: G.shape[0] + 1] += 1.0 / self.config.rls_p0
        else:
            G.diagonal().add_(1.0 / self.config.rls_p0)
        L, info = torch.linalg.cholesky_ex(G)
        if int(info) == 0:
            P = torch.cholesky_inverse(L)
        else:  # numerically indefinite (huge raw inputs): the pseudo-inverse
            P = torch.linalg.pinv(G, hermitian=True)
        if cpu and (P.is_contiguous() or P.t().is_contiguous()):
            # (in P's own layout: cholesky_inverse gives column-major, and torch's P + P.T follows its first
            # operand's layout, which the later products, torch's and NumPy's, see; tested)
            Q = torch.empty_like(P)
            Pn, Qn = P.numpy(), Q.numpy()
            np.add(Pn, Pn.T, out=Qn)
            np.divide(Qn, 2, out=Qn)
            P = Q
        else:
            P = (P + P.T) / 2
        W = P @ (Phi.T @ T)
        old = self.P
        if (cpu and old is not None and old.shape == P.shape and old.dtype == P.dtype and old.is_cpu
                and old.stride() == P.stride() and (old.is_contiguous() or old.t().is_contiguous())):
            old.copy_(P)  # (in place, in the same layout: the learner's NumPy views of P stay valid)
        else:
            self.P = P
        m.weight.data.copy_(W.view(m.num_rules, m.num_terms, m.out_features))
