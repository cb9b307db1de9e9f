"""GFNNLearner and GFNNConfig: spec section 2 step by step, invariants, round trips."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.learning import SCHEDULES, WIDTH_RULES, StepRecord, case_counts
from afnc_torch.offline.datasets import dsi_reference

F64 = torch.float64


def _learner(r=2, s=1, dtype=F64, **cfg):
    cfg.setdefault("input_range", ([0.0] * r, [4.0] * r))
    cfg.setdefault("n_samples", 30)
    model = GFNN(r, s, dtype=dtype)
    return model, GFNNLearner(model, GFNNConfig(**cfg))


def _stream(n, r=2, s=1, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, r, generator=g, dtype=dtype) * 4
    t = torch.stack([torch.sin(x.sum(1) + o) for o in range(s)], 1)
    return x, t


def _snapshot(model, learner):
    return {
        k: v.clone() for k, v in model.state_dict().items() if isinstance(v, torch.Tensor)
    }, learner.state_dict()


def _same(a, b):
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(u, v) for u, v in zip(a, b))
    return a == b


# ---------------------------------------------------------------------------------------------- config
def test_config_defaults_are_spec_section_3_and_round_trip():
    cfg = GFNNConfig()
    assert (cfg.e_max, cfg.e_min, cfg.k_overlap, cfg.k_mf, cfg.k_err) == (1.0, 0.03, 1.35, 0.8, 0.01)
    assert math.isclose(cfg.d_max, math.sqrt(math.log(2))) and math.isclose(
        cfg.d_min, math.sqrt(math.log(1.25))
    )
    cfg = GFNNConfig(input_range=([0, 1], [2, 3]), consequents="recursive", max_rules=5)
    d = dataclasses.asdict(cfg)
    assert GFNNConfig.from_dict(d) == cfg
    assert cfg.input_range == ((0.0, 1.0), (2.0, 3.0))


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("e_max", 0.0, "e_max must be > 0"),
        ("e_min", 2.0, "e_min <= e_max"),
        ("e_min", float("nan"), "finite number"),
        ("k_mf", -1.0, "k_mf must be >= 0"),
        ("eps_min", 1.0, r"eps_min must be in \(0, 1\)"),
        ("eps_min", 0.9, "eps_min < eps_max"),
        ("beta", 1.0, "beta must be in"),
        ("k_w", 1.5, "k_w must be in"),
        ("forgetting", 1.1, "forgetting must be in"),
        ("schedule", "linear", "unknown schedule"),
        ("width_rule", "wide", "unknown width_rule"),
        ("consequents", "sgd", "unknown consequents"),
        ("lstsq", "qr", "unknown lstsq"),
        ("first_rule_regressor", "x", "unknown first_rule_regressor"),
        ("err_method", "mgs", "unknown err_method"),
        ("n_samples", 0, "n_samples must be a positive int"),
        ("max_rules", 2.5, "max_rules must be a positive int"),
        ("window", None, "window must be a positive int"),
        ("rls_trace_max", -1.0, "rls_trace_max must be > 0"),
        ("input_range", ([0.0], [0.0]), "max > min"),
        ("input_range", ([0.0, 1.0], [1.0]), "same positive length"),
        ("input_range", ([float("inf")], [1.0]), "NaN or inf"),
        ("input_range", 3.0, "pair"),
    ],
)
def test_config_rejects_invalid_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        GFNNConfig(**{field: value})


def test_config_type_errors_and_unknown_fields():
    with pytest.raises(TypeError, match="scale_inputs must be a bool"):
        GFNNConfig(scale_inputs=1)
    with pytest.raises(ValueError, match="unknown GFNNConfig field"):
        GFNNConfig.from_dict({"e_maxx": 1.0})
    with pytest.raises(TypeError, match="must be a dict"):
        GFNNConfig.from_dict([1])
    with pytest.raises(TypeError, match="must be a GFNN"):
        GFNNLearner(torch.nn.Linear(2, 1))
    with pytest.raises(TypeError, match="must be a GFNNConfig"):
        GFNNLearner(GFNN(2, 1), {"e_max": 1.0})
    with pytest.raises(ValueError, match="input_range has 1 inputs"):
        GFNNLearner(GFNN(2, 1), GFNNConfig(input_range=([0.0], [1.0])))


# ---------------------------------------------------------------------------------------------- schedules
def test_three_phase_schedule_matches_spec():
    # e_max != 1 and d_max != 1, so that a dropped factor of either shows (spec §2.2 step 3)
    cfg = GFNNConfig(e_max=2.5, e_min=0.03)
    n = 199
    f = SCHEDULES["three_phase"]
    assert f(cfg, 66, n) == (2.5, cfg.d_max, 0.8)
    assert f(cfg, 133, n) == (0.03, cfg.d_min, 0.95)
    beta = (0.03 / 2.5) ** (3 / n)
    gamma = (cfg.d_min / cfg.d_max) ** (3 / n)
    for k in (67, 100, 132):
        ke, kd, kw = f(cfg, k, n)
        assert math.isclose(ke, max(2.5 * beta ** (k - n / 3), 0.03), rel_tol=1e-12), k
        assert math.isclose(kd, max(cfg.d_max * gamma ** (k - n / 3), cfg.d_min), rel_tol=1e-12), k
        assert kw == 0.9
    # continuous into the last phase: at k -> 2n/3 the decay reaches e_min and d_min
    ke, kd, _ = f(cfg, 132, n)
    assert 0.03 <= ke < 0.03 * 1.1 and cfg.d_min <= kd < cfg.d_min * 1.05
    with pytest.raises(ValueError, match="needs n_samples"):
        f(cfg, 1, None)


def test_exponential_schedule_matches_spec():
    cfg = GFNNConfig(schedule="exponential", e_max=2.0, e_min=0.1, beta=0.9, gamma=0.8, k_w=0.7)
    ke, kd, kw = SCHEDULES["exponential"](cfg, 5, None)
    assert (
        math.isclose(ke, 2.0 * 0.9**5) and math.isclose(kd, max(cfg.d_max * 0.8**5, cfg.d_min)) and kw == 0.7
    )
    assert SCHEDULES["exponential"](cfg, 10_000, None)[:2] == (0.1, cfg.d_min)


# ---------------------------------------------------------------------------------------------- steps
def test_first_rule_snaps_to_boundary_and_uses_reference_regressor():
    model, lrn = _learner(r=2, k_mf=0.8, lstsq="basic")
    rec = lrn.observe([0.5, 2.0], [3.0])
    assert rec.case == "first" and rec.added == 1 and rec.md_min == math.inf and rec.nearest == -1
    # input 0 is 0.5 from the boundary 0 (<= k_mf): copy the boundary MF; input 1 is 2 away: own MF
    torch.testing.assert_close(model.centers, torch.tensor([[0.0, 2.0]], dtype=F64))
    torch.testing.assert_close(model.widths, torch.tensor([[2.0, 2.0 / 0.8]], dtype=F64))
    # the reference regressor [phi, x1, x2] = [e^{-1/16}, 0.5, 2]; basic LS picks the largest column (x2)
    phi = math.exp(-((0.5 / 2.0) ** 2))
    A = torch.tensor([[phi, 0.5, 2.0]], dtype=F64)
    w = model.weight.detach().view(-1)
    torch.testing.assert_close(w, torch.tensor([0.0, 0.0, 1.5], dtype=F64))
    torch.testing.assert_close(A @ w, torch.tensor([3.0], dtype=F64))
    model2, lrn2 = _learner(r=2, k_mf=0.8, lstsq="minnorm", first_rule_regressor="standard")
    lrn2.observe([0.5, 2.0], [3.0])
    torch.testing.assert_close(
        model2(torch.tensor([[0.5, 2.0]], dtype=F64)), torch.tensor([[3.0]], dtype=F64)
    )


def test_new_rule_reuses_candidates_ties_to_first_and_overlap_width():
    model, lrn = _learner(r=2, k_mf=0.3, k_overlap=2.0)
    model.add_rules(
        torch.tensor([[1.0, 1.0], [3.0, 1.0]], dtype=F64), torch.tensor([[0.5, 0.6], [0.7, 0.8]], dtype=F64)
    )
    c, w = lrn._new_rule(torch.tensor([2.0, 1.2], dtype=F64))
    # input 0: equidistant (1.0) to centres 1 and 3 -> d = 1 > k_mf: own centre, width k*d = 2
    # input 1: 0.2 from centre 1.0 (rule 0 first) -> copy rule 0's MF (width 0.6)
    torch.testing.assert_close(c, torch.tensor([2.0, 1.0], dtype=F64))
    torch.testing.assert_close(w, torch.tensor([2.0, 0.6], dtype=F64))
    c, w = lrn._new_rule(torch.tensor([3.9, 0.1], dtype=F64))  # both near boundaries: boundary MFs (width 2)
    torch.testing.assert_close(c, torch.tensor([4.0, 0.0], dtype=F64))
    torch.testing.assert_close(w, torch.tensor([2.0, 2.0], dtype=F64))


def test_neighbour_width_rule():
    model, lrn = _learner(r=1, k_mf=0.1, width_rule="neighbour")
    model.add_rules(torch.tensor([[1.0]], dtype=F64), torch.tensor([[0.5]], dtype=F64))
    c, w = lrn._new_rule(torch.tensor([2.5], dtype=F64))
    # neighbours: 1.0 on the left (1.5 away), the boundary 4.0 on the right (1.5 away)
    torch.testing.assert_close(w, torch.tensor([1.5 / lrn.config.d_max], dtype=F64))
    assert WIDTH_RULES["neighbour"](lrn.config, 5.0, [1.0, 4.0], 1.0) == 1.0 / lrn.config.d_max


def test_duplicate_centre_replaces_the_older_rule():
    model, lrn = _learner(r=2, k_mf=5.0, e_max=0.01, e_min=0.01, n_samples=3)
    lrn.observe([1.0, 1.0], [1.0])  # first rule on the boundaries [0, 0]
    model.widths.fill_(0.1)  # make the next sample far from it
    rec = lrn.observe([1.0, 1.0], [5.0])
    assert rec.case == "A" and rec.added == 1 and rec.removed == 1 and model.num_rules == 1
    # both candidates (the rule's centre 0 and the boundary 0) are 1 away: ties go to the existing rule's MF
    torch.testing.assert_close(model.widths, torch.full((1, 2), 0.1, dtype=F64))
    torch.testing.assert_close(model.centers, torch.zeros(1, 2, dtype=F64))


def test_case_c_shrinks_all_widths_when_underdetermined():
    model, lrn = _learner(r=2, e_max=0.01, e_min=0.01, n_samples=3)
    lrn.observe([2.0, 2.0], [1.0])
    w0 = model.widths.clone()
    rec = lrn.observe([2.1, 2.0], [5.0])  # near the rule, large error, u(r+1) = 3 > N = 2
    assert rec.case == "C" and rec.widths_changed and rec.structure_changed
    assert rec.k_w == 0.95  # three-phase, n = 3: k = 2 >= 2n/3 is the fine phase
    torch.testing.assert_close(model.widths, w0 * 0.95)


def test_case_c_uses_err_shares_when_determined():
    """B_iJ <= 1/r shrinks exactly the inputs the ERR of rule J assigns little to (hand-computed)."""
    x, t = _stream(20, r=2, seed=3)
    model, lrn = _learner(r=2, e_max=1e3, e_min=1e3, n_samples=40)
    lrn.fit(x, t)
    assert model.num_rules == 1
    X, T = lrn.window_data()
    w_before = model.widths.clone()
    lrn.config.e_max = lrn.config.e_min = 1e-9  # force case C on the next sample
    H = model.regressor(X)[:, GFNN.term_major_permutation(1, 3)]
    from afnc_torch.linalg import err_gram_schmidt

    xn, tn = model.centers[0].clone(), torch.tensor([9.0], dtype=F64)  # md = 0: near, big error
    H = model.regressor(torch.cat([X, xn[None]]))[:, GFNN.term_major_permutation(1, 3)]
    E = err_gram_schmidt(H, torch.cat([T, tn[None]])).abs().sum(1)
    B = E[1:] / E[1:].sum()
    rec = lrn.observe(xn, tn)
    assert rec.case == "C"
    expect = torch.where(B <= 0.5, w_before[0] * rec.k_w, w_before[0])
    torch.testing.assert_close(model.widths[0], expect)


def test_pruning_removes_insignificant_rules_but_never_all():
    x, t = _stream(40, r=1, seed=4)
    t = t + 2.0
    model, lrn = _learner(r=1, e_max=1e3, e_min=1e3, n_samples=40, k_err=0.05)
    lrn.fit(x[:10], t[:10])
    # a rule at the edge that barely fires has an ERR of ~0: pruned
    model.add_rules(torch.tensor([[4.6]], dtype=F64), torch.tensor([[0.2]], dtype=F64))
    assert lrn._prune() == 1 and model.num_rules == 1
    # a rule that fires nowhere (columns exactly zero) has no defined ERR (NaN): never pruned (spec §2.5)
    model.add_rules(torch.tensor([[100.0]], dtype=F64), torch.tensor([[0.1]], dtype=F64))
    assert lrn._prune() == 0 and model.num_rules == 2
    model.remove_rules(1)
    lrn.config.k_err = 2.0  # every rule insignificant: none removed
    assert lrn._prune() == 0 and model.num_rules == 1


def test_pruning_gate_allows_n_equal_to_u_r_plus_1():
    """Spec §2.5's gate u(r+1) <= N, on its boundary: two rules of one input (u(r+1) = 4) are pruned with
    N = 4 stored samples (the edge rule that barely fires goes) and not with N = 3 (underdetermined)."""
    for n, pruned in ((4, 1), (3, 0)):
        x, t = _stream(n, r=1, seed=4)
        model, lrn = _learner(r=1, e_max=1e3, e_min=1e3, n_samples=40, k_err=0.1)
        lrn.fit(x * 0.5, t + 2.0)  # samples in [0, 2]: one rule
        assert model.num_rules == 1 and lrn._count == n
        kept = model.centers.clone()
        model.add_rules(torch.tensor([[4.6]], dtype=F64), torch.tensor([[0.2]], dtype=F64))
        assert model.num_rules * model.num_terms == 4
        assert lrn._prune() == pruned and model.num_rules == 2 - pruned, n
        if pruned:
            assert torch.equal(model.centers, kept)


def test_budget_blocks_new_rules():
    x, t = _stream(60, r=2, seed=5)
    model, lrn = _learner(r=2, e_max=0.05, e_min=0.01, n_samples=60, k_mf=0.0, max_rules=2)
    hist = lrn.fit(x, t)
    assert model.num_rules <= 2 and any(r.budget_full for r in hist)
    assert all(r.added == 0 for r in hist if r.budget_full)


def test_prune_underdetermined_option():
    model, lrn = _learner(r=2, prune_underdetermined=True, k_err=0.5, n_samples=10)
    lrn.observe([1.0, 1.0], [1.0])
    model.add_rules(torch.tensor([[3.0, 3.0]], dtype=F64), torch.tensor([[0.01, 0.01]], dtype=F64))
    assert lrn._count * 1 < model.num_rules * 3
    assert lrn._prune() == 1  # the rule that fires nowhere goes although u(r+1) > N
    model2, lrn2 = _learner(r=2, k_err=0.5, n_samples=10)
    lrn2.observe([1.0, 1.0], [1.0])
    model2.add_rules(torch.tensor([[3.0, 3.0]], dtype=F64), torch.tensor([[0.01, 0.01]], dtype=F64))
    assert lrn2._prune() == 0  # the reference gate


def test_batch_consequents_are_least_squares_over_all_samples():
    x, t = _stream(25, r=2, seed=6)
    model, lrn = _learner(r=2, n_samples=25)
    lrn.fit(x, t)
    W = torch.linalg.pinv(model.regressor(x)) @ t
    torch.testing.assert_close(model.weight.detach().reshape(-1, 1), W, rtol=1e-7, atol=1e-9)


def test_evaluate_matches_network():
    x, t = _stream(30, r=3, s=2, seed=7)
    model, lrn = _learner(r=3, s=2, n_samples=30, input_range=([0.0] * 3, [4.0] * 3), scale_inputs=True)
    lrn.fit(x, t)
    A = lrn._arrays()
    md2, Phi = lrn._evaluate(x[3].numpy(), A)
    torch.testing.assert_close(torch.from_numpy(Phi), model.regressor(x[3]))
    torch.testing.assert_close(torch.from_numpy(md2).sqrt(), model.distances(x[3]))


def test_scale_inputs_maps_range_to_unit_box():
    model, lrn = _learner(r=2, scale_inputs=True, input_range=([0.0, -10.0], [4.0, 10.0]))
    torch.testing.assert_close(
        model.scale_input(torch.tensor([4.0, -10.0], dtype=F64)), torch.tensor([1.0, -1.0], dtype=F64)
    )
    lo, hi, bw = lrn._boundaries()
    torch.testing.assert_close(bw, torch.ones(2, dtype=F64))


@pytest.mark.parametrize("mode", ["batch", "recursive"])
def test_numpy_fast_path_equals_torch_path(mode):
    x, t = _stream(80 if mode == "recursive" else 40, r=2, s=2, seed=8)
    out = []
    for use_numpy in (True, False):
        model, lrn = _learner(
            r=2,
            s=2,
            consequents=mode,
            window=40,
            forgetting=0.98,
            n_samples=80,
            input_range=([0.0] * 2, [4.0] * 2),
        )
        lrn._use_numpy = use_numpy
        hist = lrn.fit(x, t)
        out.append((model.num_rules, [r.case for r in hist], model.weight.detach().clone()))
    # measured: the paths' weights differ by 0 (batch) and 3e-13 (recursive, |W| ~ 4); every error and
    # distance decision is >= 0.3 % from its threshold, so the cases cannot flip at that drift, and the
    # tolerance leaves 3000x of room
    assert out[0][:2] == out[1][:2]
    torch.testing.assert_close(out[0][2], out[1][2], rtol=1e-9, atol=1e-11)


def test_recursive_mode_tracks_batch_solution_with_fixed_structure():
    x, t = _stream(200, r=2, seed=9)
    model, lrn = _learner(r=2, consequents="recursive", e_max=1e3, e_min=1e3, n_samples=200, rls_p0=100.0)
    lrn.fit(x, t)
    assert model.num_rules == 1
    Phi = model.regressor(x)  # RLS from W = 0, P = p0 I is ridge regression with 1/p0
    W = torch.linalg.solve(Phi.T @ Phi + torch.eye(3, dtype=F64) / 100.0, Phi.T @ t)
    torch.testing.assert_close(model.weight.detach().reshape(-1, 1), W, rtol=1e-8, atol=1e-10)


def test_resize_hook_keeps_covariance_in_step_with_any_edit():
    model, lrn = _learner(r=2, consequents="recursive", rls_p0=7.0)
    x, t = _stream(5, r=2)
    lrn.fit(x, t)
    u = model.num_rules
    assert lrn.P.shape == (3 * u, 3 * u)
    model.add_rules(torch.ones(2, 2, dtype=F64), torch.ones(2, 2, dtype=F64))
    assert lrn.P.shape == (3 * (u + 2),) * 2
    torch.testing.assert_close(lrn.P[-6:, -6:], 7.0 * torch.eye(6, dtype=F64))
    P = lrn.P.clone()
    model.remove_rules([u])  # the first of the two new ones
    keep = torch.ones(u + 2, dtype=torch.bool)
    keep[u] = False
    cols = keep.repeat_interleave(3)
    torch.testing.assert_close(lrn.P, P[cols][:, cols])
    model.load_state_dict(GFNN(2, 1, dtype=F64).state_dict())
    assert lrn.P.shape == (0, 0)
    lrn.close()
    model.add_rules(torch.ones(1, 2, dtype=F64), torch.ones(1, 2, dtype=F64))
    assert lrn.P.shape == (0, 0)


def test_record_fields_and_case_counts():
    rec = StepRecord(2, "A", 0.1, 1.0, 0, 1.0, 0.8, 0.8, 2, added=1)
    assert rec.structure_changed
    assert not StepRecord(3, "B", 0.1, 1.0, 0, 1.0, 0.8, 0.8, 2).structure_changed
    assert case_counts([rec, StepRecord(1, "first", 0, math.inf, -1, 1, 1, 1, 1)]) == {
        "A": 1,
        "B": 0,
        "C": 0,
        "D": 0,
    }


# ---------------------------------------------------------------------------------------------- robustness
@pytest.mark.parametrize(
    "x,t,match",
    [
        ([1.0, float("nan")], [1.0], "x contains NaN"),
        ([1.0, 2.0], [float("inf")], "t contains NaN"),
        ([1.0, 2.0, 3.0], [1.0], r"x must have shape \(2,\)"),
        ([[1.0, 2.0]], [1.0], r"x must have shape \(2,\)"),
        ([1.0, 2.0], [1.0, 2.0], r"t must have shape \(1,\)"),
        (["a", "b"], [1.0], "x is not numeric"),
    ],
)
@pytest.mark.parametrize("mode", ["batch", "recursive"])
def test_bad_sample_raises_and_changes_nothing(x, t, match, mode):
    model, lrn = _learner(r=2, consequents=mode)
    xs, ts = _stream(12, r=2)
    lrn.fit(xs, ts)
    before = _snapshot(model, lrn)
    with pytest.raises(ValueError, match=match):
        lrn.observe(x, t)
    assert _same(before, _snapshot(model, lrn))


def test_observe_needs_range_and_n_samples():
    model = GFNN(2, 1, dtype=F64)
    with pytest.raises(ValueError, match="needs input_range"):
        GFNNLearner(model, GFNNConfig()).observe([1.0, 1.0], [1.0])
    with pytest.raises(ValueError, match="needs n_samples"):
        GFNNLearner(model, GFNNConfig(input_range=([0, 0], [1, 1]))).observe([1.0, 1.0], [1.0])


def test_fit_validates_and_takes_range_from_data():
    model = GFNN(2, 1, dtype=F64)
    lrn = GFNNLearner(model, GFNNConfig())
    with pytest.raises(ValueError, match=r"X must have shape \(n, 2\)"):
        lrn.fit(torch.zeros(3, 3), torch.zeros(3, 1))
    with pytest.raises(ValueError, match=r"T must have shape \(3, 1\)"):
        lrn.fit(torch.zeros(3, 2), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="NaN or inf"):
        lrn.fit(torch.full((3, 2), float("nan")), torch.zeros(3))
    with pytest.raises(ValueError, match="needs data"):
        lrn.fit(torch.zeros(0, 2), torch.zeros(0, 1))
    x = torch.tensor([[1.0, 5.0], [3.0, 5.0]], dtype=F64)
    calls = []
    hist = lrn.fit(x, torch.tensor([1.0, 2.0], dtype=F64), progress=lambda i, n, rec: calls.append((i, n)))
    assert calls == [(1, 2), (2, 2)] and len(hist) == 2
    torch.testing.assert_close(lrn.input_min, torch.tensor([1.0, 4.5], dtype=F64))  # constant input: +-0.5
    torch.testing.assert_close(lrn.input_max, torch.tensor([3.0, 5.5], dtype=F64))
    assert lrn.n_samples == 2


def test_fit_text_progress(capsys):
    x, t = _stream(20, r=2)
    _, lrn = _learner(r=2)
    lrn.fit(x, t, progress=True)
    assert "20/20 samples" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- state
@pytest.mark.parametrize("mode", ["batch", "recursive"])
def test_state_dict_resumes_bit_identically(mode, tmp_path):
    x, t = _stream(90, r=2, s=2, seed=10)
    cfg = dict(consequents=mode, window=30, forgetting=0.99, n_samples=90, input_range=([0.0] * 2, [4.0] * 2))
    model, lrn = _learner(r=2, s=2, **cfg)
    full = lrn.fit(x, t)
    model_a, lrn_a = _learner(r=2, s=2, **cfg)
    lrn_a.fit(x[:45], t[:45])
    torch.save({"model": model_a.state_dict(), "learner": lrn_a.state_dict()}, tmp_path / "ckpt.pt")
    ck = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    model_b = GFNN(2, 2, dtype=F64)
    lrn_b = GFNNLearner(model_b, GFNNConfig.from_dict(ck["learner"]["config"]))
    model_b.load_state_dict(ck["model"])
    lrn_b.load_state_dict(ck["learner"])
    rest = lrn_b.fit(x[45:], t[45:])
    assert [dataclasses.astuple(r) for r in full[45:]] == [dataclasses.astuple(r) for r in rest]
    assert torch.equal(model.weight, model_b.weight) and torch.equal(model.widths, model_b.widths)


def test_load_state_dict_rejects_mismatches():
    model, lrn = _learner(r=2, consequents="recursive")
    x, t = _stream(10, r=2)
    lrn.fit(x, t)
    sd = lrn.state_dict()
    with pytest.raises(ValueError, match="not a GFNNLearner state"):
        lrn.load_state_dict({})
    with pytest.raises(ValueError, match="newer"):
        lrn.load_state_dict({**sd, "format_version": 99})
    with pytest.raises(ValueError, match="another GFNNConfig"):
        lrn.load_state_dict({**sd, "config": {**sd["config"], "k_err": 0.5}})
    fresh_model, fresh = _learner(r=2, consequents="recursive")
    with pytest.raises(ValueError, match="load the network's state first"):
        fresh.load_state_dict(sd)
    with pytest.raises(ValueError, match="stored data have shapes"):
        lrn.load_state_dict({**sd, "data_x": torch.zeros(200, 3, dtype=F64)})
    with pytest.raises(ValueError, match="window or count"):
        lrn.load_state_dict({**sd, "count": 10_000})


# ---------------------------------------------------------------------------------------------- properties
CONFIGS = [
    dict(schedule="three_phase", consequents="batch", lstsq="basic"),
    dict(schedule="three_phase", consequents="batch", lstsq="minnorm", width_rule="neighbour"),
    dict(schedule="exponential", consequents="recursive", forgetting=0.97, window=12, beta=0.9, gamma=0.9),
    dict(
        schedule="exponential",
        consequents="recursive",
        window=8,
        err_method="householder",
        prune_underdetermined=True,
        max_rules=4,
        scale_inputs=True,
    ),
]


@st.composite
def _data(draw):
    r = draw(st.integers(1, 3))
    n = draw(st.integers(2, 30))
    vals = st.floats(-3, 3, allow_nan=False, width=32)
    rows = draw(st.lists(st.lists(vals, min_size=r, max_size=r), min_size=1, max_size=n))
    if draw(st.booleans()):  # duplicated samples
        rows = rows + rows[: draw(st.integers(1, len(rows)))]
    x = np.array(rows, dtype=np.float64)
    if draw(st.booleans()):  # a constant input
        x[:, 0] = draw(vals)
    t = np.array(draw(st.lists(vals, min_size=len(x), max_size=len(x))), dtype=np.float64)[:, None]
    return x, t, draw(st.sampled_from(range(len(CONFIGS))))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_data())
def test_invariants_in_every_schedule_and_mode(data):
    x, t, which = data
    r = x.shape[1]
    model = GFNN(r, 1, dtype=F64)
    lrn = GFNNLearner(
        model, GFNNConfig(e_max=1.0, e_min=0.01, k_mf=0.3, k_overlap=1.5, k_err=0.05, **CONFIGS[which])
    )
    hist = lrn.fit(x, t)
    assert sum(rec.added - rec.removed for rec in hist) == model.num_rules >= 1
    assert bool((model.widths > 0).all())
    for tensor in (model.centers, model.widths, model.weight):
        assert bool(torch.isfinite(tensor).all())
    for rec in hist:
        assert all(not (isinstance(v, float) and math.isnan(v)) for v in dataclasses.astuple(rec))
    if lrn.P is not None:
        assert bool(torch.isfinite(lrn.P).all())
    assert bool(torch.isfinite(model(torch.from_numpy(x))).all())


def test_dsi_in_float32_runs():
    dtype = torch.float32  # float64 is tests/test_reproduction.py
    data = dsi_reference(dtype=dtype)
    model = GFNN(3, 1, dtype=dtype)
    GFNNLearner(model, GFNNConfig(lstsq="basic")).fit(data.x_train, data.t_train)
    assert model.weight.dtype == dtype
    # float32 follows the float64 reference (6 rules, RMSE 0.016993, tests/test_reproduction.py): the
    # same structure and an accuracy within float32's effect on the least-squares solutions
    assert model.num_rules == 6
    with torch.no_grad():
        rmse = float((model(data.x_train) - data.t_train).double().square().mean().sqrt())
    assert abs(rmse - 0.016993) < 2e-4, rmse


def test_rls_refit_solves_ridge_least_squares_over_the_window_after_an_edit():
    x, t = _stream(60, r=2, seed=11)
    settings = dict(r=2, consequents="recursive", rls_refit=True, window=25, rls_p0=50.0, n_samples=60,
                    e_max=0.05, e_min=0.01, k_mf=0.1)
    model, lrn = _learner(**settings)
    hist = lrn.fit(x, t)
    last = max(i for i, rec in enumerate(hist) if rec.structure_changed)
    assert last > 0
    # replay: the state right after that edit is ridge LS over the window of the 25 samples up to it
    model2, lrn2 = _learner(**settings)
    lrn2.fit(x[: last + 1], t[: last + 1])
    lo = max(0, last + 1 - 25)
    Phi = model2.regressor(x[lo : last + 1])
    G = Phi.T @ Phi + torch.eye(Phi.shape[1], dtype=F64) / 50.0
    W = torch.linalg.solve(G, Phi.T @ t[lo : last + 1])
    torch.testing.assert_close(model2.weight.detach().reshape(-1, 1), W, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(lrn2.P, torch.linalg.inv(G), rtol=1e-8, atol=1e-10)
    assert bool(torch.isfinite(model.weight).all())


@pytest.mark.parametrize("weights", ["forgetting", "uniform"])
def test_rls_refit_under_forgetting_weighs_the_window_as_the_recursion_does(weights):
    """With forgetting lam < 1 the refit after an edit solves (Phi^T L Phi + I/p0) W = Phi^T L T with
    L = diag(lam^age) over the window in arrival order (``refit_weights="forgetting"``), or L = I
    ("uniform"); built here from the raw samples, independently of the learner's ring buffer."""
    x, t = _stream(90, r=2, seed=11)
    lam = 0.9
    settings = dict(r=2, consequents="recursive", rls_refit=True, window=25, rls_p0=50.0, n_samples=90,
                    e_max=0.05, e_min=0.01, k_mf=0.1, forgetting=lam, refit_weights=weights)
    model, lrn = _learner(**settings)
    hist = lrn.fit(x, t)
    last = max(i for i, rec in enumerate(hist) if rec.structure_changed)
    assert last >= 25  # the ring has wrapped: arrival order differs from slot order
    model2, lrn2 = _learner(**settings)
    lrn2.fit(x[: last + 1], t[: last + 1])
    lo = last + 1 - 25
    Phi = model2.regressor(x[lo : last + 1])
    age = torch.arange(24, -1, -1, dtype=F64)
    w = lam ** age if weights == "forgetting" else torch.ones(25, dtype=F64)
    G = Phi.T @ (w[:, None] * Phi) + torch.eye(Phi.shape[1], dtype=F64) / 50.0
    W = torch.linalg.solve(G, Phi.T @ (w[:, None] * t[lo : last + 1]))
    torch.testing.assert_close(model2.weight.detach().reshape(-1, 1), W, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(lrn2.P, torch.linalg.inv(G), rtol=1e-8, atol=1e-10)
    with pytest.raises(ValueError, match="refit_weights"):
        GFNNConfig(refit_weights="recent")


@pytest.mark.slow
def test_long_recursive_stream_has_flat_memory_and_no_nan():
    """300k samples along a periodic path in recursive mode (benchmarks/learner.py --stream runs 1M)."""
    import os

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    r, s = 6, 2
    model = GFNN(r, s, dtype=F64)
    cfg = GFNNConfig(
        schedule="exponential",
        e_max=0.5,
        e_min=0.05,
        beta=0.995,
        gamma=0.995,
        k_w=0.95,
        k_overlap=1.35,
        k_mf=0.3,
        k_err=0.005,
        consequents="recursive",
        forgetting=0.999,
        window=1200,
        max_rules=16,
        rls_refit=True,
        input_range=([-1.0] * r, [1.0] * r),
    )
    lrn = GFNNLearner(model, cfg)
    rss = []
    for chunk in range(30):
        th = 2 * math.pi * torch.arange(chunk * 10_000, (chunk + 1) * 10_000, dtype=F64) / 1000
        x = torch.stack(
            [
                torch.sin(th),
                torch.cos(th),
                torch.sin(2 * th),
                torch.cos(2 * th),
                0.5 * torch.sin(3 * th),
                0.5 * torch.cos(3 * th),
            ],
            1,
        )
        t = torch.stack([x[:, 0] * x[:, 1] + x[:, 2], torch.cos(x[:, 3] + x[:, 4])], 1)
        for i in range(x.shape[0]):
            rec = lrn.observe(x[i], t[i])
            assert math.isfinite(rec.error)
        rss.append(rss_mb())
    assert max(rss[3:]) - rss[2] < 20.0, rss  # flat: no growth beyond noise after warm-up
    for v in (model.centers, model.widths, model.weight, lrn.P):
        assert bool(torch.isfinite(v).all())
    assert 1 <= model.num_rules <= 16


@pytest.mark.parametrize("consequents", ["recursive", "batch"])
def test_window_regressor_cache_changes_nothing(consequents, monkeypatch):
    """The learner keeps Phi of its stored samples within a step (the ERR, a width change and the refit
    share it): the same records and the bit-identical network as recomputing Phi every time."""
    g = torch.Generator().manual_seed(5)
    X = torch.rand(150, 3, generator=g, dtype=torch.float64) * 2 - 1
    T = torch.stack([torch.sin(3 * X[:, 0]) * X[:, 1], torch.cos(2 * X[:, 2]) + X[:, 0] ** 2], 1)
    cfg = GFNNConfig(e_max=0.5, e_min=0.02, k_err=0.002, schedule="exponential", consequents=consequents,
                     window=60, rls_refit=True, input_range=((-1.0,) * 3, (1.0,) * 3))
    runs = []
    for cached in (True, False):
        net = GFNN(3, 2, dtype=torch.float64)
        learner = GFNNLearner(net, cfg)
        if not cached:
            monkeypatch.setattr(learner, "_window_valid", lambda: False)
        runs.append((learner.fit(X, T), net))
    (h1, n1), (h2, n2) = runs
    assert [(r.case, r.num_rules, r.widths_changed) for r in h1] == [(r.case, r.num_rules, r.widths_changed)
                                                                     for r in h2]
    assert sum(r.case == "C" and r.widths_changed for r in h1) > 0 and sum(r.added for r in h1) > 2
    for a, b in zip(n1.state_dict().values(), n2.state_dict().values()):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b)


def test_kept_window_regressor_follows_any_premise_change():
    """The window regressor kept across samples is current after every sample (it equals a recomputation
    exactly) and is dropped when the premises change behind the learner's back, even through ``.data``
    (which bypasses the version counters)."""
    g = torch.Generator().manual_seed(6)
    X = torch.rand(120, 3, generator=g, dtype=torch.float64) * 2 - 1
    T = torch.stack([torch.sin(3 * X[:, 0]) * X[:, 1], torch.cos(2 * X[:, 2]) + X[:, 0] ** 2], 1)
    cfg = GFNNConfig(e_max=0.5, e_min=0.02, k_err=0.002, schedule="exponential", consequents="recursive",
                     window=40, rls_refit=True, input_range=((-1.0,) * 3, (1.0,) * 3))
    net = GFNN(3, 2, dtype=torch.float64)
    learner = GFNNLearner(net, cfg)
    kept = 0
    for i in range(120):
        learner.observe(X[i], T[i])
        if learner._window_valid():
            kept += 1
            assert torch.equal(learner.window_regressor(), net.regressor(learner.window_data()[0]))
    assert kept > 60  # the kept Phi is used across samples
    assert learner._window_valid()
    net.centers.data[0, 0] += 0.125  # no version bump
    assert not learner._window_valid()
    assert torch.equal(learner.window_regressor(), net.regressor(learner.window_data()[0]))
