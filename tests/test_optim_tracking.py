"""GFNN.track_optimizer: optimiser state that survives rule edits (issue 12, deliverable 2)."""

import copy

import pytest
import torch

from afnc_torch import GFNN

F64 = torch.float64

# (optimiser class, hyper-parameters, initial value of each state entry shaped like the parameter): the
# reference below builds the remapped state from this table, independently of the library
OPTIMIZERS = [
    (torch.optim.Adam, {"lr": 0.02}, {"exp_avg": 0.0, "exp_avg_sq": 0.0}),
    (torch.optim.AdamW, {"lr": 0.02, "amsgrad": True, "weight_decay": 0.1},
     {"exp_avg": 0.0, "exp_avg_sq": 0.0, "max_exp_avg_sq": 0.0}),
    (torch.optim.SGD, {"lr": 0.01, "momentum": 0.9}, {"momentum_buffer": 0.0}),
    (torch.optim.RMSprop, {"lr": 0.005, "momentum": 0.5, "centered": True},
     {"square_avg": 0.0, "momentum_buffer": 0.0, "grad_avg": 0.0}),
    (torch.optim.Adagrad, {"lr": 0.05, "initial_accumulator_value": 0.3}, {"sum": 0.3}),
    # Rprop: ``prev`` starts at zeros, ``step_size`` at lr (torch.optim.Rprop's _init_group); ``step`` is a
    # scalar per tensor and stays
    (torch.optim.Rprop, {"lr": 0.01}, {"prev": 0.0, "step_size": 0.01}),
]
IDS = ["Adam", "AdamW-amsgrad", "SGD-momentum", "RMSprop", "Adagrad", "Rprop"]


def _net(u=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(2, 1, dtype=F64)
    net.add_rules(torch.rand(u, 2, generator=g, dtype=F64) * 2 - 1,
                  0.4 + torch.rand(u, 2, generator=g, dtype=F64),
                  torch.randn(u, 3, 1, generator=g, dtype=F64) * 0.1)
    return net


def _data(seed=1):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(64, 2, generator=g, dtype=F64) * 2 - 1
    return x, torch.sin(2 * x[:, :1]) * torch.cos(2 * x[:, 1:])


def _train(net, opt, x, y, steps):
    for _ in range(steps):
        opt.zero_grad()
        (net(x) - y).square().mean().backward()
        opt.step()


def _expected_state(old_state, keep, added, init):
    """The remapped state, built by hand: surviving rows, then ``added`` rows of the initial value."""
    out = {}
    for key, v in old_state.items():
        if key in init:
            v = v[keep]
            v = torch.cat([v, v.new_full((added,) + tuple(v.shape[1:]), init[key])])
        out[key] = v.clone()
    return out


@pytest.mark.parametrize("cls, hp, init", OPTIMIZERS, ids=IDS)
def test_training_on_after_rule_edits_equals_a_fresh_optimizer_given_the_remapped_state(cls, hp, init):
    x, y = _data()
    net = _net()
    opt = cls(net.parameters(), **hp)
    net.track_optimizer(opt)
    _train(net, opt, x, y, 5)
    old = {name: {k: (v.clone() if torch.is_tensor(v) else v) for k, v in opt.state[p].items()}
           for name, p in net.named_parameters()}
    # remove rule 1, then add two rules
    net.remove_rules([1])
    keep = torch.tensor([True, False, True])
    g = torch.Generator().manual_seed(5)
    net.add_rules(torch.rand(2, 2, generator=g, dtype=F64), 0.5 + torch.rand(2, 2, generator=g, dtype=F64))
    for name, p in net.named_parameters():
        want = _expected_state(old[name], keep, 2, init)
        got = opt.state[p]
        assert set(got) == set(want)
        for k in want:
            assert torch.equal(torch.as_tensor(got[k]), torch.as_tensor(want[k])), (name, k)
    # the reference: a copy of the edited network with a freshly built optimiser given that state
    twin = copy.deepcopy(net)
    opt2 = cls(twin.parameters(), **hp)
    sd = opt2.state_dict()
    sd["state"] = {i: _expected_state(old[name], keep, 2, init) for i, (name, _) in
                   enumerate(net.named_parameters())}
    opt2.load_state_dict(sd)
    _train(net, opt, x, y, 5)
    _train(twin, opt2, x, y, 5)
    for a, b in zip(net.parameters(), twin.parameters()):
        assert torch.equal(a, b)
    assert torch.equal(net.widths, twin.widths)


@pytest.mark.parametrize("cls, hp, init", OPTIMIZERS, ids=IDS)
def test_a_shape_changing_load_restarts_every_row(cls, hp, init):
    x, y = _data()
    net = _net()
    opt = cls(net.parameters(), **hp)
    net.track_optimizer(opt)
    _train(net, opt, x, y, 3)
    same = _net(u=3, seed=4)
    before = {k: v.clone() for k, v in opt.state[net.weight].items() if torch.is_tensor(v)}
    net.load_state_dict(same.state_dict())  # same rule count: the state stays
    for k, v in before.items():
        assert torch.equal(opt.state[net.weight][k], v)
    net.load_state_dict(_net(u=5, seed=3).state_dict())
    for name, p in net.named_parameters():
        for k, v0 in init.items():
            assert torch.equal(opt.state[p][k], torch.full_like(p, v0)), (name, k)
    _train(net, opt, x, y, 2)  # and it steps


@pytest.mark.parametrize("cls, hp, init", OPTIMIZERS, ids=IDS)
def test_copy_from_remaps_a_tracked_optimizer(cls, hp, init):
    """``copy_from`` a network of another rule count is a load: every row of the tracked state restarts at
    the optimiser's initial value (as a fresh optimiser's state), the scalars stay, and training goes on; a
    copy of the same rule count keeps the state as it is."""
    x, y = _data()
    net = _net()
    opt = cls(net.parameters(), **hp)
    net.track_optimizer(opt)
    _train(net, opt, x, y, 3)
    before = {k: v.clone() for k, v in opt.state[net.weight].items()}
    net.copy_from(_net(u=3, seed=4))
    for k, v in before.items():
        assert torch.equal(opt.state[net.weight][k], v), k
    net.copy_from(_net(u=5, seed=3))
    assert net.num_rules == 5
    for name, p in net.named_parameters():
        assert set(opt.state[p]) == set(before)
        for k, v0 in init.items():
            assert torch.equal(opt.state[p][k], torch.full_like(p, v0)), (name, k)
        for k in set(before) - set(init):  # the scalars (step)
            assert torch.equal(torch.as_tensor(opt.state[p][k]), torch.as_tensor(before[k])), (name, k)
    _train(net, opt, x, y, 2)  # and it steps
    assert all(bool(torch.isfinite(p).all()) for p in net.parameters())


def test_an_untracked_optimizer_gets_an_error_naming_track_optimizer():
    x, y = _data()
    net = _net()
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    _train(net, opt, x, y, 2)
    net.add_rules(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    opt.zero_grad()
    (net(x) - y).square().mean().backward()
    with pytest.raises(RuntimeError, match=r"track_optimizer"):
        opt.step()
    # an optimiser built after the edit, or one that never stepped before it, is fine
    fresh = torch.optim.SGD(net.parameters(), lr=0.01, momentum=0.9)
    fresh.step()
    never = torch.optim.Adam(net.parameters(), lr=0.01)
    net.remove_rules([0])
    (net(x) - y).square().mean().backward()
    never.step()


def test_tracking_handles_errors_and_removal():
    net, other = _net(), _net()
    with pytest.raises(TypeError, match="Optimizer"):
        net.track_optimizer([net.weight])
    with pytest.raises(ValueError, match="none of this network"):
        net.track_optimizer(torch.optim.SGD(other.parameters(), lr=0.1))
    x, y = _data()
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    handle = net.track_optimizer(opt)
    assert net.track_optimizer(opt) is handle  # tracked once
    _train(net, opt, x, y, 1)
    handle.remove()
    net.add_rules(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    assert opt.state[net.weight]["exp_avg"].shape[0] == 3  # no longer remapped


def test_a_rejected_load_leaves_the_tracked_state_unchanged():
    x, y = _data()
    net = _net()
    opt = torch.optim.Adam(net.parameters(), lr=0.01)
    net.track_optimizer(opt)
    _train(net, opt, x, y, 2)
    before = {k: v.clone() for k, v in opt.state[net.centers].items()}
    bad = _net(u=5).state_dict()
    bad["unexpected"] = torch.zeros(1)
    with pytest.raises(RuntimeError):
        net.load_state_dict(bad)
    assert net.num_rules == 3
    for k, v in before.items():
        assert torch.equal(opt.state[net.centers][k], v)
    _train(net, opt, x, y, 1)


def test_the_adaptive_law_follows_edits_itself_and_is_not_checked():
    """AdaptiveLaw (an Optimizer) resizes its own state on rule edits: its public step, hooks included,
    runs after an edit without track_optimizer."""
    from afnc_torch.adaptive.law import AdaptiveLaw

    net = _net()
    law = AdaptiveLaw(net, kappa=10.0, PB=torch.ones(2, 1, dtype=F64), margin=2.0)
    law.reset_bounds()
    net.add_rules(torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    assert law.state[net.weight]["w0"].shape == net.weight.shape
    x = torch.tensor([[0.1, 0.2]], dtype=F64)
    law.step(net.regressor(x)[0].detach(), torch.tensor([0.01, 0.02], dtype=F64), 1e-3)
