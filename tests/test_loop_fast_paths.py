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
from afnc_torch.adaptive import AdaptiveLaw
from afnc_torch.control import Supervisor, _desired_regressor
from afnc_torch.experiment import ReproduceConfig, apply_override, build
from afnc_torch.linalg import _err_cholesky_of, err_cholesky
from afnc_torch.simulate import simulate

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
            cases.append(law._step(None, None, 0.01, rate.numpy() if as_numpy else rate).tolist())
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
    fast, fast_case = ctrl.policy.weight.detach().clone(), ctrl._last_case.clone()
    with torch.no_grad():
        ctrl.policy.weight.copy_(W)
    n = 10
    R = torch.tensor(ctrl._R_rows[:n], dtype=F64)
    rate = (ctrl.kappa / n) * (ctrl._phi[:n].t() @ R)
    ref_case = ctrl.law._step(None, None, n * ctrl.dt, rate)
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
        assert _same(_err_cholesky_of(A, 30, T, 0.0), err_cholesky(H, T))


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
