"""What the AFNC takes from its sensor (sixth session; docs/sensing.md): the "filtered" reading's window
and the learner's error floor. Imports nothing of the controller; :mod:`.afnc` reads these at run time
(module attributes, so a test may change ``NOISE_MULTIPLE`` for an ablation).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from .float_plan import smoothing_kernels

__all__ = ["FILTER_STEPS_IDEAL", "FILTER_STEPS_NOISY", "NOISE_MULTIPLE", "NOISE_PATH_POINTS", "noise_floor",
           "path_inertia", "target_noise"]

#: the "filtered" reading's half-width N (control steps) by sensor, where ``AFNCConfig.filter_steps`` is
#: None: under noise (issue 20's realistic sensor: N = 12 met the claims on 8 / 16 tasks, N = 20 on 16 / 16;
#: N = 40 fails on tasks that N = 20 meets even without noise) and for the true state (no noise to average:
#: the shorter delay learns faster; on every family N = 10 meets at least as many tasks as N = 20, N = 5
#: fewer on the two-link arm; docs/sensing.md, "The filter's length follows the sensor")
FILTER_STEPS_NOISY = 20
FILTER_STEPS_IDEAL = 10
#: the learner's error floor under a noisy velocity reading, in standard deviations of the error that the
#: noise alone puts on the "filtered" target (:func:`target_noise`): e_min is raised to this many of them,
#: so that the learner does not treat the sensor's noise as model error (adding rules, reshaping widths
#: for it). Measured with 2 (the one value tried; docs/sensing.md, "The learner's error floor follows the
#: sensor"): Panda under realistic sensing 60 -> 63 / 64, UR5 58 -> 64 / 64, the two-link arm under x10
#: noise 17 -> 63 / 64 (seed 2)
NOISE_MULTIPLE = 2.0


def target_noise(velocity_noise: float, filter_steps: int, degree: int, dt: float, M_hat: Tensor) -> float:
    """The RMS over the m joints (the learner's error e is sqrt(|res|^2 / m)) of the torque noise that white
    velocity noise of sigma ``velocity_noise`` (rad/s, each joint) puts on the "filtered" target: the
    reading's acceleration is sum_j d_j q'_(c+j) (:func:`smoothing_kernels`), its noise sigma_v ||d|| per
    joint, independent across joints; through the nominal inertia M_hat (m, m), or (B, m, m) at B points
    of the path (their mean square), its RMS is sigma_v ||d|| ||M_hat||_F / sqrt(m) N m."""
    d, _ = smoothing_kernels(int(filter_steps), float(dt), int(degree))
    norm_d = math.sqrt(math.fsum(v * v for v in d))
    M = M_hat.double().reshape(-1, M_hat.shape[-2], M_hat.shape[-1])
    m = M.shape[-1]
    fro = math.sqrt(float(M.square().sum((1, 2)).mean()))
    return float(velocity_noise) * norm_d * fro / math.sqrt(m)


#: points of the desired path at which :meth:`AFNC.start` takes the nominal inertia for the noise floor
NOISE_PATH_POINTS = 32


def path_inertia(nominal: Callable | None, G_hat: Tensor, desired: Tensor, m: int) -> Tensor:
    """The nominal arm's M(q) (B, m, m) at NOISE_PATH_POINTS points of the desired path ``desired`` (T, >= m:
    q first), column j = tau_nom(q, 0, e_j) - tau_nom(q, 0, 0) of the batched inverse dynamics ``nominal``
    (q, qd, qdd) -> tau; without one, G_hat^-1 (1, m, m)."""
    if nominal is None:
        return torch.linalg.inv(G_hat.detach().double())[None]
    T = desired.shape[0]
    idx = torch.linspace(0, T - 1, min(T, NOISE_PATH_POINTS)).round().long()
    q = desired[idx, :m].detach().double()
    zero = torch.zeros_like(q)
    base = nominal(q, zero, zero)
    cols = [nominal(q, zero, zero.index_fill(1, torch.tensor([j]), 1.0)) - base for j in range(m)]
    return torch.stack(cols, -1)  # (B, m, m): column j of M


def noise_floor(velocity_noise: float, filter_steps: int, degree: int, dt: float, M_hat: Tensor) -> float:
    """The learner's error floor (N m): NOISE_MULTIPLE times :func:`target_noise`."""
    return NOISE_MULTIPLE * target_noise(velocity_noise, filter_steps, degree, dt, M_hat)
