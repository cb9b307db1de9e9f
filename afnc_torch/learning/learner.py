"""The G-FNN learning algorithm: online structure and parameter learning (spec section 2).

:class:`GFNNLearner` takes one sample (x_k, t_k) at a time (:meth:`GFNNLearner.observe`) and edits a
:class:`~afnc_torch.network.gfnn.GFNN` in place: it adds rules (case A, §2.3), removes duplicate centres and
insignificant rules (§2.5, by the error reduction ratio), shrinks widths (case C, §2.4) and updates the
consequents after every sample (§2.6) by least squares over all samples seen (``consequents="batch"``,
the reference semantics) or by recursive least squares with a forgetting factor and a sliding ERR
window (``consequents="recursive"``, bounded cost per sample for online control).

Everything is configured by :class:`~afnc_torch.learning.config.GFNNConfig`; the threshold schedules
(§2.2 step 3) and the width rules of new rules (§2.3) are small registries, ``SCHEDULES`` and
``WIDTH_RULES`` (all in :mod:`afnc_torch.learning.config`); what each sample did is a
:class:`~afnc_torch.learning.records.StepRecord`.

This module holds the algorithm: the per-sample cases A-D (§2.2), the first rule (§2.1), a new rule
(§2.3), the width adjustment (§2.4), the ERR and pruning (§2.5), the consequents' updates (§2.6), the
learner's state. Two parts of the class live beside it as mixins (to keep each file short):
:class:`~afnc_torch.learning.window.WindowMixin` (the stored samples, the kept window regressor, the
refit after an edit; also the model gate's interface ``window_data``/``window_regressor``/
``window_weights``) and :class:`~afnc_torch.learning.fast.FastPathMixin` (the per-sample arrays,
evaluation and float entry of the common path, with the references they equal).

Structure learning works in the network's scaled input space (identity unless ``scale_inputs``, which
maps ``input_range`` onto [-1, 1] inside the network, spec §2.0): centres, widths, ``k_mf`` and
``k_overlap`` are in those units. The defaults reproduce the reference results of spec §4.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..linalg import ERR_METHODS, LSTSQ, err_cholesky_of, rls_grow, rls_shrink, rls_update_
from ..network import GFNN, ResizeEvent
from .config import SCHEDULES, WIDTH_RULES, GFNNConfig
from .fast import FastPathMixin, SampleArrays, SampleBuffers, tensor_of
from .records import CHURN_EDITS, CHURN_SPAN, STATE_VERSION, RuleChurnWarning, StepRecord
from .window import WindowMixin

__all__ = ["GFNNLearner"]

#: the sample index recorded for a rule whose widths never shrank (``GFNNConfig.width_every``)
_NEVER = -(1 << 62)

_subtract = np.subtract


class GFNNLearner(FastPathMixin, WindowMixin):
    """Online structure and parameter learning of a :class:`GFNN` (spec section 2).

    Args:
        model: the network to edit in place (any rule count, typically zero).
        config: a :class:`GFNNConfig`.
        warn_churn: warn once (:class:`RuleChurnWarning`) when pruning keeps removing what the error
            criterion adds; False for a learner whose rules come and go by design (the AFNC's).

    The learner registers a resize hook on the network, so the RLS covariance follows every structure
    edit, its own and anyone else's. Its state (samples seen, data or window, covariance, the resolved
    input range and n_samples) is in :meth:`state_dict`; load the network's state first, then the
    learner's, to resume bit-identically.
    """

    def __init__(self, model: GFNN, config: GFNNConfig | None = None, *, warn_churn: bool = True) -> None:
        if not isinstance(model, GFNN):
            raise TypeError(f"model must be a GFNN, got {type(model).__name__}")
        config = GFNNConfig() if config is None else config
        if not isinstance(config, GFNNConfig):
            raise TypeError(f"config must be a GFNNConfig, got {type(config).__name__}")
        config.validate()
        self.model = model
        self.config = dataclasses.replace(config)
        r, s = model.in_features, model.out_features
        if config.input_range is not None and len(config.input_range[0]) != r:
            raise ValueError(f"input_range has {len(config.input_range[0])} inputs, the model {r}")
        self.num_seen = 0
        self.n_samples = config.n_samples
        self.input_min: Tensor | None = None
        self.input_max: Tensor | None = None
        self._range_from_data = False  # fit() took the range (n_samples) from its data: later chunks
        self._n_from_data = False  # extend it (accumulate it)
        kw = self._kw()
        self._x = torch.empty(0, r, **kw)  # batch: all samples (capacity grows); recursive: ring window
        self._t = torch.empty(0, s, **kw)
        self._count = 0  # rows of _x in use
        self._pos = 0  # recursive: next ring slot
        self.P: Tensor | None = None
        self._arrays_cache: SampleArrays | None = None
        self._fast_cache: SampleBuffers | None = None  # the common path's buffers, for the arrays they name
        self._d_cache: tuple | None = None  # (eps_min, eps_max, d_max, d_min): see _thresholds_now
        self._phi_window: tuple | None = None  # (key, seen, Phi, premises): see window_regressor
        self._use_numpy = True  # the CPU fast path; tests switch it off to compare with the torch path
        # the structure edits' NumPy steps (the ERR's [H T] buffer, the refit's and the width edit's
        # elementwise steps): the same bits as the torch steps; tests switch it off to compare
        self._fast_edits = True
        # the common path of observe() (recursive mode, CPU): validation from the samples' floats and the
        # step in preallocated NumPy buffers (the same bits); tests switch it off to compare
        self._fast_common = True
        if config.consequents == "recursive":
            self._x = torch.zeros(config.window, r, **kw)
            self._t = torch.zeros(config.window, s, **kw)
            self.P = self._fresh_cov(model.num_rules)
        if config.input_range is not None:
            lo, hi = config.input_range
            self._set_range(torch.tensor(lo, **kw), torch.tensor(hi, **kw))
        self._shrunk_at = [_NEVER] * model.num_rules  # see _on_resize and _adjust_widths
        #: the mean square of the a-priori errors over the learner's memory (``width_evidence``; None
        #: before the first sample with rules)
        self.error_ms: float | None = None
        self._hook = model.register_resize_hook(self._on_resize)
        self._churn: list = []  # (k, added, removed) of the recent samples that edited rules: _note_churn
        self.churn_warned = False
        # False for a learner whose rules come and go by design (the AFNC's: it forgets within its
        # window and its record counts every edit): then no RuleChurnWarning
        self.warn_churn = bool(warn_churn)

    # ------------------------------------------------------------------ helpers
    def _kw(self) -> dict[str, Any]:
        return {"dtype": self.model.centers.dtype, "device": self.model.centers.device}

    def _fresh_cov(self, u: int) -> Tensor:
        M = u * self.model.num_terms
        P = torch.zeros(M, M, **self._kw())
        P.diagonal().fill_(self.config.rls_p0)
        return P

    def _on_resize(self, model: GFNN, event: ResizeEvent) -> None:
        # the sample of each rule's last width shrink (``width_every``), aligned with the rules
        if event.kind == "add":
            self._shrunk_at.extend([_NEVER] * event.num_added)
        elif event.kind == "remove":
            self._shrunk_at = [s for s, keep in zip(self._shrunk_at, event.keep.tolist()) if keep]
        else:
            self._shrunk_at = [_NEVER] * event.new_num_rules
        if self.P is None:
            return
        p = model.num_terms
        if event.kind == "add":
            self.P = rls_grow(self.P, event.num_added * p, self.config.rls_p0)
        elif event.kind == "remove":
            self.P = rls_shrink(self.P, event.keep.repeat_interleave(p).to(self.P.device))
        else:  # "load": every rule replaced; a learner state loaded afterwards brings its own P
            self.P = self._fresh_cov(event.new_num_rules)

    def close(self) -> None:
        """Detach from the network (remove the resize hook)."""
        self._hook.remove()

    def _set_range(self, lo: Tensor, hi: Tensor) -> None:
        self.input_min, self.input_max = lo, hi
        if self.config.scale_inputs and self.model.num_rules == 0:
            self.model.set_input_range(lo, hi)

    def _boundaries(self) -> tuple[Tensor, Tensor, Tensor]:
        """Boundary MFs in the network's space: centres at the scaled mins and maxs, widths half the range."""
        lo = self.model.scale_input(self.input_min)
        hi = self.model.scale_input(self.input_max)
        return lo, hi, (hi - lo) / 2

    def _as_sample(self, value: Any, n: int, name: str) -> Tensor:
        """One validated sample as a tensor (n,) of the network's dtype and device (a copy or a view)."""
        c = self.model._parameters["centers"]  # direct access: Module.__getattr__ is slow in a 1 kHz loop
        dtype = c.dtype
        if isinstance(value, Tensor):
            v = value.detach() if value.requires_grad else value  # (read only here: no alias is written)
            # (two CPU tensors share the device: no device objects built and compared in the loop)
            if v.dtype != dtype or not (v.is_cpu and c.is_cpu or v.device == c.device):
                v = v.to(dtype=dtype, device=c.device)
        else:
            try:
                arr = np.asarray(value, dtype=torch.empty(0, dtype=dtype).numpy().dtype)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} is not numeric: {exc}") from None
            v = torch.from_numpy(arr.copy()).to(c.device)
        if v.dim() == 0 and n == 1:
            v = v.reshape(1)
        if v.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {tuple(v.shape)}")
        if v.is_cpu:  # a few values: Python's test on the list is cheaper than a NumPy view and reduction
            finite = all(map(math.isfinite, v.tolist())) if n <= 64 else np.isfinite(v.numpy()).all()
        else:
            finite = torch.isfinite(v).all()
        if not bool(finite):
            raise ValueError(f"{name} contains NaN or inf")
        return v

    def thresholds(self, k: int) -> tuple[float, float, float]:
        """(k_e, k_d, k_w) in force at sample k under the configured schedule (spec §2.2 step 3)."""
        return SCHEDULES[self.config.schedule](self.config, k, self.n_samples)


    # ------------------------------------------------------------------ the algorithm
    def _first_rule(self, x: Tensor, t: Tensor) -> None:
        """Spec §2.1: the first rule from the boundaries, then its consequent by least squares."""
        cfg, m = self.config, self.model
        lo, hi, bw = self._boundaries()
        xn = m.scale_input(x)
        dl, dr = (xn - lo).abs(), (xn - hi).abs()
        snap = torch.minimum(dl, dr) <= cfg.k_mf
        left = dl <= dr
        c = torch.where(snap, torch.where(left, lo, hi), xn)
        w = torch.where(snap, bw, torch.maximum(dl, dr) / cfg.first_width_divisor).clamp_min(cfg.min_width)
        m.add_rules(c.unsqueeze(0), w.unsqueeze(0))
        if cfg.consequents == "recursive":  # RLS from W = 0, P = p0·I: LS over every sample seen, regularised
            self._fit_recursive(x, t, None, None)
            return
        phi = m.firing(x.unsqueeze(0))  # (1, 1)
        if cfg.first_rule_regressor == "reference" and m.order == 1:
            A = torch.cat([phi, xn.unsqueeze(0)], dim=1)
        else:
            A = m.regressor(x.unsqueeze(0))
        W = LSTSQ[cfg.lstsq](A, t.unsqueeze(0))
        m.weight.data.copy_(W.view(1, m.num_terms, m.out_features))

    def _new_rule(self, xn: Tensor) -> tuple[Tensor, Tensor]:
        """Spec §2.3: centre and widths of a new rule at scaled input xn (r,)."""
        cfg, m = self.config, self.model
        lo, hi, bw = self._boundaries()
        C = m.centers.tolist()
        S = m.widths.tolist()
        lo, hi, bw, xs = lo.tolist(), hi.tolist(), bw.tolist(), xn.tolist()
        width_rule = WIDTH_RULES[cfg.width_rule]
        c_new, w_new = [], []
        for i, xi in enumerate(xs):
            cand = [row[i] for row in C] + [lo[i], hi[i]]
            cw = [row[i] for row in S] + [bw[i], bw[i]]
            dist = [abs(xi - c) for c in cand]
            j = min(range(len(cand)), key=dist.__getitem__)  # first minimum: ties to the first
            if dist[j] <= cfg.k_mf:
                c_new.append(cand[j])
                w_new.append(cw[j])
            else:
                c_new.append(xi)
                w_new.append(max(width_rule(cfg, xi, cand, dist[j]), cfg.min_width))
        kw = self._kw()
        return torch.tensor(c_new, **kw), torch.tensor(w_new, **kw)


    def _err(self, *, underdetermined: bool) -> Tensor:
        """ERR (u, p, s) of every rule, term and output over the stored samples (spec §2.5)."""
        m = self.model
        X, T = self.window_data()
        u, p = m.num_rules, m.num_terms
        Phi = self.window_regressor()
        tol = self.config.err_tol
        if underdetermined:
            tol = max(tol, math.sqrt(torch.finfo(Phi.dtype).eps))
        n, s = Phi.shape[0], T.shape[1]
        if (self._fast_edits and self.config.err_method == "cholesky" and Phi.is_cpu
                and Phi.dtype in (torch.float32, torch.float64)
                and T.dtype == Phi.dtype and not Phi.requires_grad and n >= p * u + s):
            # [H T] in one buffer (torch's allocation, filled through NumPy): the values and layout of
            # err_cholesky's concatenation of the term-major copy of H and T, without the two copies
            A = Phi.new_empty(n, p * u + s)
            An = A.numpy()
            Hv = An[:, : p * u].reshape(n, p, u)  # (a view: the column axis split into (term, rule))
            np.copyto(Hv, Phi.numpy().reshape(n, u, p).transpose(0, 2, 1))
            An[:, p * u:] = T.numpy()
            err = err_cholesky_of(A, p * u, T, tol)
        else:
            # term-major columns t*u + j (GFNN.term_major_permutation), as a transposed copy of the cache
            H = Phi.view(-1, u, p).transpose(1, 2).reshape(-1, p * u)
            err = ERR_METHODS[self.config.err_method](H, T, tol=tol)  # (p*u, s), row t*u + j
        err = err.view(p, u, -1).transpose(0, 1)
        if underdetermined:
            err = torch.nan_to_num(err, nan=0.0)
        return err

    def _prune(self) -> int:
        """Spec §2.5: remove every rule with η_j < k_err, gated by u(r+1) <= N; none if all would go."""
        cfg, m = self.config, self.model
        u, p, s = m.num_rules, m.num_terms, m.out_features
        under = u * p > self._count
        if u == 0 or (under and not cfg.prune_underdetermined):
            return 0
        err = self._err(underdetermined=under)
        eta = err.reshape(u, p * s).square().sum(1).div(s * p).sqrt()  # NaN stays NaN: never pruned
        remove = eta < cfg.k_err
        if bool(remove.all()) or not bool(remove.any()):
            return 0
        valid = self._window_valid()
        n = m.remove_rules(remove)
        self._window_removed(valid, ~remove)
        return n

    def _adjust_widths(self, J: int, k_w: float) -> bool:
        """Spec §2.4: shrink rule J's widths where the ERR share B_iJ <= 1/r (all of them when u(r+1) > N,
        or for zero-order consequents, which have no per-input terms)."""
        cfg, m = self.config, self.model
        if cfg.width_every > 1 and self.num_seen - self._shrunk_at[J] < cfg.width_every:
            return False  # (``width_every``: this rule's widths shrank fewer samples ago)
        u, p, r = m.num_rules, m.num_terms, m.in_features
        if u * p <= self._count and m.order == 1:
            E = self._err(underdetermined=False)[J].abs().sum(1)  # (p,) E_t, t = 0..r
            B = E[1:] / E[1:].sum()
            mask = B <= 1.0 / r  # NaN compares False: no change
        else:
            mask = torch.ones(r, dtype=torch.bool, device=m.centers.device)
        if not bool(mask.any()):
            return False
        S = m.widths
        valid = self._window_valid()
        if self._fast_edits and S.is_cpu and S.dtype in (torch.float32, torch.float64) and S.is_contiguous():
            # the row in NumPy (the same products, maximum and selection), written back through torch (so
            # that the buffer's version counter moves: log_widths and every cache keyed on it follow)
            w = S.numpy()[J].copy()
            new = np.where(mask.numpy(), np.maximum(w * k_w, cfg.min_width), w)
            S[J] = torch.from_numpy(new)
            m.sync_widths()  # (log_widths follows now, as the original's re-read of m.widths made it)
            changed = bool((new != w).any())
        else:
            w = S[J].clone()
            S[J] = torch.where(mask, (w * k_w).clamp_min(cfg.min_width), w)
            changed = bool((S[J] != w).any())
        if changed:
            self._shrunk_at[J] = self.num_seen
            if valid:
                self._update_window_rule(J)
        return changed

    def _fit_batch(self) -> None:
        m = self.model
        X, T = self.window_data()
        W = LSTSQ[self.config.lstsq](m.regressor(X), T)
        m.weight.data.copy_(W.view(m.num_rules, m.num_terms, m.out_features))


    def _rls_trace_max(self, M: int) -> float:
        """The RLS bound on trace(P) for M unknowns: ``rls_trace_max``, or p0 times M."""
        cfg = self.config
        return cfg.rls_trace_max if cfg.rls_trace_max is not None else cfg.rls_p0 * M

    def _fit_recursive(self, xa, ta, Phi, A: SampleArrays | None, error=None) -> None:
        """One RLS step on sample (xa, ta); Phi its regressor (None: computed here), ``error`` the a-priori
        error ``ta - Phi @ W`` computed from that Phi and the current W (or None)."""
        if Phi is None:
            error = None
            A = self._arrays()
            if A.xp is np and isinstance(xa, Tensor):
                xa, ta = xa.numpy(), ta.numpy()
            _, Phi = self._evaluate(xa, A)
        rls_update_(A.W, A.P, Phi, ta, self.config.forgetting, self._rls_trace_max(Phi.shape[0]), error=error)

    def observe(self, x: Any, t: Any) -> StepRecord:
        """Learn from one sample (spec §2.1-2.6) and return what happened.

        Args:
            x: raw inputs (r,) (tensor, array or sequence). t: targets (s,) (a scalar when s = 1).

        Returns:
            A :class:`StepRecord`.

        Raises:
            ValueError: NaN, inf or a wrong shape in x or t; no input range known; "three_phase" without
                n_samples. Nothing is changed then.
        """
        fast = self._fast_sample(x, t) if self._fast_common else None
        if fast is None:
            x = self._as_sample(x, self.model.in_features, "x")
            t = self._as_sample(t, self.model.out_features, "t")
        if self.input_min is None:
            raise ValueError("the learner needs input_range (config) before observe(); fit() takes it "
                             "from its data (for a stream: GFNNConfig.stream(input_range))")
        if self.n_samples is None and self.config.schedule == "three_phase":
            raise ValueError('schedule "three_phase" needs n_samples (fit() takes it from the data; for a '
                             'stream: GFNNConfig.stream(input_range), the "exponential" schedule)')
        if torch.is_grad_enabled():  # the algorithm uses no autograd (the premises are Parameters)
            with torch.no_grad():
                return self._observe(x, t, fast)
        return self._observe(x, t, fast)


    def _observe(self, x: Tensor, t: Tensor, fast: tuple | None = None) -> StepRecord:
        """One sample (validated); ``fast`` the lists of :meth:`_fast_sample` (or None). x and t are tensors,
        or (with ``fast``) the lists themselves: then made tensors (of the same values) where a path
        needs them."""
        self._sync()
        cfg, m = self.config, self.model
        k = self.num_seen + 1
        k_e, k_d, k_w = self._thresholds_now(k)
        if type(x) is list and not (m._parameters["centers"].shape[0] and cfg.consequents == "recursive"
                                    and m.order == 1 and not m.normalize):
            x, t = tensor_of(x), tensor_of(t)  # (a path below that reads tensors)
        if m._parameters["centers"].shape[0] == 0:
            err = float(t.square().mean().sqrt())
            self.num_seen = k
            self._store(x, t)
            self._first_rule(x, t)
            return StepRecord(k, "first", err, math.inf, -1, k_e, k_d, k_w, m.num_rules, added=1)
        self.num_seen = k
        A = self._arrays()
        F = None
        if fast is not None and cfg.consequents == "recursive" and m.order == 1 and not m.normalize:
            F = self._fast_cache
            if F is None or F.A is not A:
                F = self._fast_buffers(A)
        if F is not None:
            # the common path: the sample written from its floats straight into its window row (the same
            # values as _store's copy), evaluated and fitted in the buffers of F (the same bits)
            pos = self._pos
            xa, ta = A.Xw[pos], A.Tw[pos]
            xa[:], ta[:] = fast
            self._pos = (pos + 1) % cfg.window
            self._count = min(self._count + 1, cfg.window)
            md2, Phi = F.evaluate(xa, A)
        else:
            if type(x) is list:  # (no buffers for this A: the tensors of the same values)
                x, t = tensor_of(x), tensor_of(t)
            npath = A.xp is np
            xa, ta = (x.numpy(), t.numpy()) if npath else (x, t)
            if npath and cfg.consequents == "recursive":
                self._store(xa, ta, A)
            else:
                self._store(x, t)
            md2, Phi = self._evaluate(xa, A)
        J = int(md2.argmin())
        md_min = math.sqrt(float(md2[J]))
        res = ta - Phi @ A.W if F is None else _subtract(ta, Phi @ A.W, F.res)
        e = math.sqrt(float(res @ res) / m.out_features)
        far, big = md_min > k_d, e > k_e
        ms = self.error_ms  # (the errors' mean square over the memory: width_evidence)
        lam = cfg.forgetting
        self.error_ms = e * e if ms is None else ms + ((1.0 - lam) if lam < 1.0 else 1.0 / k) * (e * e - ms)
        added = removed = 0
        reshaped = budget_full = False
        if far and big:
            case = "A"
            if cfg.max_rules is not None and A.C.shape[0] >= cfg.max_rules:
                budget_full = True
            else:
                if type(x) is list:  # (the sample's floats: its tensor, the same values)
                    x = tensor_of(x)
                c_new, w_new = self._new_rule((x - m.input_offset) / m.input_scale)
                dup = (m.centers == c_new).all(1)
                valid = self._window_valid()
                m.add_rules(c_new.unsqueeze(0), w_new.unsqueeze(0))
                self._window_added(valid, 1)
                added = 1
                if bool(dup.any()):  # the older rule with the same centre goes (spec §2.3)
                    valid = self._window_valid()
                    gone = torch.cat([dup, dup.new_zeros(1)])
                    removed += m.remove_rules(gone)
                    self._window_removed(valid, ~gone)
            removed += self._prune()
            Phi = None
            if added or removed:
                self._note_churn(k, added, removed)
        elif far:
            case = "B"
        elif big:
            case = "C"
            if cfg.width_evidence == "sample" or self.error_ms > k_e * k_e:
                reshaped = self._adjust_widths(J, k_w)
            Phi = None if reshaped else Phi
        else:
            case = "D"
        if cfg.consequents == "batch":
            self._fit_batch()
        elif cfg.rls_refit and (added or removed or reshaped):
            self._refit_window()
        elif F is not None and Phi is not None:  # the common path: _fit_recursive's step in F's buffers
            F.rls.update_(A.W, A.P, Phi, ta, cfg.forgetting, self._rls_trace_max(Phi.shape[0]), res)
            # (no structure edit in this sample: the rules are A's)
            return StepRecord(k, case, e, md_min, J, k_e, k_d, k_w, A.C.shape[0], added, removed, reshaped,
                              budget_full)
        else:  # (Phi not None: no edit since res = ta - Phi @ W, the step's a-priori error)
            self._fit_recursive(xa, ta, Phi, A, res if Phi is not None else None)
        u = m._parameters["centers"].shape[0]  # (direct access: Module.__getattr__ is slow per sample)
        return StepRecord(k, case, e, md_min, J, k_e, k_d, k_w, u, added, removed, reshaped, budget_full)

    def _note_churn(self, k: int, added: int, removed: int) -> None:
        """After a sample that edited rules: warn once (:class:`RuleChurnWarning`) when at least
        CHURN_EDITS rules were added and CHURN_EDITS removed within the last CHURN_SPAN samples, after
        the first CHURN_SPAN samples (the structure of a fresh learner settles there), i.e.
        pruning removes what the error criterion adds (every such sample refits the window: slow, and
        the error does not fall). Costs nothing on samples without an edit."""
        ev = self.__dict__.setdefault("_churn", [])
        ev.append((k, added, removed))
        while ev and ev[0][0] <= k - CHURN_SPAN:
            del ev[0]
        n_add, n_rm = sum(e[1] for e in ev), sum(e[2] for e in ev)
        if (n_add >= CHURN_EDITS and n_rm >= CHURN_EDITS and k > CHURN_SPAN
                and not self.__dict__.get("churn_warned") and self.__dict__.get("warn_churn", True)):
            self.churn_warned = True
            import warnings

            cfg = self.config
            warnings.warn(
                f"GFNNLearner: rule churn: {n_add} rules added and {n_rm} removed in the last {CHURN_SPAN} "
                f"samples (sample {k}, {self.model.num_rules} rules): pruning (k_err={cfg.k_err}) removes "
                f"what the error criterion adds; lower k_err, raise k_overlap or e_min, or start from "
                f"GFNNConfig.stream(input_range)", RuleChurnWarning, stacklevel=3)

    def _sync(self) -> None:
        """Follow the network to a new dtype or device (after ``model.to(...)``), and its widths to its
        ``log_widths`` after a gradient step on them (a no-op otherwise)."""
        self.model.sync_widths()
        c = self.model._parameters["centers"]
        x = self._x
        if x.dtype is c.dtype and (x.is_cpu and c.is_cpu or x.device == c.device):
            return
        kw = self._kw()
        self._x, self._t = self._x.to(**kw), self._t.to(**kw)
        if self.P is not None:
            self.P = self.P.to(**kw)
        if self.input_min is not None:
            self.input_min, self.input_max = self.input_min.to(**kw), self.input_max.to(**kw)

    def _extend_range(self, X: Tensor) -> None:
        """A later chunk of fit(): grow the range taken from the first chunk to cover X, and warn."""
        self._sync()
        lo, hi = X.amin(0), X.amax(0)
        out = (lo < self.input_min) | (hi > self.input_max)
        if not bool(out.any()):
            return
        import warnings

        lo0, hi0 = self.input_min.tolist(), self.input_max.tolist()
        where = ", ".join(f"x{i + 1} in [{float(lo[i]):.4g}, {float(hi[i]):.4g}] (range [{lo0[i]:.4g}, "
                          f"{hi0[i]:.4g}])" for i in out.nonzero().flatten().tolist())
        head = f"GFNNLearner.fit: this chunk leaves the input range taken from the first chunk: {where}"
        if self.config.scale_inputs and self.model.num_rules:
            warnings.warn(f"{head}; with scale_inputs the network's scaling is fixed once it has rules, so "
                          "the range stays; give the whole data's input_range in the config", UserWarning,
                          stacklevel=4)
            return
        new_lo, new_hi = torch.minimum(self.input_min, lo), torch.maximum(self.input_max, hi)
        warnings.warn(f"{head}; the range grows to cover it (the boundary membership functions move, so the "
                      "result differs from one fit over all the data; give the whole data's input_range in "
                      "the config for that)", UserWarning, stacklevel=4)
        self._set_range(new_lo, new_hi)

    @torch.no_grad()
    def fit(
        self,
        X: Any,
        T: Any,
        *,
        progress: bool | Callable[[int, int, StepRecord], None] = False,
    ) -> list[StepRecord]:
        """Learn from a data set in order, one pass (spec §2), and return the per-sample records.

        Args:
            X: inputs (n, r). T: targets (n, s) (or (n,) when s = 1).
            progress: a callable ``progress(i, n, record)`` called after every sample, or True for a
                plain text line on stderr every 10 %.

        If ``input_range`` is unknown it is taken from X (per input min and max; a constant input gets
        a range of ±0.5 around its value); if "three_phase" has no n_samples, n = len(X).

        Successive calls continue the same pass (data in chunks). What the first call took from its
        data follows the later chunks: ``n_samples`` becomes the samples seen so far plus the chunk's
        (300 after 3 × 100), and the input range grows to cover each chunk, with a ``UserWarning``
        naming the inputs that left it (the boundary membership functions move; with ``scale_inputs``
        the network's scaling is fixed once it has rules, so the range cannot grow then, and the
        warning says so). The schedule and the boundaries then differ from one call over all the data;
        to make chunks give exactly the one-call result, put the whole data's ``input_range`` and
        ``n_samples`` in the config.
        """
        kw = self._kw()
        r, s = self.model.in_features, self.model.out_features
        X = torch.as_tensor(X.detach() if isinstance(X, Tensor) else X, **kw)
        T = torch.as_tensor(T.detach() if isinstance(T, Tensor) else T, **kw)
        if T.dim() == 1 and s == 1:
            T = T.unsqueeze(1)
        if X.dim() != 2 or X.shape[1] != r:
            raise ValueError(f"X must have shape (n, {r}), got {tuple(X.shape)}")
        if T.shape != (X.shape[0], s):
            raise ValueError(f"T must have shape ({X.shape[0]}, {s}), got {tuple(T.shape)}")
        if not (bool(torch.isfinite(X).all()) and bool(torch.isfinite(T).all())):
            raise ValueError("X or T contains NaN or inf")
        n = X.shape[0]
        if self.input_min is None:
            if n == 0:
                raise ValueError("fit() needs data or an input_range")
            lo, hi = X.amin(0), X.amax(0)
            flat = hi <= lo
            self._set_range(torch.where(flat, lo - 0.5, lo), torch.where(flat, hi + 0.5, hi))
            self._range_from_data = True
        elif self._range_from_data and n:
            self._extend_range(X)
        if self.config.schedule == "three_phase":
            if self.n_samples is None:
                self.n_samples = n
                self._n_from_data = True
            elif self._n_from_data and self.num_seen and n:
                self.n_samples = self.num_seen + n
        if progress is True:
            import sys

            step = max(1, n // 10)

            def progress(i, n, rec):
                if i % step == 0 or i == n:
                    print(f"fit: {i}/{n} samples, {rec.num_rules} rules", file=sys.stderr)

        history = []
        for i in range(n):
            rec = self._observe(X[i], T[i])
            history.append(rec)
            if progress:
                progress(i + 1, n, rec)
        return history

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The learner's state: config, samples seen, stored data or window, covariance (tensors cloned)."""
        X, T = (self._x, self._t) if self.config.consequents == "recursive" else self.window_data()
        return {
            "format_version": STATE_VERSION,
            "config": dataclasses.asdict(self.config),
            "num_seen": self.num_seen,
            "n_samples": self.n_samples,
            "num_rules": self.model.num_rules,
            "range_from_data": self._range_from_data,
            "n_from_data": self._n_from_data,
            "input_min": None if self.input_min is None else self.input_min.clone(),
            "input_max": None if self.input_max is None else self.input_max.clone(),
            "data_x": X.clone(),
            "data_t": T.clone(),
            "count": self._count,
            "pos": self._pos,
            "P": None if self.P is None else self.P.clone(),
            "shrunk_at": list(self._shrunk_at),
            "error_ms": self.error_ms,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output. Load the network's state first (its rule count is checked).

        Raises:
            ValueError: another config, a newer format, or tensors that do not fit the network.
        """
        if not isinstance(state, dict) or "format_version" not in state:
            raise ValueError("not a GFNNLearner state dict")
        if int(state["format_version"]) > STATE_VERSION:
            raise ValueError(f"learner state format {state['format_version']} is newer than {STATE_VERSION}")
        saved = GFNNConfig.from_dict(dict(state["config"]))
        if saved != self.config:
            raise ValueError("the state was saved with another GFNNConfig; build the learner with "
                             "GFNNConfig.from_dict(state['config'])")
        kw = self._kw()
        m = self.model
        r, s = m.in_features, m.out_features
        X = torch.as_tensor(state["data_x"]).to(**kw)
        T = torch.as_tensor(state["data_t"]).to(**kw)
        count, pos = int(state["count"]), int(state["pos"])
        if X.dim() != 2 or X.shape[1] != r or T.shape != (X.shape[0], s):
            raise ValueError(f"stored data have shapes {tuple(X.shape)}, {tuple(T.shape)}; the network has "
                             f"r={r}, s={s}")
        recursive = self.config.consequents == "recursive"
        if not 0 <= count <= X.shape[0] or (recursive and X.shape[0] != self.config.window):
            raise ValueError("stored data do not match the learner's window or count")
        saved_rules = state.get("num_rules")  # absent in states written before it was stored
        if saved_rules is not None and int(saved_rules) != m.num_rules:
            raise ValueError(f"the learner state was saved with a network of {int(saved_rules)} rules, this "
                             f"network has {m.num_rules}; load the network's state first")
        if saved_rules is None and int(state["num_seen"]) > 0 and m.num_rules == 0:
            raise ValueError("the learner state has seen samples but this network has no rules; load the "
                             "network's state first")
        P = state["P"]
        if self.config.consequents == "recursive":
            M = m.num_rules * m.num_terms
            if P is None or tuple(P.shape) != (M, M):
                raise ValueError(f"covariance has shape {None if P is None else tuple(P.shape)}, the network "
                                 f"needs ({M}, {M}); load the network's state first")
            P = P.to(**kw).clone()
        shrunk = state.get("shrunk_at")  # (absent in states written before width_every: none recorded)
        shrunk = [_NEVER] * m.num_rules if shrunk is None else [int(v) for v in shrunk]
        if len(shrunk) != m.num_rules:
            raise ValueError(f"the learner state records {len(shrunk)} rules' width edits, the network has "
                             f"{m.num_rules} rules")
        lo, hi = state["input_min"], state["input_max"]
        ems = state.get("error_ms")  # (absent in states written before width_evidence: none recorded)
        if ems is not None and not (isinstance(ems, (int, float)) and not isinstance(ems, bool)
                                    and math.isfinite(ems) and ems >= 0):
            raise ValueError(f"the learner state's error_ms must be a finite float >= 0 or None, got {ems!r}")
        self._shrunk_at = shrunk
        self.error_ms = None if ems is None else float(ems)
        self.num_seen = int(state["num_seen"])
        self.n_samples = state["n_samples"]
        self._range_from_data = bool(state.get("range_from_data", False))
        self._n_from_data = bool(state.get("n_from_data", False))
        self.input_min = None if lo is None else lo.to(**kw).clone()
        self.input_max = None if hi is None else hi.to(**kw).clone()
        self._x, self._t = X.clone(), T.clone()
        self._count, self._pos = count, pos
        self.P = P if self.config.consequents == "recursive" else None
