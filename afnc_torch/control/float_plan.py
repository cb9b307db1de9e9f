"""What the AFNC prepares once (per run, or per controller) from its reference objects for the float path.

* :func:`float_nominal`: the nominal model's float form ``z (3m floats) -> tau (m floats)``, where the
  nominal inverse dynamics is an arm's own ``inverse_dynamics`` (its reference;
  tests/test_loop_fast_paths.py ``test_float_inverse_dynamics_equals_the_tensor_method_bit_for_bit``,
  ``test_nominal_row_equals_nominal_at``).
* :func:`two_link_coefficients`: the two-link arm's (a1, a2, a3, a4), with which ``AFNC._update_filtered``
  writes the nominal arm's inverse dynamics out per step (against :func:`float_nominal`:
  tests/test_sensing.py ``test_filtered_residual_written_out_equals_the_nominal_models``).
* :func:`smoothing_kernels`: the "filtered" acceleration reading's kernels (the least-squares derivative at
  the centre of a window and its form on step differences).
* :func:`adopt_learner_state`: a saved learner state re-packed for the controller's own learner (warm
  start with ``learner_state=``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch

from ..learning import GFNNLearner
from .base import defined_in

__all__ = ["adopt_learner_state", "float_nominal", "smoothing_kernels", "two_link_coefficients"]


@functools.lru_cache(maxsize=16)
def smoothing_kernels(n: int, dt: float, degree: int = 4) -> tuple[tuple, tuple]:
    """The "filtered" reading's kernels for half-width n (see ``AFNC._update_filtered``): (d_j, j = -n..n:
    the derivative at the centre of the least-squares polynomial of ``degree`` through 2n + 1 samples,
    in 1/s; exact on polynomials of that degree), (w_i, i = -n..n-1: the kernel on the step differences
    that d is, w_i = dt sum_(j > i) d_j, sum 1)."""
    j = np.arange(-n, n + 1, dtype=np.float64)
    V = np.vander(j, degree + 1, increasing=True)  # (2n+1, degree+1)
    row = np.linalg.pinv(V)[1]  # the fit's linear coefficient: the slope at the centre per unit step
    d = row / dt
    w = np.cumsum(d[::-1])[::-1][1:] * dt  # w_i = dt sum_(j > i) d_j, i = -n..n-1
    return tuple(d.tolist()), tuple(w.tolist())


def two_link_coefficients(nominal: Callable | None) -> tuple | None:
    """(a1, a2, a3, a4) of a nominal model that is a two-link arm's own ``inverse_dynamics`` (as
    :func:`float_nominal` finds it; unbatched float64 coefficients), else None."""
    if float_nominal(nominal) is None:
        return None
    owner = nominal.__self__
    co = getattr(owner, "coefficients", None)
    if co is None or co.dim() != 1 or co.shape[0] < 4 or not hasattr(owner, "coefficients_of"):
        return None
    return tuple(float(v) for v in owner.coefficients_of(co, 1)[:4])


def float_nominal(nominal: Callable | None) -> Callable | None:
    """The float form ``z (3m floats) -> tau (m floats)`` of a nominal inverse dynamics that is an arm's
    own ``inverse_dynamics`` method (bound, defined by the same class as the arm's
    ``float_inverse_dynamics``, unbatched float64 parameters); None for any other callable."""
    owner, func = getattr(nominal, "__self__", None), getattr(nominal, "__func__", None)
    if owner is None or getattr(nominal, "__name__", None) != "inverse_dynamics":
        return None
    cls = type(owner)
    home = defined_in(cls, "inverse_dynamics")
    if home is None or func is not vars(home)["inverse_dynamics"] or home is not defined_in(
            cls, "float_inverse_dynamics"):
        return None
    try:
        return owner.float_inverse_dynamics()
    except ValueError:  # batched or non-float64 parameters
        return None


def adopt_learner_state(learner: GFNNLearner, state: dict) -> dict:
    """A saved learner state re-packed for ``learner`` (its own config, window size and input range):
    the covariance and the sample count as saved, the most recent samples of the saved window in order.

    Raises:
        ValueError: not a learner state, or a covariance that does not fit the learner's network.
    """
    if not isinstance(state, dict) or not {"data_x", "data_t", "count", "pos", "P", "num_seen"} <= set(state):
        raise ValueError("learner_state is not a GFNNLearner state dict")
    if learner.config.consequents != "recursive":
        raise ValueError("learner_state needs the recursive learner (gfnn.consequents='recursive')")
    own = learner.state_dict()
    X, T = torch.as_tensor(state["data_x"]), torch.as_tensor(state["data_t"])
    count, pos = int(state["count"]), int(state["pos"])
    if X.ndim != 2 or X.shape[1] != own["data_x"].shape[1] or T.shape != (X.shape[0], own["data_t"].shape[1]):
        raise ValueError(f"learner_state holds samples of shape {tuple(X.shape)}, {tuple(T.shape)}; the "
                         f"learner needs (n, {own['data_x'].shape[1]}), (n, {own['data_t'].shape[1]})")
    if not 0 <= count <= X.shape[0]:
        raise ValueError(f"learner_state count {count} does not fit its {X.shape[0]} stored samples")
    saved_recursive = dict(state.get("config") or {}).get("consequents", "recursive") == "recursive"
    if saved_recursive and count == X.shape[0]:  # a full ring: oldest sample at pos
        order = torch.arange(count).add(pos).remainder(count)
    else:
        order = torch.arange(count)
    X, T = X[order], T[order]
    window = learner.config.window
    n = min(count, window)
    out = dict(own)
    out["data_x"] = own["data_x"].new_zeros(own["data_x"].shape)
    out["data_t"] = own["data_t"].new_zeros(own["data_t"].shape)
    out["data_x"][:n] = X[count - n:].to(out["data_x"])
    out["data_t"][:n] = T[count - n:].to(out["data_t"])
    out["count"], out["pos"] = n, n % window
    out["num_seen"] = int(state["num_seen"])
    out["P"] = None if state["P"] is None else torch.as_tensor(state["P"])
    return out
