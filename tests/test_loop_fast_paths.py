"""The closed loop's CPU fast paths of issue 13 against their reference paths, bit for bit (``torch.equal``
and equal sign bits): the premises that ``GFNN.copy_from`` keeps, the controller's regressor of the
desired path in NumPy, the adaptive law's NumPy rate, the one reset of the law's bounds per W(0) sync,
the learner's NumPy steps of a structure edit (the ERR's [H T] buffer, the refit, the width edit), and
the supervisor's inline V. Each reference is the code path the fast path replaces (kept in the library,
or written out here)."""

import math

import numpy as np
import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.adaptive.law import AdaptiveLaw
from afnc_torch.control import Supervisor
from afnc_torch.control.network import _desired_regressor
from afnc_torch.linalg import err_cholesky, err_cholesky_of
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build
from afnc_torch.sim.simulate import simulate

from .control_helpers import act_under_plans
from .control_helpers import dot as _dot

F64 = torch.float64


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal values and equal sign bits (torch.equal alone takes -0.0 for 0.0)."""
    return (a.shape == b.shape and bool(torch.equal(a, b))
            and bool(torch.equal(torch.signbit(a), torch.signbit(b))))


def _net(u=5, r=3, s=2, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(r, s, dtype=dtype)
    net.set_input_range([-2.0] * r, [3.0] * r)
    c = (torch.rand(u, r, generator=g, dtype=F64) * 2 - 1).to(dtype)
    w = (torch.rand(u, r, generator=g, dtype=F64) * 0.5 + 0.05).to(dtype)
    W = torch.randn(u, r + 1, s, generator=g, dtype=F64).to(dtype)
    net.add_rules(c, w, W)
    return net


def _state(net: GFNN) -> dict:
    sd = net.state_dict(keep_vars=True)
    return {k: v.detach().clone() for k, v in sd.items() if isinstance(v, torch.Tensor)}


# ---------------------------------------------------------------------------------------------- copy_from
def test_copy_from_keeps_identical_premises_and_equals_a_fresh_copy():
    src = _net(seed=1)
    dst = GFNN(3, 2, dtype=F64)
    dst.copy_from(src)
    kept = (dst.centers.data_ptr(), dst.widths.data_ptr(), dst.input_offset.data_ptr())
    with torch.no_grad():
        src.weight.add_(0.5)  # new weights, the same rules: the next copy keeps the premise tensors
    events = []
    dst.register_resize_hook(lambda net, ev: events.append(ev.kind))
    dst.copy_from(src)
    assert (dst.centers.data_ptr(), dst.widths.data_ptr(), dst.input_offset.data_ptr()) == kept
    assert events == ["load"]  # the event fires as for any copy
    ref = GFNN(3, 2, dtype=F64)
    ref.load_state_dict(src.state_dict())  # the reference copy
    for name, value in _state(ref).items():
        assert _same(_state(dst)[name], value), name
    x = torch.randn(7, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    assert _same(dst(x), src(x))


@pytest.mark.parametrize("edit", ["inplace", "data", "dst_data", "signed_zero", "widths"])
def test_copy_from_sees_every_premise_edit(edit):
    """An edit of either side's premises since the last copy, with or without a version bump (through
    ``.data``), or one that only flips the sign of a zero, makes the copy take other's values again."""
    src = _net(seed=3)
    dst = GFNN(3, 2, dtype=F64)
    dst.copy_from(src)
    with torch.no_grad():
        if edit == "inplace":
            src.centers.add_(0.125)
        elif edit == "data":
            src.centers.data[1, 2] += 0.25
        elif edit == "dst_data":
            dst.centers.data[0, 0] -= 0.5
        elif edit == "signed_zero":
            src.input_offset.data[1] = -0.0 if float(src.input_offset[1]) == 0.0 else 0.0
            dst.input_offset.data[1] = -float(src.input_offset[1])  # the other zero on dst
        else:
            src.widths[2, 1] *= 0.9  # the learner's way (log_widths follows)
    dst.copy_from(src)
    ref = GFNN(3, 2, dtype=F64)
    ref.load_state_dict(src.state_dict())
    for name, value in _state(ref).items():
        assert _same(_state(dst)[name], value), name


# ---------------------------------------------------------------------------------------------- controller
def test_desired_regressor_equals_the_network_regressor():
    for dtype in (F64, torch.float32):
        net = _net(u=7, r=6, seed=4, dtype=dtype)
        with torch.no_grad():  # a far rule: firing far below 1e-150 (the zeroed entries) in float64
            net.widths[3] = 1e-3
        zd = (torch.rand(50, 6, generator=torch.Generator().manual_seed(5), dtype=F64) * 5 - 2).to(dtype)
        with torch.no_grad():
            got = _desired_regressor(net, zd, zd.numpy())
            ref = net.regressor(zd)
            ref = ref.masked_fill(ref.abs() < 1e-150, 0.0)
        assert got is not None and _same(got, ref)
        if dtype == F64:
            assert bool((ref == 0).any())  # (the masking was exercised)
    norm = GFNN(6, 2, normalize=True, dtype=F64)
    norm.add_rules(torch.zeros(1, 6, dtype=F64), torch.ones(1, 6, dtype=F64))
    with torch.no_grad():
        assert _desired_regressor(norm, zd.double(), zd.double().numpy()) is None  # (the network's own path)


def test_law_step_with_a_numpy_rate_equals_the_tensor_rate():
    """The rate a controller hands over as a NumPy array gives the step of the same rate as a tensor: W,
    cases and counts, on interior, boundary and clipped steps."""
    results = []
    for as_numpy in (False, True):
        net = _net(u=4, r=3, s=2, seed=6)
        law = AdaptiveLaw(net, kappa=5.0, PB=torch.ones(4, 2, dtype=F64))
        law.reset_bounds()
        g = torch.Generator().manual_seed(7)
        cases = []
        for i in range(12):
            rate = torch.randn(16, 2, generator=g, dtype=F64) * (10.0 ** (i % 4))  # up to far outside
            cases.append(law.step_block(None, None, 0.01, rate.numpy() if as_numpy else rate).tolist())
        results.append((net.weight.detach().clone(), cases, law.state[net.weight]["case_counts"].clone()))
    (W0, c0, n0), (W1, c1, n1) = results
    assert _same(W0, W1) and c0 == c1 and torch.equal(n0, n1)
    assert {c for cs in c0 for c in cs} >= {0, 3}  # interior and clipped steps were taken


def _warm_afnc(duration=0.6):
    cfg = apply_override(ReproduceConfig(), f"duration={duration}")
    plant, traj, ctrl = build(cfg, "afnc")
    simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    return ctrl


def test_sync_policy_resets_the_bounds_once_and_as_reset_bounds_does():
    ctrl = _warm_afnc()
    law, p = ctrl.law, ctrl.policy.weight
    resets = law.load_resets
    ctrl._sync_policy()  # copy_from's load event resets the bounds; reset_bounds is then skipped
    assert law.load_resets == resets + 1
    st = law.state[p]
    w0, bound = st["w0"].clone(), st["bound"].clone()
    assert _same(ctrl.policy.weight.detach(), ctrl.model.weight.detach())
    law.reset_bounds()  # the reference: what the skipped call records
    assert _same(st["w0"], w0) and _same(st["bound"], bound)
    # a law with no state yet (the controller's first sync): reset_bounds runs
    fresh = AdaptiveLaw(ctrl.policy, kappa=1.0, PB=ctrl.PB)
    ctrl.law = fresh
    ctrl._sync_policy()
    assert _same(fresh.state[p]["w0"], ctrl.policy.weight.detach())


@torch.no_grad()
def test_adapt_block_equals_the_tensor_rate_step():
    """The block's law step with the rate scaled in NumPy equals the step with the rate of the reference
    expression (kappa / n) * (Phi^T R) as a tensor."""
    ctrl = _warm_afnc()
    k0 = 400
    for k in range(k0, k0 + 10):
        ctrl.act_float(k, ctrl._xd[k].tolist())  # fills the block's rows
    W = ctrl.policy.weight.detach().clone()
    counts = ctrl.law_cases.clone()
    ctrl._adapt_block(k0 + 9)
    fast, fast_case = ctrl.policy.weight.detach().clone(), torch.as_tensor(ctrl._last_case)
    with torch.no_grad():
        ctrl.policy.weight.copy_(W)
    n = 10
    R = torch.tensor(ctrl._R_rows[:n], dtype=F64)
    rate = (ctrl.kappa / n) * (ctrl._phi[:n].t() @ R)
    ref_case = ctrl.law.step_block(None, None, n * ctrl.dt, rate)
    assert _same(fast, ctrl.policy.weight.detach()) and torch.equal(fast_case, ref_case)
    assert int((ctrl.law_cases - counts).sum()) == ctrl.m  # one case per output counted


# ---------------------------------------------------------------------------------------------- learner
def test_err_from_the_prebuilt_buffer_equals_err_cholesky():
    g = torch.Generator().manual_seed(8)
    H = torch.randn(120, 30, generator=g, dtype=F64)
    T = torch.randn(120, 2, generator=g, dtype=F64)
    for case in ("regular", "dependent"):
        if case == "dependent":  # a column within ~1e-9 of the span of the others: the Householder fallback
            H[:, 7] = H[:, 3] + 1e-9 * H[:, 5]
        A = torch.empty(120, 32, dtype=F64)
        A[:, :30], A[:, 30:] = H, T
        assert _same(err_cholesky_of(A, 30, T, 0.0), err_cholesky(H, T))


def _stream(n, r, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, r, generator=g, dtype=F64) * 4 - 2
    t = torch.stack([torch.sin(2 * x[:, 0]) * x[:, 1], torch.cos(x.sum(1)) + 0.1 * x[:, 0] ** 2], 1)
    return x, t


def test_learner_structure_edits_in_numpy_equal_the_torch_steps():
    """A recursive-mode learner with the ERR by Cholesky and refits after every edit, on a stream with
    many additions, width changes and prunings: the NumPy steps of the edits (``_fast_edits``) against the
    torch steps, every record and the final network and covariance bit for bit."""
    x, t = _stream(400, 3, seed=9)
    out = []
    for fast in (False, True):
        net = GFNN(3, 2, dtype=F64)
        cfg = GFNNConfig(consequents="recursive", window=80, forgetting=0.99, err_method="cholesky",
                         schedule="exponential", e_max=2.0, e_min=0.05, k_err=0.02, k_mf=0.3, max_rules=10,
                         prune_underdetermined=True, scale_inputs=True, input_range=([-2.0] * 3, [2.0] * 3))
        lrn = GFNNLearner(net, cfg)
        lrn._fast_edits = fast
        hist = lrn.fit(x, t)
        out.append(([(r.case, r.num_rules, r.added, r.removed, r.widths_changed, r.error, r.md_min)
                     for r in hist], net.weight.detach().clone(), lrn.P.clone(), net.centers.detach().clone(),
                    net.widths.clone(), net.log_widths.detach().clone()))
    ref, got = out
    assert got[0] == ref[0]
    for a, b in zip(got[1:], ref[1:]):
        assert _same(a, b)
    # the edits ran: rules added (and pruned: measured 104 and 94) and widths changed (32)
    added, removed, reshaped = (sum(c[i] for c in ref[0]) for i in (2, 3, 4))
    assert added >= 20 and removed >= 20 and reshaped >= 10


def test_learner_sample_check_rejects_non_finite_values():
    net = GFNN(2, 1, dtype=F64)
    lrn = GFNNLearner(net, GFNNConfig(consequents="recursive", input_range=([-1.0] * 2, [1.0] * 2),
                                      schedule="exponential"))
    lrn.observe(torch.tensor([0.1, 0.2], dtype=F64), torch.tensor([0.3], dtype=F64))
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match="NaN or inf"):
            lrn.observe(torch.tensor([0.1, bad], dtype=F64), torch.tensor([0.3], dtype=F64))
        with pytest.raises(ValueError, match="NaN or inf"):
            lrn.observe(torch.tensor([0.1, 0.2], dtype=F64), torch.tensor([bad], dtype=F64))
    assert lrn.num_seen == 1


# ---------------------------------------------------------------------------------------------- supervisor
def test_supervisor_alpha_trips_exactly_where_value_exceeds_the_limit():
    g = np.random.default_rng(10)
    M = g.normal(size=(4, 4))
    P = M @ M.T + np.eye(4)
    for _ in range(200):
        sup = Supervisor(torch.tensor(P), v_early=3.0, v_late=1.0, period=1.0)
        e = list(g.normal(size=4) * 0.7)
        t = float(g.uniform(0, 4))
        limit = 3.0 if t < 2.0 else 1.0
        assert sup.alpha(t, e) == (1.0 if sup.value(e) <= limit else 0.0)
    sup = Supervisor(torch.tensor(P), v_early=1e-9, v_late=1e-9, period=1.0)
    assert sup.alpha(0.1, [math.nan] * 4) == 0.0 and sup.trip_time == 0.1  # NaN trips


def test_symmetrised_covariance_keeps_torchs_layout():
    """The refit's (P + P^T) / 2 in NumPy into ``empty_like(P)`` gives torch's values and memory layout
    for the column-major P of cholesky_inverse and for a row-major P (the later products see the layout)."""
    g = torch.Generator().manual_seed(11)
    M = torch.randn(9, 9, generator=g, dtype=F64)
    L = torch.linalg.cholesky(M @ M.T + torch.eye(9, dtype=F64))
    for P in (torch.cholesky_inverse(L), torch.cholesky_inverse(L).contiguous()):
        ref = (P + P.T) / 2
        Q = torch.empty_like(P)
        np.add(P.numpy(), P.numpy().T, out=Q.numpy())
        np.divide(Q.numpy(), 2, out=Q.numpy())
        assert _same(Q, ref) and Q.stride() == ref.stride()


# ---------------------------------------------------------------------------------- issue 13, third pass


def _arm_samples(n=4000, seed=12):
    """Rows [q1, q2, qd1, qd2, qdd1, qdd2]: wide angles (torch's and the C library's cos differ in the last
    bit on some), small values, zeros of either sign."""
    g = torch.Generator().manual_seed(seed)
    Z = torch.randn(n, 6, generator=g, dtype=F64) * torch.tensor([3, 3, 5, 5, 50, 50.0], dtype=F64)
    Z[:50] *= 1e-6
    Z[50:60, 4:] = 0.0
    Z[60:70, 4:] = -0.0
    Z[70:80, 2:4] = -0.0
    Z[80:90, 1] = -0.0
    return Z


def test_float_inverse_dynamics_equals_the_tensor_method_bit_for_bit():
    from afnc_torch import TwoLinkArm

    for arm in (TwoLinkArm(), TwoLinkArm(me=2.7)):
        inverse = arm.float_inverse_dynamics()
        for z in _arm_samples():
            ref = arm.inverse_dynamics(z[None, :2], z[None, 2:4], z[None, 4:])[0]
            got = torch.tensor(inverse(z.tolist()), dtype=F64)
            assert _same(got, ref), z.tolist()
        with pytest.raises(ValueError, match="NaN or infinite"):  # the tensor method's error
            inverse([0.1, math.nan, 0.0, 0.0, 1.0, 1.0])
    batched = TwoLinkArm(me=torch.tensor([2.1, 2.2], dtype=F64))
    with pytest.raises(ValueError, match="unbatched"):
        batched.float_inverse_dynamics()


def test_float_nominal_takes_only_an_arms_own_inverse_dynamics():
    from afnc_torch import TwoLinkArm
    from afnc_torch.control.float_plan import float_nominal

    class Other(TwoLinkArm):
        def inverse_dynamics(self, q, qd, qdd, tau_d=None):  # a changed model: its float form is unknown
            return 2.0 * super().inverse_dynamics(q, qd, qdd, tau_d)

    arm = TwoLinkArm()
    assert float_nominal(arm.inverse_dynamics) is not None
    assert float_nominal(Other().inverse_dynamics) is None
    assert float_nominal(lambda q, qd, qdd: arm.inverse_dynamics(q, qd, qdd)) is None
    assert float_nominal(None) is None
    assert float_nominal(TwoLinkArm(me=torch.tensor([2.1, 2.2], dtype=F64)).inverse_dynamics) is None


def test_nominal_row_equals_nominal_at():
    ctrl = _warm_afnc(0.1)
    assert ctrl._nominal_floats(ctrl._zd[0]) is not None  # (the float form is taken)
    for z in _arm_samples(500, seed=13):
        assert _same(ctrl._nominal_row(z), ctrl._nominal_at(z[None])[0])


def test_learner_target_and_gate_average_equal_the_tensor_expressions():
    """The sample's target shift in NumPy and the model gate's mean square in floats: the torch
    expressions they replace, t + tau_nom(z_bar_d) - tau_nom(z) and float(t.square().mean()) (m = 2)."""
    g = np.random.default_rng(14)
    for _ in range(2000):
        scale = 10.0 ** g.integers(-8, 4, size=3)
        t, nd, nom = (g.normal(size=2) * s for s in scale)
        tt = torch.from_numpy(t.copy())
        ref = (tt + torch.from_numpy(nd)) - torch.from_numpy(nom)
        tn = t + nd
        np.subtract(tn, nom.tolist(), out=tn)
        assert _same(torch.from_numpy(tn), ref)
        a, b = tn.tolist()
        assert (a * a + b * b) / 2 == float(ref.square().mean())


def test_law_block_step_equals_the_general_step():
    """``AdaptiveLaw.step_block_numpy`` against ``step_block`` with the same NumPy rate: W, cases, case counts
    and step count, over interior, boundary and clipped steps, and across a weight replaced (set_) and a
    rule added; None (the general step) where it does not apply."""
    results = []
    for fast in (False, True):
        net = _net(u=4, r=3, s=2, seed=15)
        law = AdaptiveLaw(net, kappa=5.0, PB=torch.ones(4, 2, dtype=F64))
        law.reset_bounds()
        g = torch.Generator().manual_seed(16)
        cases = []
        for i in range(24):
            if i == 8:  # a new tensor behind the same Parameter (as GFNN.copy_from does)
                with torch.no_grad():
                    net.weight.set_(net.weight.detach().clone())
            if i == 16:
                net.add_rules(torch.zeros(1, 3, dtype=F64), torch.ones(1, 3, dtype=F64))
            N = net.weight.shape[0] * net.weight.shape[1]
            rate = (torch.randn(N, 2, generator=g, dtype=F64) * (10.0 ** (i % 4))).numpy()
            if fast:
                got = law.step_block_numpy(rate, 0.01)
                assert got is not None
                cases.append(got)
            else:
                cases.append(law.step_block(None, None, 0.01, rate).tolist())
        st = law.state[net.weight]
        results.append((net.weight.detach().clone(), cases, st["case_counts"].clone(), st["step"]))
    (W0, c0, n0, s0), (W1, c1, n1, s1) = results
    assert _same(W0, W1) and c0 == c1 and torch.equal(n0, n1) and s0 == s1
    assert {c for cs in c0 for c in cs} >= {0, 3}
    net32 = _net(u=2, r=3, s=2, seed=17, dtype=torch.float32)
    law32 = AdaptiveLaw(net32, kappa=1.0, PB=torch.ones(4, 2, dtype=torch.float32))
    law32.reset_bounds()
    assert law32.step_block_numpy(np.zeros((8, 2), dtype=np.float32), 0.01) is None
    fresh = AdaptiveLaw(_net(seed=18), kappa=1.0, PB=torch.ones(4, 2, dtype=F64))  # no state yet
    assert fresh.step_block_numpy(np.zeros((20, 2)), 0.01) is None


def test_act_float_for_two_joints_equals_the_general_float_step():
    """``_make_plan22`'s step` (m = n = 2 written out) against the general float step on the same controller
    state: the torque, the block's rows e^T P b_i and the supervisor's trip, at every step of two blocks
    and for errors that trip it; both against sums written out left to right."""
    import sys

    ctrl = _warm_afnc(0.6)
    k0 = 400
    for scale in (1e-3, 1e-1, 3.0):
        out = act_under_plans(ctrl, "_plan22", ctrl._xd_rows, k0, scale, seed=20)
        assert ctrl._plan22 is False
        if sys.version_info < (3, 12):  # (from 3.12 sum() compensates its rounding)
            assert out["special"] == out["general"]
        # the reference in sums written out: error, rows, V, torque
        ctrl.guard.reset()
        ctrl._k0, ctrl._plan22 = -1, None
        rng = np.random.default_rng(20)
        P, cols, gains = ctrl.guard.P, ctrl.PB.t().tolist(), ctrl.pd_gain_T.t().tolist()
        trip = None
        for i, k in enumerate(range(k0, k0 + 20)):
            x = (np.array(ctrl._xd_rows[k]) + rng.normal(size=4) * scale).tolist()
            e = [a - b for a, b in zip(ctrl._xd_rows[k], x)]
            if k == k0 or k == k0 + 10:
                ctrl._block(k)
            ff = ctrl._ff.tolist()[(k - k0) % 10]
            v = _dot(e, [_dot(row, e) for row in P])
            if trip is None and not v <= ctrl.guard.limit(k * ctrl.dt):
                trip = k * ctrl.dt
            if trip is not None:  # alpha = 0 from the trip on
                ff = [f * 0.0 for f in ff]
            ref = [f + _dot(row, e) for f, row in zip(ff, gains)]
            assert out["special"][0][i] == ref
            assert out["special"][1][i // 10][(k - k0) % 10] == [_dot(c, e) for c in cols]
        assert out["special"][2] == trip
        assert (trip is not None) == (scale == 3.0)  # (the supervisor tripped in the large-error case only)


def test_feedforward_saturation_in_numpy_equals_torch():
    ctrl = _warm_afnc(0.6)
    k0 = 400
    lim = ctrl._ff_limit
    ctrl._ff_limit = lim / 50  # (so that the saturation acts on most entries)
    with torch.no_grad():
        ctrl._block(k0)
        W = ctrl.policy.weight.detach().view(-1, ctrl.m)
        ref = torch.maximum(torch.minimum(ctrl._phi @ W, ctrl._ff_limit), -ctrl._ff_limit)
    assert _same(ctrl._ff, ref)
    assert bool((ref.abs() == ctrl._ff_limit).any()) and bool((ref.abs() < ctrl._ff_limit).any())
    ctrl._ff_limit.mul_(3.0)  # an edit in place: the cached NumPy limits follow it
    with torch.no_grad():
        ctrl._block(k0)
        ref = torch.maximum(torch.minimum(ctrl._phi @ W, ctrl._ff_limit), -ctrl._ff_limit)
    assert _same(ctrl._ff, ref)


def test_law_reset_norm_of_the_view_equals_the_flattened_norm():
    for contiguous in (True, False):
        net = _net(u=6, r=3, s=2, seed=24)
        if not contiguous:  # a weight in another layout: the flatten path
            with torch.no_grad():
                net.weight.set_(net.weight.detach().transpose(0, 1).contiguous().transpose(0, 1))
            assert not net.weight.is_contiguous()
        law = AdaptiveLaw(net, kappa=1.0, PB=torch.ones(4, 2, dtype=F64))
        law.reset_bounds()
        ref = torch.linalg.vector_norm(net.weight.detach().flatten(0, 1), 2, 0)
        assert _same(law.state[net.weight]["bound"], ref)


def test_desired_regressor_rows_do_not_depend_on_the_chunk():
    """Each row of the desired path's regressor is computed on its own: the controller's chunk (1000 rows
    at once, 12 rules: the default loop's largest) equals 50-row chunks and single rows, bit for bit."""
    from afnc_torch.control import AdaptiveNetworkController

    n = AdaptiveNetworkController.regressor_chunk
    assert n == 1000
    net = _net(u=12, r=6, seed=21)
    zd = torch.rand(n, 6, generator=torch.Generator().manual_seed(22), dtype=F64) * 5 - 2
    with torch.no_grad():
        whole = _desired_regressor(net, zd, zd.numpy())
        z = zd.numpy()
        parts = torch.cat([_desired_regressor(net, zd[i:i + 50], z[i:i + 50]) for i in range(0, n, 50)])
        single = torch.cat([_desired_regressor(net, zd[i:i + 1], z[i:i + 1]) for i in range(0, n, 7)])
    assert _same(whole, parts) and _same(whole[::7], single)


def test_copy_from_copies_the_weight_into_its_storage_when_the_shape_is_kept():
    src = _net(seed=23)
    dst = GFNN(3, 2, dtype=F64)
    dst.copy_from(src)  # another rule count: a new tensor
    ptr = dst.weight.data_ptr()
    with torch.no_grad():
        src.weight.mul_(-0.5)
    dst.copy_from(src)
    assert dst.weight.data_ptr() == ptr and dst.weight.data_ptr() != src.weight.data_ptr()
    assert _same(dst.weight.detach(), src.weight.detach())
    with torch.no_grad():
        src.weight.add_(1.0)  # a copy, not an alias
    assert not torch.equal(dst.weight.detach(), src.weight.detach())
    src.add_rules(torch.zeros(1, 3, dtype=F64), torch.ones(1, 3, dtype=F64))
    dst.copy_from(src)
    assert dst.weight.shape == src.weight.shape and _same(dst.weight.detach(), src.weight.detach())


def test_controller_weight_views_follow_the_policy_weight():
    """The cached views behind ``weight_norms`` and the block's W: the reference expressions after a copy
    into the same storage, after a rule edit (a new tensor) and after a weight replaced through ``.data``."""
    from afnc_torch.adaptive.kernels import fast_einsum

    ctrl = _warm_afnc(0.3)
    net = ctrl.policy

    def ref_norms():
        w = net.weight.detach().numpy().reshape(-1, ctrl.m)
        return torch.from_numpy(np.sqrt(fast_einsum("ns,ns->s", w, w)))

    for edit in ("none", "copy", "add", "data"):
        if edit == "copy":
            with torch.no_grad():
                ctrl.model.weight.mul_(1.5)
            ctrl._sync_policy()
        elif edit == "add":
            net.add_rules(torch.zeros(1, 6, dtype=F64), torch.ones(1, 6, dtype=F64))
        elif edit == "data":
            net.weight.data = net.weight.detach() * 2.0
        assert _same(ctrl.weight_norms(), ref_norms())
        with torch.no_grad():
            ctrl._block(100)
            W = net.weight.detach().view(-1, ctrl.m)
            ref = torch.maximum(torch.minimum(ctrl._phi @ W, ctrl._ff_limit), -ctrl._ff_limit)
        assert _same(ctrl._ff, ref)


def test_rls_update_in_numpy_equals_the_broadcast_products():
    """The NumPy RLS step's outer products by ``np.multiply.outer``: the broadcast expressions it replaces,
    bit for bit (the torch path keeps the broadcasts)."""
    from afnc_torch.linalg import rls_update_

    g = np.random.default_rng(25)
    for M, s, lam in ((35, 2, 0.95), (7, 1, 1.0), (12, 3, 0.99)):
        A = g.normal(size=(M, M))
        P0, W0 = A @ A.T + np.eye(M), g.normal(size=(M, s))
        phi, t = g.normal(size=M), g.normal(size=s)
        P, W = P0.copy(), W0.copy()
        e = rls_update_(W, P, phi, t, lam, None)
        Pf = P0 @ phi
        root = math.sqrt(lam + float(phi @ Pf))
        v = Pf / root
        We = W0 + v[:, None] * ((t - phi @ W0) / root)[None, :]
        Pe = P0 - v[:, None] * v[None, :]
        if lam != 1.0:
            Pe *= 1.0 / lam
        assert np.array_equal(W, We) and np.array_equal(P, Pe) and np.array_equal(e, t - phi @ W0)


def test_learner_regressor_of_a_sample_equals_the_broadcast_product():
    net = _net(u=5, r=6, seed=26)
    lrn = GFNNLearner(net, GFNNConfig(consequents="recursive", input_range=([-2.0] * 6, [3.0] * 6)))
    A = lrn._arrays()
    x = np.random.default_rng(27).uniform(-2, 3, size=6)
    md2, phi = lrn._evaluate(x, A)
    xn = (x - A.off) / A.sc
    d = (xn - A.C) / A.S
    f = np.exp(-(d * d).sum(1))
    terms = np.concatenate([[1.0], xn])
    assert np.array_equal(phi, (f[:, None] * terms[None, :]).reshape(-1))


def _record(rec, ctrl) -> dict:
    out = {"state": rec.state, "torque": rec.torque, "w_norm": rec.w_norm, "bound": rec.bound,
           "rules": rec.rules, "law_case": rec.law_case, "W": ctrl.policy.weight.detach().clone()}
    if hasattr(ctrl, "learner"):
        out["learner W"] = ctrl.model.weight.detach().clone()
        out["P"] = ctrl.learner.P.clone()
    return out


@pytest.mark.parametrize("override", ["", "afnc.prior=nominal", "afnc.sample_at=actual",
                                      "afnc.acceleration=finite_difference", "afnc.learn_gate=0.3",
                                      "afnc.acceleration=filtered"])
def test_update_float_equals_update_with_tensors(override):
    """The float path's block update without tensors (``AFNC.update_float``) against the tensors handed to
    ``update`` (``Controller.update_float``, what simulate did before): the whole run bit for bit, in the
    plant's-acceleration reading (the default before issue 20) and in readings that go through the
    tensors; and in the "filtered" reading (issue 20's default), whose update takes the same floats from
    either (it does not go through ``_observe``)."""
    cfg = apply_override(ReproduceConfig(), "duration=1.5")
    cfg = apply_override(cfg, "afnc.acceleration=plant")
    if override:
        cfg = apply_override(cfg, override)
    from afnc_torch.control import Controller

    runs, kinds = [], []
    for fast in (True, False):
        plant, traj, ctrl = build(cfg, "afnc")
        assert ctrl.float_update() is not None
        if not fast:  # the tensors, as the base class builds them
            ctrl.float_update = lambda c=ctrl: (lambda *a: Controller.update_float(c, *a))
        observe = ctrl._observe

        def spy(x, t, k, observe=observe, fast=fast):
            kinds.append((fast, type(t).__name__))
            return observe(x, t, k)

        ctrl._observe = spy
        rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
        runs.append((_record(rec, ctrl), rec.learner_case))
    (a, ca), (b, cb) = runs
    for key in a:
        assert _same(a[key], b[key]), key
    assert ca == cb
    if override == "afnc.acceleration=filtered":
        assert kinds == [] and a["rules"].numel() and int(a["rules"].max()) > 0  # (it learned)
        return
    floats = {kind for fast, kind in kinds if fast}
    assert floats == ({"list"} if override in ("", "afnc.prior=nominal") else {"Tensor"})  # (the path taken)
    assert {kind for fast, kind in kinds if not fast} == {"Tensor"}


def test_float_update_pairs_with_update():
    from afnc_torch.control import AFNC, Controller, RBFController

    class Own(AFNC):
        def update(self, k, state, tau, qdd):  # update alone overridden: its update_float is not this class's
            super().update(k, state, tau, qdd)

    assert Own.update_float is AFNC.update_float
    ctrl = _warm_afnc(0.1)
    ctrl.__class__ = Own
    assert ctrl.float_update() is None
    ctrl.__class__ = AFNC
    assert ctrl.float_update() is not None
    update = ctrl.update
    ctrl.update = lambda *a: update(*a)  # a hook on the instance: the tensors go through it
    assert ctrl.float_update() is None
    assert RBFController.update_float is Controller.update_float  # (RBF's own update: tensors)


# ---------------------------------------------------------------------------------------------- fourth pass
def _reference_float_step(arm, x, u, t, dt):
    """The float step as it was before it was written out: the stage inputs, then ``_rk4_floats``."""
    from afnc_torch.plants.two_link_kernels import rk4_floats as _rk4_floats

    terms = None if arm.disturbance is None else list(arm.disturbance.float_terms())
    u1, u2 = u
    if terms is None:
        r = [(u1, u2)] * 3
    else:
        (ea, wa, pa), (eb, wb, pb) = terms
        r = [(u1 - ea * math.sin(wa * s + pa), u2 - eb * math.sin(wb * s + pb))
             for s in (t, t + 0.5 * dt, t + dt)]
    return _rk4_floats(arm._float_coefficients(), x, r, dt)


@pytest.mark.parametrize("disturbed", [True, False])
def test_float_step_written_out_equals_rk4_floats(disturbed):
    """``TwoLinkArm.float_functions()``'s step (the four stages written out) equals ``_rk4_floats`` bit for
    bit on random states, torques and times, and gives its NaN where a stage overflows."""
    plant, _, _ = build(apply_override(ReproduceConfig(), "duration=0.1"), "afnc")
    if not disturbed:
        plant.disturbance = None
    step, _ = plant.float_functions()
    rng = np.random.default_rng(40)
    for _ in range(3000):
        scale = 10.0 ** rng.uniform(-3, 2)
        x = (rng.normal(size=4) * scale).tolist()
        u = (rng.normal(size=2) * 10.0 ** rng.uniform(-2, 4)).tolist()
        t, dt = float(rng.uniform(0, 20)), float(rng.choice([1e-3, 1e-4, 0.02]))
        got, ref = step(x, u, t, dt), _reference_float_step(plant, x, u, t, dt)
        assert np.array_equal(np.array(got).view(np.int64), np.array(ref).view(np.int64)), (x, u, t, dt)
    x = [0.1, 0.2, 1e200, -1e200]  # the stages overflow: cos(inf) -> NaN, as the reference gives
    got, ref = step(x, [1.0, 2.0], 0.0, 1e-3), _reference_float_step(plant, x, [1.0, 2.0], 0.0, 1e-3)
    assert all(map(math.isnan, ref)) and all(map(math.isnan, got))
    with pytest.raises(ValueError, match="state"):
        step([0.0, math.inf, 0.0, 0.0], [0.0, 0.0], 0.0, 1e-3)
    with pytest.raises(ValueError, match="u contains"):
        step([0.0, 0.0, 0.0, 0.0], [math.nan, 0.0], 0.0, 1e-3)


@pytest.mark.parametrize("s", [2, 3])
@pytest.mark.parametrize("margin", [1.0, 1.7])
def test_law_reset_in_numpy_equals_the_torch_norm(s, margin):
    """``AdaptiveLaw._reset_numpy`` (float64 CPU weights with s >= 2 columns): the radii equal
    ``margin * torch.linalg.vector_norm(W, 2, 0)`` bit for bit over 12 decades of magnitude and 1-15 rules,
    W(0) equals the weight and is copied into its own storage from the second reset on (not an alias)."""
    rng = np.random.default_rng(41 + s)
    for i in range(300):
        u = int(rng.integers(1, 16))
        net = _net(u=u, r=3, s=s, seed=i)
        with torch.no_grad():
            net.weight.mul_(10.0 ** rng.uniform(-6, 6))
        law = AdaptiveLaw(net, kappa=1.0, PB=torch.ones(4, s, dtype=F64), margin=margin)
        law.reset_bounds()
        st = law.state[net.weight]
        ptr = st["w0"].data_ptr()
        with torch.no_grad():
            net.weight.mul_(-1.5)  # new weights, the same storage: the second reset copies into w0's
        law.reset_bounds()
        ref = torch.linalg.vector_norm(net.weight.detach().flatten(0, 1), 2, 0)
        ref = ref if margin == 1.0 else margin * ref
        assert _same(st["bound"], ref)
        assert _same(st["w0"], net.weight.detach()) and st["w0"].data_ptr() == ptr != net.weight.data_ptr()
        assert law.bound_floats[0] is st["bound"] and law.bound_floats[2] == st["bound"].tolist()
    net = _net(u=3, r=3, s=1, seed=0)  # one column: torch's own reduction (NumPy's sums differ there)
    law = AdaptiveLaw(net, kappa=1.0, PB=torch.ones(4, 1, dtype=F64))
    assert not law._reset_numpy({"step": 0, "case_counts": None}, net.weight, 1.0)


def test_law_reset_sees_a_weight_transposed_in_its_own_memory():
    """The reset's cached views are not used when the weight keeps its memory and shape but not its layout
    (dims 0 and 1 swapped): the radii are the norms of the weight as it now reads (the torch reset)."""
    net = _net(u=4, r=3, s=2, seed=60)  # weight (4, 4, 2): dims 0 and 1 swap within the same shape
    law = AdaptiveLaw(net, kappa=1.0, PB=torch.ones(4, 2, dtype=F64))
    law.reset_bounds()
    law.reset_bounds()  # (the second reset takes the cached views)
    p = net.weight
    ptr = p.data_ptr()
    with torch.no_grad():
        p.data = p.data.transpose(0, 1)
    assert p.shape == (4, 4, 2) and p.data_ptr() == ptr and not p.is_contiguous()
    law.reset_bounds()
    ref = torch.linalg.vector_norm(p.detach().flatten(0, 1), 2, 0)
    assert _same(law.state[p]["bound"], ref)
    assert _same(law.state[p]["w0"], p.detach())


def test_law_block_step_reads_the_radii_as_edited():
    """The block step's cached radii (kept by the reset) give way to an edit of the bound in place or a new
    bound tensor: the same W and cases as ``step_block``, which reads the tensor."""
    out = []
    for fast in (False, True):
        net = _net(u=4, r=3, s=2, seed=50)
        law = AdaptiveLaw(net, kappa=5.0, PB=torch.ones(4, 2, dtype=F64))
        law.reset_bounds()
        st = law.state[net.weight]
        g = torch.Generator().manual_seed(51)
        cases = []
        for i in range(12):
            if i == 4:
                st["bound"].mul_(0.5)  # in place: the cached floats are stale
            if i == 8:
                st["bound"] = st["bound"] * 0.7  # a new tensor
            rate = (torch.randn(16, 2, generator=g, dtype=F64) * 100).numpy()
            cases.append(law.step_block_numpy(rate, 0.01) if fast
                         else law.step_block(None, None, 0.01, rate).tolist())
        out.append((net.weight.detach().clone(), cases))
    assert _same(out[0][0], out[1][0]) and out[0][1] == out[1][1]
    assert {c for cs in out[0][1] for c in cs} - {0}  # (the smaller radii made the boundary cases occur)


def test_copy_from_weight_through_numpy_views_follows_every_replacement():
    """Repeated ``copy_from`` (the third copy on goes through the kept NumPy views): after edits in place,
    a weight replaced behind the same Parameter (``set_``) on either side, and a rule edit, always the
    source's weight bit for bit, never an alias."""
    src, dst = _net(seed=60), GFNN(3, 2, dtype=F64)
    for i in range(8):
        with torch.no_grad():
            if i == 3:
                src.weight.set_(src.weight.detach().clone() * 2.0)
            elif i == 5:
                dst.weight.set_(dst.weight.detach().clone())
            else:
                src.weight.mul_(-1.25).add_(0.5)
        if i == 6:
            src.add_rules(torch.zeros(1, 3, dtype=F64), torch.ones(1, 3, dtype=F64))
        dst.copy_from(src)
        assert _same(dst.weight.detach(), src.weight.detach())
        assert dst.weight.data_ptr() != src.weight.data_ptr()


def test_block_products_by_einsum_equal_torchs_products():
    """The block's feed-forward Phi W and rate Phi^T R by NumPy's einsum (``_block_product``, in ``_block``
    and ``_adapt_block`` on the float path) equal torch's ``phi @ W`` and ``phi.t() @ R`` bit for bit, for
    the block shapes of 1-15 rules over 12 decades, or defer to them where an entry is zero (the sign of a
    zero sum differs); and the controller's block after a warm run holds exactly the tensor expressions."""
    from afnc_torch.control.network import _block_product

    rng = np.random.default_rng(70)
    zeros = 0
    for _ in range(1000):
        N = 7 * int(rng.integers(1, 16))
        n = int(rng.integers(1, 11))
        phi = rng.random((n, N)) ** 3 * 10.0 ** rng.uniform(-3, 3)
        if rng.random() < 0.2:
            phi[rng.random(phi.shape) < 0.5] = 0.0  # (far rules: zeroed subnormals)
        W = rng.normal(size=(N, 2)) * 10.0 ** rng.uniform(-6, 6)
        R = rng.normal(size=(n, 2)) * 10.0 ** rng.uniform(-6, 2)
        pt = torch.from_numpy(phi)
        for got, ref in ((_block_product("ij,jk->ik", phi, W), pt @ torch.from_numpy(W)),
                         (_block_product("ji,jk->ik", phi, R), pt.t() @ torch.from_numpy(R))):
            if got is None:  # (a zero entry: the caller takes torch's product)
                assert not bool(ref.all())
                zeros += 1
            else:
                assert _same(torch.from_numpy(got), ref)
    assert 0 < zeros < 200
    ctrl = _warm_afnc(0.6)
    with torch.no_grad():
        ctrl.act_float(400, ctrl._xd[400].tolist())  # a new block
        assert ctrl._phi_np is not None and np.shares_memory(ctrl._phi_np, ctrl._phi_cache.numpy())
        assert _same(torch.from_numpy(ctrl._phi_np), ctrl._phi)
        W = ctrl.policy.weight.detach().view(-1, ctrl.m)
        ref = torch.maximum(torch.minimum(ctrl._phi @ W, ctrl._ff_limit), -ctrl._ff_limit)
        assert _same(ctrl._ff, ref)


def test_rls_update_with_the_callers_error_equals_the_update_that_computes_it():
    """``rls_update_(..., error=t - phi @ W)`` (the learner's common path hands over the a-priori error it
    computed for its case test) leaves W and P bit for bit as the update that computes it, NumPy and torch."""
    from afnc_torch.linalg import rls_update_

    rng = np.random.default_rng(80)
    for _ in range(200):
        M = int(rng.integers(1, 90))
        A = rng.normal(size=(M, M))
        P0, W0 = A @ A.T, rng.normal(size=(M, 2))
        phi, t = rng.random(M), rng.normal(size=2) * 10.0
        for xp in ("numpy", "torch"):
            out = []
            for given in (False, True):
                P, W = P0.copy(), W0.copy()
                ph, tt = phi, t
                if xp == "torch":
                    P, W, ph, tt = (torch.from_numpy(a) for a in (P, W, phi, t))
                e = rls_update_(W, P, ph, tt, 0.95, 1e12, error=(tt - ph @ W) if given else None)
                out.append([torch.as_tensor(a) for a in (W, P, e)])
            assert all(_same(a, b) for a, b in zip(*out))


def test_weight_norms_from_the_reset_equal_the_norms_of_the_weight():
    """The record's ||w_i|| read from the law's last reset (while the weight keeps its bytes) equals the
    norms computed from the weight, after a sync, after the law's block step, after an edit of the weight
    through NumPy (no version bump) and after an edit of the bound in place (which it must not follow)."""
    from afnc_torch.adaptive.kernels import fast_einsum

    ctrl = _warm_afnc(0.3)

    def ref():
        w = ctrl.policy.weight.detach().numpy().reshape(-1, ctrl.m)
        return torch.from_numpy(np.sqrt(fast_einsum("ns,ns->s", w, w)))

    ctrl._sync_policy()
    assert ctrl.law.reset_norm[0] is ctrl.policy.weight
    assert _same(ctrl.weight_norms(), ref())
    ctrl.law.state[ctrl.policy.weight]["bound"].mul_(0.5)  # the radii edited: the norms are not
    assert _same(ctrl.weight_norms(), ref())
    ctrl.policy.weight.detach().numpy()[0, 0, 0] += 1.0  # the weight edited behind torch's back
    assert _same(ctrl.weight_norms(), ref())
    ctrl._sync_policy()
    rate = np.full((ctrl.policy.weight.shape[0] * ctrl.policy.weight.shape[1], ctrl.m), 3.0)
    assert ctrl.law.step_block_numpy(rate, 0.01) is not None  # the law's block step moves W
    assert _same(ctrl.weight_norms(), ref())


@pytest.mark.parametrize("override", ["", "afnc.w0_policy=on_structure_change", "afnc.learn=false"])
def test_block_record_from_values_equals_the_record_from_stats(override):
    """The float path's block record from ``block_values()`` (Python values, tensors once at the end)
    equals the record from ``stats()`` (a tensor per block) bit for bit, and a subclass's own ``stats``
    is what its record takes."""
    cfg = apply_override(ReproduceConfig(), "duration=1.2")
    if override:
        cfg = apply_override(cfg, override)
    recs = []
    for mode in ("values", "stats", "subclass"):
        plant, traj, ctrl = build(cfg, "afnc")
        calls = {"stats": 0}
        stats = ctrl.stats

        def counted(stats=stats, calls=calls):
            calls["stats"] += 1
            return stats()

        ctrl.stats = counted
        if mode == "stats":
            ctrl.block_values = lambda: None  # (the fallback: stats() per block)
        elif mode == "subclass":
            ctrl.__class__ = type("OwnStats", (type(ctrl),), {"stats": type(ctrl).stats})
        rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
        assert (calls["stats"] == 0) == (mode == "values")
        recs.append(rec)
    a = recs[0]
    for b in recs[1:]:
        for key in ("block_times", "rules", "w_norm", "bound", "law_case", "state"):
            x, y = getattr(a, key), getattr(b, key)
            assert x.dtype == y.dtype and x.shape == y.shape and _same(x, y), key
        assert a.learner_case == b.learner_case
    assert a.rules.shape[0] == 120
    if override == "afnc.learn=false":  # no rules, no law step: every block's cases are the -1 of "none yet"
        assert bool((a.law_case == -1).all()) and a.learner_case == [""] * 120
    elif override:  # the law acts between structure edits: its cases recorded
        assert bool((a.law_case >= 0).any()) and "D" in a.learner_case
    else:  # the default: every block with a sample takes no law step (its W(0) is re-taken at once)
        assert bool((a.law_case == -1).all()) and "D" in a.learner_case


def test_learner_samples_as_floats_equal_the_samples_as_tensors():
    """The AFNC's float path hands the learner its sample as Python floats (the learner's list entry)
    where the learner's own ``observe`` runs, and as tensors where ``observe`` is hooked on the instance:
    the whole run is the same bit for bit, and a hook sees tensors, as before (in the plant's-acceleration
    reading, the default before issue 20, and in the "filtered" reading, its default now)."""
    # (filtered: none in the first 2N steps, N = 10 under the ideal sensor: blocks ending at 29..1499)
    for reading, samples in (("plant", 150), ("filtered", 148)):
        _samples_as_floats_equal_tensors(reading, samples)


def _samples_as_floats_equal_tensors(reading: str, samples: int) -> None:
    cfg = apply_override(ReproduceConfig(), "duration=1.5")
    cfg = apply_override(cfg, f"afnc.acceleration={reading}")
    runs, seen = [], []
    for hooked in (False, True):
        plant, traj, ctrl = build(cfg, "afnc")
        lrn = ctrl.learner
        if hooked:
            own = lrn.observe

            def hook(x, t, own=own):
                seen.append((type(x), type(t)))
                return own(x, t)

            lrn.observe = hook
        rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
        runs.append((_record(rec, ctrl), rec.learner_case, dict(ctrl.learner_cases), ctrl._e_model,
                     ctrl._e_zero, ctrl.learner.num_seen))
    (a, *ra), (b, *rb) = runs
    for key in a:
        assert _same(a[key], b[key]), key
    assert ra == rb and ra[-1] == samples
    assert seen and all(kinds == (torch.Tensor, torch.Tensor) for kinds in seen)


def test_learner_list_samples_equal_tensor_samples_and_keep_the_checks():
    """``GFNNLearner.observe`` with lists of floats equals the same samples as float64 tensors bit for bit
    (every case, structure edits included); lists it cannot take on its fast path (ints, a NaN, a wrong
    length) go through the general conversion and its errors, with nothing changed."""
    rng = np.random.default_rng(70)
    X, T = rng.uniform(-1, 1, size=(400, 3)), rng.normal(size=(400, 2))
    out = []
    for as_list in (False, True):
        net = GFNN(3, 2, dtype=F64)
        lrn = GFNNLearner(net, GFNNConfig(consequents="recursive", schedule="exponential",
                                                 input_range=([-1.0] * 3, [1.0] * 3)))
        recs = []
        for x, t in zip(X, T):
            if as_list:
                recs.append(lrn.observe(x.tolist(), t.tolist()))
            else:
                recs.append(lrn.observe(torch.from_numpy(x.copy()), torch.from_numpy(t.copy())))
        out.append((recs, net.state_dict(), lrn.P.clone()))
    (ra, sa, pa), (rb, sb, pb) = out
    assert ra == rb and {r.case for r in ra} >= {"A", "D"}
    assert all(_same(sa[k], sb[k]) for k in sa if isinstance(sa[k], torch.Tensor)) and _same(pa, pb)
    net = GFNN(3, 2, dtype=F64)
    lrn = GFNNLearner(net, GFNNConfig(consequents="recursive", schedule="exponential",
                                                 input_range=([-1.0] * 3, [1.0] * 3)))
    assert lrn._fast_lists([0.1, 0.2, 0.3], [1.0, 2.0]) is not None  # (the fast entry takes floats)
    assert lrn._fast_lists([1, 0, 0], [1.0, 2.0]) is None and lrn._fast_lists([0.1] * 3, [1.0]) is None
    lrn.observe([0.1, 0.2, 0.3], [1.0, 2.0])
    lrn.observe([1, 0, 0], [1, 2])  # (ints: the general conversion)
    before = (lrn.num_seen, net.state_dict()["weight"].clone())
    for x, t in (([0.1, float("nan"), 0.3], [1.0, 2.0]), ([0.1, 0.2], [1.0, 2.0]),
                 ([0.1, 0.2, 0.3], [1.0, float("inf")])):
        with pytest.raises(ValueError):
            lrn.observe(x, t)
    assert lrn.num_seen == before[0] == 2 and _same(net.state_dict()["weight"], before[1])


def test_desired_regressor_cache_starts_short_after_an_edit_and_doubles_under_the_same_rules():
    """The cache of Phi(z_bar_d) refills ``regressor_chunk_first`` rows after the rules change (an edit
    makes a full chunk mostly wasted), doubling at each refill under the same rules up to
    ``regressor_chunk``; every fill's rows are the network's regressor of the path, bit for bit."""
    from afnc_torch import ReproduceConfig
    from afnc_torch.sim.experiment import apply_override, run

    _, ctrl = run(apply_override(ReproduceConfig(), "duration=3"), "afnc")
    first, full = ctrl.regressor_chunk_first, ctrl.regressor_chunk
    assert 0 < first < full
    net = ctrl.policy
    sizes = []
    for _ in range(7):  # refills under the same rules (k = 0 lies before the cache: a refill)
        ctrl._phi_c0 = 1
        ctrl._regressor_rows(0, 10)
        sizes.append(ctrl._phi_cache.shape[0])
    last = sizes[0]
    for s in sizes[1:]:
        assert s == min(full, 2 * last)
        last = s
    assert sizes[-1] == full
    with torch.no_grad():
        net.add_rules(torch.zeros(1, net.in_features, dtype=F64), torch.ones(1, net.in_features, dtype=F64))
    rows = ctrl._regressor_rows(5, 10)
    assert ctrl._phi_cache.shape[0] == first  # the edit: a short fill again
    zd = ctrl._zd[5:15]
    with torch.no_grad():
        expect = _desired_regressor(net, zd, zd.numpy())
    assert expect.shape[1] == net.num_rules * (net.in_features + 1) and _same(rows, expect)
