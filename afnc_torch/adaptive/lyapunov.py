"""The continuous Lyapunov equation of the paper's eq. (15): P A + A^T P = -Q.

``lyap(A, Q)`` solves it in torch, batched over leading dimensions, by the Kronecker (vectorised) form

    (I ⊗ A^T + A^T ⊗ I) vec(P) = -vec(Q)

which is exact for the small systems of this project (n*m = 4 for the two-link arm, a 16 x 16 solve). The
solve runs in float64 whatever the input dtype and the result is cast back, so a float32 caller still
gets a residual at float32 precision. Also :func:`companion_matrix` builds A (eq. 13 / the Lambda of
eq. 12) from the PD-like gains K = [K_n ... K_1].
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["lyap", "is_hurwitz", "companion_matrix", "input_matrix"]


def _check_square(name: str, X: Tensor) -> None:
    if not isinstance(X, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(X).__name__}")
    if not X.dtype.is_floating_point:
        raise TypeError(f"{name} must be floating point, got {X.dtype}")
    if X.ndim < 2 or X.shape[-1] != X.shape[-2]:
        raise ValueError(f"{name} must have shape (..., n, n), got {tuple(X.shape)}")
    if not bool(torch.isfinite(X).all()):
        raise ValueError(f"{name} contains NaN or inf")


def is_hurwitz(A: Tensor) -> Tensor:
    """True where every eigenvalue of A (..., n, n) has a strictly negative real part; shape (...)."""
    _check_square("A", A)
    return torch.linalg.eigvals(A.to(torch.float64)).real.amax(-1) < 0


def lyap(A: Tensor, Q: Tensor) -> Tensor:
    """P (..., n, n) with P A + A^T P = -Q (eq. 15); symmetric positive definite for Hurwitz A, Q > 0.

    Args:
        A: (..., n, n), Hurwitz (every eigenvalue in the open left half plane).
        Q: (..., n, n) symmetric; broadcast against A's batch dimensions.
    Returns:
        P: (batch..., n, n) in A's dtype (solved in float64), symmetrised.
    Raises:
        TypeError: non-tensor or non-floating input.
        ValueError: wrong shapes, NaN/inf, a non-symmetric Q, or a non-Hurwitz A (then the solution is
            not positive definite, or not unique, and the stability proof of Theorem 4.2 does not apply).
    """
    _check_square("A", A)
    _check_square("Q", Q)
    n = A.shape[-1]
    if Q.shape[-1] != n:
        raise ValueError(f"Q must be {n} x {n} like A, got {tuple(Q.shape)}")
    A64, Q64 = A.to(torch.float64), Q.to(torch.float64)
    if not torch.allclose(Q64, Q64.transpose(-1, -2), rtol=1e-10, atol=1e-12 * (1 + Q64.abs().max())):
        raise ValueError("Q must be symmetric")
    hurwitz = is_hurwitz(A64)
    if not bool(hurwitz.all()):
        lam = torch.linalg.eigvals(A64).real.amax(-1)
        raise ValueError(
            "A is not Hurwitz (largest eigenvalue real part "
            f"{float(lam.max()):.4g} >= 0): choose gains K whose polynomial s^n + K_1 s^(n-1) + ... + K_n "
            "has all roots in the open left half plane"
        )
    batch = torch.broadcast_shapes(A64.shape[:-2], Q64.shape[:-2])
    A64 = A64.expand(batch + (n, n))
    Q64 = Q64.expand(batch + (n, n))
    eye = torch.eye(n, dtype=torch.float64, device=A.device)
    At = A64.transpose(-1, -2)
    # row-major vec: vec(X A) = (I ⊗ A^T) vec(X), vec(A^T X) = (A^T ⊗ I) vec(X)
    kron1 = torch.einsum("ij,...kl->...ikjl", eye, At).reshape(batch + (n * n, n * n))
    kron2 = torch.einsum("...ij,kl->...ikjl", At, eye).reshape(batch + (n * n, n * n))
    vecP = torch.linalg.solve(kron1 + kron2, -Q64.reshape(batch + (n * n,)))
    P = vecP.reshape(batch + (n, n))
    P = 0.5 * (P + P.transpose(-1, -2))
    return P.to(A.dtype)


def companion_matrix(K: Tensor, G: Tensor | None = None) -> Tensor:
    """A of eq. (13) (or the Lambda of eq. (12) when G is None) for an n-th order, m-output system.

    Args:
        K: (..., m, m*n), the gains [K_n ... K_1] of eq. (7) acting on e_vec = [e; e'; ...; e^(n-1)].
        G: optional (..., m, m) input gain; the last block row becomes -G K.
    Returns:
        A: (..., m*n, m*n) = [[0, I, 0..], ..., [0 .. I], [-G K]].
    """
    if not isinstance(K, Tensor) or K.ndim < 2:
        raise ValueError("K must be a tensor of shape (..., m, m*n)")
    m, mn = K.shape[-2], K.shape[-1]
    if mn % m:
        raise ValueError(f"K must have shape (..., m, m*n), got {tuple(K.shape)}")
    last = -K if G is None else -(G @ K)
    batch = last.shape[:-2]
    top = torch.zeros(batch + (mn - m, mn), dtype=K.dtype, device=K.device)
    top[..., :, m:] = torch.eye(mn - m, dtype=K.dtype, device=K.device)
    return torch.cat([top, last], dim=-2)


def input_matrix(G: Tensor, n: int) -> Tensor:
    """B = [0; ...; 0; G] of eq. (12), (..., m*n, m), from the input gain G (..., m, m)."""
    m = G.shape[-1]
    zeros = torch.zeros(G.shape[:-2] + ((n - 1) * m, m), dtype=G.dtype, device=G.device)
    return torch.cat([zeros, G], dim=-2)
