"""The learner's common path of issue 13 (fifth pass) against the general path, bit for bit.

``GFNNLearner.observe`` on CPU tensor samples in recursive mode takes a fast path (``_fast_common``):
validation from the samples' floats, the sample written from those floats into its window row, the
regressor in preallocated NumPy buffers (:class:`afnc_torch.learning.fast.SampleBuffers`) and the RLS
step in :class:`afnc_torch.linalg.RLSWork`'s buffers, with the "exponential" schedule's d_max, d_min kept.
Each piece is compared with the code it replaces (kept in the library: ``_evaluate``, ``rls_update_`` without
work, ``thresholds``, ``_as_sample``) on random shapes and inputs, and whole streams and a recorded closed
loop with the fast path off and on: every record and the final state equal, sign bits included."""

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.learning.fast import SampleBuffers
from afnc_torch.linalg import RLSWork, rls_update_
from afnc_torch.network.gfnn import regressor_terms
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build
from afnc_torch.sim.simulate import simulate

F64, F32 = torch.float64, torch.float32


def _bits(a) -> bytes:
    """The bytes of an array or tensor (equal bytes: equal values, sign bits and NaN payloads)."""
    if isinstance(a, torch.Tensor):
        a = a.detach().contiguous().numpy()
    return np.ascontiguousarray(a).tobytes()


def _same(a, b) -> bool:
    return tuple(a.shape) == tuple(b.shape) and a.dtype == b.dtype and _bits(a) == _bits(b)


def _net(u, r, s, seed, dtype=F64, scale=True):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(r, s, dtype=dtype)
    lo, hi = [-3.0] * r, [2.0 + 0.5 * i for i in range(r)]
    if scale:
        net.set_input_range(lo, hi)
    c = (torch.rand(u, r, generator=g, dtype=F64) * 2 - 1).to(dtype)
    w = (torch.rand(u, r, generator=g, dtype=F64) * 0.8 + 0.02).to(dtype)
    W = torch.randn(u, r + 1, s, generator=g, dtype=F64).to(dtype)
    net.add_rules(c, w, W)
    return net, (lo, hi)


# ---------------------------------------------------------------------------------------------- pieces
@pytest.mark.parametrize("dtype", [F64, F32])
def test_fast_evaluate_equals_evaluate_on_random_shapes(dtype):
    """md² and Phi of one sample in the buffers (out=, the reduction into a buffer, the outer product by a
    column view) against ``_evaluate``, over rule counts and input sizes on both sides of NumPy's
    summation blocks (8 and 128 terms) and inputs from tiny to huge."""
    g = np.random.default_rng(1)
    checked = 0
    for u, r in itertools.product((1, 2, 5, 12, 37), (1, 2, 3, 6, 7, 8, 9, 15, 16, 17, 130)):
        net, (lo, hi) = _net(u, r, 2, seed=u * 1000 + r, dtype=dtype, scale=(u + r) % 2 == 0)
        lrn = GFNNLearner(net, GFNNConfig(consequents="recursive", input_range=(lo, hi)))
        A = lrn._arrays()
        F = SampleBuffers(A, u, r, 2)
        for scale in (1e-3, 1.0, 40.0, 1e6):
            x = (g.normal(size=r) * scale).astype(A.C.dtype)
            md2, Phi = lrn._evaluate(x, A)
            md2f, Phif = F.evaluate(x, A)
            assert _same(md2f, md2) and _same(Phif, Phi), (u, r, scale)
            checked += 1
    assert checked == 5 * 11 * 4


@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("order", [1, 0])
@pytest.mark.parametrize("normalize", [False, True])
def test_torch_evaluate_equals_the_networks_regressor(normalize, order, dtype):
    """The tensor form of ``_evaluate`` (``_use_numpy = False``: the learner's reference path) against the
    network's ``regressor_terms`` of eq. (3) bit for bit, and md² against the network's own distances:
    the learner's copy of the regressor is the network's arithmetic (it keeps md² beside Phi)."""
    g = torch.Generator().manual_seed(7)
    for u, r in itertools.product((1, 3, 12), (1, 2, 6)):
        net = GFNN(r, 2, order=order, normalize=normalize, dtype=dtype)
        net.set_input_range([-3.0] * r, [2.0] * r)
        c = torch.rand(u, r, generator=g, dtype=F64).to(dtype) * 2 - 1
        w = torch.rand(u, r, generator=g, dtype=F64).to(dtype) * 0.8 + 0.02
        net.add_rules(c, w)
        lrn = GFNNLearner(net, GFNNConfig(consequents="recursive", input_range=([-3.0] * r, [2.0] * r)))
        lrn._use_numpy = False
        A = lrn._arrays()
        assert A.xp is torch
        for _ in range(5):
            x = (torch.rand(r, generator=g, dtype=F64) * 5 - 3).to(dtype)
            with torch.no_grad():  # (as the learner runs it)
                md2, Phi = lrn._evaluate(x, A)
            xn = net.scale_input(x)
            ref = regressor_terms(xn[None], net.centers.detach(), net.widths, order, normalize)[0]
            assert _same(Phi, ref), (u, r)
            d = (xn - net.centers.detach()) / net.widths
            assert _same(md2, (d * d).sum(-1)), (u, r)


def _spd(g, M):
    A = g.normal(size=(M, M))
    return A @ A.T + np.eye(M)


@pytest.mark.parametrize("order", ["C", "F"])
def test_rls_work_step_equals_rls_update(order):
    """``rls_update_`` with an ``RLSWork`` against the plain NumPy step, several steps in a row, for P in
    both layouts (the refit leaves it column-major), with and without forgetting, the trace bound on
    either side, and the error given or computed."""
    g = np.random.default_rng(2)
    for M, s in itertools.product((1, 2, 7, 8, 9, 35, 64, 129), (1, 2, 3)):
        for lam, cap, given in ((1.0, None, True), (0.95, None, False), (0.95, 1e-9, True),
                                (0.9, 1e12, True)):
            P0 = np.asarray(_spd(g, M), order=order)
            W0 = g.normal(size=(M, s))
            P1, W1 = P0.copy(order="K"), W0.copy()
            work = RLSWork(M, s, np.float64)
            for _ in range(4):
                phi, t = g.normal(size=M), g.normal(size=s)
                err0 = t - phi @ W0 if given else None
                err1 = t - phi @ W1 if given else None
                e0 = rls_update_(W0, P0, phi, t, lam, cap, error=err0)
                e1 = rls_update_(W1, P1, phi, t, lam, cap, error=err1, work=work)
                assert _same(e1, e0) and _same(W1, W0) and _same(P1, P0), (M, s, lam, cap, order)
                assert P1.flags.f_contiguous == P0.flags.f_contiguous  # (in place: the layout kept)


def test_rls_work_trace_equals_numpys_trace():
    g = np.random.default_rng(3)
    for M in list(range(1, 20)) + [35, 127, 128, 129, 300]:
        for order in "CF":
            P = np.asarray(g.normal(size=(M, M)) * 10.0 ** g.integers(-5, 5, size=(M, M)), order=order)
            assert RLSWork(M, 1, np.float64).trace(P) == float(P.trace())


def test_rls_work_rejects_other_shapes_and_changes_nothing():
    g = np.random.default_rng(4)
    P, W = _spd(g, 6), g.normal(size=(6, 2))
    P0, W0 = P.copy(), W.copy()
    work = RLSWork(5, 2, np.float64)
    with pytest.raises(ValueError, match="RLSWork is for"):
        rls_update_(W, P, g.normal(size=6), g.normal(size=2), 0.9, None, work=work)
    with pytest.raises(ValueError, match="RLSWork is for"):
        rls_update_(W.astype(np.float32), P.astype(np.float32), g.normal(size=6), g.normal(size=2),
                    work=RLSWork(6, 2, np.float64))
    assert _same(P, P0) and _same(W, W0)


def test_exponential_thresholds_inline_equal_the_schedule():
    """The inline schedule with d_max, d_min kept against ``thresholds`` (the registry's function), also
    after the config's ε levels, β, γ or e_max change between samples."""
    cfg = GFNNConfig(schedule="exponential", e_max=110.0, e_min=1.6, beta=0.95, gamma=0.99, eps_min=0.5,
                     eps_max=0.6, consequents="recursive", input_range=([-1.0], [1.0]))
    lrn = GFNNLearner(GFNN(1, 1, dtype=F64), cfg)
    for k in range(1, 3000):
        if k == 700:
            lrn.config.eps_min, lrn.config.eps_max = 0.3, 0.7
        if k == 1500:
            lrn.config.beta, lrn.config.gamma, lrn.config.e_max = 0.999, 0.9999, 3.0
        if k == 2200:
            lrn.config.eps_max = 0.65
        assert lrn._thresholds_now(k) == lrn.thresholds(k), k
    lrn.config.schedule, lrn.n_samples = "three_phase", 900
    assert all(lrn._thresholds_now(k) == lrn.thresholds(k) for k in range(1, 1000))


# ---------------------------------------------------------------------------------------------- streams
def _stream(n, r, seed):
    g = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.arange(n, dtype=F64) / 300
    x = torch.stack([torch.sin(th * (i + 1) + i) for i in range(r)], 1) * 1.5
    x = x + 0.05 * torch.randn(n, r, generator=g, dtype=F64)
    t = torch.stack([torch.sin(2 * x[:, 0]) * x[:, 1], torch.cos(x.sum(1)) + 0.1 * x[:, 0] ** 2], 1)
    return x, t


CONFIGS = {
    "cholesky-refit": dict(forgetting=0.99, err_method="cholesky", rls_refit=True, scale_inputs=True),
    "gram-schmidt-plain-rls": dict(forgetting=0.999, err_method="gram_schmidt", rls_refit=False),
    "no-forgetting": dict(forgetting=1.0, err_method="householder", rls_refit=True),
    "width-floor": dict(forgetting=0.99, err_method="cholesky", min_width=1.0),  # case C, widths kept
    "uniform-refit-trace-cap": dict(forgetting=0.95, refit_weights="uniform", rls_trace_max=50.0,
                                    scale_inputs=True),
}


def _run(x, t, overrides, fast, dtype=F64):
    r = x.shape[1]
    net = GFNN(r, 2, dtype=dtype)
    base = dict(consequents="recursive", window=90, schedule="exponential", e_max=2.0, e_min=0.05, beta=0.99,
                gamma=0.995, k_err=0.02, k_mf=0.3, max_rules=9, prune_underdetermined=True,
                input_range=([-2.0] * r, [2.0] * r))
    lrn = GFNNLearner(net, GFNNConfig(**{**base, **overrides}))
    lrn._fast_common = fast
    recs = [lrn.observe(x[i].to(dtype), t[i].to(dtype)) for i in range(x.shape[0])]
    return recs, lrn


def _final(lrn):
    net = lrn.model
    return (net.weight.detach(), net.centers.detach(), net.widths, net.log_widths.detach(), lrn.P,
            lrn._x, lrn._t)


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("dtype", [F64, F32])
def test_stream_with_the_fast_path_equals_the_general_path(name, dtype):
    """A structure-learning stream (rules added, pruned and reshaped; refits; RLS steps in cases B, C
    and D) observed with the fast path off and on: every record and the final network, covariance and
    window bit for bit, and the fast path taken on the common samples."""
    x, t = _stream(700, 3, seed=5)
    (ref, lr), (got, lg) = (_run(x, t, CONFIGS[name], fast, dtype) for fast in (False, True))
    assert [dataclasses.astuple(a) for a in got] == [dataclasses.astuple(b) for b in ref]
    for a, b in zip(_final(lg), _final(lr)):
        assert _same(a, b)
    cases = [rec.case for rec in ref]
    assert min(cases.count(c) for c in "ABCD") >= 40  # (measured 44 to 393 of each)
    if name == "width-floor":  # case C without a width change: the RLS step on the fast path's Phi
        assert sum(rec.case == "C" and not rec.widths_changed for rec in ref) >= 30  # (measured 40)
    assert lg._fast_cache is not None and lr._fast_cache is None  # (the fast path ran, and only there)


def test_torch_arrays_do_not_take_the_fast_path():
    """With the NumPy views off (``_use_numpy``: the tensor arrays) the fast path does not apply: the fast
    switch on or off gives the same records and state (both the general torch steps)."""
    x, t = _stream(300, 3, seed=6)
    out = []
    for fast in (False, True):
        _, lrn = _run(x[:0], t[:0], CONFIGS["cholesky-refit"], fast)
        lrn._use_numpy = False
        out.append(([dataclasses.astuple(lrn.observe(x[i], t[i])) for i in range(x.shape[0])], lrn))
        assert lrn._fast_cache is None
    (ra, la), (rb, lb) = out
    assert ra == rb
    for a, b in zip(_final(la), _final(lb)):
        assert _same(a, b)


def test_recorded_closed_loop_with_the_fast_path_equals_the_general_path():
    """The default AFNC closed loop (``afnc reproduce``'s task, 2 s) with the learner's fast path off and
    on: the learner's records, the run's records and the final network and covariance bit for bit."""
    cfg = apply_override(ReproduceConfig(), "duration=2")
    runs = []
    for fast in (False, True):
        plant, traj, ctrl = build(cfg, "afnc")
        ctrl.learner._fast_common = fast
        recs = []
        observe = ctrl.learner.observe

        def spy(x, t, observe=observe, recs=recs):
            rec = observe(x, t)
            recs.append(dataclasses.astuple(rec))
            return rec

        ctrl.learner.observe = spy
        rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
        runs.append((recs, (rec.state, rec.torque, ctrl.model.weight.detach(), ctrl.learner.P,
                            ctrl.policy.weight.detach()), ctrl.learner._fast_cache is not None))
    (ra, sa, fa), (rb, sb, fb) = runs
    assert ra == rb and len(ra) >= 150
    for a, b in zip(sa, sb):
        assert _same(a, b)
    assert fb and not fa
    assert sum(r[1] == "D" for r in ra) > 100


# ---------------------------------------------------------------------------------------------- validation
def _learner_with_rules():
    x, t = _stream(120, 3, seed=7)
    _, lrn = _run(x, t, CONFIGS["cholesky-refit"], True)
    return lrn


def _snapshot(lrn):
    return [_bits(v) for v in _final(lrn)] + [lrn.num_seen, lrn._pos, lrn._count]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_fast_path_rejects_non_finite_samples_and_changes_nothing(bad):
    lrn = _learner_with_rules()
    before = _snapshot(lrn)
    x, t = torch.tensor([0.1, 0.2, 0.3], dtype=F64), torch.tensor([0.3, -0.1], dtype=F64)
    xb, tb = x.clone(), t.clone()
    xb[1], tb[0] = bad, bad
    with pytest.raises(ValueError, match="x contains NaN or inf"):
        lrn.observe(xb, t)
    with pytest.raises(ValueError, match="t contains NaN or inf"):
        lrn.observe(x, tb)
    assert _snapshot(lrn) == before


def test_fast_path_rejects_wrong_shapes_and_changes_nothing():
    lrn = _learner_with_rules()
    before = _snapshot(lrn)
    x, t = torch.tensor([0.1, 0.2, 0.3], dtype=F64), torch.tensor([0.3, -0.1], dtype=F64)
    for xb, tb, who in ((x[:2], t, "x"), (x[None], t, "x"), (x, t[:1], "t"), (x, t.reshape(2, 1), "t"),
                        (torch.zeros(0, dtype=F64), t, "x")):
        with pytest.raises(ValueError, match=f"{who} must have shape"):
            lrn.observe(xb, tb)
    assert _snapshot(lrn) == before


@pytest.mark.parametrize("variant", ["float32", "requires_grad", "list", "strided", "numpy"])
def test_samples_off_the_fast_path_give_the_same_step(variant):
    """Samples the fast path leaves to the general path (another dtype, requiring grad, not tensors) and
    samples it takes in another form (a strided view): the same record and state as the plain tensors."""
    x = torch.tensor([0.1, -0.7, 1.3], dtype=F64)
    t = torch.tensor([0.3, -0.1], dtype=F64)
    ref = _learner_with_rules()
    want = dataclasses.astuple(ref.observe(x, t))
    lrn = _learner_with_rules()
    if variant == "float32":  # (float64 values exactly representable in float32)
        xv, tv = x.to(F32), t.to(F32)
        x, t = xv.to(F64), tv.to(F64)
        ref = _learner_with_rules()
        want = dataclasses.astuple(ref.observe(x, t))
    elif variant == "requires_grad":
        xv, tv = x.clone().requires_grad_(), t.clone().requires_grad_()
    elif variant == "list":
        xv, tv = x.tolist(), t.tolist()
    elif variant == "strided":
        xv, tv = torch.stack([x, x * 2], 1)[:, 0], torch.stack([t, t], 1)[:, 1]
        assert not xv.is_contiguous()
    else:
        xv, tv = x.numpy(), t.numpy()
    assert dataclasses.astuple(lrn.observe(xv, tv)) == want
    for a, b in zip(_final(lrn), _final(ref)):
        assert _same(a, b)


def test_fast_sample_check_takes_only_finite_samples():
    """The fast check (the sum of the floats finite) accepts exactly the finite samples it can prove finite;
    a finite sample whose sum overflows goes to the general path, which learns from it as before."""
    lrn = _learner_with_rules()
    x, t = torch.tensor([0.1, 0.2, 0.3], dtype=F64), torch.tensor([0.3, -0.1], dtype=F64)
    assert lrn._fast_sample(x, t) == (x.tolist(), t.tolist())
    for bad in (math.nan, math.inf, -math.inf):
        for i in range(3):
            xb = x.clone()
            xb[i] = bad
            assert lrn._fast_sample(xb, t) is None
        assert lrn._fast_sample(x, torch.tensor([1.0, bad], dtype=F64)) is None
    assert lrn._fast_sample(torch.tensor([math.inf, -math.inf, 0.0], dtype=F64), t) is None
    big = torch.tensor([1e308, 1e308, 0.0], dtype=F64)  # finite, its sum overflows
    assert lrn._fast_sample(big, t) is None
    ref = _learner_with_rules()
    ref._fast_common = False
    with np.errstate(over="ignore"):  # (md² overflows to inf: the rule is far, as on the general path)
        a, b = lrn.observe(big, t), ref.observe(big, t)
    assert dataclasses.astuple(a) == dataclasses.astuple(b)
    for u, v in zip(_final(lrn), _final(ref)):
        assert _same(u, v)


def test_window_weights_kept_for_their_key_equal_a_fresh_computation():
    """window_weights keeps its last result for (pos, n, window, forgetting, dtype, device): a second call
    at the same sample returns a new tensor with the bits of a fresh computation (a write into one
    returned tensor changes no later one), and every sample, window fill and forgetting factor its own."""

    def fresh(lrn):
        X, _ = lrn.window_data()
        n = X.shape[0]
        age = (lrn._pos - 1 - torch.arange(n)).remainder(lrn.config.window)
        return torch.pow(torch.full((n,), lrn.config.forgetting, dtype=X.dtype), age.to(X.dtype))

    g = torch.Generator().manual_seed(4)
    net = GFNN(2, 2, dtype=F64)
    cfg = GFNNConfig(consequents="recursive", window=7, forgetting=0.97, schedule="exponential",
                     input_range=([-1.0, -1.0], [1.0, 1.0]))
    lrn = GFNNLearner(net, cfg)
    for i in range(20):
        lrn.observe(torch.rand(2, generator=g, dtype=F64) * 2 - 1, torch.randn(2, generator=g, dtype=F64))
        if i == 12:
            lrn.config.forgetting = 0.9  # (a new factor: a new key)
        a = lrn.window_weights()
        assert _same(a, fresh(lrn))
        a.fill_(-1.0)  # (the caller's tensor: the kept one is another)
        b = lrn.window_weights()
        assert b is not a and _same(b, fresh(lrn))
