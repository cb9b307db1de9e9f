"""The G-FNN's state-dict format: its version, the checks a state dict must pass before anything is
copied, and the migration of format 1 (``widths`` without ``log_widths``).

:class:`StateFormatMixin` holds the :class:`~afnc_torch.network.GFNN` methods that define the format
(``get_extra_state``, ``_save_to_state_dict``, the validation and the widths completion). A mixin rather
than helper functions because three of them are ``nn.Module`` overrides; kept apart from
``network/gfnn.py`` so that the format (what a valid checkpoint holds, how old ones read) is one file and
the G-FNN module stays under 800 lines. The loading itself (resizing the rules to the state dict's count,
the resize events, the roll-back of a rejected load) stays on GFNN with the other rule edits. The methods
use only the GFNN's attributes (``in_features``, ``num_terms``, ``out_features``, ``order``,
``normalize``) and :meth:`~afnc_torch.network.GFNN.sync_widths`.

No equation here. This module imports nothing from the package.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["FORMAT_VERSION", "StateFormatMixin"]

# 2: log_widths (the widths' Parameter) beside widths; format 1 (widths alone) still loads
FORMAT_VERSION = 2


class StateFormatMixin:
    """The state-dict format methods of :class:`~afnc_torch.network.GFNN` (see the module docstring)."""

    def get_extra_state(self):
        return {"format_version": FORMAT_VERSION, "order": self.order, "normalize": self.normalize}

    def set_extra_state(self, state) -> None:
        pass  # validated in _load_from_state_dict before anything is copied

    def _validate_state(self, state_dict, prefix: str) -> int | None:
        """Check a state dict's GFNN entries; return its rule count (None when its tensors are absent)."""
        extra = state_dict.get(prefix + "_extra_state")
        if extra is not None:
            if not isinstance(extra, dict) or "format_version" not in extra:
                raise ValueError("corrupt GFNN extra state in checkpoint")
            if int(extra["format_version"]) > FORMAT_VERSION:
                raise ValueError(
                    f"checkpoint format version {extra['format_version']} is newer than this "
                    f"library's ({FORMAT_VERSION})"
                )
            for key in ("order", "normalize"):
                if key in extra and extra[key] != getattr(self, key):
                    ours = getattr(self, key)
                    raise ValueError(f"checkpoint has {key}={extra[key]!r}, the network has {ours!r}")
        names = ("centers", "widths", "weight")
        if not all(prefix + n in state_dict for n in names):
            return None
        c, w, a = (state_dict[prefix + n] for n in names)
        r, p, s = self.in_features, self.num_terms, self.out_features
        for name, t in zip(names, (c, w, a)):
            if not isinstance(t, Tensor):
                raise ValueError(f"checkpoint entry {prefix + name} is not a tensor")
            if not t.dtype.is_floating_point:
                raise ValueError(f"checkpoint entry {prefix + name} is not floating point")
        if c.ndim != 2 or c.shape[1] != r:
            raise ValueError(f"checkpoint centers have shape {tuple(c.shape)}, expected (u, {r})")
        u = c.shape[0]
        if tuple(w.shape) != (u, r):
            raise ValueError(f"checkpoint widths have shape {tuple(w.shape)}, expected ({u}, {r})")
        if tuple(a.shape) != (u, p, s):
            raise ValueError(f"checkpoint weight has shape {tuple(a.shape)}, expected ({u}, {p}, {s})")
        for name, t in zip(names, (c, w, a)):
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"checkpoint entry {prefix + name} contains NaN or inf")
        if not bool((w > 0).all()):
            raise ValueError("checkpoint widths must all be > 0")
        for name in ("input_offset", "input_scale"):
            t = state_dict.get(prefix + name)
            if t is not None and (not isinstance(t, Tensor) or tuple(t.shape) != (r,)):
                raise ValueError(f"checkpoint entry {prefix + name} must have shape ({r},)")
            if t is not None and not bool(torch.isfinite(t).all()):
                raise ValueError(f"checkpoint entry {prefix + name} contains NaN or inf")
        scale = state_dict.get(prefix + "input_scale")
        if scale is not None and not bool((scale != 0).all()):
            raise ValueError("checkpoint input_scale must be non-zero")
        return u

    def _save_to_state_dict(self, destination, prefix, keep_vars) -> None:
        self.sync_widths()  # widths = exp(log_widths) after an optimiser step
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _complete_widths(self, state_dict, prefix: str):
        """The state dict with both ``widths`` and ``log_widths`` (format 1 holds widths alone, a dict
        built from ``named_parameters`` log_widths alone); both given must agree to rounding."""
        kw, klw = prefix + "widths", prefix + "log_widths"
        w, lw = state_dict.get(kw), state_dict.get(klw)
        if w is None and lw is None:
            return state_dict
        for name, t in ((kw, w), (klw, lw)):
            if t is not None and not (isinstance(t, Tensor) and t.dtype.is_floating_point):
                raise ValueError(f"checkpoint entry {name} is not a floating-point tensor")
        sd = dict(state_dict)
        with torch.no_grad():
            if w is None:
                sd[kw] = lw.detach().exp()
            elif lw is None:
                sd[klw] = w.detach().log()
            else:
                if tuple(w.shape) != tuple(lw.shape):
                    raise ValueError(f"checkpoint widths {tuple(w.shape)} and log_widths {tuple(lw.shape)} "
                                     "differ in shape")
                e = lw.detach().to(w.dtype).exp()
                tol = 16 * torch.finfo(torch.promote_types(w.dtype, lw.dtype)).eps
                if not bool(((e - w.detach()).abs() <= tol * w.detach().abs()).all()):
                    raise ValueError("checkpoint widths and exp(log_widths) disagree (one edited, not the "
                                     "other?)")
        return sd
