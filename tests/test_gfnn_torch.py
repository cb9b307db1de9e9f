"""The G-FNN as a torch user meets it (issue 24, section 2): torch.compile across rule edits, the
torch.func transforms, and rule edits or widths assignments between ``backward()`` and ``step()``."""

import shutil

import pytest
import torch

from afnc_torch import GFNN

F64 = torch.float64


def _net(u=4, r=2, s=2, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(r, s, dtype=dtype)
    net.set_input_range([-2.0] * r, [2.0] * r)
    net.add_rules((torch.rand(u, r, generator=g, dtype=F64) * 2 - 1).to(dtype),
                  (0.3 + torch.rand(u, r, generator=g, dtype=F64)).to(dtype),
                  torch.randn(u, r + 1, s, generator=g, dtype=F64).to(dtype))
    return net


def _x(n=16, r=2, seed=1, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, r, generator=g, dtype=F64) * 4 - 2).to(dtype)


def _edit(net, i, g):
    """Edit i of a fixed sequence: two adds for each remove, never below 3 rules."""
    r = net.in_features
    if i % 3 == 2 and net.num_rules > 3:
        net.remove_rules([int(torch.randint(net.num_rules, (1,), generator=g))])
    else:
        net.add_rules(torch.rand(r, generator=g, dtype=F64).to(net.centers.dtype) * 2 - 1,
                      torch.full((r,), 0.5, dtype=net.centers.dtype))


class _CountingBackend:
    """A torch.compile backend that counts the graphs it is given and runs them as traced."""

    def __init__(self):
        self.graphs = 0

    def __call__(self, gm, example_inputs):
        self.graphs += 1
        return gm.forward


# ---------------------------------------------------------------- torch.compile across rule edits
@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_compile_recompiles_at_most_once_over_20_rule_edits(grad):
    """20 edits (adds and removes, the rule count going up and down) cost one recompile in all (the first
    edit makes the rule count dynamic); every output, and with autograd every gradient, equals the eager
    call's bit for bit (the backend runs the traced graph as it is)."""
    torch._dynamo.reset()
    net, x, g = _net(u=3), _x(), torch.Generator().manual_seed(3)
    backend = _CountingBackend()
    cnet = torch.compile(net, backend=backend)
    counts = []
    with torch.set_grad_enabled(grad):
        for i in range(21):
            if i:
                _edit(net, i, g)
            y = cnet(x)
            if grad:
                gy = torch.autograd.grad(y.square().sum(), list(net.parameters()))
            ye = net(x)
            assert torch.equal(y, ye), (i, net.num_rules)
            if grad:
                ge = torch.autograd.grad(ye.square().sum(), list(net.parameters()))
                assert all(torch.equal(a, b) for a, b in zip(gy, ge)), (i, net.num_rules)
            counts.append(backend.graphs)
    assert counts[0] == 1
    assert counts[-1] <= 2, counts  # before issue 24: a graph at every rule count, eager after 8


def test_compile_dynamic_true_never_recompiles_for_rule_edits():
    torch._dynamo.reset()
    net, x, g = _net(u=5), _x(), torch.Generator().manual_seed(4)
    backend = _CountingBackend()
    cnet = torch.compile(net, backend=backend, dynamic=True)
    with torch.no_grad():
        first = None
        for i in range(10):
            if i:
                _edit(net, i, g)
            assert torch.equal(cnet(x), net(x))
            first = backend.graphs if first is None else first
    assert backend.graphs == first


def test_compiled_forward_sees_widths_written_in_place_and_optimiser_steps():
    """The widths agreement runs eagerly before the graph: a learner's in-place write of the widths
    buffer and an optimiser's step of log_widths both reach the compiled forward."""
    torch._dynamo.reset()
    net, x = _net(), _x()
    cnet = torch.compile(net, backend=_CountingBackend())
    with torch.no_grad():
        cnet(x)
        net.widths[1, 0] = 0.123456789
        assert torch.equal(cnet(x), net(x))
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    cnet(x).square().sum().backward()
    opt.step()
    with torch.no_grad():
        assert torch.equal(cnet(x), net(x))


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile's CPU backend needs a C++ compiler")
def test_inductor_across_rule_edits_matches_eager():
    """The default backend (inductor, float32): two edits recompile once and match eager to 1e-6."""
    torch._dynamo.reset()
    net, x, g = _net(u=3, dtype=torch.float32), _x(dtype=torch.float32), torch.Generator().manual_seed(5)
    cnet = torch.compile(net)
    frames = []
    with torch.no_grad():
        for i in range(3):
            if i:
                _edit(net, i, g)
            torch.testing.assert_close(cnet(x), net(x), rtol=1e-6, atol=1e-6)
            frames.append(torch._dynamo.utils.counters["stats"]["unique_graphs"])
    assert frames[2] == frames[1] <= frames[0] + 1, frames


# ---------------------------------------------------------------- torch.func
def test_vmap_grad_and_functional_call_equal_the_plain_call():
    net, x = _net(), _x(8)
    assert torch.equal(torch.vmap(net)(x), net(x))
    with torch.no_grad():
        assert torch.equal(torch.vmap(net)(x), net(x))
    # torch.func.grad in the input, against autograd
    gx = torch.func.grad(lambda xi: net(xi).sum())(x[0])
    xr = x[0].clone().requires_grad_()
    net(xr).sum().backward()
    assert torch.equal(gx, xr.grad)
    # per-sample input gradients: vmap of grad
    gall = torch.vmap(torch.func.grad(lambda xi: net(xi).sum()))(x)
    assert torch.equal(gall[0], gx)
    # functional_call with the network's own parameters, and torch.func.grad in the parameters
    params = {k: v.detach() for k, v in net.named_parameters()}
    assert torch.equal(torch.func.functional_call(net, params, (x,)), net(x))

    def loss(p):
        return torch.func.functional_call(net, p, (x,)).square().sum()

    gp = torch.func.grad(loss)(params)
    net.zero_grad()
    net(x).square().sum().backward()
    for k, p in net.named_parameters():
        torch.testing.assert_close(gp[k], p.grad, rtol=1e-13, atol=0)


def test_functional_call_with_other_log_widths_uses_them_and_writes_nothing():
    net, x = _net(), _x(8)
    widths, log_widths = net.widths.clone(), net.log_widths.detach().clone()
    other = {"log_widths": log_widths + 0.25}
    twin = GFNN(2, 2, dtype=F64)
    twin.set_input_range([-2.0] * 2, [2.0] * 2)
    twin.add_rules(net.centers.detach(), (log_widths + 0.25).exp(), net.weight.detach())
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            y = torch.func.functional_call(net, other, (x,))
        torch.testing.assert_close(y.detach(), twin(x).detach(), rtol=1e-14, atol=1e-15)
        assert torch.equal(net._buffers["widths"], widths)
        assert torch.equal(net.log_widths.detach(), log_widths)


def test_vmap_refuses_a_nan_input_naming_it():
    net, x = _net(), _x(8)
    x[3, 1] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN"):
        torch.vmap(net)(x)
    with pytest.raises(ValueError, match="x contains NaN"):
        torch.func.grad(lambda xi: net(xi).sum())(x[3])


# ---------------------------------------------------------------- edits between backward() and step()
def _loss(net, x):
    return (net(x) - torch.sin(x)).square().mean()


def test_widths_assignment_between_backward_and_step_takes_effect_at_once():
    net, x = _net(), _x()
    opt = torch.optim.SGD(net.parameters(), lr=0.05)
    _loss(net, x).backward()
    g = net.log_widths.grad.clone()
    new = net.widths * 1.5
    net.widths = new.clone()  # (the assigned tensor becomes the buffer, which the step then updates)
    assert torch.equal(net._buffers["widths"], new) and torch.equal(net.log_widths.detach(), new.log())
    opt.step()
    expect = new.log().add(g, alpha=-0.05)  # SGD's update of log_widths, from the assigned widths
    assert torch.equal(net.log_widths.detach(), expect)
    # widths follows the step at once (the buffer itself, before any read of the property)
    assert torch.equal(net._buffers["widths"], expect.exp())


def test_in_place_widths_write_between_backward_and_step_is_where_the_step_starts():
    net, x = _net(), _x()
    opt = torch.optim.Adam(net.parameters(), lr=0.05)
    _loss(net, x).backward()
    twin_lw = net.log_widths.detach().clone()
    with torch.no_grad():
        net.widths[2, 1] = 0.75
    twin_lw[2, 1] = torch.tensor(0.75, dtype=F64).log()
    twin_grad = net.log_widths.grad.clone()
    opt.step()
    ref = torch.nn.Parameter(twin_lw)
    ref.grad = twin_grad
    torch.optim.Adam([ref], lr=0.05).step()
    assert torch.equal(net.log_widths.detach(), ref.detach())
    assert torch.equal(net._buffers["widths"], ref.detach().exp())


def test_widths_assignment_refused_leaves_the_network_unchanged():
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items() if isinstance(v, torch.Tensor)}
    lw = net.log_widths.detach().clone()
    for bad, err, match in [
        (net.widths[:2].clone(), ValueError, r"shape \(4, 2\)"),
        (net.widths.float(), TypeError, "dtype torch.float32"),
        (-net.widths, ValueError, "> 0"),
        (net.widths.tolist(), TypeError, "torch.Tensor"),
    ]:
        with pytest.raises(err, match=match):
            net.widths = bad
    after = net.state_dict()
    assert all(torch.equal(v, after[k]) for k, v in before.items())
    assert torch.equal(net.log_widths.detach(), lw)


@pytest.mark.parametrize("edit", ["add", "remove"])
def test_rule_edit_between_backward_and_step_keeps_surviving_gradients(edit):
    """Adam, tracked: an edit between backward() and step() moves the surviving rules exactly as the same
    step without the edit would, and leaves a new rule where it was put (zero gradient, fresh state)."""
    net, x = _net(u=5), _x()
    twin = _net(u=5)
    opts = []
    for n in (net, twin):
        opt = torch.optim.Adam(n.parameters(), lr=0.05)
        n.track_optimizer(opt)
        for _ in range(2):  # some optimiser state first
            opt.zero_grad()
            _loss(n, x).backward()
            opt.step()
        opt.zero_grad()
        _loss(n, x).backward()
        opts.append(opt)
    if edit == "add":
        new_c, new_w = torch.tensor([0.3, -0.4], dtype=F64), torch.tensor([0.6, 0.7], dtype=F64)
        net.add_rules(new_c, new_w)
        keep = torch.tensor([True] * 5)
    else:
        net.remove_rules([1])
        keep = torch.tensor([True, False, True, True, True])
    assert net.weight.grad is not None and net.weight.grad.shape == net.weight.shape
    for o in opts:
        o.step()
    old = slice(0, 5) if edit == "add" else slice(None)
    for a, b in zip(net.parameters(), twin.parameters()):
        assert torch.equal(a.detach()[old], b.detach()[keep])
    if edit == "add":
        assert torch.equal(net.centers.detach()[5], new_c)
        assert torch.equal(net.widths[5], new_w) and torch.equal(net.weight.detach()[5], torch.zeros(3, 2,
                                                                                                   dtype=F64))
