"""Trainable premises: centres and widths as Parameters (issue 12, deliverable 1)."""

import copy
import io
from pathlib import Path

import pytest
import torch
from torch.func import functional_call

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.checkpoints import load_model
from afnc_torch.network import gfnn_forward

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def _net(u=4, r=2, s=1, seed=0, **kw):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(r, s, dtype=F64, **kw)
    net.add_rules(torch.rand(u, r, generator=g, dtype=F64) * 2 - 1,
                  0.3 + torch.rand(u, r, generator=g, dtype=F64),
                  torch.randn(u, r + 1, s, generator=g, dtype=F64))
    return net


def _data(n=200, seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=F64) * 2 - 1
    return x, (torch.sin(2 * x[:, :1]) * torch.cos(2 * x[:, 1:]))


def test_parameters_are_centres_log_widths_and_weight():
    net = _net()
    names = dict(net.named_parameters())
    assert set(names) == {"centers", "log_widths", "weight"}
    assert all(p.requires_grad for p in names.values())
    assert "widths" in dict(net.named_buffers())
    torch.testing.assert_close(net.log_widths.exp(), net.widths, rtol=4e-16, atol=0)


def test_adam_on_parameters_trains_premises_and_reduces_the_loss():
    net = _net(u=6, seed=2)
    x, y = _data()
    c0, w0 = net.centers.detach().clone(), net.widths.clone()
    opt = torch.optim.Adam(net.parameters(), lr=0.02)
    loss0 = float((net(x) - y).square().mean().detach())
    for _ in range(300):
        opt.zero_grad()
        loss = (net(x) - y).square().mean()
        loss.backward()
        opt.step()
    loss1 = float((net(x) - y).square().mean().detach())
    assert loss1 < 0.05 * loss0
    assert not torch.equal(net.centers.detach(), c0) and not torch.equal(net.widths, w0)
    # the buffer follows the Parameter after the steps, exactly
    assert torch.equal(net.widths, net.log_widths.detach().exp())


def test_widths_stay_positive_under_any_gradient_step():
    net = _net()
    x, y = _data(50)
    opt = torch.optim.SGD(net.parameters(), lr=1e4)  # absurd steps: log-widths go far negative/positive
    for _ in range(3):
        opt.zero_grad()
        (net(x) - y).square().mean().backward()
        opt.step()
    assert bool((net.widths > 0).all()) or not bool(torch.isfinite(net.log_widths).all())
    finite = torch.isfinite(net.log_widths)
    assert bool((net.widths[finite] > 0).all())


def test_freezing_the_premises():
    net = _net(train_premises=False)
    assert not net.centers.requires_grad and not net.log_widths.requires_grad and net.weight.requires_grad
    c0, w0, a0 = net.centers.detach().clone(), net.widths.clone(), net.weight.detach().clone()
    x, y = _data(50)
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    opt.zero_grad()
    (net(x) - y).square().mean().backward()
    opt.step()
    assert torch.equal(net.centers.detach(), c0) and torch.equal(net.widths, w0)
    assert not torch.equal(net.weight.detach(), a0)


def test_gradcheck_centres_and_log_widths_float64():
    net = _net(u=3, r=2, s=2, seed=3)
    x = torch.rand(7, 2, dtype=F64) * 2 - 1

    def f(c, lw, a):
        return functional_call(net, {"centers": c, "log_widths": lw, "weight": a}, (x,))

    args = tuple(t.detach().clone().requires_grad_(True) for t in (net.centers, net.log_widths, net.weight))
    assert torch.autograd.gradcheck(f, args)
    assert torch.autograd.gradgradcheck(f, args)
    # and the pure function in the widths themselves (the matmul distance branch too)
    xn = torch.rand(11000, 2, dtype=F64)  # above MATMUL_PAIRS (32768 pairs) with 3 rules

    def g(c, w):
        return gfnn_forward(xn[:5], c, w, net.weight.detach(), order=1).sum() + \
            gfnn_forward(xn, c, w, net.weight.detach(), order=1).sum() * 1e-4

    cw = (net.centers.detach().clone().requires_grad_(True), net.widths.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(g, cw)


def test_module_gradient_is_the_chain_rule_through_exp():
    """d loss / d log_w = d loss / d sigma * sigma (sigma = exp(log_w)), against the pure function."""
    net = _net(u=5, seed=4)
    x, y = _data(30)
    (net(x) - y).square().sum().backward()
    c = net.centers.detach().clone().requires_grad_(True)
    w = net.widths.clone().requires_grad_(True)
    loss = (gfnn_forward(net.scale_input(x), c, w, net.weight.detach()) - y).square().sum()
    gc, gw = torch.autograd.grad(loss, (c, w))
    torch.testing.assert_close(net.centers.grad, gc, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(net.log_widths.grad, gw * net.widths, rtol=1e-12, atol=1e-14)


def test_written_widths_are_used_exactly_in_every_mode():
    """The learner writes the widths buffer; every forward (with or without autograd) uses that value bit
    for bit, and log_widths follows."""
    net = _net(seed=5)
    with torch.no_grad():
        net.widths[1] = torch.tensor([0.1234567890123, 0.9876543210987], dtype=F64)
    ref = GFNN(2, 1, dtype=F64)
    ref.add_rules(net.centers.detach(), net.widths.clone(), net.weight.detach())
    x, _ = _data(20)
    with torch.no_grad():
        y_ng = net(x)
    y_g = net(x)
    assert y_g.requires_grad
    assert torch.equal(y_ng, ref(x).detach()) and torch.equal(y_g.detach(), y_ng)
    assert torch.equal(net.log_widths.detach(), net.widths.log())
    # an assignment of the buffer is followed too
    net.widths = net.widths * 2
    assert torch.equal(net.log_widths.detach(), net.widths.log())


def test_rule_edits_keep_parameter_identity_and_fresh_gradient_shapes():
    net = _net(u=3, seed=6)
    ids = [id(p) for p in net.parameters()]
    x, y = _data(20)
    old = (net(x) - y).square().sum()  # a graph from before the edit stays alive
    old.backward()
    pending = [p.grad.clone() for p in net.parameters()]
    net.add_rules(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    net.remove_rules([0])
    assert [id(p) for p in net.parameters()] == ids
    # pending gradients follow the edits: the survivors' rows kept, the new rule's row zero (issue 24)
    for p, g in zip(net.parameters(), pending):
        assert torch.equal(p.grad, torch.cat([g, torch.zeros_like(g[:1])])[1:])
    net.zero_grad()
    loss = (net(x) - y).square().sum()
    loss.backward()
    fresh = GFNN(2, 1, dtype=F64)
    fresh.add_rules(net.centers.detach(), net.widths.clone(), net.weight.detach())
    (fresh(x) - y).square().sum().backward()
    for a, b in zip(net.parameters(), fresh.parameters()):
        assert a.grad.shape == a.shape
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-13, atol=1e-14)
    del old


def test_state_dict_round_trip_takes_the_identical_adam_step():
    net = _net(seed=7)
    x, y = _data(40)
    opt = torch.optim.Adam(net.parameters(), lr=0.05)
    for _ in range(3):
        opt.zero_grad()
        (net(x) - y).square().mean().backward()
        opt.step()
    buf = io.BytesIO()
    torch.save({"net": net.state_dict(), "opt": opt.state_dict()}, buf)
    buf.seek(0)
    saved = torch.load(buf, weights_only=True)
    twin = GFNN(2, 1, dtype=F64)
    twin.load_state_dict(saved["net"])
    opt2 = torch.optim.Adam(twin.parameters(), lr=0.05)
    opt2.load_state_dict(saved["opt"])
    for o, n in ((opt, net), (opt2, twin)):
        o.zero_grad()
        (n(x) - y).square().mean().backward()
        o.step()
    for a, b in zip(net.parameters(), twin.parameters()):
        assert torch.equal(a, b)
    assert torch.equal(net.widths, twin.widths)


def test_format_1_state_dicts_load_and_bad_ones_are_refused():
    net = _net(seed=8)
    sd = net.state_dict()
    v1 = {k: v for k, v in sd.items() if k != "log_widths"}
    v1["_extra_state"] = {"format_version": 1, "order": 1, "normalize": False}
    other = GFNN(2, 1, dtype=F64)
    other.load_state_dict(v1)
    assert torch.equal(other.widths, net.widths)
    assert torch.equal(other.log_widths.detach(), net.widths.log())
    # log_widths alone (a dict built from named_parameters) loads too
    lw_only = {k: v for k, v in sd.items() if k != "widths"}
    third = GFNN(2, 1, dtype=F64)
    third.load_state_dict(lw_only)
    assert torch.equal(third.widths, net.log_widths.detach().exp())
    # widths and log_widths that disagree: refused, nothing changed
    bad = dict(sd)
    bad["log_widths"] = sd["log_widths"] + 0.1
    before = copy.deepcopy(other.state_dict())
    with pytest.raises(ValueError, match="disagree"):
        other.load_state_dict(bad)
    for k, v in other.state_dict().items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, before[k])


def test_the_shipped_model_loads_with_its_exact_widths():
    import safetensors.torch

    stem = ROOT / "models" / "two_link_inverse"
    model, card = load_model(stem)
    tensors = safetensors.torch.load_file(str(stem) + ".safetensors")
    assert torch.equal(model.widths, tensors["widths"].to(model.widths.dtype))
    x = torch.randn(16, 6, dtype=model.centers.dtype)
    with torch.no_grad():
        y = model(x)
    xn = (x - tensors["input_offset"]) / tensors["input_scale"]
    expect = gfnn_forward(xn, tensors["centers"], tensors["widths"], tensors["weight"], order=model.order,
                          normalize=model.normalize)
    assert torch.equal(y, expect)
    assert model.num_rules == card["num_rules"]


def test_copies_and_conversions_keep_the_exact_widths():
    net = _net(seed=9)
    with torch.no_grad():
        net.widths[0, 0] = 0.3141592653589793
    cp = copy.deepcopy(net)
    assert torch.equal(cp.widths, net.widths) and torch.equal(cp.log_widths, net.log_widths)
    buf = io.BytesIO()
    torch.save(net, buf)
    buf.seek(0)
    pk = torch.load(buf, weights_only=False)
    assert torch.equal(pk.widths, net.widths)
    f32 = copy.deepcopy(net).float()
    assert torch.equal(f32.widths, net.widths.float())
    # after a copy, an optimiser step on the copy's log_widths is still followed
    with torch.no_grad():
        cp.log_widths.add_(0.5)
    assert torch.equal(cp.widths, cp.log_widths.detach().exp())
    assert not torch.equal(cp.widths, net.widths)


def test_learner_is_unaffected_by_trainable_premises():
    """The learner run on a trainable and a frozen network, with and without grad mode: identical."""
    x, y = _data(150, seed=10)
    results = []
    for train, grad in ((True, True), (False, False), (True, False)):
        net = GFNN(2, 1, dtype=F64, train_premises=train)
        lrn = GFNNLearner(net, GFNNConfig(e_max=0.5, e_min=0.02, n_samples=150,
                                          input_range=([-1.0, -1.0], [1.0, 1.0])))
        with torch.set_grad_enabled(grad):
            for xi, yi in zip(x, y):
                lrn.observe(xi, yi)
        results.append(net.state_dict())
    for other in results[1:]:
        for k, v in results[0].items():
            if isinstance(v, torch.Tensor):
                assert torch.equal(v, other[k]), k


def test_learner_follows_a_gradient_step_on_the_widths():
    """A gradient step on log_widths between learner samples: the learner's next distance md_min is the
    one of sigma = exp(log_widths) (computed here independently)."""
    x, y = _data(120, seed=11)
    net = GFNN(2, 1, dtype=F64)
    lrn = GFNNLearner(net, GFNNConfig(e_max=0.5, e_min=0.02, n_samples=120,
                                      input_range=([-1.0, -1.0], [1.0, 1.0])))
    for xi, yi in zip(x[:60], y[:60]):
        lrn.observe(xi, yi)
    assert net.num_rules >= 2
    with torch.no_grad():
        net.log_widths.mul_(0.5).add_(0.3)  # an in-place step, as an optimiser takes
    sigma = net.log_widths.detach().exp()
    c = net.centers.detach()
    md = (((x[60] - c) / sigma) ** 2).sum(1).sqrt().min()
    rec = lrn.observe(x[60], y[60])
    torch.testing.assert_close(torch.tensor(rec.md_min, dtype=F64), md, rtol=1e-13, atol=0)
