"""The adaptive law of the paper's eqs. (14)-(17) as an optimiser: gradient adaptation of the G-FNN
consequents with projection onto the constraint set Gamma = {||w_i|| <= ||w_i(0)||} (eq. 16, Theorem 4.1).

Two layers, as torch.optim does (``SGD`` + ``sgd()``):

* the functional kernels in :mod:`afnc_torch.adaptive.kernels` (:func:`~.kernels.projected_step`, the
  reference of eq. 17, its NumPy and factored forms, and the dispatch :func:`~.kernels.projected_step_`
  that picks one), batched over any leading dimensions where they are torch.
* :class:`AdaptiveLaw` (here): a ``torch.optim.Optimizer`` over a G-FNN's ``weight`` Parameter (u, p, s),
  whose rule-major reshape (u*p, s) is the W of eq. (3). It honours the Optimizer contract: ``step()``
  after :meth:`AdaptiveLaw.set_inputs`, or ``step(closure)`` with a closure returning the law's inputs
  (regressor, error, dt); the direct ``step(regressor, error, dt)`` stays. A controller steps it once per
  control block through :meth:`AdaptiveLaw.step_rate` (a given mean rate). Its state (``w0``, ``bound``)
  follows the network's rule edits through the network's resize hook, and ``state_dict`` round trips
  (with shape checks).
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from ..network import no_grad_fast
from .kernels import adaptive_law_rate, fast_einsum, projected_step_

__all__ = ["AdaptiveLaw"]


def _check_float(name: str, value, *, positive: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not (value == value) or value in (float("inf"), float("-inf")):
        raise ValueError(f"{name} must be finite, got {value}")
    if positive and value <= 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


class AdaptiveLaw(Optimizer):
    """The adaptive law (14) with projection (17) as an optimiser over G-FNN consequents. No autograd.

    Args:
        params: a :class:`~afnc_torch.GFNN` (its ``weight`` is adapted and its rule edits are followed),
            or an iterable of weight Parameters of shape (u, p, s) (then call :meth:`attach` for each
            network whose rules may change).
        kappa: the adaptation gain kappa > 0 of eq. (14).
        PB: P @ B (m*n, s): P from eq. (15) (see :func:`~afnc_torch.lyap`), B = [0; G_hat] (eq. 12).
        margin: the radius is ``margin * ||w_i(0)||``; 1 is the paper's (eq. 16), > 1 gives the law room
            to grow the weights.

    State per parameter: ``w0`` (u, p, s), the weights recorded by :meth:`reset_bounds`; ``bound`` (s,),
    the radii; ``step`` (number of steps); ``case_counts`` (4, s), how often each case of (17) applied.
    The first :meth:`step` records W(0) if :meth:`reset_bounds` was never called.

    On a rule edit of an attached network: added rules append their weights to ``w0`` and grow the
    radius to ``sqrt(bound^2 + margin^2 ||new rows||^2)`` (so the ball still holds the current W);
    removed rules drop their rows of ``w0`` and keep the radius (removing rows cannot leave the ball);
    a ``load`` resets the bounds from the loaded weights.
    """

    #: the law resizes its own state on rule edits (attach), so GFNN's untracked-optimiser check skips it
    follows_rule_edits = True

    #: what the last NumPy reset (:meth:`reset_bounds` of a float64 CPU weight) computed, for readers that
    #: would otherwise compute it again: (the weight Parameter, the bytes of its (u*p, s) NumPy view then,
    #: ||w_i|| (s,) of those bytes); None before such a reset. Read it through :meth:`reset_norms`.
    reset_norm: tuple | None = None
    #: (the bound tensor that reset recorded, its ``_version`` then, its values as s floats); None before
    #: such a reset. Valid while the state's ``bound`` is that tensor at that version (an edit in place
    #: bumps the version). Read it through :meth:`radii_floats`.
    bound_floats: tuple | None = None

    def __init__(self, params, *, kappa: float, PB: Tensor, margin: float = 1.0) -> None:
        kappa = _check_float("kappa", kappa)
        margin = _check_float("margin", margin)
        if margin < 1:
            raise ValueError(f"margin must be >= 1 (the paper's radius is ||w_i(0)||), got {margin}")
        networks = []
        if isinstance(params, nn.Module):
            if not hasattr(params, "register_resize_hook"):
                raise TypeError("AdaptiveLaw needs a GFNN (with register_resize_hook) or parameters")
            networks.append(params)
            params = [params.weight]
        elif isinstance(params, Tensor):
            raise TypeError("params must be a GFNN or an iterable of Parameters, not a single tensor")
        params = list(params) if isinstance(params, Iterable) else params
        for p in params:
            if isinstance(p, dict):
                continue
            if not isinstance(p, Tensor) or p.ndim != 3:
                raise ValueError("AdaptiveLaw adapts G-FNN weights of shape (u, p, s)")
        PB = self._check_PB(PB, params)
        super().__init__(params, {"kappa": kappa, "PB": PB, "margin": margin})
        self._block_views: tuple | None = None  # (weight, pointer, counts, NumPy views): step_block_numpy
        self._inputs: tuple | None = None  # set_inputs' (regressor, error, dt, rate) for the next step()
        self._handles = []
        #: how many "load" events of attached networks reset the bounds (a controller that copies a network
        #: into its policy sees from it that the bounds are already those reset_bounds() would record)
        self.load_resets = 0
        for net in networks:
            self.attach(net)

    @staticmethod
    def _check_PB(PB, params) -> Tensor:
        if not isinstance(PB, Tensor):
            raise TypeError(f"PB must be a torch.Tensor, got {type(PB).__name__}")
        if PB.ndim != 2:
            raise ValueError(f"PB must have shape (m*n, s), got {tuple(PB.shape)}")
        if not bool(torch.isfinite(PB).all()):
            raise ValueError("PB contains NaN or inf")
        for p in params:
            if isinstance(p, Tensor) and p.shape[-1] != PB.shape[-1]:
                raise ValueError(f"PB has {PB.shape[-1]} columns but the weights have s = {p.shape[-1]}")
        return PB.detach().clone()

    # ------------------------------------------------------------------ structure following
    def attach(self, network) -> None:
        """Follow ``network``'s rule edits (its ``weight`` must be one of this law's parameters)."""
        if not any(p is network.weight for g in self.param_groups for p in g["params"]):
            raise ValueError("the network's weight is not a parameter of this AdaptiveLaw")
        self._handles.append(network.register_resize_hook(self._on_resize))

    @no_grad_fast
    def _on_resize(self, network, event) -> None:
        p = network._parameters["weight"]
        st = self.state.get(p)
        if not st:
            return
        margin = self._group_of(p)["margin"]
        if event.kind == "add":
            new = p[-event.num_added:] if event.num_added else p[:0]
            st["w0"] = torch.cat([st["w0"], new.detach().clone()])
            add2 = (new * new).sum((0, 1))
            grown = (st["bound"] ** 2 + margin**2 * add2).sqrt()
            # the ball must hold the current W as computed, not only in exact arithmetic: a W on the
            # sphere whose grown radius rounds below its norm keeps the radius of its norm (an ulp more)
            st["bound"] = torch.maximum(grown, torch.linalg.vector_norm(p.detach().flatten(0, 1), 2, 0))
        elif event.kind == "remove":
            st["w0"] = st["w0"][event.keep.to(st["w0"].device)]
        else:  # "load": every rule replaced
            self._reset(p, margin, st)  # (its state, looked up above)
            self.load_resets = getattr(self, "load_resets", 0) + 1

    def _group_of(self, p: Tensor) -> dict:
        for g in self.param_groups:
            for q in g["params"]:
                if q is p:
                    return g
        raise ValueError("tensor is not a parameter of this AdaptiveLaw")  # pragma: no cover

    def _reset(self, p: Tensor, margin: float, st: dict | None = None) -> None:
        # (no no_grad of its own: its callers, _on_resize and reset_bounds, run under it; ``st``: the state
        # of p where the caller has it, ``self.state[p]``)
        if st is None:
            st = self.state[p]
        if self._reset_numpy(st, p, margin):
            return
        w = p.detach()
        st["w0"] = w.clone()
        # (the kernel of Tensor.norm(dim=0), without torch.functional.norm's Python dispatch; times a margin
        # of 1 is the norm itself, bit for bit)
        # (a contiguous w: its view, the same memory and strides as flatten's, a cheaper call)
        flat = w.view(-1, w.shape[-1]) if w.is_contiguous() else w.flatten(0, 1)
        norm = torch.linalg.vector_norm(flat, 2, 0)
        st["bound"] = norm if margin == 1.0 else margin * norm
        if "step" not in st:
            st["step"] = 0
        if "case_counts" not in st:
            st["case_counts"] = torch.zeros(4, p.shape[-1], dtype=torch.long, device=p.device)

    def _reset_numpy(self, st: dict, p: Tensor, margin: float) -> bool:
        """:meth:`_reset` for a float64 CPU weight (u, p, s) with s >= 2 columns and fewer than 32768
        values (once per control block in the closed loop): W(0) copied into the state's own ``w0``
        when it has the weight's shape (a new tensor otherwise), the radii ``margin * ||w_i||`` from the
        column sums of squares in NumPy (``np.einsum("ns,ns->s")``: the same sums, row by row for each
        column, as torch's ``vector_norm(W, 2, 0)`` computes them on a reduction over the outer dimension;
        tests/test_loop_fast_paths.py checks them bit for bit), the bound's floats kept for
        :meth:`step_block_numpy`. Returns False (nothing done) where it does not apply. (``p`` itself is
        read, not a detached alias: the same dtype, layout and memory, one tensor fewer a block.)"""
        old = st.get("w0")
        cache = getattr(self, "_w0_views", None)
        if (cache is not None and old is cache[0] and cache[2] is p and "case_counts" in st and "step" in st
                and p.data_ptr() == cache[3] and old.data_ptr() == cache[1] and old.shape == p.shape
                and p.dtype == torch.float64 and p.is_contiguous()):
            # (the views' weight: the memory and shape that passed the checks below, so the same device,
            # rank and size; its dtype and layout are checked again)
            w0v, wv = cache[4], cache[5]
            np.copyto(w0v, wv)  # (W(0) into its own storage: the same values as a clone)
        else:
            if not (p.is_cpu and p.dtype == torch.float64 and p.ndim == 3 and p.shape[-1] >= 2
                    and p.numel() < 32768 and p.is_contiguous()) or "case_counts" not in st \
                    or "step" not in st:
                return False
            s = p.shape[-1]
            w = p.detach()
            wv = w.view(-1, s).numpy()
            if (isinstance(old, Tensor) and old.shape == w.shape and old.dtype == w.dtype and old.is_cpu
                    and old.is_contiguous() and old.data_ptr() != w.data_ptr()):
                w0v = old.view(-1, s).numpy()
                np.copyto(w0v, wv)
            else:
                old = w.clone()
                w0v = old.view(-1, s).numpy()
            self._w0_views = (old, old.data_ptr(), p, w.data_ptr(), w0v, wv)
        st["w0"] = old
        norm = np.sqrt(fast_einsum("ns,ns->s", wv, wv))
        # (the weight, its bytes and ||w_i|| at this reset: a controller's record of ||w_i|| reads it while
        # the weight keeps these bytes, the same norms by the same sums; see reset_norms)
        self.reset_norm = (p, wv.tobytes(), norm.copy())  # (a copy: the bound may share norm's memory)
        if margin != 1.0:
            norm = margin * norm
        bound = torch.from_numpy(norm)
        st["bound"] = bound
        self.bound_floats = (bound, bound._version, norm.tolist())
        return True

    @no_grad_fast
    def reset_bounds(self) -> None:
        """Record W(0) = the current weights and the radii ``margin * ||w_i(0)||`` (eq. 16).

        Call it when the learner has refitted W (the moments the controller's W(0) policy names).
        """
        for g in self.param_groups:
            for p in g["params"]:
                self._reset(p, g["margin"])

    def bounds(self, p: Tensor | None = None) -> Tensor:
        """The radii (s,) of a parameter (default: the first)."""
        p = self.param_groups[0]["params"][0] if p is None else p
        st = self.state.get(p)
        if not st:
            raise ValueError("no bounds recorded yet: call reset_bounds() or step() first")
        return st["bound"]

    # ------------------------------------------------------------------ the law
    def set_inputs(self, regressor: Tensor | None, error: Tensor | None, dt: float, *,
                   rate: Tensor | None = None) -> None:
        """Store the inputs of the next :meth:`step` (``law.set_inputs(phi, e, dt); law.step()``: the
        ``torch.optim`` way, where ``step()`` takes no data). Checked by that step, used once.

        Args: as :meth:`step`.
        """
        self._inputs = (regressor, error, dt, rate)

    def step(self, closure=None, error: Tensor | None = None, dt: float | None = None, *,
             rate: Tensor | None = None) -> Tensor:
        """Integrate the law (17) over ``dt`` for every parameter.

        The ``torch.optim.Optimizer`` contract is honoured: ``step()`` takes the inputs stored by
        :meth:`set_inputs` (used once), and ``step(closure)`` calls ``closure()``, which returns the
        inputs as a tuple ``(regressor, error, dt)`` (or with ``rate`` as a fourth entry) or a dict with
        those keys; as for any optimiser, the closure is evaluated afresh at every step. The direct form
        ``step(regressor, error, dt)`` (``step(None, None, dt, rate=R)``) works as before. Every form
        runs the same kernel on the same values (the results are bit for bit those of the direct call).

        Args:
            regressor: Phi(z_d) (u*p,), rule-major (``GFNN.regressor``), for the current rule base, of the
                law's dtype.
            error: the tracking error vector (m*n,), e = z_d - z stacked as [e; e'; ...], of the law's
                dtype.
            dt: step length (> 0).
            rate: optional precomputed unprojected rate (u*p, s) (e.g. the law's rate averaged over a
                block of control steps); then ``regressor`` and ``error`` are ignored (may be None).
        Returns:
            the cases (s,) of eq. (17) for the last parameter (see :class:`LawStep`).
        Raises:
            TypeError: a regressor or error that is not a tensor of the law's dtype (the message names
                both dtypes), a closure's result of the wrong form, or ``step()`` without stored inputs
                (a RuntimeError). ValueError: shapes, NaN or inf, dt <= 0.
        """
        if callable(closure):
            if error is not None or dt is not None or rate is not None:
                raise TypeError("step(closure) takes no other arguments (the closure returns the inputs)")
            regressor, error, dt, rate = self._closure_inputs(closure())
        elif closure is None and error is None and dt is None and rate is None:
            inputs = self.__dict__.get("_inputs")
            if inputs is None:
                raise RuntimeError("AdaptiveLaw.step() has no inputs: call law.set_inputs(regressor, error, "
                                   "dt) first, or step(closure) with a closure returning (regressor, error, "
                                   "dt), or step(regressor, error, dt)")
            regressor, error, dt, rate = inputs
            self._inputs = None
        else:
            regressor = closure
            if dt is None:
                raise TypeError("AdaptiveLaw.step(regressor, error, dt) needs dt")
        with torch.no_grad():
            return self.step_block(regressor, error, dt, rate)

    @staticmethod
    def _closure_inputs(got) -> tuple:
        """(regressor, error, dt, rate) from a closure's result (see :meth:`step`)."""
        if isinstance(got, dict):
            unknown = set(got) - {"regressor", "error", "dt", "rate"}
            if unknown or "dt" not in got:
                raise TypeError("a step closure's dict needs 'dt' and may hold only 'regressor', 'error', "
                                f"'dt', 'rate'; got {sorted(got)}")
            return got.get("regressor"), got.get("error"), got["dt"], got.get("rate")
        if isinstance(got, (tuple, list)) and len(got) in (3, 4):
            return tuple(got) + (None,) * (4 - len(got))
        raise TypeError("a step closure must return (regressor, error, dt), (regressor, error, dt, rate) or "
                        f"a dict of those, got {type(got).__name__}")

    def step_block(self, regressor: Tensor | None, error: Tensor | None, dt: float,
                   rate: Tensor | None) -> Tensor:
        """:meth:`step` without ``Optimizer.step``'s profiling and hook wrapper (about 30 us), for a
        controller that steps the law once per control block. Writes through ``p.detach()``, so it runs
        with or without grad mode."""
        dt = _check_float("dt", dt)
        case = None
        for g in self.param_groups:
            for p in g["params"]:
                u, pp, s = p.shape
                if rate is None:
                    self._check_step_inputs(regressor, error, u * pp, g["PB"], p.dtype)
                    G = adaptive_law_rate(regressor, error, g["PB"], g["kappa"])
                else:  # (a NumPy array too: a controller's block rate, computed in NumPy on the CPU)
                    if not isinstance(rate, (Tensor, np.ndarray)) or tuple(rate.shape) != (u * pp, s):
                        raise ValueError(f"rate must have shape ({u * pp}, {s})")
                    G = rate
                st = self.state[p]
                if not st:
                    self._reset(p, g["margin"])
                if st["w0"].shape != p.shape:
                    raise ValueError(
                        f"law state has w0 of shape {tuple(st['w0'].shape)} but the weight is "
                        f"{tuple(p.shape)}: attach() the network so the law follows its rule edits"
                    )
                W = p.detach().view(u * pp, s) if p.is_contiguous() else p.detach().reshape(u * pp, s)
                case = projected_step_(W, st["bound"], G, dt, st["case_counts"])  # (the kernel dispatch)
                if W.data_ptr() != p.data_ptr():  # (W is p's storage when p is contiguous)
                    p.detach().copy_(W.view(u, pp, s))
                st["step"] += 1
        return case

    def step_block_numpy(self, rate: np.ndarray, dt: float) -> list[int] | None:
        """:meth:`step_block` with a NumPy ``rate`` for a law over one float64 CPU weight, for a controller's
        block step: the same arithmetic (the in-place NumPy kernel of
        :func:`~afnc_torch.adaptive.kernels.projected_step_`, the bits of the NumPy kernel) on the same
        arrays, the same writes
        (the weight, the case counts, the step count), without the per-call validation and conversions
        (the caller passes a finite rate of the weight's shape and dtype, and a dt > 0). Returns the
        cases (s ints), or None where it does not apply (no state yet, several parameters, another dtype,
        device or layout, a law that does not follow the weight's shape): the caller then takes
        ``step_block``."""
        groups = self.param_groups
        if len(groups) != 1 or len(groups[0]["params"]) != 1:
            return None
        p = groups[0]["params"][0]
        st = self.state.get(p)
        if not st or st["w0"].shape != p.shape:
            return None
        counts = st["case_counts"]
        views = self._block_views
        if views is None or views[0] is not p or views[1] != p.data_ptr() or views[2] is not counts \
                or views[3].shape != rate.shape:
            if not (p.is_cpu and p.dtype == torch.float64 and p.is_contiguous() and counts.is_cpu
                    and counts.dtype == torch.long and counts.is_contiguous()
                    and rate.dtype == np.float64 and p.shape[0] * p.shape[1] == rate.shape[0]
                    and p.shape[2] == rate.shape[1]):
                return None
            u, pp, s = p.shape
            Wv = p.detach().view(u * pp, s).numpy()
            views = self._block_views = (p, p.data_ptr(), counts, Wv, counts.numpy(), np.empty_like(Wv))
        bound = st["bound"]
        bf = self.bound_floats  # (the radii as floats, kept by _reset_numpy)
        if bf is not None and bf[0] is bound and bf[1] == bound._version:
            bound = bf[2]
        elif bound.is_cpu and bound.dtype == torch.float64:
            bound = bound.tolist()
        else:
            return None
        cases = projected_step_(views[3], bound, rate, dt, views[4], buf=views[5])  # (NumPy arrays: in place)
        st["step"] += 1
        return cases

    def step_rate(self, rate: Tensor | np.ndarray, dt: float) -> list[int] | Tensor:
        """The law's block step, the one a controller calls once per control block: eq. (17) over ``dt``
        with a given unprojected rate (u*p, s) (e.g. the mean of eq. 14's rate over the block's steps), for
        every parameter.

        The kernel is chosen here: a float64 NumPy ``rate`` for a law over one float64 CPU weight takes
        :meth:`step_block_numpy` (the in-place NumPy kernel, without the per-call checks: the caller passes
        a finite rate of the weight's shape and a dt > 0); anything else :meth:`step_block` (the checks,
        then the NumPy or the torch kernel as :func:`~afnc_torch.adaptive.kernels.projected_step_` picks).

        Returns:
            the cases of eq. (17) per column of the last parameter: s ints from the in-place kernel, an
            (s,) int64 tensor (on the weight's device) from :meth:`step_block`.
        """
        if isinstance(rate, np.ndarray):
            cases = self.step_block_numpy(rate, dt)
            if cases is not None:
                return cases
        return self.step_block(None, None, dt, rate)

    def radii_floats(self, p: Tensor) -> list[float] | None:
        """The radii (s floats) of parameter ``p``, ``bounds(p).tolist()``, from the floats the last NumPy
        reset kept (:attr:`bound_floats`) while the bound tensor is unchanged; None before the first reset
        (no state). The list may be the law's own: do not edit it."""
        st = self.state.get(p)
        if not st:
            return None
        bound = st["bound"]
        bf = self.bound_floats
        if bf is not None and bf[0] is bound and bf[1] == bound._version:
            return bf[2]
        return bound.tolist()

    def reset_norms(self, p: Tensor, w: np.ndarray) -> np.ndarray | None:
        """||w_i|| (s,) of the last reset (:attr:`reset_norm`) where ``w`` (N, s), the NumPy view of ``p``
        now, still holds the bytes it had then (the same sums, computed once); None otherwise (the caller
        computes the norms). The array is the law's own: copy it before handing it on."""
        rn = self.reset_norm
        if rn is not None and rn[0] is p and rn[2].shape[0] == w.shape[1] and w.tobytes() == rn[1]:
            return rn[2]
        return None

    @staticmethod
    def _check_step_inputs(regressor, error, N: int, PB: Tensor, dtype: torch.dtype) -> None:
        if not isinstance(regressor, Tensor) or not isinstance(error, Tensor):
            raise TypeError("regressor and error must be torch.Tensors")
        if error.dtype != PB.dtype:  # (e^T P b_i needs one dtype; the regressor is promoted as before)
            raise TypeError(f"error has dtype {error.dtype} but the law's PB is {PB.dtype} (its weight "
                            f"{dtype}): pass error.to({PB.dtype})")
        if regressor.shape != (N,):
            raise ValueError(
                f"regressor must have shape ({N},) for the current rules, got {tuple(regressor.shape)}"
            )
        if error.shape != (PB.shape[0],):
            raise ValueError(f"error must have shape ({PB.shape[0]},), got {tuple(error.shape)}")
        if not (bool(torch.isfinite(regressor).all()) and bool(torch.isfinite(error).all())):
            raise ValueError("regressor or error contains NaN or inf")

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self):
        sd = super().state_dict()
        return copy.deepcopy(sd)

    def load_state_dict(self, state_dict) -> None:
        """Load a state dict; shapes of ``w0``/``bound`` must match the current weights (else ValueError)."""
        groups = self.param_groups
        saved = state_dict.get("state", {})
        params = [p for g in groups for p in g["params"]]
        for idx, st in saved.items():
            if not isinstance(idx, int) or not 0 <= idx < len(params):
                raise ValueError(f"state for unknown parameter index {idx!r}")
            p = params[idx]
            if "w0" in st and tuple(st["w0"].shape) != tuple(p.shape):
                raise ValueError(
                    f"saved law state has w0 {tuple(st['w0'].shape)}, the weight is {tuple(p.shape)}"
                )
            if "bound" in st and tuple(st["bound"].shape) != (p.shape[-1],):
                raise ValueError(f"saved law bound has shape {tuple(st['bound'].shape)}")
        for g in state_dict.get("param_groups", []):
            if "PB" in g:
                self._check_PB(g["PB"], params)
        super().load_state_dict(state_dict)
        for st in self.state.values():  # Optimizer casts every non-"step" entry to the weight dtype
            if "case_counts" in st:
                st["case_counts"] = st["case_counts"].long()
