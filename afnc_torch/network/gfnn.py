"""The G-FNN module: ellipsoidal Gaussian rules with TSK consequents (paper eq. 3, spec §1).

:class:`GFNN` holds the rule base as an ``nn.Module`` (centres c_j, widths sigma_j in the network's
*scaled* input space, see :meth:`GFNN.set_input_range`; consequents W) and evaluates eq. (3),
y = W^T Phi(x), through the one regressor in :mod:`afnc_torch.network.regressor` (where eq. (3) is
written out). The output is *not* normalised by default (GD-FNN); ``normalize=True`` divides the firing
strengths by their sum (D-FNN). Rules are added and pruned at run time (:meth:`GFNN.add_rules`,
:meth:`GFNN.remove_rules`, :meth:`GFNN.copy_from`, a ``load_state_dict`` of another rule count): all
tensors are resized in place, the Parameters (``centers``, ``log_widths``, ``weight``) keep their identity
and :class:`ResizeEvent` tells dependents what changed. Also here: :class:`RuleTable`, the rules in raw
units.

Every parameter is differentiable: ``centers`` and ``weight`` directly, the widths through
``log_widths`` (sigma = exp(log_widths), so any gradient step keeps them positive). ``widths`` is the
exact value the forward pass uses: a buffer that follows ``log_widths`` after an optimiser step, and that
the online learner writes directly (then ``log_widths`` follows it), so the learner sees exactly the
widths it sets.

Two groups of GFNN's methods live in mixins in sibling modules, each a concern of its own that a reader
can take in separately (and so this file stays under 800 lines): the optimiser tracking across rule edits
(:class:`~afnc_torch.network.tracking.OptimizerTrackingMixin`, beside the global optimiser step hooks it
uses) and the state-dict format (:class:`~afnc_torch.network.state_format.StateFormatMixin`: version,
validation, format 1). Every method is GFNN's own; the mixins hold no state of their own. This module
imports only its siblings in ``network/``.
"""

from __future__ import annotations

import collections
import dataclasses
import weakref
from collections.abc import Callable, Sequence

import numpy as _np
import torch
from torch import Tensor, nn
from torch.nn.modules import module as _module_mod
from torch.utils.hooks import RemovableHandle

from .regressor import exact_exp, firing_strengths, gfnn_forward, no_grad_fast, regressor_terms, sq_distances
from .state_format import FORMAT_VERSION, StateFormatMixin
from .tracking import OptimizerTrackingMixin, replace_data, set_grads, watch_widths

__all__ = ["GFNN", "ResizeEvent", "RuleTable"]

_NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


@dataclasses.dataclass(frozen=True)
class ResizeEvent:
    """What a structure edit did; passed to every resize hook after the edit.

    Attributes:
        kind: ``"add"`` (rules appended at the end), ``"remove"`` (rules dropped) or ``"load"``
            (a state dict replaced every rule; dependents should reset).
        old_num_rules, new_num_rules: rule counts before and after.
        num_added: for ``"add"``, how many rules were appended (they are the last ones).
        keep: for ``"remove"``, a bool tensor of shape (old_num_rules,) that is True for kept rules.
    """

    kind: str
    old_num_rules: int
    new_num_rules: int
    num_added: int = 0
    keep: Tensor | None = None


@dataclasses.dataclass(frozen=True)
class RuleTable:
    """The rules of a :class:`GFNN` in the inputs' own (raw) units: what :meth:`GFNN.rule_table` returns.

    Rule j reads: IF x_1 is about ``centers[j, 0]`` (width ``widths[j, 0]``) AND ... THEN
    y_o = ``consequents[j, 0, o]`` + sum_i ``consequents[j, 1 + i, o]`` x_i (eq. 3 with the input scaling
    folded in: the same outputs for raw x).

    Attributes:
        names: the r input names.
        centers, widths: (u, r) float64, centre and width sigma of each rule's Gaussian along each input
            (membership exp(-((x_i - c_ij) / sigma_ij)^2)).
        consequents: (u, p, s) float64, p = r + 1 (constant first) or 1 (order 0), in raw units.
        firing_share: (u,) float64 or None: each rule's share of the firing on the given data, the mean
            over samples of phi_j(x) / sum_k phi_k(x) (the shares sum to 1; a sample no rule fires on
            counts for none); None without data.
        normalize: whether the network divides the firing strengths by their sum (then the output is the
            firing-weighted mean of the consequents).
    """

    names: tuple[str, ...]
    centers: Tensor
    widths: Tensor
    consequents: Tensor
    firing_share: Tensor | None
    normalize: bool

    @property
    def num_rules(self) -> int:
        return self.centers.shape[0]

    def rows(self) -> list[dict]:
        """One JSON-ready dict per rule (Python floats): rule (1-based), centers and widths by input name,
        consequents (list over outputs of [constant, coefficient of each input]), firing_share."""
        out = []
        for j in range(self.num_rules):
            out.append({
                "rule": j + 1,
                "centers": dict(zip(self.names, self.centers[j].tolist())),
                "widths": dict(zip(self.names, self.widths[j].tolist())),
                "consequents": self.consequents[j].t().tolist(),
                "firing_share": None if self.firing_share is None else float(self.firing_share[j]),
            })
        return out


_LOAD_EVENTS: dict[tuple[int, int], ResizeEvent] = {}  # copy_from's "load" events by (old, new) rule count


def _unwrapped(x: Tensor) -> Tensor:
    """The plain tensor under torch.func wrappers (vmap: with its batch dimension; grad: the values)."""
    f = torch._C._functorch
    while f.is_functorch_wrapped_tensor(x):
        x = f.get_unwrapped(x)
    return x


class GFNN(OptimizerTrackingMixin, StateFormatMixin, nn.Module):
    """Generalised fuzzy neural network with a run-time rule base (paper eq. 3, spec §1).

    Args:
        in_features: r, the number of inputs.
        out_features: s, the number of outputs.
        order: 1 for first-order TSK consequents (p = r + 1 terms per rule), 0 for constants (p = 1).
        normalize: divide firing strengths by their sum (D-FNN style). Default False (GD-FNN).
        dtype, device: of every tensor; default ``torch.get_default_dtype()`` and CPU.

        train_premises: whether ``centers`` and ``log_widths`` require gradients. Default True: like
            any torch module, ``torch.optim.Adam(net.parameters())`` then trains the whole network
            (premises and consequents). The online learner, the adaptive law and the closed loop do not
            use autograd, so the flag costs them nothing; ``False`` freezes the premises (they stay
            Parameters, with ``requires_grad=False``) for consequent-only gradient training.

    State (all registered, so ``.to()``, ``state_dict`` and ``deepcopy`` work):
        centers: Parameter (u, r), rule centres in the scaled input space.
        log_widths: Parameter (u, r), log sigma: what optimisers update (positivity by construction).
        widths: buffer (u, r), per-input widths sigma = exp(log_widths), all > 0: the exact value every
            forward pass uses. An assignment (``net.widths = t``) sets ``log_widths`` in the same call;
            an in-place write updates ``log_widths`` at the next read or optimiser step (before the step:
            the step starts from the written widths). An optimiser step of ``log_widths`` updates it
            right after the step (any other in-place change of ``log_widths``: at its next read).
        weight: Parameter (u, p, s); ``weight[j, 0]`` is rule j's constant term, ``weight[j, 1 + i]``
            the coefficient of input i. ``weight.reshape(u * p, s)`` is the W of eq. (3).
        input_offset, input_scale: buffers (r,); the network sees ``(x - offset) / scale``
            (identity by default, see :meth:`set_input_range`).

    ``state_dict`` holds ``centers``, ``widths`` (exact), ``weight``, ``input_offset``, ``input_scale``
    (format 1, as before trainable premises); ``log_widths`` is derived on load (a state dict that holds
    ``log_widths`` instead of ``widths`` loads too). Under ``torch.func.functional_call`` substitute
    ``centers``, ``log_widths`` and ``weight``, not the ``widths`` buffer.

    The network starts with zero rules; its output is then zeros.

    Edits between ``backward()`` and ``step()``: :meth:`add_rules` and :meth:`remove_rules` keep the
    pending gradients of the surviving rules (new rules' rows zero); a ``load`` that changes the rule
    count drops them (every rule is replaced). ``torch.compile`` follows rule edits with one recompile
    in all (see :meth:`_compile_inputs`); ``torch.vmap``, ``torch.func.grad`` and ``functional_call``
    check their inputs in torch.
    """

    _version = FORMAT_VERSION

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        order: int = 1,
        normalize: bool = False,
        train_premises: bool = True,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(in_features, int) or in_features < 1:
            raise ValueError(f"in_features must be a positive int, got {in_features!r}")
        if not isinstance(out_features, int) or out_features < 1:
            raise ValueError(f"out_features must be a positive int, got {out_features!r}")
        if order not in (0, 1):
            raise ValueError(f"order must be 0 or 1, got {order!r}")
        dtype = torch.get_default_dtype() if dtype is None else dtype
        if not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating-point dtype, got {dtype}")
        self.in_features = in_features
        self.out_features = out_features
        self.order = order
        self.normalize = bool(normalize)
        r, p, s = in_features, self.num_terms, out_features
        kw = {"dtype": dtype, "device": device}
        self.centers = nn.Parameter(torch.empty(0, r, **kw), requires_grad=bool(train_premises))
        self.log_widths = nn.Parameter(torch.empty(0, r, **kw), requires_grad=bool(train_premises))
        # the exact widths: a persistent buffer under the name "widths", read through the property below
        # (register_buffer refuses a name the class defines, so the entry is made directly)
        self._buffers["widths"] = torch.empty(0, r, **kw)
        self.register_buffer("input_offset", torch.zeros(r, **kw))
        self.register_buffer("input_scale", torch.ones(r, **kw))
        self.weight = nn.Parameter(torch.empty(0, p, s, **kw))
        self._resize_hooks: collections.OrderedDict[int, Callable] = collections.OrderedDict()
        self._optimizers: list = []  # weak references to tracked optimisers (see track_optimizer)
        self._wsync: tuple = ()
        self._record_widths()
        watch_widths(self)

    # ------------------------------------------------------------------ widths <-> log_widths
    def _widths_key(self) -> tuple:
        raw, buf = self._parameters["log_widths"], self._buffers["widths"]
        return (raw, raw._version, raw.data_ptr(), buf, buf._version, buf.data_ptr())

    def _record_widths(self) -> None:
        """Mark ``widths`` and ``log_widths`` as agreeing (after every edit that sets both)."""
        self.__dict__["_wsync"] = self._widths_key()  # (not through Module.__setattr__: a plain attribute)

    def sync_widths(self) -> Tensor:
        """Bring ``widths`` and ``log_widths`` into agreement and return the widths buffer.

        Whichever changed since the last agreement wins: ``log_widths`` (an optimiser step, an assignment
        of its data) sets ``widths = exp(log_widths)``; else ``widths`` (the learner writing it, in place
        or by assignment) sets ``log_widths = log(widths)``. Nothing changed: a few integer compares.
        """
        old = self._wsync
        raw, buf = self._parameters["log_widths"], self._buffers["widths"]
        if (len(old) == 6 and raw is old[0] and buf is old[3] and raw._version == old[1]
                and buf._version == old[4] and raw.data_ptr() == old[2] and buf.data_ptr() == old[5]):
            return buf  # (the key's compares one by one, without building it: this runs a few times a block)
        key = self._widths_key()
        raw_same = len(old) == 6 and old[0] is raw and old[1:3] == key[1:3]
        with torch.no_grad():
            if not raw_same:
                new = raw.detach().exp()
                if new.shape == buf.shape and new.dtype == buf.dtype and new.device == buf.device:
                    buf.copy_(new)  # in place: views of the buffer (the learner's arrays) stay valid
                else:
                    self._buffers["widths"] = buf = new
            else:
                new = buf.detach().log()
                if new.shape == raw.shape and new.dtype == raw.dtype and new.device == raw.device:
                    raw.copy_(new)
                else:
                    replace_data(raw, new)
        self._record_widths()
        return buf

    @property
    def widths(self) -> Tensor:
        """sigma (u, r), the exact per-input widths (a buffer; see the class docstring).

        Assigning it (``net.widths = t``, t of shape (u, r), the network's dtype, finite, > 0) takes
        effect at once: the buffer becomes ``t`` (moved to the network's device) and ``log_widths`` is
        set to log(t) in place in the same call, so an optimiser step after the assignment (between
        ``backward()`` and ``step()`` too) starts from the assigned widths: ``log_widths.grad`` is kept
        and applied to log(t). A rejected value leaves the network unchanged.
        """
        return self.sync_widths()

    def __setattr__(self, name: str, value) -> None:
        if name == "widths" and "_wsync" in self.__dict__:
            self._assign_widths(value)
        else:
            super().__setattr__(name, value)

    @no_grad_fast
    def _assign_widths(self, value) -> None:
        """``net.widths = value``: the buffer and log_widths together (see :attr:`widths`)."""
        if not isinstance(value, Tensor):
            raise TypeError(f"widths must be a torch.Tensor, got {type(value).__name__}")
        raw = self._parameters["log_widths"]
        if value.dtype != raw.dtype:
            raise TypeError(f"widths has dtype {value.dtype} but the network is {raw.dtype}")
        if tuple(value.shape) != tuple(raw.shape):
            raise ValueError(f"widths must have shape {tuple(raw.shape)} (num_rules, in_features), got "
                             f"{tuple(value.shape)}: add or remove rules with add_rules / remove_rules")
        value = value.detach().to(raw.device)
        if not bool(torch.isfinite(value).all()) or not bool((value > 0).all()):
            raise ValueError("widths must be finite and all > 0")
        raw.copy_(value.log())
        self._buffers["widths"] = value
        self._record_widths()

    def premise_widths(self) -> Tensor:
        """The widths a forward pass uses: with autograd on ``log_widths``, exp(log_widths) as a
        differentiable tensor whose value is the ``widths`` buffer wherever the two agree to rounding (so
        the value is the learner's exact widths, the derivative that of exp); otherwise the buffer.

        Under ``torch.compile`` this runs eagerly (:meth:`_compile_inputs`). Under
        ``torch.func.functional_call`` with substituted ``log_widths`` or ``widths`` nothing is written:
        the substituted tensors give the value, as above."""
        raw = self._parameters["log_widths"]
        old, buf = self._wsync, self._buffers["widths"]
        if len(old) == 6 and (buf is not old[3] or (raw is not old[0] and type(raw) is not nn.Parameter)):
            return exact_exp(raw, buf)  # (functional_call substituted one of them: nothing is written)
        if not (raw.requires_grad and torch.is_grad_enabled()):
            return self.sync_widths()
        return exact_exp(raw, self._buffers["widths"])

    def _rule_tensors(self) -> tuple[Tensor, Tensor, Tensor]:
        """(centers, widths, weight) for an evaluation: the Parameters and :meth:`premise_widths`, or,
        under ``torch.compile``, the same values from :meth:`_compile_inputs`."""
        if torch.compiler.is_compiling():
            return self._compile_inputs()
        return self._parameters["centers"], self.premise_widths(), self._parameters["weight"]

    @torch.compiler.disable
    def _compile_inputs(self) -> tuple[Tensor, Tensor, Tensor]:
        """The rule tensors handed to a compiled evaluation, made eagerly (one graph break before the
        graph): the widths agreement (version and pointer compares) stays out of the graph and its
        guards, and the tensors come as views rather than as Parameters, whose shapes dynamo keeps
        static (``force_parameter_static_shapes``). So the rule count is an ordinary dynamic size: the
        first rule edit after compiling recompiles once (automatic dynamic shapes), later ones not at all
        (``torch.compile(net, dynamic=True)``: not even once). Gradients flow through the views."""
        c, a = self._parameters["centers"], self._parameters["weight"]
        return c.view_as(c), self.premise_widths().view_as(c), a.view_as(a)

    def __setstate__(self, state) -> None:
        super().__setstate__(state)
        if "_wsync" in self.__dict__:
            self._record_widths()  # a copy (deepcopy, pickle) agrees as the original did at the copy
            watch_widths(self)

    def _apply(self, fn, recurse: bool = True):
        self.sync_widths()
        out = super()._apply(fn, recurse)
        self._record_widths()
        return out

    @no_grad_fast
    def _set_premises(self, centers: Tensor, widths: Tensor, log_widths: Tensor | None = None) -> None:
        """Replace the premise tensors' data in place (Parameter objects kept); ``log_widths`` defaults
        to log(widths)."""
        self.sync_widths()
        replace_data(self._parameters["centers"], centers)
        replace_data(self._parameters["log_widths"], widths.log() if log_widths is None else log_widths)
        self._buffers["widths"] = widths
        self._record_widths()

    # ------------------------------------------------------------------ shapes and helpers
    @property
    def num_rules(self) -> int:
        """u, the current number of rules."""
        return self.centers.shape[0]

    @property
    def num_terms(self) -> int:
        """p, consequent terms per rule: r + 1 for order 1, 1 for order 0."""
        return self.in_features + 1 if self.order == 1 else 1

    @staticmethod
    def term_major_permutation(u: int, p: int, device: torch.device | str | None = None) -> Tensor:
        """Index ``perm`` (u*p,) such that ``Phi[..., perm]`` is in the spec's term-major order.

        The regressor is stored rule-major (column ``j*p + t``); term-major (spec §1, used by the error
        reduction ratio) is ``[phi_1..phi_u, x_1 phi_1..x_1 phi_u, ...]``, i.e. column ``t*u + j``.
        """
        return torch.arange(u * p, device=device).view(u, p).t().reshape(-1)

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, order={self.order}, "
            f"normalize={self.normalize}, num_rules={self.num_rules}"
        )

    def _checked_rule_tensors(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`_check_input` of ``x``, then :meth:`_rule_tensors` (under ``torch.compile`` these come
        first, so that the traced code reads no Parameter: see :meth:`_compile_inputs`)."""
        if torch.compiler.is_compiling():
            tensors = self._compile_inputs()
            self._check_input(x, dtype=tensors[0].dtype)
            return tensors
        self._check_input(x)
        return self._rule_tensors()

    def _check_input(self, x: Tensor, name: str = "x", dtype: torch.dtype | None = None) -> None:
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        dtype = self._parameters["centers"].dtype if dtype is None else dtype
        if x.dtype != dtype:
            raise TypeError(f"{name} has dtype {x.dtype} but the network is {dtype}")
        if x.ndim == 0 or x.shape[-1] != self.in_features:
            raise ValueError(
                f"{name} must have shape (..., {self.in_features}), got {tuple(x.shape)}"
            )
        if torch.compiler.is_compiling():
            return
        if torch._C._functorch.peek_interpreter_stack() is not None:
            # under a torch.func transform (vmap, grad, jacrev, ...): in torch, on the plain tensor beneath
            # (vmap's batched tensor allows no data-dependent bool; NumPy sees no storage there)
            finite = torch.isfinite(_unwrapped(x)).all()
        elif x.is_cpu and x.dtype in _NUMPY_FLOATS:  # (NumPy: cheaper on small arrays)
            finite = _np.isfinite(x.detach().numpy()).all()
        else:
            finite = torch.isfinite(x).all()
        if not bool(finite):
            raise ValueError(f"{name} contains NaN or inf")

    # ------------------------------------------------------------------ evaluation
    def scale_input(self, x: Tensor) -> Tensor:
        """The network's view of raw inputs: ``(x - input_offset) / input_scale``, (..., r)."""
        return (x - self.input_offset) / self.input_scale

    def set_input_range(self, mins: Sequence[float] | Tensor | None, maxs: Sequence[float] | Tensor | None):
        """Map each input's range [min_i, max_i] affinely onto [-1, 1] inside the network (spec §2.0).

        ``None`` restores the identity. Only allowed while the network has no rules, since centres and
        widths live in the scaled space.
        """
        if self.num_rules:
            raise ValueError("set_input_range is only allowed on a network with zero rules")
        kw = {"dtype": self.centers.dtype, "device": self.centers.device}
        if mins is None and maxs is None:
            self.input_offset.zero_()
            self.input_scale.fill_(1.0)
            return self
        lo = torch.as_tensor(mins, **kw).reshape(-1)
        hi = torch.as_tensor(maxs, **kw).reshape(-1)
        if lo.shape != (self.in_features,) or hi.shape != (self.in_features,):
            raise ValueError(f"mins and maxs must each hold {self.in_features} values")
        if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            raise ValueError("input range contains NaN or inf")
        if not bool((hi > lo).all()):
            raise ValueError("every input range needs max > min")
        self.input_offset.copy_((hi + lo) / 2)
        self.input_scale.copy_((hi - lo) / 2)
        return self

    def distances(self, x: Tensor) -> Tensor:
        """Mahalanobis-like distances md_j(x) (..., u) of raw inputs x (..., r) to every rule (spec §1)."""
        c, w, _ = self._checked_rule_tensors(x)
        return sq_distances(self.scale_input(x), c, w).sqrt()

    def firing(self, x: Tensor) -> Tensor:
        """Firing strengths phi_j(x) (..., u) of raw inputs x (..., r) (normalised if ``normalize``)."""
        c, w, _ = self._checked_rule_tensors(x)
        return firing_strengths(self.scale_input(x), c, w, self.normalize)

    def regressor(self, x: Tensor) -> Tensor:
        """Phi(x) of eq. (3), (..., u*p), rule-major: column ``j*p + t`` is ``phi_j * [1, x_1..x_r][t]``.

        ``x`` are raw inputs (..., r); the x terms are the scaled inputs. Use
        :meth:`term_major_permutation` for the spec's term-major order.
        """
        c, w, _ = self._checked_rule_tensors(x)
        return regressor_terms(self.scale_input(x), c, w, self.order, self.normalize)

    def forward(self, x: Tensor) -> Tensor:
        """y = W^T Phi(x) (eq. 3): raw inputs x (..., r) -> outputs (..., s).

        Raises ValueError for NaN or inf in ``x`` (also ``firing`` and ``regressor``), except under
        ``torch.compile``: a compiled forward skips that data-dependent check (it would break the graph)
        and returns NaN for a NaN input, so check inputs before a compiled network where they may be bad.
        """
        c, w, a = self._checked_rule_tensors(x)
        return gfnn_forward(self.scale_input(x), c, w, a, order=self.order, normalize=self.normalize)

    @no_grad_fast
    def rule_table(self, x: Tensor | None = None, names: Sequence[str] | None = None) -> RuleTable:
        """Every rule's centres, widths and consequents in raw input units, and its firing share on ``x``.

        Args:
            x: optional raw inputs (n, r) (or (..., r)) for the firing shares (:class:`RuleTable`).
            names: the r input names (default x1..xr).
        Returns:
            a :class:`RuleTable` (float64 CPU tensors). Centres and widths are mapped back from the scaled
            space (c = offset + scale c_scaled, sigma = |scale| sigma_scaled); the consequents of eq. (3)
            are rewritten for raw x: a_i / scale_i for input i, a_0 - sum_i a_i offset_i / scale_i for
            the constant.
        Raises:
            ValueError: names not r strings; x of the wrong shape or with NaN or inf. TypeError: x not a
            tensor of the network's dtype.
        """
        r = self.in_features
        if names is None:
            names = tuple(f"x{i + 1}" for i in range(r))
        else:
            names = tuple(names)
            if len(names) != r or not all(isinstance(n, str) and n for n in names):
                raise ValueError(f"names must be {r} non-empty strings, got {list(names)!r}")
        share = None
        if x is not None:
            phi = self.firing(x).double().cpu()
            phi = phi.reshape(-1, phi.shape[-1]) if phi.numel() else phi.new_zeros(0, self.num_rules)
            tot = phi.sum(-1, keepdim=True)
            share = (phi / tot.where(tot > 0, torch.ones_like(tot))).sum(0) / max(phi.shape[0], 1)
        off = self.input_offset.detach().double().cpu()
        sc = self.input_scale.detach().double().cpu()
        c = off + sc * self.centers.detach().double().cpu()
        w = sc.abs() * self.widths.detach().double().cpu()
        a = self.weight.detach().double().cpu().clone()  # (u, p, s)
        if self.order == 1:
            coef = a[:, 1:, :] / sc[:, None]
            const = a[:, :1, :] - (coef * off[:, None]).sum(1, keepdim=True)
            a = torch.cat([const, coef], dim=1)
        return RuleTable(names, c, w, a, share, self.normalize)

    # ------------------------------------------------------------------ structure edits
    def register_resize_hook(self, hook: Callable[[GFNN, ResizeEvent], None]) -> RemovableHandle:
        """Call ``hook(module, event)`` after every structure edit (add, remove, load).

        Dependents (an RLS covariance, the adaptive law's bounds) resize their own state there, so that
        structure and state change in the same call. Hooks are not copied by ``deepcopy`` or pickling:
        a copy of the network has no dependents.
        """
        handle = RemovableHandle(self._resize_hooks)
        self._resize_hooks[handle.id] = hook
        return handle

    def _emit(self, event: ResizeEvent) -> None:
        for hook in list(self._resize_hooks.values()):
            hook(self, event)

    def __getstate__(self):
        self.sync_widths()  # a copy (deepcopy, pickle) starts from agreeing widths and log_widths
        state = super().__getstate__()
        state = dict(state)
        state["_resize_hooks"] = collections.OrderedDict()
        state["_optimizers"] = []  # a copy's parameters are new: no optimiser holds them
        state.pop("_copy_memo", None)  # (views of this network's and another's tensors: not the copy's)
        state.pop("_weight_copy", None)
        return state

    def _as_rule_tensor(self, value, shape: tuple[int, ...], name: str) -> Tensor:
        if not isinstance(value, Tensor):
            value = torch.as_tensor(value, dtype=self.centers.dtype, device=self.centers.device)
        if value.dtype != self.centers.dtype:
            raise TypeError(f"{name} has dtype {value.dtype} but the network is {self.centers.dtype}")
        if value.ndim == len(shape) - 1:
            value = value.unsqueeze(0)
        if value.ndim != len(shape) or tuple(value.shape[1:]) != shape[1:] or (
            shape[0] >= 0 and value.shape[0] != shape[0]
        ):
            want = ("k",) + shape[1:] if shape[0] < 0 else shape
            raise ValueError(f"{name} must have shape {want}, got {tuple(value.shape)}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return value.to(self.centers.device)

    @no_grad_fast
    def add_rules(self, centers: Tensor, widths: Tensor, weight: Tensor | None = None) -> Tensor:
        """Append k rules in place.

        Args:
            centers: (k, r) or (r,), in the scaled input space.
            widths: same shape as centers, all > 0.
            weight: (k, p, s) or (p, s) consequents; zeros when None.
        Returns:
            the indices (k,) of the new rules (the last k).

        Pending gradients (an edit between ``backward()`` and ``step()``) are kept for the existing rules,
        and the new rules' rows of ``centers.grad``, ``log_widths.grad`` and ``weight.grad`` are zero, so
        the step moves the old rules as it would have and leaves the new ones where they were put (with
        a tracked optimiser, see :meth:`track_optimizer`; weight decay still acts on them).
        """
        r, p, s = self.in_features, self.num_terms, self.out_features
        c = self._as_rule_tensor(centers, (-1, r), "centers")
        k = c.shape[0]
        w = self._as_rule_tensor(widths, (k, r), "widths")
        if not bool((w > 0).all()):
            raise ValueError("widths must all be > 0")
        if weight is None:
            a = c.new_zeros(k, p, s)
        else:
            a = self._as_rule_tensor(weight, (k, p, s), "weight")
        u = self.num_rules
        ev = ResizeEvent("add", u, u + k, num_added=k)
        self._remap_optimizers(ev)
        grads = self._remapped_grads(ev)
        self._set_premises(torch.cat([self.centers.data, c]), torch.cat([self.widths, w]),
                           torch.cat([self.log_widths.data, w.log()]))
        replace_data(self.weight, torch.cat([self.weight.detach(), a]))
        set_grads(grads)
        self._emit(ev)
        return torch.arange(u, u + k, device=self.centers.device)

    def _keep_mask(self, index_or_mask) -> Tensor:
        u = self.num_rules
        if isinstance(index_or_mask, (list, tuple)) and len(index_or_mask) == 0:
            index_or_mask = torch.empty(0, dtype=torch.long)
        idx = torch.as_tensor(index_or_mask, device=self.centers.device)
        if idx.dtype == torch.bool:
            if idx.shape != (u,):
                raise ValueError(f"a rule mask must have shape ({u},), got {tuple(idx.shape)}")
            return ~idx
        if idx.dtype.is_floating_point or idx.dtype.is_complex:
            raise TypeError("rule indices must be integers or a bool mask")
        idx = idx.reshape(-1).long()
        if idx.numel() and (int(idx.min()) < -u or int(idx.max()) >= u):
            raise ValueError(f"rule index out of range for {u} rules: {idx.tolist()}")
        keep = torch.ones(u, dtype=torch.bool, device=self.centers.device)
        keep[idx % max(u, 1)] = False
        return keep

    @no_grad_fast
    def remove_rules(self, index_or_mask) -> int:
        """Remove rules in place, keeping the order of the rest.

        Args:
            index_or_mask: an int, a sequence or LongTensor of indices (negative allowed), or a bool
                mask (u,) that is True for the rules to remove.
        Returns:
            the number of rules removed.

        Pending gradients keep the rows of the surviving rules (an edit between ``backward()`` and
        ``step()``: the step moves the survivors as it would have).
        """
        keep = self._keep_mask(index_or_mask)
        u = self.num_rules
        if bool(keep.all()):
            return 0
        ev = ResizeEvent("remove", u, int(keep.sum()), keep=keep)
        self._remap_optimizers(ev)
        grads = self._remapped_grads(ev)
        self._set_premises(self.centers.detach()[keep], self.widths[keep], self.log_widths.detach()[keep])
        replace_data(self.weight, self.weight.detach()[keep])
        set_grads(grads)
        self._emit(ev)
        return u - self.num_rules

    @no_grad_fast
    def copy_from(self, other: GFNN) -> None:
        """Make this network a copy of ``other`` in place: rules (centres, widths), weights and input
        scaling, in this network's dtype and device; the ``weight`` Parameter object is kept (and its
        storage, when the rule count, dtype and device are the same: the values are copied into it) and a
        "load" resize event fires (as :meth:`load_state_dict` does). ``other`` must have the same r, s, order
        and normalisation. For copies between live networks (a controller taking its learner's estimate
        every few samples), without the checkpoint validation and snapshot of ``load_state_dict``. When
        the premises (centres, widths, log widths, input scaling) already hold ``other``'s values bit for
        bit since the last copy from it (CPU floats), their tensors are kept rather than replaced by equal
        copies, so caches keyed on them stay valid; the weights are always copied.

        Raises:
            ValueError: ``other`` is not a GFNN of the same kind.
        """
        if not isinstance(other, GFNN):
            raise ValueError(f"copy_from needs a GFNN, got {type(other).__name__}")
        mine = (self.in_features, self.out_features, self.order, self.normalize)
        theirs = (other.in_features, other.out_features, other.order, other.normalize)
        if mine != theirs:
            raise ValueError(f"copy_from: (r, s, order, normalize) {theirs} does not match {mine}")
        mine_c = self._parameters["centers"]
        old_u = mine_c.shape[0]

        def copy(t: Tensor) -> Tensor:  # (a clone where nothing converts: the same values, less overhead)
            t = t.detach()
            dtype, device = mine_c.dtype, mine_c.device  # (read here: only a copy needs them)
            return t.clone() if t.dtype == dtype and t.device == device else t.to(dtype=dtype, device=device)

        op, ob = other._parameters, other._buffers
        new_u = op["centers"].shape[0]
        ev = _LOAD_EVENTS.get((old_u, new_u))
        if ev is None:  # (events are frozen: one per rule-count pair serves every copy)
            if len(_LOAD_EVENTS) > 4096:
                _LOAD_EVENTS.clear()
            ev = _LOAD_EVENTS.setdefault((old_u, new_u), ResizeEvent("load", old_u, new_u))
        self._remap_optimizers(ev)
        ow = other.sync_widths()  # synced with other's log_widths
        if not self._same_premises(other, ow):
            self._set_premises(copy(op["centers"]), copy(ow), copy(op["log_widths"]))
            for name in ("input_offset", "input_scale"):
                value = copy(ob[name])
                if _module_mod._global_buffer_registration_hooks:  # (what Module.__setattr__ would run)
                    setattr(self, name, value)
                else:
                    self._buffers[name] = value
            self._remember_copy(other)
        # (else the premises and the scaling already hold other's values bit for bit: kept as they are, so
        # caches keyed on them, e.g. a controller's regressor of its desired trajectory, stay valid)
        w, ow_ = self._parameters["weight"], op["weight"]
        wc = self.__dict__.get("_weight_copy")  # (NumPy views of both weights from the last such copy)
        if (wc is not None and wc[0] is w and wc[2] is ow_ and w.data_ptr() == wc[1]
                and ow_.data_ptr() == wc[3] and w.shape == ow_.shape == wc[4].shape):
            _np.copyto(wc[4], wc[5])  # (the copy below through the views of the same memory: the same bytes)
        elif (w.shape == ow_.shape and w.dtype == ow_.dtype and w.device == ow_.device and w.is_contiguous()
                and ow_.is_contiguous() and w.data_ptr() != ow_.data_ptr()):
            # the same values into the same storage (as load_state_dict copies): views of the weight and
            # caches keyed on its storage (the adaptive law's NumPy views) stay valid
            w.detach().copy_(ow_.detach())
            if w.is_cpu and w.dtype in _NUMPY_FLOATS:
                self.__dict__["_weight_copy"] = (w, w.data_ptr(), ow_, ow_.data_ptr(), w.detach().numpy(),
                                                 ow_.detach().numpy())
        else:
            replace_data(w, copy(ow_))
        self._emit(ev)

    def _same_premises(self, other: GFNN, other_widths: Tensor) -> bool:
        """Whether this network's centres, widths, log widths and input scaling equal ``other``'s bit for
        bit, so that copying them would change nothing: both sides hold the tensors (same objects and
        storage) with the bytes that the last :meth:`copy_from` from ``other`` left (compared through NumPy
        views kept from then: any edit, in place, through ``.data`` or by a new storage, is seen).
        Only for CPU tensors of one float dtype (else False: the copy is made)."""
        memo = self.__dict__.get("_copy_memo")
        if memo is None or memo[0]() is not other:
            return False
        mp, op, mb, ob = self._parameters, other._parameters, self._buffers, other._buffers
        mine = (mp["centers"], self.sync_widths(), mp["log_widths"], mb["input_offset"], mb["input_scale"])
        theirs = (op["centers"], other_widths, op["log_widths"], ob["input_offset"], ob["input_scale"])
        for (a, av, ak, b, bv, bk, data), x, y in zip(memo[1], mine, theirs):
            # (no version compare: the bytes are compared, and an in-place write of the same bytes leaves
            # the same values; caches keyed on a version see its bump themselves)
            if (x is not a or y is not b or x.data_ptr() != ak or y.data_ptr() != bk
                    or av.tobytes() != data or bv.tobytes() != data):
                return False
        return True

    def _remember_copy(self, other: GFNN) -> None:
        """After a copy from ``other``: what :meth:`_same_premises` checks next time (CPU floats only)."""
        mp, op, mb, ob = self._parameters, other._parameters, self._buffers, other._buffers
        mine = (mp["centers"], self._buffers["widths"], mp["log_widths"], mb["input_offset"],
                mb["input_scale"])
        theirs = (op["centers"], other._buffers["widths"], op["log_widths"], ob["input_offset"],
                  ob["input_scale"])
        entries = []
        for x, y in zip(mine, theirs):
            if not (x.is_cpu and y.is_cpu and x.dtype == y.dtype and x.dtype in _NUMPY_FLOATS
                    and x.is_contiguous() and y.is_contiguous()):
                self.__dict__.pop("_copy_memo", None)
                return
            xv, yv = x.detach().numpy(), y.detach().numpy()
            data = xv.tobytes()
            if yv.tobytes() != data:  # (cannot happen after a copy; safe side)
                self.__dict__.pop("_copy_memo", None)
                return
            entries.append((x, xv, x.data_ptr(), y, yv, y.data_ptr(), data))
        self.__dict__["_copy_memo"] = (weakref.ref(other), entries)

    # ------------------------------------------------------------------ loading (format: state_format.py)
    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        state_dict = self._complete_widths(state_dict, prefix)
        u = self._validate_state(state_dict, prefix)
        old_u = self.num_rules
        if u is not None and u != self.num_rules:
            # resize before the copy (as lazy modules materialise), keeping the Parameter objects
            r, p, s = self.in_features, self.num_terms, self.out_features
            kw = {"dtype": self.centers.dtype, "device": self.centers.device}
            self._remap_optimizers(ResizeEvent("load", old_u, u))
            self._set_premises(torch.empty(u, r, **kw), torch.ones(u, r, **kw), torch.zeros(u, r, **kw))
            replace_data(self.weight, torch.empty(u, p, s, **kw))
        n_missing = len(missing_keys)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)
        self._record_widths()
        # the extra state (format version) is optional: tensor-only exports (safetensors) omit it
        extra_key = prefix + "_extra_state"
        if extra_key in missing_keys[n_missing:]:
            missing_keys.remove(extra_key)
        if u is not None:
            self._emit(ResizeEvent("load", old_u, u))

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Load a state dict of any rule count; a rejected one leaves the network (and the state of the
        optimisers it tracks) unchanged.

        Format 1 state dicts (``widths`` without ``log_widths``: every checkpoint and export before
        trainable premises) load as they are: ``log_widths = log(widths)``.

        Raises:
            ValueError: inconsistent rule counts between tensors, wrong r or s, widths <= 0, NaN or inf,
                widths and log_widths that disagree, a newer format version, or a different
                ``order``/``normalize``.
            RuntimeError: missing or unexpected keys (with ``strict``), as ``nn.Module`` does.
        """
        self.sync_widths()
        snapshot = {k: v.detach().clone() for k, v in self.state_dict(keep_vars=True).items()
                    if isinstance(v, Tensor)}
        opt_snapshot = [(opt, {id(p): dict(opt.state[p]) for p in self._parameters.values()
                               if p in opt.state}) for opt in self._tracked_optimizers()]
        try:
            return super().load_state_dict(state_dict, strict=strict, assign=assign)
        except Exception:
            u = self.num_rules
            self._restore(snapshot)
            for opt, states in opt_snapshot:
                for p in self._parameters.values():
                    if id(p) in states:
                        opt.state[p] = states[id(p)]
            if u != self.num_rules:
                self._emit(ResizeEvent("load", u, self.num_rules))
            raise

    @torch.no_grad()
    def _restore(self, snapshot: dict[str, Tensor]) -> None:
        self._set_premises(snapshot["centers"], snapshot["widths"], snapshot["log_widths"])
        replace_data(self.weight, snapshot["weight"])
        self.input_offset = snapshot["input_offset"]
        self.input_scale = snapshot["input_scale"]
