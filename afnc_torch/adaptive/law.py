"""The adaptive law of the paper's eqs. (14)-(17): gradient adaptation of the G-FNN consequents with
projection onto the constraint set Gamma = {||w_i|| <= ||w_i(0)||} (eq. 16, Theorem 4.1).

Two layers, as torch.optim does (``SGD`` + ``sgd()``):

* :func:`adaptive_law_step` / :func:`projected_step`: pure functional kernels, batched over any leading
  dimensions (e.g. ``(B, u*p, s)`` for B plants evaluated at once). No autograd, no Python branching on
  data, so one implementation serves the single controller and batched evaluations.
* :class:`AdaptiveLaw`: a ``torch.optim.Optimizer`` over a G-FNN's ``weight`` Parameter (u, p, s), whose
  rule-major reshape (u*p, s) is the W of eq. (3). It honours the Optimizer contract: ``step()`` after
  :meth:`AdaptiveLaw.set_inputs`, or ``step(closure)`` with a closure returning the law's inputs
  (regressor, error, dt); the direct ``step(regressor, error, dt)`` stays. Its state (``w0``,
  ``bound``) follows the network's rule edits through the network's resize hook, and ``state_dict``
  round trips (with shape checks).

Discrete projection. Over a step of length dt the rate of eq. (14), g_i = kappa Phi e^T P b_i, is first
projected as in eq. (17) (its radial component is removed when w_i is on the boundary and g_i points
outward), then the Euler step is taken and the result is projected back onto the ball (radially). The
second projection is what makes Theorem 4.1 hold after every discrete step: Euler along the tangent of a
sphere leaves the sphere by O(dt^2), and a step from the interior can cross the boundary.

In floating point. "||w_i|| <= ||w_i(0)|| after every step" holds exactly, in float32 and float64, on
every path (the generic kernel, the NumPy kernel of :class:`AdaptiveLaw`, the factored and the compiled
kernels), for the norm computed in any order of summation: a column whose computed ||w_i||^2 lies within
a few rounding errors of bound^2 (or beyond) is scaled onto the radius bound (1 - 2 gamma), with gamma =
(N + 8) eps a bound on the relative rounding of a sum of N squares (:func:`_ball_guard`); before this
guard, a boundary step could end one ulp outside. The columns it moves move by ~1e-14 relative (float64).

Factored rate. When the rate has the form G = Phi^T R, as the mean rate of a block of L control steps
does (Phi (L, N) the block's regressors, R (L, s) the steps' kappa e^T P b_i / L), the step needs W only
through ||w_i||^2, w_i^T G_i = sum_l (Phi W)_li R_li and ||G_i||^2 = R_i^T (Phi Phi^T) R_i, and the new W
is a per-column scale of W plus Phi^T (R times a per-column factor). :func:`projected_step_factored` is
that specialisation of :func:`projected_step` (the same cases, the same arithmetic up to rounding, tested
equal): given Phi W (which a controller computes anyway for its feed-forward) it makes one scale-and-add
pass over W and one pass for the norms of the result (which the guard checks), instead of the generic
kernel's passes for G, the reductions, the step and the rescaling.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from ..network import no_grad_fast

__all__ = [
    "AdaptiveLaw",
    "LawStep",
    "adaptive_law_rate",
    "adaptive_law_step",
    "projected_step",
    "projected_step_factored",
    "FactoredLawStep",
    "CASE_NAMES",
]

# the cases of eq. (17), as returned per output column by the kernels
CASE_NAMES = ("interior", "boundary_inward", "boundary_projected", "clipped")
INTERIOR, BOUNDARY_INWARD, BOUNDARY_PROJECTED, CLIPPED = range(4)


class LawStep(NamedTuple):
    """Result of one discrete step of the law.

    Attributes:
        weight: the new W (..., N, s).
        case: (..., s) int64, which case of eq. (17) applied to each column ``w_i``:
            0 interior (first line of 17), 1 on the boundary moving inward (first line), 2 on the boundary
            with the outward component removed (second line), 3 a step from the interior that crossed the
            boundary and was projected back onto it.
    """

    weight: Tensor
    case: Tensor


def _ball_gamma(n: int, eps: float) -> float:
    """A bound on the relative rounding error of a computed ||w||^2 of ``n`` terms, whatever the order of
    summation (recursive, pairwise or blocked: at most (n - 1) eps for the sums and eps for the squares),
    with room to spare: (n + 8) eps."""
    return (n + 8) * eps


def _boundary_tol(dtype: torch.dtype, n: int = 1) -> float:
    """Relative band of ||w_i||^2 around bound^2 that counts as "on the boundary" in eq. (17): wide enough
    to hold a column that the radial guard put at bound (1 - 2 gamma) (see :func:`_ball_guard`)."""
    eps = torch.finfo(dtype).eps
    return max(64 * eps, 8 * _ball_gamma(n, eps))


def _ball_guard(nn2, bound, b2, n: int, eps: float, tiny: float):
    """The radial guard that makes Theorem 4.1 hold exactly in floating point.

    ``nn2`` is the computed ||w_i||^2 of the new column (n terms). Columns whose computed squared norm is
    within 3 gamma of bound^2 or beyond (``guard``) are scaled onto the radius bound (1 - 2 gamma), where
    gamma = :func:`_ball_gamma`. Then ||w_i|| <= bound holds for the true norm *and* for any other way of
    computing it (torch.linalg.norm, NumPy, another summation order), not only for this ``nn2``: a column
    left alone is inside by at least 3 gamma, a scaled one by at least gamma after the rounding of the
    scaling itself (the error analysis is in docs/numerics.md).
    Works on tensors and on Python floats. Returns (guard, scale) with scale < 1 where guard holds.
    """
    gam = _ball_gamma(n, eps)
    guard = nn2 > b2 * (1 - 3 * gam)
    if isinstance(nn2, Tensor):
        shrink = bound * (1 - 2 * gam) / nn2.clamp_min(tiny).sqrt()
        return guard, torch.where(guard, shrink, torch.ones_like(nn2))
    return guard, (bound * (1 - 2 * gam) / math.sqrt(max(nn2, tiny)) if guard else 1.0)


def adaptive_law_rate(phi: Tensor, error: Tensor, PB: Tensor, kappa: float | Tensor) -> Tensor:
    """The unprojected rate of eq. (14): G[..., :, i] = kappa * Phi * (e^T P b_i).

    Args:
        phi: regressor Phi(z_d) (..., N), N = u*p, rule-major as :meth:`GFNN.regressor` returns it.
        error: the tracking error vector e = [e; e'; ...; e^(n-1)] (..., m*n) (eq. 6), e = z_d - z.
        PB: P @ B (..., m*n, s) with P from eq. (15) and B = [0; G] (eq. 12); broadcast over the batch.
        kappa: the adaptation gain (> 0), a float or a tensor broadcastable to (..., 1, 1).
    Returns:
        G: (..., N, s).
    """
    r = (error.unsqueeze(-2) @ PB).squeeze(-2)  # (..., s): e^T P b_i
    if isinstance(kappa, Tensor) and kappa.ndim:
        kappa = kappa.reshape(kappa.shape + (1, 1))
    return (kappa * phi.unsqueeze(-1)) * r.unsqueeze(-2)


def projected_step(W: Tensor, bound: Tensor, G: Tensor, dt: float | Tensor) -> LawStep:
    """One discrete step of the projection algorithm (eq. 17) for a given unprojected rate G.

    Args:
        W: current weights (..., N, s); each column w_i is projected separately.
        bound: the radii (..., s), ``||w_i(0)||`` (times a margin); >= 0.
        G: the rate of eq. (14) (..., N, s) (see :func:`adaptive_law_rate`).
        dt: the step length (> 0), a float or a tensor broadcastable to (..., 1, 1).
    Returns:
        :class:`LawStep` with the new W (||w_i|| <= bound_i after the step whenever it held before, and
        also when it did not: the result is always inside the ball) and the case per column.
    """
    if isinstance(dt, Tensor) and dt.ndim:
        dt = dt.reshape(dt.shape + (1, 1))
    n = W.shape[-2]
    finfo = torch.finfo(W.dtype)
    tol = _boundary_tol(W.dtype, n)
    wn2 = (W * W).sum(-2)  # (..., s)
    wg = (W * G).sum(-2)
    b2 = bound * bound
    on = wn2 >= b2 * (1 - tol)
    outward = on & (wg > 0)
    coef = torch.where(outward, wg / wn2.clamp_min(finfo.tiny), torch.zeros_like(wg))
    W_new = W + dt * (G - coef.unsqueeze(-2) * W)
    nn2 = (W_new * W_new).sum(-2)
    over = nn2 > b2
    # radial projection of the columns that left the ball or lie within rounding of its sphere
    _, scale = _ball_guard(nn2, bound, b2, n, finfo.eps, finfo.tiny)
    W_new = W_new * scale.unsqueeze(-2)
    case = torch.where(
        outward,
        BOUNDARY_PROJECTED,
        torch.where(on, BOUNDARY_INWARD, torch.where(over, CLIPPED, INTERIOR)),
    )
    return LawStep(W_new, case)


def _projected_step_numpy(W: np.ndarray, bound: np.ndarray | list, G: np.ndarray, dt: float):
    """:func:`projected_step` for one (N, s) weight in NumPy, the per-column logic in Python floats (the
    same formulas and cases; the column sums may round differently by an ulp). Used by
    :meth:`AdaptiveLaw.step` for CPU tensors: a NumPy operation on a few hundred values costs ~1 us
    against ~4 us for a torch operation, and the law runs once per control block.
    Returns (new W, cases as a list of s ints)."""
    finfo = _FINFO[W.dtype.type]
    eps, tiny = finfo
    n = W.shape[0]
    tol = max(64 * eps, 8 * _ball_gamma(n, eps))
    bound = bound if isinstance(bound, list) else bound.tolist()
    wn2 = fast_einsum("ns,ns->s", W, W).tolist()
    wg = fast_einsum("ns,ns->s", W, G).tolist()
    b2 = [b * b for b in bound]
    on = [x >= y * (1 - tol) for x, y in zip(wn2, b2)]
    outward = [o and g > 0 for o, g in zip(on, wg)]
    coef = np.array([g / max(x, tiny) if o else 0.0 for g, x, o in zip(wg, wn2, outward)], dtype=W.dtype)
    # W + dt (G - coef W), the same three operations in one buffer
    W_new = np.multiply(coef, W)
    np.subtract(G, W_new, out=W_new)
    np.multiply(dt, W_new, out=W_new)
    np.add(W, W_new, out=W_new)
    nn2 = fast_einsum("ns,ns->s", W_new, W_new).tolist()
    over = [x > y for x, y in zip(nn2, b2)]
    scale = [_ball_guard(x, b, y, n, eps, tiny)[1] for x, b, y in zip(nn2, bound, b2)]
    if any(c != 1.0 for c in scale):
        W_new *= np.array(scale, dtype=W.dtype)
    case = [BOUNDARY_PROJECTED if w else BOUNDARY_INWARD if o else CLIPPED if v else INTERIOR
            for w, o, v in zip(outward, on, over)]
    return W_new, case


def _projected_step_numpy_(W: np.ndarray, bound: list[float], G: np.ndarray, dt: float,
                           buf: np.ndarray) -> list[int]:
    """:func:`_projected_step_numpy` in place: the new W written into W (N, s) itself, ``buf`` (N, s,
    C-contiguous like W) as scratch; the same operations on the same values in the same order (the
    column sums by the same einsum on the same layout), so the same bits. For the law's block step.
    Returns the cases (s ints)."""
    eps, tiny = _FINFO[W.dtype.type]
    n = W.shape[0]
    gam = (n + 8) * eps  # (_ball_gamma)
    tol = max(64 * eps, 8 * gam)
    wn2 = fast_einsum("ns,ns->s", W, W).tolist()
    wg = fast_einsum("ns,ns->s", W, G).tolist()
    b2, on, outward, coef = [], [], [], []
    for b, x, g in zip(bound, wn2, wg):  # (the columns' tests of _projected_step_numpy in one loop)
        y = b * b
        o = x >= y * (1 - tol)
        w = o and g > 0
        b2.append(y)
        on.append(o)
        outward.append(w)
        coef.append(g / max(x, tiny) if w else 0.0)
    coef = np.array(coef, dtype=W.dtype)
    np.multiply(coef, W, out=buf)  # W + dt (G - coef W)
    np.subtract(G, buf, out=buf)
    np.multiply(dt, buf, out=buf)
    np.add(W, buf, out=W)
    nn2 = fast_einsum("ns,ns->s", W, W).tolist()
    case = []
    scale = []
    shrink = False
    for x, b, y, w, o in zip(nn2, bound, b2, outward, on):
        if x > y * (1 - 3 * gam):  # (_ball_guard)
            scale.append(b * (1 - 2 * gam) / math.sqrt(max(x, tiny)))
            shrink = shrink or scale[-1] != 1.0
        else:
            scale.append(1.0)
        case.append(BOUNDARY_PROJECTED if w else BOUNDARY_INWARD if o else CLIPPED if x > y else INTERIOR)
    if shrink:
        W *= np.array(scale, dtype=W.dtype)
    return case


_FINFO = {t: (float(np.finfo(t).eps), float(np.finfo(t).tiny)) for t in (np.float32, np.float64)}
_NUMPY_DTYPES = (torch.float32, torch.float64)
_NP_DTYPE = {torch.float32: np.dtype(np.float32), torch.float64: np.dtype(np.float64)}

try:  # np.einsum without its Python wrapper (the same C routine: np.einsum calls it when optimize=False)
    from numpy._core.multiarray import c_einsum as fast_einsum
except ImportError:  # pragma: no cover - other NumPy layouts
    fast_einsum = np.einsum


def _numpy_ok(W: Tensor, G: Tensor, bound: Tensor, counts: Tensor) -> bool:
    return (W.is_cpu and G.is_cpu and bound.is_cpu and counts.is_cpu
            and W.dtype in _NUMPY_DTYPES and G.dtype in _NUMPY_DTYPES and bound.dtype in _NUMPY_DTYPES
            and not (W.requires_grad or G.requires_grad or bound.requires_grad)
            and counts.dtype == torch.long)


class FactoredLawStep(NamedTuple):
    """Result of :func:`projected_step_factored`: ``weight`` and ``case`` as :class:`LawStep`, and
    ``norm2`` (..., s), ||w_i||^2 of the new weight, summed over the formed ``weight`` (a caller may
    carry it to the next step instead of another pass over W)."""

    weight: Tensor
    case: Tensor
    norm2: Tensor


def projected_step_factored(
    W: Tensor,
    bound: Tensor,
    phi: Tensor,
    R: Tensor,
    dt: float | Tensor,
    *,
    ff: Tensor | None = None,
    norm2: Tensor | None = None,
    gram: Tensor | None = None,
    out: Tensor | None = None,
    compiled: bool = False,
) -> FactoredLawStep:
    """:func:`projected_step` (eq. 17) for a rate of the form G = Phi^T R, without forming G.

    The cases and the formulas are those of :func:`projected_step`; only the per-column quantities come
    from small factors: with wn2 = ||w_i||^2, wg = w_i^T G_i = sum_l (Phi W)_li R_li, gg = ||G_i||^2 =
    R_i^T (Phi Phi^T) R_i, coef = wg / wn2 on an outward boundary column (else 0) and a = 1 - dt coef,
    the Euler step is a W + dt G, of squared norm a^2 wn2 + 2 a dt wg + dt^2 gg, and the radial
    projection multiplies it by ``scale``; so the new W = (scale a) W + Phi^T (R scale dt), one pass.

    Args:
        W: current weights (..., N, s).
        bound: the radii (..., s), >= 0.
        phi: the factor Phi (..., L, N) (e.g. the regressors of a block of L steps, shared by a batch).
        R: the factor R (..., L, s); the rate is G = Phi^T R (..., N, s) (for a block's mean rate of
            eq. 14, R_li = kappa e_l^T P b_i / L).
        dt: the step length (> 0), a float or a tensor broadcastable to (..., 1).
        ff: optional Phi @ W (..., L, s) (a controller's feed-forward of the block); computed if None.
        norm2: optional ||w_i||^2 (..., s) (e.g. the previous step's ``norm2``); computed if None.
        gram: optional Phi @ Phi^T (..., L, L); computed if None.
        out: optional tensor for the new W (may be ``W`` itself: updated in place; ``ff`` and ``norm2``
            must then describe W before the call, as they do).
        compiled: run the per-column arithmetic (a dozen small operations on (..., s) and (..., L, s)
            tensors) through ``torch.compile`` as one fused loop; the passes over W stay eager. The first
            call compiles (seconds).
    Returns:
        :class:`FactoredLawStep` (weight, case, norm2).
    """
    if W.ndim < 2 or phi.ndim < 2 or R.ndim < 2:
        raise ValueError("W, phi and R must have at least two dimensions: (..., N, s), (..., L, N), "
                         "(..., L, s)")
    N, s, L = W.shape[-2], W.shape[-1], phi.shape[-2]
    if phi.shape[-1] != N or R.shape[-2:] != (L, s):
        raise ValueError(f"phi must be (..., L, {N}) and R (..., L, {s}) for W (..., {N}, {s}); got "
                         f"phi {tuple(phi.shape)}, R {tuple(R.shape)}")
    if ff is not None and ff.shape[-2:] != (L, s):
        raise ValueError(f"ff must be phi @ W of shape (..., {L}, {s}), got {tuple(ff.shape)}")
    if out is not None and out.shape != W.shape:
        raise ValueError(f"out must have the shape of W {tuple(W.shape)}, got {tuple(out.shape)}")
    if isinstance(dt, Tensor) and dt.ndim:
        dt = dt.reshape(dt.shape + (1,))
    ff = phi @ W if ff is None else ff
    gram = phi @ phi.mT if gram is None else gram
    wn2 = (W * W).sum(-2) if norm2 is None else norm2
    columns = _compiled_factored_columns() if compiled else _factored_columns
    alpha, Rs, case, _ = columns(ff, R, gram, wn2, bound, dt, N)
    alpha = alpha.unsqueeze(-2)
    phi_t = phi.mT
    if W.ndim == 2 and phi.ndim == 2:  # one pass: scale in place, then a rank-L update in place
        if out is W:
            out.mul_(alpha)  # (torch.mul with out=W aliasing its input is several times slower)
        else:
            out = torch.mul(W, alpha, out=out) if out is not None else W * alpha
        out.addmm_(phi_t.contiguous(), Rs)
    else:
        new = W * alpha + phi_t @ Rs
        out = new if out is None else out.copy_(new)
    # The factored ||w_new||^2 can differ from the formed W's by more than rounding of a sum of squares
    # (the two terms of the update may cancel), so the ball is checked on the formed W: one pass over W,
    # 1/L of the rank-L update's work. Columns within rounding of the sphere get the radial guard.
    finfo = torch.finfo(out.dtype)
    norm2 = (out * out).sum(-2)
    _, fix = _ball_guard(norm2, bound, bound * bound, N, finfo.eps, finfo.tiny)
    # unconditional (fix is exactly 1 on unguarded columns, and x * 1 is exact): no device sync per step
    out.mul_(fix.unsqueeze(-2))
    norm2 = norm2 * (fix * fix)
    return FactoredLawStep(out, case, norm2)


def _factored_columns(ff: Tensor, R: Tensor, gram: Tensor, wn2: Tensor, bound: Tensor, dt, n: int):
    """The per-column arithmetic of :func:`projected_step_factored` (eq. 17's cases and factors); ``n`` is
    the row count N of W (for the rounding bounds of :func:`_ball_guard`).

    Returns (alpha (..., s), R * scale dt (..., L, s), case (..., s), ||w_new||^2 (..., s) from the factors).
    """
    finfo = torch.finfo(wn2.dtype)
    tiny = finfo.tiny
    tol = _boundary_tol(wn2.dtype, n)
    wg = (ff * R).sum(-2)  # (..., s): w_i^T G_i
    gg = (R * (gram @ R)).sum(-2)  # ||G_i||^2
    b2 = bound * bound
    on = wn2 >= b2 * (1 - tol)
    outward = on & (wg > 0)
    coef = torch.where(outward, wg / wn2.clamp_min(tiny), torch.zeros_like(wg))
    a = 1 - dt * coef
    nn2 = (a * a * wn2 + 2 * dt * a * wg + dt * dt * gg).clamp_min(0)
    over = nn2 > b2
    _, scale = _ball_guard(nn2, bound, b2, n, finfo.eps, tiny)
    case = torch.where(
        outward,
        BOUNDARY_PROJECTED,
        torch.where(on, BOUNDARY_INWARD, torch.where(over, CLIPPED, INTERIOR)),
    )
    return scale * a, R * (scale * dt).unsqueeze(-2), case, scale * scale * nn2


_COMPILED: dict = {}


def _compiled_factored_columns():
    """``torch.compile`` of :func:`_factored_columns` (one fused loop over the columns), once per process."""
    if "columns" not in _COMPILED:
        _COMPILED["columns"] = torch.compile(_factored_columns, dynamic=False)
    return _COMPILED["columns"]


def adaptive_law_step(
    W: Tensor,
    bound: Tensor,
    phi: Tensor,
    error: Tensor,
    PB: Tensor,
    kappa: float | Tensor,
    dt: float | Tensor,
) -> LawStep:
    """One discrete step of the adaptive law with projection, eqs. (14) and (17), batched.

    Shapes: W (..., N, s), bound (..., s), phi (..., N), error (..., m*n), PB (..., m*n, s) (broadcast),
    kappa and dt scalars or tensors broadcastable to the batch. See :func:`projected_step`.
    """
    return projected_step(W, bound, adaptive_law_rate(phi, error, PB, kappa), dt)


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
            self._reset(p, margin)
            self.load_resets = getattr(self, "load_resets", 0) + 1

    def _group_of(self, p: Tensor) -> dict:
        for g in self.param_groups:
            for q in g["params"]:
                if q is p:
                    return g
        raise ValueError("tensor is not a parameter of this AdaptiveLaw")  # pragma: no cover

    def _reset(self, p: Tensor, margin: float) -> None:
        # (no no_grad of its own: its callers, _on_resize and reset_bounds, run under it)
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
        #: (the weight, its bytes and ||w_i|| at this reset: a controller's record of ||w_i|| reads it while
        #: the weight keeps these bytes, the same norms by the same sums)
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
                counts = st["case_counts"]
                bound = st["bound"]
                npy = isinstance(G, np.ndarray)
                if npy and not (_numpy_ok(W, W, bound, counts) and G.dtype == _NP_DTYPE[W.dtype]):
                    G, npy = torch.from_numpy(np.ascontiguousarray(G)).to(device=W.device), False
                if not npy and G.dtype != W.dtype:
                    G = G.to(W.dtype)
                if npy or _numpy_ok(W, G, bound, counts):
                    Wn = W.numpy()
                    W_new, cases = _projected_step_numpy(Wn, bound.tolist(), G if npy else G.detach().numpy(),
                                                         dt)
                    np.copyto(Wn, W_new)  # (W is p's storage when p is contiguous)
                    if W.data_ptr() != p.data_ptr():
                        p.detach().copy_(W.view(u, pp, s))
                    cn = counts.numpy()
                    for j, c in enumerate(cases):
                        cn[c, j] += 1
                    case = torch.from_numpy(np.array(cases, dtype=np.int64))  # (torch.tensor: 3x slower)
                else:
                    res = projected_step(W, st["bound"], G.detach(), dt)
                    p.detach().copy_(res.weight.view(u, pp, s))
                    case = res.case
                    counts[case.to(counts.device), torch.arange(s, device=counts.device)] += 1
                st["step"] += 1
        return case

    def step_block_numpy(self, rate: np.ndarray, dt: float) -> list[int] | None:
        """:meth:`step_block` with a NumPy ``rate`` for a law over one float64 CPU weight, for a controller's
        block step: the same kernel (:func:`_projected_step_numpy`) on the same arrays, the same writes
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
        bf = getattr(self, "bound_floats", None)  # (the radii as floats, kept by _reset_numpy)
        if bf is not None and bf[0] is bound and bf[1] == bound._version:
            bound = bf[2]
        elif bound.is_cpu and bound.dtype == torch.float64:
            bound = bound.tolist()
        else:
            return None
        cases = _projected_step_numpy_(views[3], bound, rate, dt, views[5])
        cn = views[4]
        for j, c in enumerate(cases):
            cn[c, j] += 1
        st["step"] += 1
        return cases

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
