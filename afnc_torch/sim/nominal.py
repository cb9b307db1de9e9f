"""The controller's nominal arm: the payload it carries when the true one is not known (docs/robots.md,
"The nominal arm's payload"), and its inverse dynamics in the float forms the AFNC's loop reads."""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor

__all__ = ["FloatNominal", "balanced_payload"]


class FloatNominal:
    """A robot's nominal inverse dynamics with a float form for the AFNC's learner samples (the AFNC finds
    ``float_inverse_dynamics`` beside ``inverse_dynamics``): the SerialArm's RNEA on tensors, Pinocchio's
    ``pin.rnea`` on one sample's floats (about 10 us instead of a few ms of small tensor operations). The
    two agree to ~1e-15 relative (tests/test_serial_pinocchio.py checks SerialArm's RNEA against
    Pinocchio's to 1e-10); both of the loop's paths take the float form, so they stay equal."""

    def __init__(self, arm) -> None:
        self.arm = arm

    def inverse_dynamics(self, q, qd, qdd, tau_d=None):
        return self.arm.inverse_dynamics(q, qd, qdd, tau_d)

    def float_inverse_dynamics(self):
        """``inverse(z)``: z the 3m floats [q, q', q''] -> tau (m floats), ValueError for NaN or inf in z.
        Its attribute ``arrays(q, qd, qdd)`` is the same RNEA on three float64 (m,) arrays (the caller
        checks them finite) -> an (m,) array, for a loop that holds its vectors as arrays."""
        import numpy as np

        try:
            import pinocchio as pin
        except ImportError:
            raise ValueError("no float form without Pinocchio") from None
        model = self.arm.pinocchio_model()
        data = model.createData()
        m = self.arm.dof
        rnea, isfinite = pin.rnea, math.isfinite

        def inverse(z):
            if not all(map(isfinite, z)):
                raise ValueError("the nominal model's sample contains NaN or inf")
            x = np.asarray(z, dtype=float)
            return rnea(model, data, x[:m], x[m:2 * m], x[2 * m:]).tolist()

        # (arrays(q, qd, qdd): rnea on the model and its data, as a partial: no Python frame per call)
        inverse.arrays = functools.partial(rnea, model, data)
        return inverse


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
