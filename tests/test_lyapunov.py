"""lyap (eq. 15): residual, SciPy oracle, batching, positive definiteness, every raise."""

import numpy as np
import pytest
import scipy.linalg
import torch

from afnc_torch.adaptive.lyapunov import companion_matrix, input_matrix, is_hurwitz, lyap


def _stable(n, gen, dtype):
    X = torch.randn(n, n, generator=gen, dtype=torch.float64)
    A = X - (torch.linalg.eigvals(X).real.max() + 0.5) * torch.eye(n, dtype=torch.float64)
    return A.to(dtype)


def test_residual_and_scipy(dtype):
    gen = torch.Generator().manual_seed(0)
    for n in (1, 2, 4, 6):
        A = _stable(n, gen, dtype)
        R = torch.randn(n, n, generator=gen, dtype=torch.float64)
        Q = (R @ R.T + n * torch.eye(n, dtype=torch.float64)).to(dtype)
        P = lyap(A, Q)
        assert P.dtype == dtype
        res = P @ A + A.T @ P + Q
        tol = 1e-4 if dtype == torch.float32 else 1e-10
        assert float(res.abs().max()) <= tol * float(Q.abs().max())
        ref = scipy.linalg.solve_continuous_lyapunov(A.double().numpy().T, -Q.double().numpy())
        np.testing.assert_allclose(
            P.double().numpy(),
            ref,
            rtol=1e-4 if dtype == torch.float32 else 1e-9,
            atol=1e-5 if dtype == torch.float32 else 1e-11,
        )
        torch.testing.assert_close(P, P.T)
        assert bool((torch.linalg.eigvalsh(P.double()) > 0).all())


def test_batched_equals_loop():
    gen = torch.Generator().manual_seed(1)
    A = torch.stack([_stable(4, gen, torch.float64) for _ in range(3)])
    Q = torch.eye(4, dtype=torch.float64)
    P = lyap(A, Q)
    assert P.shape == (3, 4, 4)
    for b in range(3):
        torch.testing.assert_close(P[b], lyap(A[b], Q))


def test_companion_matrix_and_arm_gains():
    K = torch.tensor([[25.0, 0, 7, 0], [0, 25, 0, 7]], dtype=torch.float64)
    A = companion_matrix(K)
    expect = torch.zeros(4, 4, dtype=torch.float64)
    expect[0, 2] = expect[1, 3] = 1
    expect[2:, :] = -K
    torch.testing.assert_close(A, expect)
    # eigenvalues are the roots of s^2 + 7 s + 25
    ev = torch.linalg.eigvals(A)
    roots = torch.from_numpy(np.roots([1, 7, 25])).to(ev.dtype)
    for r in roots:
        assert float((ev - r).abs().min()) < 1e-9
    G = torch.tensor([[0.5, 0.1], [0.1, 2.0]], dtype=torch.float64)
    torch.testing.assert_close(companion_matrix(K, G)[2:], -(G @ K))
    B = input_matrix(G, 2)
    torch.testing.assert_close(B, torch.cat([torch.zeros(2, 2, dtype=torch.float64), G]))
    assert bool(is_hurwitz(A))


def test_raises():
    Q = torch.eye(2, dtype=torch.float64)
    with pytest.raises(ValueError, match="not Hurwitz"):
        lyap(torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64), Q)  # marginal
    with pytest.raises(ValueError, match="not Hurwitz"):
        lyap(torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64), Q)
    with pytest.raises(ValueError, match="symmetric"):
        lyap(-torch.eye(2, dtype=torch.float64), torch.tensor([[1.0, 2.0], [0.0, 1.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        lyap(torch.tensor([[float("nan"), 0.0], [0.0, -1.0]], dtype=torch.float64), Q)
    with pytest.raises(ValueError, match="shape"):
        lyap(torch.zeros(2, 3, dtype=torch.float64), Q)
    with pytest.raises(ValueError, match="like A"):
        lyap(-torch.eye(3, dtype=torch.float64), Q)
    with pytest.raises(TypeError):
        lyap(np.eye(2), Q)
    with pytest.raises(TypeError):
        lyap(torch.eye(2, dtype=torch.long), Q)
    with pytest.raises(ValueError):
        companion_matrix(torch.zeros(2, 3))
    with pytest.raises(ValueError):
        companion_matrix(torch.zeros(3))
