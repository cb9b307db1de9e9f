"""The kernels of the adaptive law: the rate of eq. (14), the projected step of eq. (17) (the reference,
:func:`projected_step`) and its fast forms, with one dispatch (:func:`projected_step_`) that picks the kernel,
as ``torch.optim``'s functional form (``sgd()``) picks ``_single_tensor_*`` or ``_multi_tensor_*`` once.

The kernels, each with its reference and the test that compares them:

* :func:`adaptive_law_rate`: eq. (14), G = kappa Phi e^T P b_i (the reference; tests/test_adaptive.py
  ``test_rate_is_equation_14``).
* :func:`projected_step`: eq. (17), torch, batched over leading dimensions: **the reference**.
  :func:`adaptive_law_step` = the two composed.
* :func:`_projected_step_numpy`: one (N, s) CPU weight in NumPy, the per-column logic in Python floats
  (tests/test_adaptive.py ``test_numpy_kernel_equals_torch_kernel_and_holds_the_bound``).
* :func:`_projected_step_numpy_`: the same in place with a scratch buffer, the same bits
  (tests/test_loop_fast_paths.py ``test_law_block_step_equals_the_general_step``).
* :func:`projected_step_factored` (with :func:`_factored_columns`, optionally compiled): eq. (17) for a
  rate G = Phi^T R without forming G (tests/test_adaptive.py ``test_factored_step_equals_generic``,
  ``test_factored_step_compiled_matches_eager``, ``test_factored_step_holds_the_bound_exactly``).
* :func:`projected_step_`: the dispatch for a formed rate, in place on W (N, s) with the case counts:
  the in-place NumPy kernel for NumPy arrays, the NumPy kernel for CPU tensors NumPy can take, else the
  torch reference (tests/test_adaptive.py ``test_law_takes_the_torch_kernel_off_numpy``).

Discrete projection. Over a step of length dt the rate of eq. (14), g_i = kappa Phi e^T P b_i, is first
projected as in eq. (17) (its radial component is removed when w_i is on the boundary and g_i points
outward), then the Euler step is taken and the result is projected back onto the ball (radially). The
second projection is what makes Theorem 4.1 hold after every discrete step: Euler along the tangent of a
sphere leaves the sphere by O(dt^2), and a step from the interior can cross the boundary.

In floating point. "||w_i|| <= ||w_i(0)|| after every step" holds exactly, in float32 and float64, on
every path (the generic kernel, the NumPy kernels, the factored and the compiled kernels), for the norm
computed in any order of summation: a column whose computed ||w_i||^2 lies within a few rounding errors of
bound^2 (or beyond) is scaled onto the radius bound (1 - 2 gamma), with gamma = (N + 8) eps a bound on the
relative rounding of a sum of N squares (:func:`_ball_guard`); before this guard, a boundary step could end
one ulp outside. The columns it moves move by ~1e-14 relative (float64).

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

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "CASE_NAMES",
    "FactoredLawStep",
    "LawStep",
    "adaptive_law_rate",
    "adaptive_law_step",
    "fast_einsum",
    "projected_step",
    "projected_step_",
    "projected_step_factored",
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
    """One discrete step of the projection algorithm (eq. 17) for a given unprojected rate G: the reference
    of eq. (17), the one every other kernel here is tested against.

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
    Returns (new W, cases as a list of s ints).

    Reference: :func:`projected_step`; tested against it in tests/test_adaptive.py
    ``test_numpy_kernel_equals_torch_kernel_and_holds_the_bound``."""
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
    Returns the cases (s ints).

    Reference: :func:`_projected_step_numpy` (and through it :func:`projected_step`); tested bit for bit
    in tests/test_loop_fast_paths.py ``test_law_block_step_equals_the_general_step`` and
    ``test_law_block_step_reads_the_radii_as_edited``."""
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

    Reference: :func:`projected_step` with G = Phi^T R; tested against it in tests/test_adaptive.py
    ``test_factored_step_equals_generic`` (and ``test_factored_step_holds_the_bound_exactly``).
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
    (Reference: the per-column part of :func:`projected_step`, through :func:`projected_step_factored`'s
    tests.)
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
    """``torch.compile`` of :func:`_factored_columns` (one fused loop over the columns), once per process.
    Reference: the eager :func:`_factored_columns`; tested in tests/test_adaptive.py
    ``test_factored_step_compiled_matches_eager``."""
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



def projected_step_(W: Tensor | np.ndarray, bound: Tensor | list[float], G: Tensor | np.ndarray, dt: float,
                    counts: Tensor | np.ndarray, *, buf: np.ndarray | None = None) -> Tensor | list[int]:
    """:func:`projected_step` (eq. 17) in place on one weight W (N, s), counting the cases: the law's
    kernel dispatch (one choice per call, as ``torch.optim``'s functional forms make it).

    * NumPy arrays (W C-contiguous, ``bound`` s floats, G of W's dtype and layout, ``counts`` (4, s) int64,
      ``buf`` scratch like W, allocated if None): :func:`_projected_step_numpy_`; returns the cases as s
      ints.
    * Tensors (W a view of the weight or a copy the caller writes back, ``bound`` (s,), G a tensor or a
      NumPy array, ``counts`` (4, s) long): :func:`_projected_step_numpy` where NumPy can take them (CPU,
      float32/float64, no autograd, a NumPy G of W's dtype), else the torch reference
      :func:`projected_step`; returns the cases as an (s,) int64 tensor.

    ``counts[case_i, i]`` is incremented for every column i. The caller checks shapes and dt > 0.
    """
    if isinstance(W, np.ndarray):
        cases = _projected_step_numpy_(W, bound, G, dt, np.empty_like(W) if buf is None else buf)
        for j, c in enumerate(cases):
            counts[c, j] += 1
        return cases
    npy = isinstance(G, np.ndarray)
    if npy and not (_numpy_ok(W, W, bound, counts) and G.dtype == _NP_DTYPE[W.dtype]):
        G, npy = torch.from_numpy(np.ascontiguousarray(G)).to(device=W.device), False
    if not npy and G.dtype != W.dtype:
        G = G.to(W.dtype)
    if npy or _numpy_ok(W, G, bound, counts):
        Wn = W.numpy()
        W_new, cases = _projected_step_numpy(Wn, bound.tolist(), G if npy else G.detach().numpy(), dt)
        np.copyto(Wn, W_new)
        cn = counts.numpy()
        for j, c in enumerate(cases):
            cn[c, j] += 1
        return torch.from_numpy(np.array(cases, dtype=np.int64))  # (torch.tensor: 3x slower)
    res = projected_step(W, bound, G.detach(), dt)
    W.copy_(res.weight)
    case = res.case
    counts[case.to(counts.device), torch.arange(W.shape[-1], device=counts.device)] += 1
    return case
