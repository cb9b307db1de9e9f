"""The float paths for many joints (issue 22, item 6: the Panda loop's speed), each against its reference
bit for bit: ``_act_float_wide`` against the general float step and sums written out, the "filtered"
reading's residual rows in arrays and the kernel's einsum against the per-column lists, and the Pinocchio
plant's RK4 on the whole state against the q and v halves stepped apart.

Bit for bit holds where Python's ``sum`` adds left to right (CPython before 3.12; from 3.12 it compensates
its rounding), so those comparisons are skipped there; the tolerance checks run everywhere."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from afnc_torch.sim.experiment import apply_override, build, robot_config
from afnc_torch.sim.simulate import simulate

from .control_helpers import act_under_plans
from .control_helpers import dot as _dot

pytest.importorskip("pinocchio")

SEQUENTIAL_SUM = sys.version_info < (3, 12)




def _panda(duration: float, **attrs):
    cfg = apply_override(robot_config("panda"), f"duration={duration}")
    plant, traj, ctrl = build(cfg)
    for k, v in attrs.items():
        setattr(ctrl, k, v)
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0, trial_length=cfg.trial_length)
    return ctrl, rec


@pytest.fixture(scope="module")
def warm_panda():
    ctrl, rec = _panda(0.3)
    assert ctrl.m == 7 and int(rec.rules[-1]) > 0
    return ctrl


def test_act_float_wide_equals_the_general_float_step(warm_panda):
    """m = 7: the torque, the block's rows e^T P b_i and the supervisor's trip of ``_act_float_wide`` equal
    the general float step's, and sums written out left to right, at every step of two blocks and for
    errors that trip the supervisor."""
    ctrl = warm_panda
    k0 = 200
    mn = 2 * ctrl.m
    xd = ctrl._xd.tolist()
    for scale in (1e-4, 1e-2, 2.0):
        out = act_under_plans(ctrl, "_plan_wide", xd, k0, scale, seed=7)
        assert ctrl._plan_wide is False
        np.testing.assert_allclose(np.array(out["special"][0]), np.array(out["general"][0]),
                                   rtol=1e-12, atol=1e-12)
        assert (out["special"][2] is None) == (out["general"][2] is None)
        if not SEQUENTIAL_SUM:
            continue
        assert out["special"] == out["general"]
        # the reference in sums written out: error, rows, V, torque
        ctrl.guard.reset()
        ctrl._k0, ctrl._plan_wide = -1, None
        rng = np.random.default_rng(7)
        P, cols, gains = ctrl.guard.P, ctrl.PB.t().tolist(), ctrl.pd_gain_T.t().tolist()
        trip = None
        for i, k in enumerate(range(k0, k0 + 20)):
            x = (np.array(xd[k]) + rng.normal(size=mn) * scale).tolist()
            e = [a - b for a, b in zip(xd[k], x)]
            if k in (k0, k0 + 10):
                ctrl._block(k)
            ff = ctrl._ff.tolist()[(k - k0) % 10]
            v = _dot(e, [_dot(row, e) for row in P])
            if trip is None and not v <= ctrl.guard.limit(k * ctrl.dt):
                trip = k * ctrl.dt
            if trip is not None:
                ff = [f * 0.0 for f in ff]
            assert out["special"][0][i] == [f + _dot(row, e) for f, row in zip(ff, gains)]
            assert out["special"][1][i // 10][(k - k0) % 10] == [_dot(c, e) for c in cols]
        assert out["special"][2] == trip
    assert out["special"][2] is not None, "the largest errors trip the supervisor"


def test_the_wide_paths_run_the_general_loop_bit_for_bit():
    """The Panda's default loop over 0.15 s (learner samples, rule edits, law steps) with the wide paths
    (act, the residual rows in arrays, the kernel's einsum) and with every one of them off
    (``wide_from`` above m, the nominal model's list form): the same states, torques, learner window and
    weights, bit for bit; within 1e-9 where Python's sum compensates."""
    runs = {}
    for name, attrs in (("wide", {}), ("general", {"wide_from": 99})):
        ctrl, rec = _panda(0.15, **attrs)
        buf = ctrl._filt
        assert buf[5] is (name == "wide") and (buf[7] is not None) is (name == "wide")
        assert (ctrl._plan_wide is False) is (name == "general")
        runs[name] = (rec, ctrl)
    (a, ca), (b, cb) = runs["wide"], runs["general"]
    assert a.rules.tolist() == b.rules.tolist() and int(a.rules.max()) > 0
    assert ca.learner.num_seen == cb.learner.num_seen > 10
    if SEQUENTIAL_SUM:
        assert torch.equal(a.state, b.state) and torch.equal(a.torque, b.torque)
        assert torch.equal(ca.model.weight, cb.model.weight)
        assert torch.equal(ca.policy.weight, cb.policy.weight)
        sa, sb = ca.learner.state_dict(), cb.learner.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in ("data_x", "data_t", "P"))
    else:
        assert float((a.state - b.state).abs().max()) < 1e-9


def test_the_wide_residual_refuses_a_non_finite_reading():
    """The residual rows in arrays refuse NaN in the state as the list form does (its nominal model's
    ValueError), rather than passing a NaN row to the kernel."""
    ctrl, _ = _panda(0.02)
    buf = ctrl._filt
    assert buf[7] is not None
    k = 15
    state = list(buf[2][0])
    state[3] = math.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        ctrl._update_filtered(k, state, [0.0] * ctrl.m)


def test_the_residual_reads_the_control_steps_array_only_for_its_own_step_and_state():
    """The residual rows take the state's array that ``act_float`` made only when it is of the same step
    and the same list; a cached array of another list or another step is not read (a poisoned cache of
    99s leaves the row as without any cache)."""
    rows = []
    for poison in (None, "other list", "other step"):
        ctrl, _ = _panda(0.02)
        buf = ctrl._filt
        k = 20
        state = [v + 1e-4 for v in buf[2][0]]
        bad = np.full(len(state), 99.0)
        d = ctrl.__dict__
        d.pop("_state_array", None)
        if poison == "other list":
            d["_state_array"] = (k, list(state), bad)
        elif poison == "other step":
            d["_state_array"] = (k - 1, state, bad)
        ctrl._update_filtered(k, state, [0.0] * ctrl.m)
        rows.append(np.array(buf[0][-1]).tolist())
    assert rows[0] == rows[1] == rows[2] and all(math.isfinite(v) for v in rows[0])


def _rk4_halves(aba, model, data, terms, x, u, t, dt, m):
    """The reference: RK4 with the q and v halves stepped apart (the arm's float step before issue 22's
    speed pass), the disturbance's torque subtracted at each stage's time."""
    def r_at(tt):
        return np.array([ui - a * math.sin(w * tt + ph) for ui, (a, w, ph) in zip(u, terms)])

    q, v = np.array(x[:m]), np.array(x[m:])
    h = 0.5 * dt
    a1 = aba(model, data, q, v, r_at(t))
    v2 = v + h * a1
    a2 = aba(model, data, q + h * v, v2, r_at(t + h))
    v3 = v + h * a2
    a3 = aba(model, data, q + h * v2, v3, r_at(t + h))
    v4 = v + dt * a3
    a4 = aba(model, data, q + dt * v3, v4, r_at(t + dt))
    s6 = dt / 6.0
    q1 = q + s6 * (v + 2.0 * v2 + 2.0 * v3 + v4)
    return np.concatenate([q1, v + s6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)]).tolist()


def test_pinocchio_rk4_on_the_whole_state_equals_the_halves_bit_for_bit():
    """The Pinocchio float step (stages as [v, a] rows, the three stage torques as one array) equals RK4
    on the q and v halves bit for bit, along 200 steps of a disturbed Panda under a varying torque; with
    friction the step still equals the tensor step to 1e-10."""
    import pinocchio as pin

    cfg = robot_config("panda")
    plant, _, _ = build(cfg, "pd")
    step, _ = plant.float_functions(float_backend="pinocchio")
    model = plant.pinocchio_model()
    data = model.createData()
    terms = list(plant.disturbance.float_terms())
    m = plant.dof
    x = list(cfg.plant.initial_state)
    rng = np.random.default_rng(3)
    for k in range(200):
        u = (rng.normal(size=m) * 5.0).tolist()
        got = step(x, u, k * 1e-3, 1e-3)
        assert got == _rk4_halves(pin.aba, model, data, terms, x, u, k * 1e-3, 1e-3, m)
        x = got
    with torch.no_grad():
        plant.friction_viscous.fill_(0.3)
        plant.friction_coulomb.fill_(0.1)
    step, _ = plant.float_functions(float_backend="pinocchio")
    x = list(cfg.plant.initial_state)
    xt = torch.tensor([x], dtype=torch.float64)
    u = [1.0, -2.0, 0.5, 0.3, -0.1, 0.2, 0.05]
    ut = torch.tensor([u], dtype=torch.float64)
    for k in range(20):
        x = step(x, u, k * 1e-3, 1e-3)
        xt = plant.step(xt, ut, k * 1e-3, 1e-3)
    assert max(abs(a - b) for a, b in zip(x, xt[0].tolist())) < 1e-10
