"""Linear algebra for the G-FNN learning algorithm (spec section 2.5 and 2.6).

* least squares in the two modes the spec names: ``"minnorm"`` (SVD, the minimum-norm solution) and
  ``"basic"`` (Householder QR with column pivoting; the "basic" solution that MATLAB's backslash returns and
  that the reference results used), in the registry :data:`LSTSQ`;
* the error reduction ratio (ERR) by classical Gram-Schmidt (spec section 2.5);
* recursive least squares with a forgetting factor, and the covariance grow/shrink that structure edits
  need (spec section 2.6, ``recursive``).

Every function takes and returns tensors; dtype and device follow the inputs. Nothing here knows about
rules: callers reorder columns (term-major for the ERR) and expand rule masks to column masks.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = [
    "LSTSQ",
    "err_gram_schmidt",
    "lstsq",
    "lstsq_basic",
    "lstsq_minnorm",
    "qr_pivoted",
    "rls_grow",
    "rls_shrink",
    "rls_update_",
]


def _check_matrices(A: Tensor, B: Tensor) -> None:
    if not isinstance(A, Tensor) or not isinstance(B, Tensor):
        raise TypeError("A and B must be tensors")
    if A.dim() != 2:
        raise ValueError(f"A must be a matrix (m, n), got shape {tuple(A.shape)}")
    if B.dim() not in (1, 2) or B.shape[0] != A.shape[0]:
        raise ValueError(f"B must have shape ({A.shape[0]},) or ({A.shape[0]}, k), got {tuple(B.shape)}")
    if not A.dtype.is_floating_point or A.dtype != B.dtype:
        raise TypeError(f"A and B must share one floating dtype, got {A.dtype} and {B.dtype}")


def qr_pivoted(A: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Householder QR with column pivoting (the column of largest remaining norm first, ties to the first).

    Args:
        A: (m, n).

    Returns:
        Q (m, p) with orthonormal columns, R (p, n) upper triangular with non-increasing |diag|, and
        perm (n,) long, such that ``A[:, perm] = Q @ R``; p = min(m, n).

    The remaining column norms are recomputed at every step (not downdated as LAPACK's xGEQP3 does), so
    the pivot order is the exact-arithmetic one.
    """
    if not isinstance(A, Tensor):
        raise TypeError("A must be a tensor")
    if A.dim() != 2 or not A.dtype.is_floating_point:
        raise ValueError(f"A must be a floating matrix (m, n), got shape {tuple(A.shape)}, {A.dtype}")
    m, n = A.shape
    p = min(m, n)
    R = A.clone()
    perm = torch.arange(n, device=A.device)
    vs = []
    for k in range(p):
        norms = R[k:, k:].square().sum(dim=0)
        j = k + int(torch.argmax(norms))  # argmax returns the first maximum: ties to the first column
        if j != k:
            R[:, [k, j]] = R[:, [j, k]]
            perm[[k, j]] = perm[[j, k]]
        x = R[k:, k]
        nx = torch.linalg.vector_norm(x)
        v = x.clone()
        if nx == 0:
            vs.append(None)
            continue
        sign = 1.0 if float(x[0]) >= 0 else -1.0
        v[0] = v[0] + sign * nx
        v = v / torch.linalg.vector_norm(v)
        R[k:, k:] -= 2.0 * torch.outer(v, v @ R[k:, k:])
        R[k + 1 :, k] = 0.0
        vs.append(v)
    Q = torch.eye(m, p, dtype=A.dtype, device=A.device)
    for k in range(p - 1, -1, -1):  # Q = H_0 H_1 ... H_{p-1} I[:, :p]
        v = vs[k]
        if v is not None:
            Q[k:, :] -= 2.0 * torch.outer(v, v @ Q[k:, :])
    return Q, torch.triu(R[:p]), perm


def _default_tol(A: Tensor, top: Tensor) -> Tensor:
    return max(A.shape) * torch.finfo(A.dtype).eps * top


def lstsq_basic(A: Tensor, B: Tensor, rcond: float | None = None) -> Tensor:
    """The basic least-squares solution of A X ≈ B by QR with column pivoting (spec section 2.6).

    Numerical rank k = the number of |R_ii| > tol with tol = max(m, n)·eps·|R_11| (or ``rcond``·|R_11|);
    the leading k×k triangle is solved for the k pivoted unknowns and the others are set to zero, so X has
    at most k nonzero rows (MATLAB's ``A\\B`` for rectangular A).

    Args:
        A: (m, n). B: (m,) or (m, k).

    Returns:
        X: (n,) or (n, k), same dtype and device as A.
    """
    _check_matrices(A, B)
    vec = B.dim() == 1
    Bm = B.unsqueeze(1) if vec else B
    m, n = A.shape
    X = torch.zeros(n, Bm.shape[1], dtype=A.dtype, device=A.device)
    if m == 0 or n == 0:
        return X.squeeze(1) if vec else X
    if m > n:
        # tall: an unpivoted QR first (LAPACK), then the pivoted QR of the small triangle. Q0 is
        # orthogonal, so the column norms that drive the pivoting, and the factorisation, are the same.
        Q0, R0 = torch.linalg.qr(A)
        Q, R, perm = qr_pivoted(R0)
        Bm = Q0.T @ Bm
    else:
        Q, R, perm = qr_pivoted(A)
    d = R.diagonal().abs()
    tol = _default_tol(A, d[0]) if rcond is None else rcond * d[0]
    rank = int((d > tol).sum()) if d[0] > 0 else 0
    if rank > 0:
        y = Q[:, :rank].T @ Bm
        X[perm[:rank]] = torch.linalg.solve_triangular(R[:rank, :rank], y, upper=True)
    return X.squeeze(1) if vec else X


def lstsq_minnorm(A: Tensor, B: Tensor, rcond: float | None = None) -> Tensor:
    """The minimum-norm least-squares solution of A X ≈ B by the SVD (the pseudo-inverse).

    Singular values ≤ max(m, n)·eps·σ_max (or ``rcond``·σ_max) count as zero, as in MATLAB's ``pinv``.

    Args:
        A: (m, n). B: (m,) or (m, k).

    Returns:
        X: (n,) or (n, k).
    """
    _check_matrices(A, B)
    vec = B.dim() == 1
    Bm = B.unsqueeze(1) if vec else B
    m, n = A.shape
    if m == 0 or n == 0:
        X = torch.zeros(n, Bm.shape[1], dtype=A.dtype, device=A.device)
        return X.squeeze(1) if vec else X
    U, S, Vh = torch.linalg.svd(A, full_matrices=False)
    tol = _default_tol(A, S[0]) if rcond is None else rcond * S[0]
    keep = S > tol
    X = Vh[keep].T @ ((U[:, keep].T @ Bm) / S[keep].unsqueeze(1))
    return X.squeeze(1) if vec else X


LSTSQ: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "minnorm": lstsq_minnorm,
    "basic": lstsq_basic,
}


def lstsq(A: Tensor, B: Tensor, mode: str = "minnorm") -> Tensor:
    """Least squares A X ≈ B in a named mode of :data:`LSTSQ` (``"minnorm"`` or ``"basic"``)."""
    try:
        fn = LSTSQ[mode]
    except KeyError:
        raise ValueError(f"unknown lstsq mode {mode!r}; choose one of {sorted(LSTSQ)}") from None
    return fn(A, B)


def err_gram_schmidt(H: Tensor, T: Tensor, *, tol: float = 0.0) -> Tensor:
    """Error reduction ratios of the columns of H for each target column (spec section 2.5).

    Classical Gram-Schmidt in the given column order, H = Q A: q_1 = h_1, q_k = h_k − Σ_{i<k} a_ik q_i
    with a_ik = q_iᵀh_k / q_iᵀq_i (every coefficient from the original column). Then
    err_o(k) = (q_kᵀ T_o)² / (q_kᵀq_k · T_oᵀT_o).

    A column that depends linearly on the earlier ones (q_kᵀq_k ≤ tol²·h_kᵀh_k; exactly zero with the
    default tol = 0) has no defined ERR: its entries are NaN, and it is left out of the later projections.
    A target column that is all zero gives NaN for every column. Callers decide what NaN means (the G-FNN
    never prunes a rule because of it).

    Args:
        H: (N, M) regressor matrix, columns in the order to orthogonalise (term-major for the G-FNN).
        T: (N, s) or (N,) targets.

    Returns:
        err: (M, s) (or (M,) for 1-D T), values in [0, 1] or NaN.
    """
    _check_matrices(H, T)
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    vec = T.dim() == 1
    Tm = T.unsqueeze(1) if vec else T
    N, M = H.shape
    Q = torch.empty_like(H)
    qq = torch.empty(M, dtype=H.dtype, device=H.device)
    hh = H.square().sum(dim=0)
    for k in range(M):
        h = H[:, k]
        if k == 0:
            q = h
        else:
            a = (Q[:, :k].T @ h) / qq[:k]
            q = h - Q[:, :k] @ a
        Q[:, k] = q
        qk = q @ q
        if qk <= (tol * tol) * hh[k] or qk == 0:
            # dependent column: NaN marks it, inf in qq zeroes its coefficient in later projections
            qq[k] = float("inf")
        else:
            qq[k] = qk
    num = (Q.T @ Tm).square()
    den = qq.unsqueeze(1) * Tm.square().sum(dim=0).unsqueeze(0)
    err = num / den
    err[torch.isinf(qq)] = float("nan")
    err[:, Tm.square().sum(dim=0) == 0] = float("nan")
    return err.squeeze(1) if vec else err


def rls_update_(
    W: Tensor,
    P: Tensor,
    phi: Tensor,
    t: Tensor,
    lam: float = 1.0,
    max_trace: float | None = None,
) -> Tensor:
    """One recursive least-squares step with forgetting factor λ, in place.

    e = t − Wᵀφ (a-priori error); g = Pφ / (λ + φᵀPφ); W ← W + g eᵀ; P ← (P − Pφ φᵀP / (λ + φᵀPφ)) / λ.
    P stays exactly symmetric (the update is a symmetric outer product). When ``max_trace`` is given and
    dividing by λ would take trace(P) above it, the division is skipped for this step (no covariance
    wind-up in directions the data do not excite).

    Args:
        W: (M, s) weights, updated in place. P: (M, M) covariance, updated in place.
        phi: (M,) regressor. t: (s,) target.

    Returns:
        e: (s,) the a-priori error.
    """
    Pf = P @ phi
    denom = lam + float(phi @ Pf)
    e = t - phi @ W
    W.addr_(Pf, e, alpha=1.0 / denom)
    P.addr_(Pf, Pf, alpha=-1.0 / denom)
    if lam != 1.0:
        if max_trace is None or float(P.diagonal().sum()) / lam <= max_trace:
            P.div_(lam)
    return e


def rls_grow(P: Tensor, num: int, p0: float) -> Tensor:
    """The covariance extended by ``num`` new unknowns at the end: block diag(P, p0·I).

    Args:
        P: (M, M). num: >= 0. p0: > 0.

    Returns:
        (M + num, M + num), same dtype and device.
    """
    if num < 0 or p0 <= 0:
        raise ValueError(f"need num >= 0 and p0 > 0, got num={num}, p0={p0}")
    M = P.shape[0]
    out = torch.zeros(M + num, M + num, dtype=P.dtype, device=P.device)
    out[:M, :M] = P
    out[M:, M:].diagonal().fill_(p0)
    return out


def rls_shrink(P: Tensor, keep: Tensor) -> Tensor:
    """The covariance restricted to the kept unknowns (rows and columns where ``keep`` is True).

    Args:
        P: (M, M). keep: (M,) bool.

    Returns:
        (K, K), K = keep.sum().
    """
    if keep.dtype != torch.bool or keep.shape != (P.shape[0],):
        raise ValueError(
            f"keep must be a bool mask of shape ({P.shape[0]},), got {keep.dtype} {tuple(keep.shape)}"
        )
    return P[keep][:, keep].contiguous()
