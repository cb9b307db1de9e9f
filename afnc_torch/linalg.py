"""Linear algebra for the G-FNN learning algorithm (spec section 2.5 and 2.6).

* least squares in the two modes the spec names: ``"minnorm"`` (SVD, the minimum-norm solution) and
  ``"basic"`` (Householder QR with column pivoting; the "basic" solution that MATLAB's backslash returns and
  that the reference results used), in the registry :data:`LSTSQ`;
* the error reduction ratio (ERR) by classical Gram-Schmidt (spec section 2.5);
* recursive least squares with a forgetting factor, and the covariance grow/shrink that structure edits
  need (spec section 2.6, ``recursive``);
* least squares over data that arrive in chunks (:class:`ChunkedLeastSquares`, a running QR factor solved
  by :func:`lstsq`: the offline fit of the consequents and the hybrid refinement).

Every function takes and returns tensors; dtype and device follow the inputs. Nothing here knows about
rules: callers reorder columns (term-major for the ERR) and expand rule masks to column masks.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "ChunkedLeastSquares",
    "ERR_METHODS",
    "LSTSQ",
    "err_cholesky",
    "err_householder",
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
    cpu = A.device.type == "cpu"
    xp = np if cpu else torch
    R = A.detach().numpy().copy() if cpu else A.detach().clone()  # small ops: numpy on the CPU
    perm = list(range(n))
    vs = []
    for k in range(p):
        sub = R[k:, k:]
        j = k + int((sub * sub).sum(0).argmax())  # the first maximum: ties to the first column
        if j != k:
            R[:, [k, j]] = R[:, [j, k]]
            perm[k], perm[j] = perm[j], perm[k]
        x = R[k:, k]
        nx = math.sqrt(float(x @ x))
        if nx == 0:
            vs.append(None)
            continue
        v = x.copy() if cpu else x.clone()
        v[0] = v[0] + (nx if float(x[0]) >= 0 else -nx)
        v = v / math.sqrt(float(v @ v))
        R[k:, k:] -= 2.0 * (v[:, None] * (v @ R[k:, k:])[None, :])
        R[k + 1 :, k] = 0.0
        vs.append(v)
    Q = xp.eye(m, p, dtype=R.dtype) if cpu else torch.eye(m, p, dtype=A.dtype, device=A.device)
    for k in range(p - 1, -1, -1):  # Q = H_0 H_1 ... H_{p-1} I[:, :p]
        v = vs[k]
        if v is not None:
            Q[k:, :] -= 2.0 * (v[:, None] * (v @ Q[k:, :])[None, :])
    if cpu:
        Q, R = torch.from_numpy(Q), torch.from_numpy(R)
    return Q, torch.triu(R[:p]), torch.tensor(perm, device=A.device)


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


def _err_check(H: Tensor, T: Tensor, tol: float) -> tuple[Tensor, bool]:
    _check_matrices(H, T)
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    vec = T.dim() == 1
    return (T.unsqueeze(1) if vec else T), vec


def err_gram_schmidt(H: Tensor, T: Tensor, *, tol: float = 0.0) -> Tensor:
    """Error reduction ratios of the columns of H for each target column (spec section 2.5).

    Classical Gram-Schmidt in the given column order, H = Q A: q_1 = h_1, q_k = h_k − Σ_{i<k} a_ik q_i
    with a_ik = q_iᵀh_k / q_iᵀq_i (every coefficient from the original column). Then
    err_o(k) = (q_kᵀ T_o)² / (q_kᵀq_k · T_oᵀT_o).

    A column that depends linearly on the earlier ones (q_kᵀq_k ≤ tol²·h_kᵀh_k; exactly zero with the
    default tol = 0) has no defined ERR: its entries are NaN, and it is left out of the later projections.
    A target column that is all zero gives NaN for every column. Callers decide what NaN means (the G-FNN
    never prunes a rule because of it). CPU tensors are processed in numpy (small-op speed).

    Args:
        H: (N, M) regressor matrix, columns in the order to orthogonalise (term-major for the G-FNN).
        T: (N, s) or (N,) targets.

    Returns:
        err: (M, s) (or (M,) for 1-D T), values in [0, 1] or NaN.
    """
    Tm, vec = _err_check(H, T, tol)
    N, M = H.shape
    cpu = H.device.type == "cpu"
    xp = np if cpu else torch
    Hx = H.detach().numpy() if cpu else H.detach()
    Q = Hx.copy() if cpu else Hx.clone()  # column k becomes q_k
    Ql = xp.zeros_like(Hx)  # the independent q's so far, packed
    hh = (Hx * Hx).sum(0)
    ql = xp.zeros_like(hh)
    dead = [False] * M
    qq = [0.0] * M
    nl = 0
    for k in range(M):
        h = Hx[:, k]
        if nl:
            q = h - Ql[:, :nl] @ ((Ql[:, :nl].T @ h) / ql[:nl])
            Q[:, k] = q
        else:
            q = h
        qk = float(q @ q)
        qq[k] = qk
        if qk > (tol * tol) * float(hh[k]) and qk > 0:
            Ql[:, nl] = q
            ql[nl] = qk
            nl += 1
        else:
            dead[k] = True
    Qt = torch.from_numpy(Q) if cpu else Q
    qqt = torch.tensor(qq, dtype=H.dtype, device=H.device)
    tt = Tm.square().sum(dim=0)
    err = (Qt.T @ Tm).square() / (qqt.unsqueeze(1) * tt.unsqueeze(0))
    err[torch.tensor(dead, dtype=torch.bool, device=H.device)] = float("nan")
    err[:, tt == 0] = float("nan")
    return err.squeeze(1) if vec else err


def err_householder(H: Tensor, T: Tensor, *, tol: float = 0.0) -> Tensor:
    """The error reduction ratios of :func:`err_gram_schmidt` from a Householder QR (LAPACK), faster.

    Equal in exact arithmetic (q_kᵀq_k = R_kk²); rounding differs, and a dependent column is one with
    R_kk² ≤ tol²·h_kᵀh_k (tol = 0: R_kk exactly zero), or any column beyond the N-th.

    Args:
        H: (N, M). T: (N, s) or (N,).

    Returns:
        err: (M, s) (or (M,)), in [0, 1] or NaN.
    """
    Tm, vec = _err_check(H, T, tol)
    N, M = H.shape
    # R of [H T] only: its block R[:K, M:] is Q_Hᵀ T (Q not formed), K = min(N, M)
    R = torch.linalg.qr(torch.cat([H, Tm.to(H.dtype)], dim=1), mode="r").R
    err = _err_from_r(R, H, M, Tm, tol)
    return err.squeeze(1) if vec else err


def _err_from_r(R: Tensor, H: Tensor | None, M: int, Tm: Tensor, tol: float,
                A: Tensor | None = None) -> Tensor:
    """:func:`err_householder`'s ratios from R of [H T] (M columns of H; ``H`` None: H = A[:, :M]). On a
    CPU float tensor the elementwise steps run in NumPy (:func:`_err_from_r_numpy`, the same bits)."""
    if R.is_cpu and R.dtype in (torch.float32, torch.float64) and not R.requires_grad:
        return _err_from_r_numpy(R, H, M, Tm, tol, A)
    return _err_from_r_torch(R, H if H is not None else A[:, :M], M, Tm, tol)


def _err_from_r_torch(R: Tensor, H: Tensor, M: int, Tm: Tensor, tol: float) -> Tensor:
    """:func:`_err_from_r` in torch (any device; the reference of the NumPy form)."""
    N = H.shape[0]
    K = min(N, M)
    tt = Tm.square().sum(dim=0)
    err = torch.full((M, Tm.shape[1]), float("nan"), dtype=H.dtype, device=H.device)
    err[:K] = R[:K, M:].square() / tt.unsqueeze(0)
    rkk = R.diagonal()[:K].square()
    dead = (rkk <= (tol * tol) * H[:, :K].square().sum(0)) | (rkk == 0)
    err[:K][dead] = float("nan")
    err[:, tt == 0] = float("nan")
    return err


def _err_from_r_numpy(R: Tensor, H: Tensor | None, M: int, Tm: Tensor, tol: float,
                      A: Tensor | None) -> Tensor:
    """The elementwise rest of :func:`_err_from_r` in NumPy, each operation the IEEE operation torch's
    does (square, divide, compare), so the same bits at a fraction of the small-tensor overhead (the QR's
    cost is ~40 % of the torch form's for a window of a few hundred samples). The reductions stay in torch:
    T_oᵀT_o, and h_kᵀh_k only where tol > 0 (with tol = 0 the test R_kk² <= 0 h_kᵀh_k is R_kk² <= 0 for the
    finite h_kᵀh_k of a checked H, so it is not computed)."""
    N = (H if H is not None else A).shape[0]
    K = min(N, M)
    Rn = R.numpy()
    tt = Tm.square().sum(dim=0).numpy()
    err = np.full((M, Tm.shape[1]), np.nan, dtype=Rn.dtype)
    with np.errstate(divide="ignore", invalid="ignore"):  # (a zero target column: NaN below, as torch's)
        err[:K] = np.square(Rn[:K, M:]) / tt[None, :]
    rkk = np.square(np.diagonal(Rn)[:K])
    if tol == 0:
        dead = rkk <= 0
    else:
        Hk = (H if H is not None else A[:, :M].contiguous())[:, :K]
        dead = (rkk <= (tol * tol) * Hk.square().sum(0).numpy()) | (rkk == 0)
    err[:K][dead] = np.nan
    err[:, tt == 0] = np.nan
    return torch.from_numpy(err)


def err_cholesky(H: Tensor, T: Tensor, *, tol: float = 0.0) -> Tensor:
    """The error reduction ratios of :func:`err_householder` from the Cholesky factor of the Gram matrix
    of [H T] (its R, up to row signs, is the QR's R): one matrix product and a small factorisation instead
    of a QR of the tall matrix, about half the cost for a window of a few hundred samples.

    The Gram matrix squares the condition number, so this is used only where it is accurate: when the
    factorisation succeeds and every pivot keeps at least 1e-8 of its column's norm (R_kk² ≥ 1e-8 h_kᵀh_k,
    i.e. no column within ~1e-4 of the span of the earlier ones, where the ERR's rounding stays below
    ~1e-8); otherwise, and with fewer samples than columns, it returns :func:`err_householder`'s result.

    Args:
        H: (N, M). T: (N, s) or (N,).

    Returns:
        err: (M, s) (or (M,)), in [0, 1] or NaN.
    """
    Tm, vec = _err_check(H, T, tol)
    N, M = H.shape
    s = Tm.shape[1]
    if N < M + s:
        return err_householder(H, T, tol=tol)
    A = torch.cat([H, Tm.to(H.dtype)], dim=1)
    G = A.T @ A
    L, info = torch.linalg.cholesky_ex(G)
    if G.is_cpu and not G.requires_grad:  # the same elementwise arithmetic in NumPy (small-op speed)
        return _err_cholesky_numpy(H, Tm, G, L, int(info), tol, vec)
    return _err_cholesky_rest(H, T, Tm, G, L, info, tol, vec)


def err_cholesky_of(A: Tensor, M: int, Tm: Tensor, tol: float) -> Tensor:
    """:func:`err_cholesky` of H = A[:, :M] and T = Tm = A[:, M:] given A = [H T] (N, M + s) itself, a CPU
    float tensor with N >= M + s and 2-D targets (the learner builds A in place of the two copies of its
    term-major H and the concatenation; A must hold exactly the values of ``torch.cat([H, Tm], 1)``, laid
    out as a contiguous tensor of torch's allocation, so the Gram product is the same call on the same
    memory layout). No input checks."""
    G = A.T @ A
    L, info = torch.linalg.cholesky_ex(G)
    return _err_cholesky_numpy(None, Tm, G, L, int(info), tol, False, A=A, M=M)


def _err_cholesky_rest(H, T, Tm, G, L, info, tol, vec):
    M = H.shape[1]
    hh = G.diagonal()[:M]
    rkk = L.diagonal()[:M].square()
    if int(info) != 0 or not bool((rkk >= 1e-8 * hh).all()):
        return err_householder(H, T, tol=tol)
    tt = Tm.square().sum(dim=0)
    err = L[M:, :M].T.square() / tt.unsqueeze(0)  # R[:M, M:] = L[M:, :M]^T
    dead = (rkk <= (tol * tol) * hh) | (rkk == 0)
    err[dead] = float("nan")
    err[:, tt == 0] = float("nan")
    return err.squeeze(1) if vec else err


def _err_cholesky_numpy(H: Tensor | None, Tm: Tensor, G: Tensor, L: Tensor, info: int, tol: float,
                        vec: bool, *, A: Tensor | None = None, M: int | None = None) -> Tensor:
    """The rest of :func:`err_cholesky` on CPU tensors, elementwise in NumPy (each operation the same
    IEEE operation as torch's, so the same bits; the one reduction, T_oᵀT_o, stays in torch). H None:
    H = A[:, :M] (a contiguous copy where the Householder fallback needs it)."""
    if H is None:
        def fallback():  # (err_householder of H = A[:, :M] and Tm: the QR of A itself, which holds the
            # values and layout of their concatenation, as err_cholesky_of requires: the same R)
            R = torch.linalg.qr(A, mode="r").R
            return _err_from_r(R, None, M, Tm, tol, A)
    else:
        M = H.shape[1]

        def fallback():
            return err_householder(H, Tm.squeeze(1) if vec else Tm, tol=tol)
    if info != 0:
        return fallback()
    Gn, Ln = G.numpy(), L.numpy()
    hh = np.diagonal(Gn)[:M]
    rkk = np.square(np.diagonal(Ln)[:M])
    if not (rkk >= 1e-8 * hh).all():
        return fallback()
    tt = Tm.square().sum(dim=0).numpy()
    err = np.ascontiguousarray(np.square(Ln[M:, :M]).T)  # R[:M, M:] = L[M:, :M]^T
    err /= tt[None, :]
    dead = (rkk <= (tol * tol) * hh) | (rkk == 0)
    err[dead] = np.nan
    err[:, tt == 0] = np.nan
    out = torch.from_numpy(err)
    return out.squeeze(1) if vec else out


ERR_METHODS: dict[str, Callable[..., Tensor]] = {
    "gram_schmidt": err_gram_schmidt,
    "householder": err_householder,
    "cholesky": err_cholesky,
}


def rls_update_(W, P, phi, t, lam: float = 1.0, max_trace: float | None = None, *, error=None, work=None):
    """One recursive least-squares step with forgetting factor λ, in place.

    e = t − Wᵀφ (a-priori error); W ← W + Pφ eᵀ / (λ + φᵀPφ); P ← (P − Pφ φᵀP / (λ + φᵀPφ)) / λ.
    P stays exactly symmetric (the update is the outer product v vᵀ with v = Pφ / sqrt(λ + φᵀPφ)). When
    ``max_trace`` is given and dividing by λ would take trace(P) above it, the division is skipped for
    this step (no covariance wind-up in directions the data do not excite).

    Works on torch tensors and, for the learner's CPU fast path, on numpy arrays (views of tensors).

    Args:
        W: (M, s) weights, updated in place. P: (M, M) symmetric covariance, updated in place.
        phi: (M,) regressor. t: (s,) target.
        error: optionally the a-priori error ``t - phi @ W`` (s,) as the caller computed it from the same
            arrays (the learner's common path has it): used instead of computing it again.
        work: NumPy arrays only: an :class:`RLSWork` for these shapes and dtype (its buffers take the
            temporaries; the same operations on the same layouts, so the same bits as without it).

    Returns:
        e: (s,) the a-priori error.
    """
    if work is not None:
        return work.update_(W, P, phi, t, lam, max_trace, error)
    Pf = P @ phi
    denom = lam + float(phi @ Pf)
    e = t - phi @ W if error is None else error
    root = math.sqrt(denom)
    v = Pf / root
    if isinstance(P, np.ndarray):  # (the same products as the broadcasts below, by one ufunc call each)
        W += np.multiply.outer(v, e / root)
        P -= np.multiply.outer(v, v)
    else:
        W += v[:, None] * (e / root)[None, :]
        P -= v[:, None] * v[None, :]
    if lam != 1.0:
        if max_trace is None or float(P.trace()) / lam <= max_trace:
            P *= 1.0 / lam
    return e


_add, _divide, _multiply, _subtract = np.add, np.divide, np.multiply, np.subtract


class RLSWork:
    """Buffers for :func:`rls_update_` on NumPy arrays W (M, s), P (M, M) of one dtype: the step's
    temporaries written into them (``out=``) instead of new arrays, and P's diagonal view for its trace.

    Every operation is the one :func:`rls_update_` does (the outer products as ``v[:, None] * y``, the same
    products; the trace as ``P.trace()`` reduces the diagonal view), into buffers of the layout NumPy
    would allocate (C-contiguous), so the results are the same bits; only allocations, keyword parsing
    and attribute look-ups go. For a column-major P (as the learner's refit leaves it) vvᵀ enters the
    subtraction through its transpose, the same values (v_i v_j = v_j v_i exactly) in P's layout. The
    products with BLAS stay the same calls on the same arrays (``P @ phi``, ``phi @ Pf``). Tested against
    the plain step in ``tests/test_learner_fast_path.py``.

    Args:
        M: unknowns. s: outputs. dtype: the NumPy dtype of W and P.
    """

    __slots__ = ("M", "s", "dtype", "er", "MS", "MM", "_W", "_P", "_diag", "_flip")

    def __init__(self, M: int, s: int, dtype) -> None:
        self.M, self.s, self.dtype = M, s, np.dtype(dtype)
        self.er = np.empty(s, dtype=self.dtype)
        self.MS = np.empty((M, s), dtype=self.dtype)
        self.MM = np.empty((M, M), dtype=self.dtype)
        self._W = None  # the W and P last checked (a NumPy array's shape, dtype and layout never change)
        self._P = None  # (P: that of the views below)
        self._diag = None  # its diagonal view
        self._flip = False  # whether it is column-major only (then vvᵀ is used through its transpose)

    def _bind(self, P) -> None:
        if self._P is not P:
            self._P, self._diag = P, np.diagonal(P)
            self._flip = bool(P.flags.f_contiguous and not P.flags.c_contiguous)

    def fits(self, W, P) -> bool:
        """Whether W, P are NumPy arrays of the shapes and dtype these buffers are for."""
        return (isinstance(P, np.ndarray) and isinstance(W, np.ndarray) and P.shape == (self.M, self.M)
                and W.shape == (self.M, self.s) and P.dtype == self.dtype and W.dtype == self.dtype)

    def trace(self, P) -> float:
        """trace(P) as ``P.trace()`` computes it (the add-reduction of P's diagonal view)."""
        self._bind(P)
        return float(_add.reduce(self._diag))

    def update_(self, W, P, phi, t, lam, max_trace, error):
        """The NumPy branch of :func:`rls_update_` in these buffers (see there)."""
        if W is not self._W or P is not self._P:
            if not self.fits(W, P):
                raise ValueError(f"RLSWork is for W ({self.M}, {self.s}), P ({self.M}, {self.M}) of "
                                 f"{self.dtype}")
            self._bind(P)
            self._W = W
        Pf = P @ phi
        denom = lam + float(phi @ Pf)
        e = t - phi @ W if error is None else error
        root = math.sqrt(denom)
        v = _divide(Pf, root, Pf)  # (out= by position: the same ufunc calls without keyword parsing)
        vcol = v[:, None]  # (vcol * y is np.multiply.outer(v, y): the same products)
        _add(W, _multiply(vcol, _divide(e, root, self.er), self.MS), W)
        vv = _multiply(vcol, v, self.MM)
        # (P column-major, as the refit leaves it: vvᵀ through its transpose, the same array (v_i v_j =
        # v_j v_i exactly), so that both operands share P's layout and the subtraction runs contiguously)
        _subtract(P, vv.T if self._flip else vv, P)
        if lam != 1.0:
            if max_trace is None or float(_add.reduce(self._diag)) / lam <= max_trace:  # trace(P)
                _multiply(P, 1.0 / lam, P)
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


class ChunkedLeastSquares:
    """Least squares over data that arrive in chunks, in bounded memory (a running QR factor).

    For chunks (A_k, B_k) the problem min ||A X - B|| over the stacked rows is the same as
    min ||R X - C|| with R (n, n) upper triangular and C (n, s) from the QR factorisation of the stack;
    :meth:`add` folds each chunk into (R, C) by one QR of [R; A_k] (better conditioned than accumulating
    the normal equations A^T A). :meth:`solve` hands (R, C) to :func:`lstsq`, whose
    minimum-norm or basic solution of the small system equals that of the full one.

    Args:
        num_unknowns: n, columns of A. num_outputs: s, columns of B.
        ridge: optional Tikhonov term lambda >= 0: minimises ||A X - B||^2 + lambda ||X||^2.
    """

    def __init__(self, num_unknowns: int, num_outputs: int, *, ridge: float = 0.0,
                 dtype: torch.dtype = torch.float64, device=None) -> None:
        if num_unknowns < 0 or num_outputs < 1:
            raise ValueError("ChunkedLeastSquares needs num_unknowns >= 0 and num_outputs >= 1")
        if not ridge >= 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        self.n, self.s, self.ridge = num_unknowns, num_outputs, float(ridge)
        kw = {"dtype": dtype, "device": device}
        self.R = torch.zeros(0, num_unknowns, **kw)
        self.C = torch.zeros(0, num_outputs, **kw)
        self.num_rows = 0
        self.target_sq = torch.zeros(num_outputs, **kw)

    def add(self, A: Tensor, B: Tensor) -> None:
        """Fold rows A (m, n), B (m, s) in."""
        if A.ndim != 2 or A.shape[1] != self.n or B.shape != (A.shape[0], self.s):
            raise ValueError(f"chunk shapes {tuple(A.shape)}, {tuple(B.shape)}; expected (m, {self.n}), "
                             f"(m, {self.s})")
        if not (bool(torch.isfinite(A).all()) and bool(torch.isfinite(B).all())):
            raise ValueError("chunk contains NaN or inf")
        A = A.to(self.R.dtype)
        B = B.to(self.R.dtype)
        Q, R = torch.linalg.qr(torch.cat([self.R, A]), mode="reduced")
        self.C = Q.mT @ torch.cat([self.C, B])
        self.R = R
        self.num_rows += A.shape[0]
        self.target_sq += B.square().sum(0)

    def solve(self, mode: str = "minnorm") -> Tensor:
        """X (n, s), the least-squares solution over every row added (``mode`` as in ``linalg.lstsq``)."""
        R, C = self.R, self.C
        if self.ridge > 0:
            R = torch.cat([R, math.sqrt(self.ridge) * torch.eye(self.n, dtype=R.dtype, device=R.device)])
            C = torch.cat([C, C.new_zeros(self.n, self.s)])
        return lstsq(R, C, mode)

    def residual_rms(self, X: Tensor) -> Tensor:
        """RMS (s,) of A X - B over the rows added, from the factor alone:
        ||AX - B||^2 = ||RX - C||^2 + (||B||^2 - ||C||^2)."""
        res = (self.R @ X - self.C).square().sum(0) + (self.target_sq - self.C.square().sum(0)).clamp_min(0)
        return (res / max(self.num_rows, 1)).sqrt()
