"""The regressor of eq. (3): its one reference, :func:`regressor_terms`, and the fast forms beside it.

For scaled inputs x (..., r) and rules with centres c_j and widths sigma_j (u, r) (spec §1)::

    md_j(x)^2 = sum_i ((x_i - c_ij) / sigma_ij)^2          :func:`sq_distances`   (no factor 1/2)
    phi_j(x)  = exp(-md_j(x)^2)                            :func:`firing_strengths` (normalised: D-FNN)
    [1, x_1..x_r] (order 1), [1] (order 0)                 :func:`tsk_terms`      (the TSK terms)
    Phi(x)    = [phi_j(x) * terms(x)]_j, rule-major        :func:`regressor_terms` (the reference)
    y(x)      = W^T Phi(x)                                 eq. (3)

The fast forms, each tested against the reference (the test is named in its docstring):

- :func:`regressor_cpu`: the reference (normalize=False) on NumPy arrays, bit for bit, for the few rows a
  learner or controller updates at a time;
- :func:`gfnn_forward`: the output y = W^T Phi(x) as a pure, differentiable function, without forming Phi;
- the matrix-product branch of :func:`sq_distances` (from :data:`MATMUL_PAIRS` sample-rule pairs on).

Also here: :func:`exact_exp` (the widths a forward pass uses: exp of the log widths, valued at the exact
widths) and :func:`no_grad_fast`, the no-grad decorator of the 1 kHz paths (the G-FNN's, the adaptive
law's, the controller's). This module imports nothing from the package.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as _np
import torch
from torch import Tensor

__all__ = [
    "MATMUL_PAIRS",
    "exact_exp",
    "firing_strengths",
    "gfnn_forward",
    "no_grad_fast",
    "regressor_cpu",
    "regressor_terms",
    "sq_distances",
    "tsk_terms",
]


# ---------------------------------------------------------------------- the reference (eq. 3)
# Above this many (sample, rule) pairs the squared distances are computed by one matrix product
# instead of the (..., u, r) difference tensor: ~10x faster for large batches, at a rounding error of
# about eps * (|x| / sigma)^2 in md^2 (negligible for inputs scaled to [-1, 1] and in float64).
MATMUL_PAIRS = 1 << 15


def sq_distances(xn: Tensor, centers: Tensor, widths: Tensor) -> Tensor:
    """md_j(x)^2 (..., u) = sum_i ((x_i - c_ij) / sigma_ij)^2 (spec §1) from xn (..., r), (u, r).

    The reference is the difference form (below :data:`MATMUL_PAIRS` pairs); from there on one matrix
    product, within a few eps of it (tests/test_fast_paths.py::
    test_matmul_distance_branch_equals_the_definition)."""
    u = centers.shape[0]
    if xn.numel() // max(xn.shape[-1], 1) * u < MATMUL_PAIRS:
        d = (xn.unsqueeze(-2) - centers) / widths
        return (d * d).sum(-1)
    iw2 = widths.reciprocal().square()  # (u, r)
    # [x^2, x, 1] @ [1/sigma^2; -2 c/sigma^2; sum c^2/sigma^2] in one product
    xa = torch.cat([xn * xn, xn, torch.ones_like(xn[..., :1])], dim=-1)
    m = torch.cat([iw2, -2 * centers * iw2, (centers * centers * iw2).sum(-1, keepdim=True)], dim=-1)
    return (xa @ m.t()).clamp_min(0)


def firing_strengths(xn: Tensor, centers: Tensor, widths: Tensor, normalize: bool) -> Tensor:
    """phi (..., u) from scaled inputs xn (..., r), centers and widths (u, r) (divided by their sum when
    ``normalize``)."""
    phi = torch.exp(-sq_distances(xn, centers, widths))
    if normalize:
        phi = phi / phi.sum(-1, keepdim=True).clamp_min(torch.finfo(phi.dtype).tiny)
    return phi


def tsk_terms(xn: Tensor, order: int) -> Tensor:
    """Consequent terms (..., p): [1, x_1..x_r] for order 1, [1] for order 0."""
    one = torch.ones(xn.shape[:-1] + (1,), dtype=xn.dtype, device=xn.device)
    return torch.cat([one, xn], dim=-1) if order == 1 else one


def regressor_terms(xn: Tensor, centers: Tensor, widths: Tensor, order: int, normalize: bool) -> Tensor:
    """Phi (..., u*p), rule-major, of scaled inputs xn (..., r) (eq. 3): the reference regressor, and
    :meth:`GFNN.regressor` without its checks (for callers whose inputs are known finite: the learner's
    stored samples, a controller's desired trajectory). Each row depends on its own input only, so rows
    computed in any grouping agree bit for bit (below the matmul branch of :func:`sq_distances`)."""
    phi = firing_strengths(xn, centers, widths, normalize)
    return (phi.unsqueeze(-1) * tsk_terms(xn, order).unsqueeze(-2)).flatten(-2)


# ---------------------------------------------------------------------- its fast forms
def regressor_cpu(xn, centers, widths, order: int, *, as_numpy: bool = False) -> Tensor:
    """:func:`regressor_terms` (normalize=False) for float CPU arrays xn (n, r), centers and widths (u, r)
    given as NumPy arrays, with the elementwise steps in NumPy and the two steps whose rounding is
    torch's own (the sum over the inputs and exp) in torch on the same layout: the same bits as
    :func:`regressor_terms` (each elementwise step is one IEEE operation either way), at a fraction of the
    per-operation cost on the few rows a learner updates at a time.

    Tested against :func:`regressor_terms` bit for bit: tests/test_gfnn_regressor.py::
    test_regressor_cpu_equals_regressor_terms_bit_for_bit, and by row and column blocks in
    tests/test_fast_paths.py::test_partial_regressors_equal_the_full_regressor_bit_for_bit."""
    d = (xn[:, None, :] - centers) / widths
    sq = torch.from_numpy(d * d).sum(-1)  # (n, u)
    phi = sq.neg_().exp_().numpy()
    if order == 1:
        terms = _np.empty((xn.shape[0], xn.shape[1] + 1), dtype=xn.dtype)
        terms[:, 0] = 1.0
        terms[:, 1:] = xn
    else:
        terms = _np.ones((xn.shape[0], 1), dtype=xn.dtype)
    out = (phi[:, :, None] * terms[:, None, :]).reshape(xn.shape[0], -1 if xn.shape[0] else
                                                         centers.shape[0] * terms.shape[1])
    return out if as_numpy else torch.from_numpy(out)


def gfnn_forward(
    xn: Tensor, centers: Tensor, widths: Tensor, weight: Tensor, *, order: int = 1, normalize: bool = False
) -> Tensor:
    """The network's output as a pure function of its tensors (eq. 3); differentiable in all of them.

    Args:
        xn: scaled inputs (..., r).
        centers, widths: (u, r).
        weight: (u, p, s) with p = r + 1 (order 1) or 1 (order 0).
    Returns:
        y: (..., s).

    Equals ``regressor_terms(xn, ...) @ weight.reshape(u * p, s)`` to rounding (the sums are grouped by
    rule rather than over all u*p columns at once): tests/test_gfnn_regressor.py::
    test_gfnn_forward_equals_regressor_terms_times_w, and tests/test_gfnn.py::test_matches_loop.
    """
    u, p, s = weight.shape
    if u == 0:
        return xn.new_zeros(xn.shape[:-1] + (s,))
    phi = firing_strengths(xn, centers, widths, normalize)  # (..., u)
    terms = tsk_terms(xn, order)  # (..., p)
    rule_out = (terms @ weight.permute(1, 0, 2).reshape(p, u * s)).unflatten(-1, (u, s))  # (..., u, s)
    return (phi.unsqueeze(-2) @ rule_out).squeeze(-2)


# ---------------------------------------------------------------------- the widths a forward pass uses
def exact_exp(raw: Tensor, buf: Tensor) -> Tensor:
    """exp(raw), differentiable in raw, whose value is ``buf`` bit for bit wherever the two agree to
    rounding (4 eps relative), else exp(raw); exp(raw) itself when the shapes or dtypes differ.

    The widths a forward pass uses (:meth:`GFNN.premise_widths`: raw the log widths, buf the exact
    widths). Tested in tests/test_gfnn_regressor.py::test_exact_exp_has_the_buffers_value_and_exps_gradient
    and tests/test_gfnn_train.py::test_written_widths_are_used_exactly_in_every_mode."""
    w = raw.exp()
    if buf.shape != w.shape or buf.dtype != w.dtype:
        return w
    tol = 4 * torch.finfo(w.dtype).eps
    exact = torch.where((w.detach() - buf).abs() <= tol * buf, buf, w.detach())
    return w + (exact - w.detach())  # Sterbenz: buf - w is exact, so the sum is buf bit for bit


# ---------------------------------------------------------------------- the fast paths' no-grad
def no_grad_fast(fn: Callable) -> Callable:
    """``@torch.no_grad()`` for a function called in a 1 kHz loop: a plain call when grad mode is already
    off (a simulation runs under no_grad), without creating and entering a context object (a few
    microseconds a call)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not torch.is_grad_enabled():
            return fn(*args, **kwargs)
        with torch.no_grad():
            return fn(*args, **kwargs)

    return wrapper
