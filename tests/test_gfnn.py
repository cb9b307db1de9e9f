"""GFNN (eq. 3, spec §1) against a per-rule loop written here from the equations."""

import copy
import math
import shutil

import pytest
import torch

from afnc_torch import GFNN
from afnc_torch.network import gfnn_forward

from .conftest import tol


def random_net(u=4, r=3, s=2, order=1, normalize=False, dtype=torch.float64, seed=0, input_range=None):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(r, s, order=order, normalize=normalize, dtype=dtype)
    if input_range is not None:
        net.set_input_range(*input_range)
    p = r + 1 if order == 1 else 1
    net.add_rules(
        torch.randn(u, r, generator=g, dtype=dtype),
        0.5 + torch.rand(u, r, generator=g, dtype=dtype),
        torch.randn(u, p, s, generator=g, dtype=dtype),
    )
    return net


def loop_reference(net, x):
    """Phi (rule-major) and y for one sample x (r,), straight from spec §1, in Python floats."""
    c, sig, a = net.centers.tolist(), net.widths.tolist(), net.weight.detach().tolist()
    off, sc = net.input_offset.tolist(), net.input_scale.tolist()
    xs = [(xi - o) / s for xi, o, s in zip(x.tolist(), off, sc)]
    u, r, s = net.num_rules, net.in_features, net.out_features
    phis = []
    for j in range(u):
        md2 = sum(((xs[i] - c[j][i]) / sig[j][i]) ** 2 for i in range(r))
        phis.append(math.exp(-md2))
    if net.normalize:
        tot = sum(phis)
        phis = [p / tot for p in phis]
    terms = [1.0] + xs if net.order == 1 else [1.0]
    Phi = [phis[j] * t for j in range(u) for t in terms]
    y = [sum(phis[j] * sum(a[j][t][o] * terms[t] for t in range(len(terms))) for j in range(u))
         for o in range(s)]
    return Phi, y


@pytest.mark.parametrize("scaled", [False, True])
@pytest.mark.parametrize("order", [0, 1])
@pytest.mark.parametrize("normalize", [False, True])
def test_matches_loop(dtype, order, normalize, scaled):
    # scaled: inputs of mixed units mapped onto [-1, 1] inside the network (the loop divides by hand)
    rng = ([-3.0, 0.0, 10.0], [1.0, 0.5, 30.0]) if scaled else None
    net = random_net(order=order, normalize=normalize, dtype=dtype, input_range=rng)
    x = torch.randn(9, 3, dtype=dtype, generator=torch.Generator().manual_seed(1))
    Phi, y = net.regressor(x), net(x)
    rtol, atol = tol(dtype)
    for b in range(x.shape[0]):
        Phi_ref, y_ref = loop_reference(net, x[b])
        torch.testing.assert_close(Phi[b], torch.tensor(Phi_ref, dtype=dtype), rtol=rtol, atol=atol)
        torch.testing.assert_close(y[b], torch.tensor(y_ref, dtype=dtype), rtol=rtol, atol=atol)
    # eq. (3): y = W^T Phi
    W = net.weight.reshape(-1, net.out_features)
    torch.testing.assert_close(y, Phi @ W, rtol=rtol, atol=atol)


def test_input_scaling_matches_loop():
    net = GFNN(3, 2, dtype=torch.float64)
    net.set_input_range([0.0, -2.0, 10.0], [1.0, 2.0, 30.0])
    torch.testing.assert_close(net.scale_input(torch.tensor([[0.0, -2.0, 10.0], [1.0, 2.0, 30.0]],
                                                            dtype=torch.float64)),
                               torch.tensor([[-1.0] * 3, [1.0] * 3], dtype=torch.float64))
    g = torch.Generator().manual_seed(3)
    net.add_rules(torch.randn(3, 3, generator=g, dtype=torch.float64),
                  torch.rand(3, 3, generator=g, dtype=torch.float64) + 0.3,
                  torch.randn(3, 4, 2, generator=g, dtype=torch.float64))
    x = torch.tensor([0.3, 1.0, 25.0], dtype=torch.float64)
    Phi_ref, y_ref = loop_reference(net, x)
    torch.testing.assert_close(net(x), torch.tensor(y_ref, dtype=torch.float64))
    torch.testing.assert_close(net.regressor(x), torch.tensor(Phi_ref, dtype=torch.float64))
    with pytest.raises(ValueError, match="zero rules"):
        net.set_input_range([0.0] * 3, [1.0] * 3)


def test_input_range_errors():
    net = GFNN(2, 1)
    with pytest.raises(ValueError, match="2 values"):
        net.set_input_range([0.0], [1.0])
    with pytest.raises(ValueError, match="max > min"):
        net.set_input_range([0.0, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        net.set_input_range([0.0, float("nan")], [1.0, 2.0])
    net.set_input_range([0.0, 0.0], [2.0, 4.0])
    net.set_input_range(None, None)
    torch.testing.assert_close(net.input_scale, torch.ones(2))


def test_distances_and_firing(dtype):
    net = random_net(dtype=dtype)
    x = torch.randn(5, 3, dtype=dtype)
    md = net.distances(x)
    torch.testing.assert_close(net.firing(x), torch.exp(-md**2), rtol=tol(dtype)[0], atol=tol(dtype)[1])


def test_any_leading_shape_and_batch_equals_loop(dtype):
    net = random_net(dtype=dtype)
    x = torch.randn(2, 3, 5, 3, dtype=dtype)
    y = net(x)
    assert y.shape == (2, 3, 5, 2)
    assert net.regressor(x).shape == (2, 3, 5, 4 * 4)
    assert net.firing(x).shape == (2, 3, 5, 4)
    loop = torch.stack([net(xi) for xi in x.reshape(-1, 3)]).reshape(2, 3, 5, 2)
    torch.testing.assert_close(y, loop, rtol=tol(dtype)[0], atol=tol(dtype)[1])
    assert net(x[0, 0, 0]).shape == (2,)


def test_zero_rules_gives_zeros(dtype):
    net = GFNN(3, 2, dtype=dtype)
    assert net.num_rules == 0
    x = torch.randn(4, 3, dtype=dtype)
    assert torch.equal(net(x), torch.zeros(4, 2, dtype=dtype))
    assert net.regressor(x).shape == (4, 0)
    assert net.firing(x).shape == (4, 0)


def test_term_major_permutation():
    u, p = 3, 4
    perm = GFNN.term_major_permutation(u, p)
    # term-major column t*u + j must be rule-major column j*p + t
    for t in range(p):
        for j in range(u):
            assert perm[t * u + j] == j * p + t
    net = random_net(u=u, r=p - 1)
    x = torch.randn(2, p - 1, dtype=torch.float64)
    Phi_tm = net.regressor(x)[..., perm]
    phi = net.firing(x)
    torch.testing.assert_close(Phi_tm[..., :u], phi)  # [phi_1..phi_u] first
    torch.testing.assert_close(Phi_tm[..., u:2 * u], phi * net.scale_input(x)[..., :1])


def test_gradcheck_all_tensors():
    net = random_net(u=3, r=2, s=2)
    x = torch.randn(4, 2, dtype=torch.float64, requires_grad=True)
    c = net.centers.clone().requires_grad_()
    w = net.widths.clone().requires_grad_()
    a = net.weight.detach().clone().requires_grad_()
    for normalize in (False, True):
        def f(x, c, w, a, normalize=normalize):
            return gfnn_forward(x, c, w, a, normalize=normalize)
        assert torch.autograd.gradcheck(f, (x, c, w, a))
    # the module itself is differentiable in x and weight
    y = net(x).sum()
    y.backward()
    assert x.grad is not None and net.weight.grad is not None
    # and in centres and widths through functional_call
    out = torch.func.functional_call(net, {"centers": c, "widths": w}, (x.detach(),)).sum()
    gc, gw = torch.autograd.grad(out, (c, w))
    assert gc.abs().sum() > 0 and gw.abs().sum() > 0


def test_add_remove_keep_parameter_identity_and_hooks():
    net = random_net(u=2)
    weight = net.weight
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    events = []
    handle = net.register_resize_hook(lambda m, e: events.append(e))
    f64 = {"dtype": torch.float64}
    idx = net.add_rules(torch.zeros(3, **f64), torch.ones(3, **f64), torch.ones(4, 2, **f64))
    assert idx.tolist() == [2] and net.num_rules == 3
    assert net.weight is weight and events[-1].kind == "add" and events[-1].num_added == 1
    assert torch.equal(net.weight[2], torch.ones(4, 2, dtype=torch.float64))
    before = net.centers.clone()
    removed = net.remove_rules(torch.tensor([True, False, False]))
    assert removed == 1 and net.num_rules == 2 and net.weight is weight
    assert torch.equal(net.centers, before[1:])
    assert events[-1].kind == "remove" and events[-1].keep.tolist() == [False, True, True]
    net.remove_rules(-1)
    assert torch.equal(net.centers, before[1:2])
    net.remove_rules([])
    assert net.num_rules == 1
    # an optimiser holding the parameter still steps after the edits
    net(torch.randn(5, 3, dtype=torch.float64)).sum().backward()
    opt.step()
    handle.remove()
    net.add_rules(torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64))
    assert len(events) == 3
    assert torch.equal(net.weight[-1], torch.zeros(4, 2, dtype=torch.float64))


def test_state_dict_across_rule_counts():
    big = random_net(u=7, seed=5)
    small = random_net(u=3, seed=6)
    weight = small.weight
    events = []
    small.register_resize_hook(lambda m, e: events.append(e))
    small.load_state_dict(big.state_dict())
    assert small.num_rules == 7 and small.weight is weight
    assert events and events[-1].kind == "load" and events[-1].new_num_rules == 7
    x = torch.randn(6, 3, dtype=torch.float64)
    assert torch.equal(small(x), big(x))
    # and back down
    smaller = random_net(u=1, seed=7)
    big.load_state_dict(smaller.state_dict())
    assert big.num_rules == 1 and torch.equal(big(x), smaller(x))
    # a tensor-only dict (e.g. from safetensors) loads too
    sd = {k: v for k, v in smaller.state_dict().items() if k != "_extra_state"}
    fresh = GFNN(3, 2, dtype=torch.float64)
    fresh.load_state_dict(sd)
    assert torch.equal(fresh(x), smaller(x))


def test_nested_module_loads_across_rule_counts():
    class Holder(torch.nn.Module):
        def __init__(self, u):
            super().__init__()
            self.net = random_net(u=u)

    a, b = Holder(5), Holder(2)
    b.load_state_dict(a.state_dict())
    assert b.net.num_rules == 5
    x = torch.randn(3, 3, dtype=torch.float64)
    assert torch.equal(a.net(x), b.net(x))


def _bad_states():
    good = random_net(u=3).state_dict()
    cases = {}

    def variant(name, **changes):
        sd = dict(good)
        sd.update(changes)
        cases[name] = sd

    variant("u differs", widths=good["widths"][:2])
    f64 = {"dtype": torch.float64}
    variant("wrong r", centers=torch.zeros(3, 4, **f64), widths=torch.ones(3, 4, **f64))
    variant("wrong s", weight=torch.zeros(3, 4, 3, dtype=torch.float64))
    variant("widths <= 0", widths=-good["widths"])
    variant("NaN", centers=good["centers"].clone().fill_(float("nan")))
    variant("newer version", _extra_state={"format_version": 99, "order": 1, "normalize": False})
    variant("order", _extra_state={"format_version": 1, "order": 0, "normalize": False})
    variant("corrupt extra", _extra_state="garbage")
    variant("integer tensor", centers=torch.zeros(3, 3, dtype=torch.long))
    variant("not a tensor", weight=[1, 2, 3])
    variant("scale shape", input_scale=torch.ones(2, dtype=torch.float64))
    variant("scale NaN", input_offset=torch.full((3,), float("nan"), dtype=torch.float64))
    variant("scale zero", input_scale=torch.zeros(3, dtype=torch.float64))
    return cases


@pytest.mark.parametrize("case", list(_bad_states()))
def test_rejects_inconsistent_state_and_stays_unchanged(case):
    sd = _bad_states()[case]
    net = random_net(u=2, seed=11)
    before = copy.deepcopy(net.state_dict())
    with pytest.raises(ValueError):
        net.load_state_dict(sd)
    after = net.state_dict()
    for k, v in before.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(after[k], v), k


def test_missing_key_raises_and_restores():
    net = random_net(u=2, seed=11)
    other = random_net(u=5).state_dict()
    del other["input_scale"]
    before = copy.deepcopy(net.state_dict())
    with pytest.raises(RuntimeError, match="input_scale"):
        net.load_state_dict(other)
    assert net.num_rules == 2
    assert torch.equal(net.centers, before["centers"]) and torch.equal(net.weight, before["weight"])


def test_deepcopy_and_to():
    net = random_net()
    net.register_resize_hook(lambda m, e: None)
    twin = copy.deepcopy(net)
    assert len(twin._resize_hooks) == 0
    x = torch.randn(3, 3, dtype=torch.float64)
    assert torch.equal(twin(x), net(x))
    f32 = twin.to(torch.float32)
    assert f32.centers.dtype == f32.weight.dtype == f32.input_scale.dtype == torch.float32
    torch.testing.assert_close(f32(x.float()), net(x).float())


def test_bad_inputs_raise_and_leave_model_unchanged():
    net = random_net()
    before = copy.deepcopy(net.state_dict())
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        net(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        net(torch.tensor(1.0, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN or inf"):
        net(torch.tensor([[0.0, float("inf"), 0.0]], dtype=torch.float64))
    with pytest.raises(TypeError, match="dtype"):
        net(torch.zeros(4, 3, dtype=torch.float32))
    with pytest.raises(TypeError, match="torch.Tensor"):
        net.firing([[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="> 0"):
        net.add_rules(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="shape"):
        net.add_rules(torch.zeros(2, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="shape"):
        net.add_rules(torch.zeros(1, 2, dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="shape"):
        net.add_rules(torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64),
                      torch.zeros(1, 3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        net.add_rules(torch.full((1, 3), float("nan"), dtype=torch.float64),
                      torch.ones(1, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="dtype"):
        net.add_rules(torch.zeros(1, 3), torch.ones(1, 3))
    with pytest.raises(ValueError, match="out of range"):
        net.remove_rules(10)
    with pytest.raises(ValueError, match="mask"):
        net.remove_rules(torch.tensor([True]))
    with pytest.raises(TypeError, match="integers"):
        net.remove_rules(torch.tensor([0.5]))
    after = net.state_dict()
    for k, v in before.items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(after[k], v), k


@pytest.mark.parametrize("args, kwargs, exc", [
    ((0, 1), {}, ValueError), ((1, 0), {}, ValueError), ((2, 1), {"order": 2}, ValueError),
    ((2, 1), {"dtype": torch.int64}, TypeError),
])
def test_constructor_validation(args, kwargs, exc):
    with pytest.raises(exc):
        GFNN(*args, **kwargs)


def test_extra_repr():
    assert "num_rules=4" in repr(random_net())


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile's CPU backend needs a C++ compiler")
def test_torch_compile_matches_eager():
    net = random_net(u=5, dtype=torch.float32)
    x = torch.randn(16, 3)
    eager = net(x)
    out = torch.compile(net)(x)  # an error here is a failure, not a skip
    torch.testing.assert_close(out, eager)


def test_copy_from_equals_load_state_dict_and_fires_load():
    g = torch.Generator().manual_seed(7)
    src = GFNN(3, 2, dtype=torch.float64)
    src.set_input_range([-2.0, 0.0, 1.0], [2.0, 5.0, 3.0])
    src.add_rules(torch.randn(4, 3, generator=g, dtype=torch.float64), torch.rand(4, 3, generator=g,
                  dtype=torch.float64) + 0.2, torch.randn(4, 4, 2, generator=g, dtype=torch.float64))
    dst, ref = GFNN(3, 2, dtype=torch.float64), GFNN(3, 2, dtype=torch.float64)
    ref.load_state_dict(src.state_dict())
    param = dst.weight
    events = []
    dst.register_resize_hook(lambda net, ev: events.append((ev.kind, ev.old_num_rules, ev.new_num_rules)))
    dst.copy_from(src)
    assert dst.weight is param and events == [("load", 0, 4)]
    for name, value in ref.state_dict().items():
        if isinstance(value, torch.Tensor):
            torch.testing.assert_close(dst.state_dict()[name], value, rtol=0, atol=0)
    x = torch.randn(5, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(dst(x), src(x), rtol=0, atol=0)
    src.weight.data.add_(1.0)  # a copy, not a view
    assert not torch.equal(dst.weight, src.weight)
    f32 = GFNN(3, 2)  # dtype follows the destination
    f32.copy_from(src)
    assert f32.centers.dtype == torch.float32 and f32.num_rules == 4
    for bad in (GFNN(3, 1), GFNN(2, 2), GFNN(3, 2, order=0), GFNN(3, 2, normalize=True), torch.zeros(3)):
        with pytest.raises(ValueError, match="copy_from"):
            dst.copy_from(bad)
    assert dst.num_rules == 4
