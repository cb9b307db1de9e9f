"""The payload the controller's nominal arm carries when the true one is not known (docs/robots.md, "The
nominal arm's payload")."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["balanced_payload"]


def balanced_payload(M_empty: Tensor, M_rated: Tensor, rated: float, *, iters: int = 60) -> float:
    """The nominal payload p in [0, rated] (kg) that balances the relative inertia error of the nominal arm
    against the two extremes of the rating: rho(I - M(p) M(0)^-1) = rho(I - M(p) M(rated)^-1), rho the
    spectral radius and M(p) = M(0) + (p / rated) (M(rated) - M(0)) the mass matrix at one pose with a point
    mass p at the tip (exactly affine in p). The first grows from 0 with p, the second falls to 0 at
    ``rated``: one crossing, found by bisection. Where the payload is light against the arm it is rated/2;
    where it dominates a joint's inertia it is far less (a nominal arm heavier than the true one by more
    than the true arm's own inertia turns the learner's shift of its samples into a growing error).

    Args:
        M_empty, M_rated: (m, m) mass matrices at the same pose without a payload and with ``rated`` kg.
        rated: kg >= 0 (0 gives 0).
    """
    if not rated > 0:
        return 0.0
    M0, MR = M_empty.to(torch.float64), M_rated.to(torch.float64)
    eye = torch.eye(M0.shape[0], dtype=torch.float64)
    A0, AR = torch.linalg.inv(M0), torch.linalg.inv(MR)

    def rho(A: Tensor) -> float:
        return float(torch.linalg.eigvals(A).abs().max())

    lo, hi = 0.0, float(rated)
    for _ in range(iters):
        p = 0.5 * (lo + hi)
        M = M0 + (p / rated) * (MR - M0)
        if rho(eye - M @ A0) < rho(eye - M @ AR):
            lo = p
        else:
            hi = p
    return 0.5 * (lo + hi)
