"""Optimiser tracking across rule edits: a torch optimiser keeps working while the G-FNN's rule count
changes (spec §1: rules are added and pruned at run time; the Parameters keep their identity).

- :class:`OptimizerTrackingMixin`: the :class:`~afnc_torch.network.GFNN` methods that remap a tracked
  optimiser's per-parameter state rows (:meth:`~OptimizerTrackingMixin.track_optimizer`) and the pending
  gradients on every rule edit. A mixin, so that these methods are read beside the global hooks they
  rely on (and ``network/gfnn.py`` stays under 800 lines); the methods are GFNN's own
  (``GFNN.track_optimizer`` is public API) and use only the GFNN's ``_parameters`` and ``_optimizers``
  (set by ``GFNN.__init__``).
- :func:`replace_data` and :func:`set_grads`: how an edit gives a Parameter its resized tensor and its
  remapped gradient while keeping the object (every optimiser and hook holds the Parameter itself);
- the global optimiser step hooks: :func:`watch_widths` registers a network whose ``widths`` follow
  ``log_widths`` right before and after any optimiser's step; a step check refuses a step of an
  *untracked* optimiser whose state predates a rule edit.

No equation here: bookkeeping only (nothing computes with the values). This module imports only
:func:`~afnc_torch.network.regressor.no_grad_fast` from the package.
"""

from __future__ import annotations

import weakref

import torch
from torch import Tensor
from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook
from torch.utils.hooks import RemovableHandle

from .regressor import no_grad_fast

__all__ = ["OptimizerTrackingMixin", "replace_data", "set_grads", "watch_widths"]


class OptimizerTrackingMixin:
    """The optimiser methods of :class:`~afnc_torch.network.GFNN` (see the module docstring)."""

    def track_optimizer(self, optimizer: torch.optim.Optimizer) -> RemovableHandle:
        """Keep ``optimizer``'s per-parameter state in step with this network's rule edits.

        From this call on, every :meth:`add_rules`, :meth:`remove_rules`, :meth:`copy_from` and
        shape-changing :meth:`load_state_dict` remaps the optimiser's state of ``centers``,
        ``log_widths`` and ``weight``: every state tensor shaped like the parameter (Adam's and AdamW's
        ``exp_avg``, ``exp_avg_sq``, ``max_exp_avg_sq``; SGD's ``momentum_buffer``; RMSprop's
        ``square_avg``, ``grad_avg``, ``momentum_buffer``; Adagrad's ``sum``; ...) keeps the rows of the
        surviving rules, and new rules get the optimiser's initial state: zeros, Adagrad's ``sum`` its
        ``initial_accumulator_value``, Rprop's ``step_size`` its ``lr``. A load that changes the rule
        count replaces every rule, so every row restarts. Scalars (``step``) are per tensor in torch
        and are kept. The optimiser is held by a weak reference.

        An optimiser that is *not* tracked and holds state of a parameter whose rule count changed
        raises a RuntimeError naming this method at its next ``step()``, instead of a shape error deep
        inside torch (an optimiser that steps through ``Optimizer.step``; edits that end at the old rule
        count, one rule removed and one added, leave shapes that match and cannot be told apart).

        Returns:
            a handle whose ``remove()`` stops the tracking.
        Raises:
            TypeError: not a ``torch.optim.Optimizer``. ValueError: it holds none of this network's
            parameters.
        """
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(f"track_optimizer needs a torch.optim.Optimizer, got {type(optimizer).__name__}")
        mine = {id(p) for p in self._parameters.values()}
        if not any(id(p) in mine for g in optimizer.param_groups for p in g["params"]):
            raise ValueError("the optimizer holds none of this network's parameters (centers, log_widths, "
                             "weight)")
        for ref in self._optimizers:
            if ref[1]() is optimizer:
                return ref[0]
        handle = _ListHandle(self._optimizers)
        self._optimizers.append((handle, weakref.ref(optimizer)))
        _install_step_check()
        return handle

    def _tracked_optimizers(self) -> list:
        self._optimizers[:] = [h for h in self._optimizers if h[1]() is not None]
        return [h[1]() for h in self._optimizers]

    @no_grad_fast
    def _remap_optimizers(self, event) -> None:
        """Before a structure edit (``event``, its :class:`~afnc_torch.network.ResizeEvent`): remap tracked
        optimisers' state rows (see :meth:`track_optimizer`) and note the edit for the untracked-optimiser
        check."""
        if event.kind == "load" and event.old_num_rules == event.new_num_rules:
            return
        for p in self._parameters.values():
            _note_edit(p, tuple(p.shape))
        for opt in self._tracked_optimizers():
            for p in self._parameters.values():
                st = opt.state.get(p)
                if not st:
                    continue
                group = next((g for g in opt.param_groups if any(q is p for q in g["params"])), {})
                for key, v in list(st.items()):
                    if not isinstance(v, Tensor) or tuple(v.shape) != tuple(p.shape):
                        continue
                    st[key] = _remap_rows(v, event, _initial_value(opt, group, key))

    def _remapped_grads(self, event) -> list:
        """Before an add or remove (``event``, its :class:`~afnc_torch.network.ResizeEvent`): each
        parameter's pending gradient with the edit's rows (survivors' rows kept, new rows zero), as
        (parameter, gradient) pairs that the edit sets after it has resized the parameters."""
        out = []
        for p in self._parameters.values():
            g = p.grad
            if g is not None and not g.is_sparse and tuple(g.shape) == tuple(p.shape):
                out.append((p, _remap_rows(g, event, 0.0)))
        return out


def replace_data(p: Tensor, value: Tensor) -> None:
    """Give Parameter ``p`` the tensor ``value`` in place (``set_``: the object, and so every optimiser's
    and hook's reference to it, is kept). Unlike assigning ``p.data``, ``set_`` also renews autograd's
    record of the shape, so a graph built before a rule edit cannot reduce the next gradient to the old
    shape. A gradient of another shape is dropped (it belongs to the old rules)."""
    if torch.is_grad_enabled():
        with torch.no_grad():
            p.set_(value)
    else:
        p.set_(value)
    if p.grad is not None and p.grad.shape != p.shape:
        p.grad = None


def set_grads(grads: list) -> None:
    """After an add or remove: give each parameter its remapped gradient (the pairs of
    :meth:`OptimizerTrackingMixin._remapped_grads`)."""
    for p, g in grads:
        p.grad = g


def _remap_rows(v: Tensor, event, init: float) -> Tensor:
    """A state tensor (u, ...) after a rule edit (``event``, a ResizeEvent): surviving rows kept, new rows
    ``init``."""
    if event.kind == "add":
        new = v.new_full((event.num_added,) + tuple(v.shape[1:]), init)
        return torch.cat([v, new])
    if event.kind == "remove":
        return v[event.keep.to(v.device)]
    return v.new_full((event.new_num_rules,) + tuple(v.shape[1:]), init)


def _initial_value(opt, group, key: str) -> float:
    """The value a fresh optimiser starts a state entry at (zeros unless torch says otherwise)."""
    if isinstance(opt, torch.optim.Adagrad) and key == "sum":
        return float(group.get("initial_accumulator_value", 0.0))
    if isinstance(opt, torch.optim.Rprop) and key == "step_size":
        lr = group.get("lr", 0.0)
        return float(lr.item() if isinstance(lr, Tensor) else lr)
    return 0.0


class _ListHandle:
    """``remove()`` drops this handle's entry from a list (the tracked optimisers)."""

    def __init__(self, entries: list) -> None:
        self._entries = entries

    def remove(self) -> None:
        self._entries[:] = [e for e in self._entries if e[0] is not self]

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.remove()


# Every G-FNN by its log_widths Parameter: id -> weak reference (an entry goes with its network). The
# optimiser step hooks below bring a stepped network's widths and log_widths into agreement.
_WIDTH_NETS: dict[int, weakref.ref] = {}
_WIDTH_HOOKS: tuple = ()


def watch_widths(net) -> None:
    """Register the G-FNN ``net`` (at its construction and unpickling) with the optimiser step hooks that
    bring its widths and log_widths into agreement (:func:`_sync_stepped_widths`); installs the hooks
    once. The entry goes with the network."""
    key = id(net._parameters["log_widths"])

    def gone(ref, key=key):
        if _WIDTH_NETS.get(key) is ref:
            del _WIDTH_NETS[key]

    _WIDTH_NETS[key] = weakref.ref(net, gone)
    global _WIDTH_HOOKS
    if not _WIDTH_HOOKS:
        _WIDTH_HOOKS = (register_optimizer_step_pre_hook(_sync_stepped_widths),
                        register_optimizer_step_post_hook(_sync_stepped_widths))


def _sync_stepped_widths(optimizer, args, kwargs) -> None:
    """Global optimizer step pre- and post-hook: every G-FNN whose ``log_widths`` the optimiser holds
    has its widths and log_widths brought into agreement (see :meth:`GFNN.sync_widths`) before the step
    (an in-place write of ``net.widths`` after ``backward()`` is the value the step starts from) and
    after it (``net.widths`` is exp(log_widths) at once, not at its next read). Cost: one dict look-up
    per parameter of the optimiser; none for an optimiser that keeps its own state (the adaptive law)."""
    if not _WIDTH_NETS or getattr(optimizer, "follows_rule_edits", False):
        return
    for group in optimizer.param_groups:
        for p in group["params"]:
            ref = _WIDTH_NETS.get(id(p))
            net = ref() if ref is not None else None
            if net is not None and net._parameters.get("log_widths") is p:
                net.sync_widths()


# Parameters of G-FNNs whose rule count changed, with the shapes they had before: id -> (weak reference,
# shapes); an entry goes with its parameter. The step check below only looks at these.
_EDITED: dict[int, tuple] = {}
_STEP_CHECK: RemovableHandle | None = None


def _note_edit(p: Tensor, old_shape: tuple) -> None:
    entry = _EDITED.get(id(p))
    if entry is None or entry[0]() is not p:
        key = id(p)
        _EDITED[key] = (weakref.ref(p, lambda _ref, key=key: _EDITED.pop(key, None)), {old_shape})
    else:
        entry[1].add(old_shape)
    _install_step_check()


def _install_step_check() -> None:
    global _STEP_CHECK
    if _STEP_CHECK is None:
        _STEP_CHECK = register_optimizer_step_pre_hook(_check_optimizer_state)


def _check_optimizer_state(optimizer, args, kwargs) -> None:
    """Global optimizer step pre-hook: refuse a step whose state of a G-FNN parameter predates a rule
    edit (the optimiser was not tracked). Cost: one look-up per edited G-FNN parameter. An optimiser
    that resizes its own state (``follows_rule_edits = True``, the adaptive law) is not checked."""
    if not _EDITED or getattr(optimizer, "follows_rule_edits", False):
        return
    state = optimizer.state
    for ref, shapes in list(_EDITED.values()):
        p = ref()
        st = state.get(p) if p is not None and p in state else None
        if not st:
            continue
        shape = tuple(p.shape)
        for key, v in st.items():
            if isinstance(v, Tensor) and v.ndim == len(shape) and tuple(v.shape) != shape \
                    and tuple(v.shape) in shapes:
                raise RuntimeError(
                    f"{type(optimizer).__name__} holds state {key!r} of shape {tuple(v.shape)} for a G-FNN "
                    f"parameter that is now {shape} after a rule edit: call net.track_optimizer(optimizer) "
                    "right after building the optimizer, so that rule edits remap its state (or build a "
                    "new optimizer after the edit)"
                )
