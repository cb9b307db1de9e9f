"""Shared by the controllers' float-step tests (test_loop_fast_paths.py, test_wide_paths.py): a dot product
summed left to right, and the float step run under a specialised plan and the general one."""

import numpy as np


def dot(row, e) -> float:
    """A dot product summed from 0.0 left to right (what ``sum(map(mul, row, e))`` does before 3.12)."""
    acc = 0.0
    for a, b in zip(row, e):
        acc = acc + a * b
    return acc


def act_under_plans(ctrl, plan_attr: str, xd_rows, k0: int, scale: float, seed: int) -> dict:
    """``ctrl.act_float`` over two blocks from step k0 (states x_d(k) + N(0, scale^2) noise of ``seed``)
    once under the specialised plan (``plan_attr`` None: made on the first step) and once under the general
    float step (``plan_attr`` False): {"special": ..., "general": ...}, each (torques, the block rows
    e^T P b_i at each block's end, the supervisor's trip time); the supervisor reset before each."""
    out = {}
    for plan in ("special", "general"):
        ctrl.guard.reset()
        ctrl._k0 = -1
        setattr(ctrl, plan_attr, None if plan == "special" else False)
        rng = np.random.default_rng(seed)
        taus, rows = [], []
        for k in range(k0, k0 + 20):
            x = (np.array(xd_rows[k]) + rng.normal(size=len(xd_rows[k])) * scale).tolist()
            taus.append(ctrl.act_float(k, x))
            if (k - k0) % 10 == 9:
                rows.append([list(r) for r in ctrl._R_rows])
        out[plan] = (taus, rows, ctrl.guard.trip_time)
    return out
