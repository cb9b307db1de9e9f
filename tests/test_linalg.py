"""linalg: least-squares modes, pivoted QR, ERR and RLS against independent computations (scipy/numpy)."""

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from afnc_torch.linalg import (
    ERR_METHODS,
    LSTSQ,
    err_gram_schmidt,
    err_householder,
    lstsq,
    lstsq_basic,
    lstsq_minnorm,
    qr_pivoted,
    rls_grow,
    rls_shrink,
    rls_update_,
)
from tests.conftest import tol


def _rand(*shape, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=dtype)


@pytest.mark.parametrize("shape", [(7, 5), (5, 7), (6, 6), (1, 4), (40, 3)])
def test_qr_pivoted_factorises_and_matches_scipy_pivots(shape, dtype):
    A = _rand(*shape, dtype=dtype)
    Q, R, perm = qr_pivoted(A)
    rtol, atol = tol(dtype)
    p = min(shape)
    assert Q.shape == (shape[0], p) and R.shape == (p, shape[1])
    torch.testing.assert_close(Q @ R, A[:, perm], rtol=rtol * 100, atol=atol * 100)
    torch.testing.assert_close(Q.T @ Q, torch.eye(p, dtype=dtype), rtol=rtol * 100, atol=atol * 100)
    assert torch.equal(R, torch.triu(R))
    d = R.diagonal().abs()
    assert bool((d[:-1] >= d[1:] * (1 - 1e-5)).all())
    _, _, piv = sl.qr(A.double().numpy(), pivoting=True, mode="economic")
    assert perm.tolist() == piv.tolist()


def test_qr_pivoted_ties_to_first_and_zero_columns():
    A = torch.tensor([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    Q, R, perm = qr_pivoted(A)
    assert perm.tolist()[0] == 0  # equal norms: the first column
    torch.testing.assert_close(Q @ R, A[:, perm])
    Z = torch.zeros(3, 2, dtype=torch.float64)
    Q, R, perm = qr_pivoted(Z)
    torch.testing.assert_close(Q @ R, Z)


def _basic_oracle(A, B):
    """The basic solution from scipy's pivoted QR (LAPACK xGEQP3)."""
    A, B = A.numpy(), B.numpy()
    m, n = A.shape
    Q, R, piv = sl.qr(A, pivoting=True, mode="economic")
    d = np.abs(np.diag(R))
    rank = int((d > max(m, n) * np.finfo(A.dtype).eps * d[0]).sum())
    X = np.zeros((n, B.shape[1]))
    X[piv[:rank]] = sl.solve_triangular(R[:rank, :rank], Q[:, :rank].T @ B)
    return X


@pytest.mark.parametrize("shape,rank", [((9, 4), 4), ((9, 4), 2), ((3, 8), 3), ((4, 8), 2), ((199, 24), 24)])
def test_lstsq_basic_matches_pivoted_qr_oracle(shape, rank):
    m, n = shape
    A = _rand(m, rank, seed=1) @ _rand(rank, n, seed=2)
    B = _rand(m, 2, seed=3)
    X = lstsq_basic(A, B)
    expect = torch.from_numpy(_basic_oracle(A, B))
    torch.testing.assert_close(X, expect, rtol=1e-7, atol=1e-9)
    assert int((X.abs().sum(1) > 0).sum()) <= rank  # at most rank unknowns nonzero
    # residual is the least-squares residual
    res = (A @ X - B).norm()
    best = (A @ torch.linalg.pinv(A) @ B - B).norm()
    torch.testing.assert_close(res, best, rtol=1e-7, atol=1e-9)


def test_lstsq_minnorm_matches_pinv(dtype):
    A = _rand(4, 9, dtype=dtype)
    B = _rand(4, 2, dtype=dtype)
    X = lstsq_minnorm(A, B)
    rtol, atol = tol(dtype)
    torch.testing.assert_close(X, torch.linalg.pinv(A) @ B, rtol=rtol * 1e3, atol=atol * 1e3)
    v = lstsq_minnorm(A, B[:, 0])
    assert v.shape == (9,)
    torch.testing.assert_close(v, X[:, 0])


def test_lstsq_registry_and_degenerate_inputs():
    A = torch.zeros(3, 2, dtype=torch.float64)
    B = torch.ones(3, 1, dtype=torch.float64)
    for mode in LSTSQ:
        torch.testing.assert_close(lstsq(A, B, mode), torch.zeros(2, 1, dtype=torch.float64))
        assert lstsq(A[:0], B[:0], mode).shape == (2, 1)
    assert lstsq_basic(A, B[:, 0]).shape == (2,)
    assert lstsq_minnorm(A[:, :0], B).shape == (0, 1)
    with pytest.raises(ValueError, match="unknown lstsq mode"):
        lstsq(A, B, "qr")
    with pytest.raises(ValueError, match="must be a matrix"):
        lstsq_basic(A[0], B)
    with pytest.raises(ValueError, match="B must have shape"):
        lstsq_basic(A, B[:2])
    with pytest.raises(TypeError, match="one floating dtype"):
        lstsq_basic(A, B.float())
    with pytest.raises(TypeError, match="must be tensors"):
        lstsq_basic(A.numpy(), B)
    with pytest.raises(TypeError, match="must be a tensor"):
        qr_pivoted(A.numpy())
    with pytest.raises(ValueError, match="floating matrix"):
        qr_pivoted(torch.ones(3, dtype=torch.float64))


def _err_oracle(H, T):
    """err_k by projections: q_k = h_k minus its projection on span(h_1..h_{k-1})."""
    H, T = H.numpy(), T.numpy()
    out = np.zeros((H.shape[1], T.shape[1]))
    for k in range(H.shape[1]):
        h = H[:, k]
        if k:
            coef, *_ = np.linalg.lstsq(H[:, :k], h, rcond=None)
            h = h - H[:, :k] @ coef
        out[k] = (h @ T) ** 2 / ((h @ h) * (T * T).sum(0))
    return out


@pytest.mark.parametrize("method", sorted(ERR_METHODS))
def test_err_matches_projection_oracle_and_sums_to_one(method, dtype):
    H = _rand(12, 6, dtype=dtype, seed=4)
    T = _rand(12, 2, dtype=dtype, seed=5)
    err = ERR_METHODS[method](H, T)
    rtol, atol = tol(dtype)
    torch.testing.assert_close(
        err, torch.from_numpy(_err_oracle(H.double(), T.double())).to(dtype), rtol=rtol * 1e3, atol=atol * 1e3
    )
    Hs = _rand(6, 6, dtype=dtype, seed=6)  # square, full rank: the q's span everything
    torch.testing.assert_close(
        ERR_METHODS[method](Hs, T[:6]).sum(0), torch.ones(2, dtype=dtype), rtol=rtol * 1e3, atol=atol * 1e3
    )


def test_err_gram_schmidt_dependent_and_zero_columns():
    H = _rand(10, 4, seed=7)
    H[:, 2] = 0.0  # dependent (zero) column: NaN, the later ones stay defined
    T = _rand(10, 1, seed=8)
    err = err_gram_schmidt(H, T)
    assert torch.isnan(err[2]).all() and torch.isfinite(err[[0, 1, 3]]).all()
    keep = [0, 1, 3]
    torch.testing.assert_close(err[keep], err_gram_schmidt(H[:, keep], T))
    H[:, 3] = H[:, 0] + H[:, 1]  # dependent up to rounding: a tolerance flags it
    assert torch.isnan(err_gram_schmidt(H, T, tol=1e-8)[3]).all()
    assert torch.isnan(err_householder(H, T, tol=1e-8)[3]).all()
    assert torch.isnan(err_gram_schmidt(H, torch.zeros(10, 1, dtype=H.dtype))).all()
    wide = err_householder(_rand(3, 5, seed=9), _rand(3, dtype=H.dtype, seed=10))
    assert wide.shape == (5,) and torch.isnan(wide[3:]).all()
    assert err_gram_schmidt(H, T[:, 0]).shape == (4,)
    with pytest.raises(ValueError, match="tol must be >= 0"):
        err_gram_schmidt(H, T, tol=-1.0)


@pytest.mark.parametrize("lam", [1.0, 0.95])
@pytest.mark.parametrize("backend", ["torch", "numpy"])
def test_rls_equals_weighted_regularised_least_squares(lam, backend):
    M, s, n, p0 = 5, 2, 30, 100.0
    Phi = _rand(n, M, seed=11)
    T = _rand(n, s, seed=12)
    W = torch.zeros(M, s, dtype=torch.float64)
    P = torch.eye(M, dtype=torch.float64) * p0
    Wa, Pa = (W.numpy(), P.numpy()) if backend == "numpy" else (W, P)
    for i in range(n):
        phi, t = (Phi[i].numpy(), T[i].numpy()) if backend == "numpy" else (Phi[i], T[i])
        e = rls_update_(Wa, Pa, phi, t, lam)
        assert e.shape == (s,)
    w = lam ** torch.arange(n - 1, -1, -1, dtype=torch.float64)
    G = Phi.T @ (w[:, None] * Phi) + lam**n * torch.eye(M, dtype=torch.float64) / p0
    torch.testing.assert_close(W, torch.linalg.solve(G, Phi.T @ (w[:, None] * T)), rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(P, torch.linalg.inv(G), rtol=1e-8, atol=1e-10)
    assert torch.equal(P, P.T)  # exactly symmetric


def test_rls_trace_bound_stops_windup():
    M = 4
    W = torch.zeros(M, 1, dtype=torch.float64)
    P = torch.eye(M, dtype=torch.float64)
    phi = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    for _ in range(2000):
        rls_update_(W, P, phi, torch.ones(1, dtype=torch.float64), 0.9, max_trace=10.0)
    assert float(P.trace()) <= 10.0 and torch.isfinite(P).all()
    torch.testing.assert_close(W[0], torch.ones(1, dtype=torch.float64), rtol=0, atol=1e-3)


def test_rls_grow_and_shrink():
    P = _rand(3, 3, seed=13)
    G = rls_grow(P, 2, 50.0)
    torch.testing.assert_close(G[:3, :3], P)
    torch.testing.assert_close(G[3:, 3:], 50.0 * torch.eye(2, dtype=P.dtype))
    assert G[:3, 3:].abs().sum() == 0 and G[3:, :3].abs().sum() == 0
    keep = torch.tensor([True, False, True, True, False])
    torch.testing.assert_close(rls_shrink(G, keep), G[[0, 2, 3]][:, [0, 2, 3]])
    with pytest.raises(ValueError, match="num >= 0 and p0 > 0"):
        rls_grow(P, 1, 0.0)
    with pytest.raises(ValueError, match="bool mask"):
        rls_shrink(P, torch.tensor([0, 1, 2]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_err_householders_numpy_rest_is_the_torch_forms_bit_for_bit(dtype):
    """err_householder on CPU runs its elementwise steps after the QR in NumPy, and err_cholesky_of's
    fallback takes the QR of [H T] itself: both equal the torch form bit for bit (NaN where it has NaN),
    with dependent and zero columns, a zero target column, tol 0 and > 0, and fewer samples than columns."""
    from afnc_torch.linalg import _err_from_r_torch, err_cholesky_of, err_householder

    g = torch.Generator().manual_seed(5)
    for N, M, s in ((350, 42, 2), (120, 30, 3), (20, 35, 2), (64, 8, 1)):
        H = torch.rand(N, M, generator=g, dtype=torch.float64).to(dtype)
        H[:, min(3, M - 1)] = H[:, 1]
        H[:, 0] = 0
        T = torch.rand(N, s, generator=g, dtype=torch.float64).to(dtype)
        T[:, 0] = 0 if s > 1 else T[:, 0]
        for rel in (0.0, 1e-4):
            R = torch.linalg.qr(torch.cat([H, T], 1), mode="r").R
            want = _err_from_r_torch(R, H, M, T, rel)
            got = err_householder(H, T, tol=rel)
            assert got.dtype == want.dtype and torch.equal(torch.isnan(got), torch.isnan(want))
            assert torch.equal(torch.nan_to_num(got), torch.nan_to_num(want)), (N, M, s, rel)
            if N >= M + s:  # (err_cholesky_of: a dependent column makes it fall back to Householder)
                A = torch.cat([H, T], 1)
                got = err_cholesky_of(A, M, T, rel)
                assert torch.equal(torch.isnan(got), torch.isnan(want))
                assert torch.equal(torch.nan_to_num(got), torch.nan_to_num(want)), (N, M, s, rel)


def test_err_cholesky_equals_householder_and_falls_back():
    from afnc_torch.linalg import err_cholesky, err_householder

    g = torch.Generator().manual_seed(11)
    H = torch.randn(300, 40, generator=g, dtype=torch.float64)
    T = torch.randn(300, 2, generator=g, dtype=torch.float64)
    torch.testing.assert_close(err_cholesky(H, T), err_householder(H, T), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(err_cholesky(H, T[:, 0]), err_householder(H, T[:, 0]), rtol=1e-9, atol=1e-12)
    # a dependent column (and a nearly dependent one): the Gram matrix is not trusted, Householder's answer
    for eps in (0.0, 1e-7):
        Hd = H.clone()
        Hd[:, 7] = Hd[:, 3] + 2 * Hd[:, 5] + eps * Hd[:, 9]
        a, b = err_cholesky(Hd, T), err_householder(Hd, T)
        assert torch.equal(torch.isnan(a), torch.isnan(b))
        torch.testing.assert_close(torch.nan_to_num(a), torch.nan_to_num(b), rtol=0, atol=0)
    # fewer samples than columns: Householder's
    torch.testing.assert_close(err_cholesky(H[:30], T[:30]), err_householder(H[:30], T[:30]), rtol=0, atol=0,
                               equal_nan=True)
    with pytest.raises(ValueError):
        err_cholesky(H, T, tol=-1.0)
