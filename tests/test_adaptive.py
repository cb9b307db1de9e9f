"""The adaptive law (eqs. 14-17): the projection bound is never broken, the cases of (17), batch equals
loop, the law's state follows rule edits, state_dict round trip, every raise."""

import copy
import shutil
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from afnc_torch.adaptive.kernels import (
    BOUNDARY_INWARD,
    BOUNDARY_PROJECTED,
    CLIPPED,
    INTERIOR,
    adaptive_law_rate,
    adaptive_law_step,
    projected_step,
    projected_step_factored,
)
from afnc_torch.adaptive.law import AdaptiveLaw
from afnc_torch.adaptive.lyapunov import companion_matrix, input_matrix, lyap
from afnc_torch.network.gfnn import GFNN


def assert_in_ball(W, bound):
    """||w_i|| <= bound_i for every column of W (..., N, s), exactly: in rational arithmetic (no rounding
    at all) and as torch.norm, torch.linalg.vector_norm and NumPy compute the norm (each in its own
    order of summation), in W's own dtype."""
    N, s = W.shape[-2], W.shape[-1]
    Wf = W.detach().double().reshape(-1, N, s)
    bf = bound.detach().double().reshape(-1, s)
    for Wb, bb in zip(Wf.tolist(), bf.tolist()):
        for i, b in enumerate(bb):
            excess = sum(Fraction(row[i]) ** 2 for row in Wb) - Fraction(b) ** 2
            assert excess <= 0, f"column {i}: ||w||^2 - bound^2 = {float(excess)}"
    for norm in (W.norm(dim=-2), torch.linalg.vector_norm(W, dim=-2),
                 torch.from_numpy(np.asarray(np.linalg.norm(W.detach().numpy(), axis=-2)))):
        assert bool((norm <= bound).all()), (norm - bound)


def assert_within_law_rounding(A, B, W, G, dt, case):
    """Two results A, B of eq. (17)'s step from (W, G, dt) agree to the rounding of the step's formulas."""
    eps = torch.finfo(W.dtype).eps
    Wd, Gd = W.double(), G.double()
    gam = (W.shape[-2] + 8) * eps
    wn2, wg = (Wd * Wd).sum(-2), (Wd * Gd).sum(-2)
    coef = torch.where(case == BOUNDARY_PROJECTED, wg / wn2.clamp_min(1e-300), torch.zeros_like(wg))
    terms = Wd.abs() + dt * Gd.abs() + dt * (coef.abs().unsqueeze(-2) * Wd.abs())
    pre = Wd + dt * (Gd - coef.unsqueeze(-2) * Wd)
    scale = (B.double().norm(dim=-2) / pre.norm(dim=-2).clamp_min(1e-300)).clamp_max(1.0).unsqueeze(-2)
    moved = 2 * gam * dt * coef.abs().unsqueeze(-2) * Wd.abs()  # coef's relative move times its term
    bound = scale * (4 * eps * terms + moved) + 2 * gam * B.double().abs()
    diff = (A.double() - B.double()).abs()
    tiny = torch.finfo(W.dtype).tiny
    assert bool((diff <= bound + tiny).all()), float(((diff - bound) / terms.clamp_min(tiny)).max())


def _PB(dtype=torch.float64):
    K = torch.tensor([[25.0, 0, 7, 0], [0, 25, 0, 7]], dtype=dtype)
    A = companion_matrix(K)
    P = lyap(A, torch.eye(4, dtype=dtype))
    return P @ input_matrix(torch.eye(2, dtype=dtype), 2)


def _net(u=3, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(6, 2, dtype=dtype)
    net.add_rules(
        torch.randn(u, 6, generator=g, dtype=dtype),
        torch.rand(u, 6, generator=g, dtype=dtype) + 0.5,
        torch.randn(u, 7, 2, generator=g, dtype=dtype),
    )
    return net


def test_rate_is_equation_14(dtype):
    g = torch.Generator().manual_seed(0)
    phi = torch.randn(21, generator=g, dtype=torch.float64).to(dtype)
    e = torch.randn(4, generator=g, dtype=torch.float64).to(dtype)
    PB = _PB(dtype)
    G = adaptive_law_rate(phi, e, PB, 7.0)
    for i in range(2):
        torch.testing.assert_close(G[:, i], 7.0 * phi * (e @ PB[:, i]))


def test_interior_step_is_euler():
    W = torch.full((5, 2), 0.1, dtype=torch.float64)
    bound = torch.tensor([10.0, 10.0], dtype=torch.float64)
    G = torch.ones(5, 2, dtype=torch.float64)
    res = projected_step(W, bound, G, 0.01)
    torch.testing.assert_close(res.weight, W + 0.01 * G)
    assert res.case.tolist() == [INTERIOR, INTERIOR]


def test_boundary_cases():
    # w on the sphere; one column pushed outward (projected: norm kept), one pushed inward (free)
    W = torch.tensor([[3.0, 3.0], [4.0, 4.0]], dtype=torch.float64)
    bound = torch.tensor([5.0, 5.0], dtype=torch.float64)
    G = torch.tensor([[1.0, -3.0], [0.0, -4.0]], dtype=torch.float64)
    res = projected_step(W, bound, G, 1e-3)
    assert res.case.tolist() == [BOUNDARY_PROJECTED, BOUNDARY_INWARD]
    n = res.weight.norm(dim=0)
    assert float(n[0]) <= 5.0
    assert float(n[0]) > 5.0 - 1e-6  # tangent move: stays on the sphere to O(dt^2)
    torch.testing.assert_close(res.weight[:, 1], W[:, 1] + 1e-3 * G[:, 1])
    # the tangential rate of (17): (I - w w^T / |w|^2) g
    w, g = W[:, 0], G[:, 0]
    tang = g - (w @ g) / (w @ w) * w
    direction = (res.weight[:, 0] - w) / 1e-3
    assert float((direction - tang).norm()) < 1e-3
    # from the interior across the boundary: clipped onto it
    res = projected_step(
        torch.tensor([[4.9], [0.0]], dtype=torch.float64),
        torch.tensor([5.0], dtype=torch.float64),
        torch.tensor([[100.0], [0.0]], dtype=torch.float64),
        1.0,
    )
    assert res.case.tolist() == [CLIPPED]
    assert float(res.weight.norm()) <= 5.0


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 30),
    s=st.integers(1, 3),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(1e-3, 1e6),
    dt=st.floats(1e-6, 10.0),
    kappa=st.floats(1e-3, 1e6),
    on_boundary=st.booleans(),
    zero_bound=st.booleans(),
    f32=st.booleans(),
)
# cases that once broke the bound by one ulp after a boundary-projected step (float64 +4.4e-16; float32
# +0.25 and +0.5 at norms of ~1e6 and ~4e6), before the radial guard of adaptive._ball_guard
@example(n=3, s=1, seed=0, scale=1.0, dt=1e-6, kappa=0.125, on_boundary=True, zero_bound=False, f32=False)
@example(n=10, s=2, seed=8, scale=1e6, dt=1e-3, kappa=1.0, on_boundary=True, zero_bound=False, f32=True)
@example(n=30, s=2, seed=30, scale=1e6, dt=1e-3, kappa=1.0, on_boundary=True, zero_bound=False, f32=True)
@example(n=30, s=2, seed=31, scale=1e3, dt=1e-3, kappa=1.0, on_boundary=True, zero_bound=False, f32=True)
def test_projection_bound_never_broken(n, s, seed, scale, dt, kappa, on_boundary, zero_bound, f32):
    dtype = torch.float32 if f32 else torch.float64
    g = torch.Generator().manual_seed(seed)
    W = (torch.randn(n, s, generator=g, dtype=torch.float64) * scale).to(dtype)
    norms = W.norm(dim=0)
    if zero_bound:
        bound = torch.zeros(s, dtype=dtype)
        W = torch.zeros_like(W)
    elif on_boundary:
        bound = norms.clone()
    else:
        bound = norms * (1 + torch.rand(s, generator=g, dtype=torch.float64).to(dtype))
    phi = (torch.randn(n, generator=g, dtype=torch.float64) * scale).to(dtype)
    e = torch.randn(4, generator=g, dtype=torch.float64).to(dtype)
    PB = torch.randn(4, s, generator=g, dtype=torch.float64).to(dtype)
    for _ in range(3):
        res = adaptive_law_step(W, bound, phi, e, PB, kappa, dt)
        assert bool(torch.isfinite(res.weight).all())
        assert_in_ball(res.weight, bound)
        W = res.weight


def test_batch_equals_loop(dtype):
    g = torch.Generator().manual_seed(3)
    B, N, s = 4, 14, 2
    W = torch.randn(B, N, s, generator=g, dtype=torch.float64).to(dtype)
    bound = W.norm(dim=-2) * torch.tensor([[1.0], [1.0], [1.2], [3.0]], dtype=dtype)
    phi = torch.randn(B, N, generator=g, dtype=torch.float64).to(dtype)
    e = torch.randn(B, 4, generator=g, dtype=torch.float64).to(dtype)
    PB = _PB(dtype)
    kappa = torch.tensor([1.0, 10.0, 100.0, 1000.0], dtype=dtype)
    res = adaptive_law_step(W, bound, phi, e, PB, kappa, 0.01)
    for b in range(B):
        one = adaptive_law_step(W[b], bound[b], phi[b], e[b], PB, float(kappa[b]), 0.01)
        torch.testing.assert_close(res.weight[b], one.weight)
        assert res.case[b].tolist() == one.case.tolist()


def _factored_case(seed, batch, dtype=torch.float64):
    """W, bound, Phi, R, dt with every case of (17) among the columns: interior (small steps), a step
    from the interior that crosses the sphere (large ones), columns on the sphere pushed out and in,
    and zero radii with zero weights."""
    g = torch.Generator().manual_seed(seed)
    N, s, L = 3 + seed % 11, 1 + seed % 4, 1 + seed % 10
    scale = 10.0 ** float(torch.randint(-2, 3, (), generator=g))

    def randn(*shape):
        return torch.randn(*batch, *shape, generator=g, dtype=torch.float64) * scale

    W = randn(N, s)
    phi = randn(L, N) / scale
    R = randn(L, s) / scale * 10.0 ** float(torch.randint(-3, 2, (), generator=g))
    kind = torch.randint(0, 4, (*batch, s), generator=g)  # 0 on the sphere, 1 inside, 2 far inside, 3 zero
    margin = torch.where(kind == 0, 1.0, torch.where(kind == 1, 1.05, 3.0)).to(torch.float64)
    bound = W.norm(dim=-2) * margin
    W = W.masked_fill((kind == 3).unsqueeze(-2), 0.0)
    bound = bound.masked_fill(kind == 3, 0.0)
    dt = 10.0 ** float(torch.randint(-3, 1, (), generator=g))
    return W.to(dtype), bound.to(dtype), phi.to(dtype), R.to(dtype), dt


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_factored_step_equals_generic(batch):
    """projected_step_factored(W, bound, Phi, R) is projected_step(W, bound, Phi^T R) to rounding,
    over a seeded sweep of sizes, scales and step lengths covering every case of (17)."""
    seen = set()
    for seed in range(60):
        W, bound, phi, R, dt = _factored_case(seed, batch)
        ref = projected_step(W, bound, phi.mT @ R, dt)
        seen.update(ref.case.flatten().tolist())
        variants = [
            projected_step_factored(W, bound, phi, R, dt),
            projected_step_factored(W, bound, phi, R, dt, ff=phi @ W, norm2=(W * W).sum(-2),
                                    gram=phi @ phi.mT),
            projected_step_factored(W.clone(), bound, phi, R, torch.tensor(dt, dtype=W.dtype)),
        ]
        Wc = W.clone()
        variants.append(projected_step_factored(Wc, bound, phi, R, dt, ff=phi @ W, out=Wc))  # in place
        assert variants[-1].weight.data_ptr() == Wc.data_ptr()
        tol = dict(rtol=1e-12, atol=1e-13 * float(bound.max().clamp_min(1e-300)))
        for res in variants:
            torch.testing.assert_close(res.weight, ref.weight, **tol)
            assert torch.equal(res.case, ref.case), (seed, res.case, ref.case)
            torch.testing.assert_close(res.norm2, (res.weight * res.weight).sum(-2), rtol=1e-12, atol=1e-300)
            assert_in_ball(res.weight, bound)
    assert seen == {INTERIOR, BOUNDARY_INWARD, BOUNDARY_PROJECTED, CLIPPED}


def test_factored_step_tensor_dt_float32_and_raises():
    W, bound, phi, R, _ = _factored_case(5, (4,))
    dt = torch.tensor([1e-3, 1e-2, 1e-1, 1.0], dtype=torch.float64)
    ref = projected_step(W, bound, phi.mT @ R, dt)
    res = projected_step_factored(W, bound, phi, R, dt)
    torch.testing.assert_close(res.weight, ref.weight, rtol=1e-12, atol=1e-12)
    assert torch.equal(res.case, ref.case)
    # float32: the same to float32 rounding, and the ball holds
    args32 = [x.float() for x in (W, bound, phi, R)]
    res32 = projected_step_factored(*args32, dt.float())
    torch.testing.assert_close(res32.weight.double(), ref.weight, rtol=1e-4, atol=1e-4 * float(bound.max()))
    assert_in_ball(res32.weight, args32[1])
    with pytest.raises(ValueError, match="at least two"):
        projected_step_factored(W[0, :, 0], bound[0], phi[0], R[0], 0.1)
    with pytest.raises(ValueError, match="phi must be"):
        projected_step_factored(W, bound, phi[..., :-1], R, 0.1)
    with pytest.raises(ValueError, match="phi must be"):
        projected_step_factored(W, bound, phi, R[..., :-1, :], 0.1)
    with pytest.raises(ValueError, match="ff must be"):
        projected_step_factored(W, bound, phi, R, 0.1, ff=R[..., :-1, :])
    before = W.clone()
    with pytest.raises(ValueError, match="out must"):
        projected_step_factored(W, bound, phi, R, 0.1, out=W[:1])
    assert torch.equal(W, before)


def test_optimizer_matches_kernel_and_holds_bound():
    net = _net()
    PB = _PB()
    law = AdaptiveLaw(net, kappa=50.0, PB=PB)
    law.reset_bounds()
    bound0 = net.weight.detach().flatten(0, 1).norm(dim=0)
    torch.testing.assert_close(law.bounds(), bound0)
    g = torch.Generator().manual_seed(1)
    for _ in range(50):
        phi = torch.randn(21, generator=g, dtype=torch.float64)
        e = torch.randn(4, generator=g, dtype=torch.float64)
        W = net.weight.detach().flatten(0, 1).clone()
        expect = adaptive_law_step(W, law.bounds(), phi, e, PB, 50.0, 0.01).weight
        law.step(phi, e, 0.01)
        torch.testing.assert_close(net.weight.detach().flatten(0, 1), expect)
        assert bool((net.weight.detach().flatten(0, 1).norm(dim=0) <= bound0).all())
    counts = law.state[net.weight]["case_counts"]
    assert int(counts.sum()) == 100 and law.state[net.weight]["step"] == 50


def test_margin_and_lazy_reset():
    net = _net()
    law = AdaptiveLaw(net, kappa=1.0, PB=_PB(), margin=2.0)
    law.step(torch.zeros(21, dtype=torch.float64), torch.zeros(4, dtype=torch.float64), 0.1)  # records W(0)
    torch.testing.assert_close(law.bounds(), 2.0 * net.weight.detach().flatten(0, 1).norm(dim=0))


def test_state_follows_rule_edits():
    net = _net(u=3)
    law = AdaptiveLaw(net, kappa=1.0, PB=_PB(), margin=1.5)
    law.reset_bounds()
    b0 = law.bounds().clone()
    w0 = law.state[net.weight]["w0"].clone()
    new = torch.randn(2, 7, 2, dtype=torch.float64)
    net.add_rules(torch.zeros(2, 6, dtype=torch.float64), torch.ones(2, 6, dtype=torch.float64), new)
    st_ = law.state[net.weight]
    assert st_["w0"].shape == (5, 7, 2)
    torch.testing.assert_close(st_["w0"][:3], w0)
    torch.testing.assert_close(st_["w0"][3:], new)
    torch.testing.assert_close(law.bounds(), (b0**2 + 1.5**2 * new.square().sum((0, 1))).sqrt())
    # the current W is still inside the ball, and a step works on the new shape
    assert bool((net.weight.detach().flatten(0, 1).norm(dim=0) <= law.bounds()).all())
    law.step(torch.ones(35, dtype=torch.float64), torch.ones(4, dtype=torch.float64), 0.01)
    b1 = law.bounds().clone()
    net.remove_rules([0, 3])
    assert st_["w0"].shape == (3, 7, 2)
    torch.testing.assert_close(st_["w0"], torch.cat([w0[1:3], new[1:]]))
    torch.testing.assert_close(law.bounds(), b1)  # removing rows cannot leave the ball
    law.step(torch.ones(21, dtype=torch.float64), torch.ones(4, dtype=torch.float64), 0.01)
    # a load replaces every rule: the bounds are re-recorded
    other = _net(u=4, seed=5)
    net.load_state_dict(other.state_dict())
    torch.testing.assert_close(law.bounds(), 1.5 * other.weight.detach().flatten(0, 1).norm(dim=0))


def test_state_dict_round_trip_identical_next_step():
    net = _net()
    law = AdaptiveLaw(net, kappa=30.0, PB=_PB(), margin=1.2)
    law.reset_bounds()
    g = torch.Generator().manual_seed(2)
    for _ in range(5):
        law.step(
            torch.randn(21, generator=g, dtype=torch.float64),
            torch.randn(4, generator=g, dtype=torch.float64),
            0.05,
        )
    sd = law.state_dict()
    net2 = copy.deepcopy(net)
    law2 = AdaptiveLaw(net2, kappa=1.0, PB=torch.zeros(4, 2, dtype=torch.float64))
    law2.load_state_dict(sd)
    assert law2.state[net2.weight]["case_counts"].dtype == torch.long
    phi, e = (
        torch.randn(21, generator=g, dtype=torch.float64),
        torch.randn(4, generator=g, dtype=torch.float64),
    )
    law.step(phi, e, 0.05)
    law2.step(phi, e, 0.05)
    torch.testing.assert_close(net.weight, net2.weight, rtol=0, atol=0)
    # a state saved for another rule count is refused
    net3 = _net(u=2)
    law3 = AdaptiveLaw(net3, kappa=1.0, PB=_PB())
    with pytest.raises(ValueError, match="w0"):
        law3.load_state_dict(sd)


def test_raises():
    net = _net()
    PB = _PB()
    with pytest.raises(ValueError, match="kappa"):
        AdaptiveLaw(net, kappa=0.0, PB=PB)
    with pytest.raises(TypeError, match="kappa"):
        AdaptiveLaw(net, kappa="1", PB=PB)
    with pytest.raises(ValueError, match="finite"):
        AdaptiveLaw(net, kappa=float("nan"), PB=PB)
    with pytest.raises(ValueError, match="margin"):
        AdaptiveLaw(net, kappa=1.0, PB=PB, margin=0.5)
    with pytest.raises(TypeError):
        AdaptiveLaw(net.weight, kappa=1.0, PB=PB)
    with pytest.raises(TypeError):
        AdaptiveLaw(torch.nn.Linear(2, 2), kappa=1.0, PB=PB)
    with pytest.raises(ValueError, match="u, p, s"):
        AdaptiveLaw([torch.nn.Parameter(torch.zeros(3, 2))], kappa=1.0, PB=PB)
    with pytest.raises(TypeError, match="PB"):
        AdaptiveLaw(net, kappa=1.0, PB=[[1.0]])
    with pytest.raises(ValueError, match="PB"):
        AdaptiveLaw(net, kappa=1.0, PB=torch.zeros(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="columns"):
        AdaptiveLaw(net, kappa=1.0, PB=torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        AdaptiveLaw(net, kappa=1.0, PB=torch.full((4, 2), float("nan"), dtype=torch.float64))
    law = AdaptiveLaw(net, kappa=1.0, PB=PB)
    with pytest.raises(ValueError, match="no bounds"):
        law.bounds()
    before = net.weight.detach().clone()
    with pytest.raises(ValueError, match="regressor"):
        law.step(torch.zeros(5, dtype=torch.float64), torch.zeros(4, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match="error"):
        law.step(torch.zeros(21, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match="NaN"):
        law.step(
            torch.full((21,), float("nan"), dtype=torch.float64), torch.zeros(4, dtype=torch.float64), 0.1
        )
    with pytest.raises(TypeError):
        law.step([0.0] * 21, torch.zeros(4, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match="dt"):
        law.step(torch.zeros(21, dtype=torch.float64), torch.zeros(4, dtype=torch.float64), -1.0)
    with pytest.raises(ValueError, match="rate"):
        law.step(None, None, 0.1, rate=torch.zeros(3, 2, dtype=torch.float64))
    torch.testing.assert_close(net.weight.detach(), before)  # failed calls change nothing
    other = _net()
    with pytest.raises(ValueError, match="not a parameter"):
        law.attach(other)
    # a law not attached to the network cannot follow its edits: a clear error on the next step
    lone = _net()
    law2 = AdaptiveLaw([lone.weight], kappa=1.0, PB=PB)
    law2.reset_bounds()
    lone.add_rules(torch.zeros(1, 6, dtype=torch.float64), torch.ones(1, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="attach"):
        law2.step(torch.zeros(28, dtype=torch.float64), torch.zeros(4, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match="unknown parameter"):
        law2.load_state_dict({"state": {5: {}}, "param_groups": law2.state_dict()["param_groups"]})


def _compiler_available() -> bool:
    """torch.compile's CPU backend (inductor) needs a C++ compiler; the project's machines have one."""
    return shutil.which("c++") is not None or shutil.which("g++") is not None


@pytest.mark.skipif(not _compiler_available(), reason="torch.compile's CPU backend needs a C++ compiler")
def test_factored_step_compiled_matches_eager():
    W, bound, phi, R, dt = _factored_case(7, ())
    ref = projected_step_factored(W, bound, phi, R, dt)
    res = projected_step_factored(W, bound, phi, R, dt, compiled=True)  # an error here is a failure
    torch.testing.assert_close(res.weight, ref.weight, rtol=1e-12, atol=1e-12 * float(bound.max()))
    assert torch.equal(res.case, ref.case)
    torch.testing.assert_close(res.norm2, ref.norm2, rtol=1e-12, atol=0)
    assert_in_ball(res.weight, bound)
    # on the sphere, pushed outward (the case that once ended an ulp outside), float32 and float64
    for dtype in (torch.float64, torch.float32):
        g = torch.Generator().manual_seed(8)
        W = (torch.randn(10, 2, generator=g, dtype=torch.float64) * 1e6).to(dtype)
        phi = torch.randn(5, 10, generator=g, dtype=torch.float64).to(dtype)
        R = (torch.randn(5, 2, generator=g, dtype=torch.float64) * 1e6).to(dtype)
        bound = W.norm(dim=0)
        res = projected_step_factored(W, bound, phi, R, 1e-3, compiled=True)
        ref = projected_step_factored(W, bound, phi, R, 1e-3)
        assert torch.equal(res.case, ref.case)
        assert_in_ball(res.weight, bound)


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 40),
    s=st.integers(1, 3),
    L=st.integers(1, 12),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(1e-3, 1e6),
    dt=st.floats(1e-6, 10.0),
    on_boundary=st.booleans(),
    f32=st.booleans(),
)
@example(n=3, s=1, L=1, seed=0, scale=1.0, dt=1e-6, on_boundary=True, f32=False)
@example(n=10, s=2, L=5, seed=8, scale=1e6, dt=1e-3, on_boundary=True, f32=True)
def test_factored_step_holds_the_bound_exactly(n, s, L, seed, scale, dt, on_boundary, f32):
    """The factored kernel (the batched evaluator's law) keeps ||w_i|| <= bound_i exactly, step after
    step, although its ||w_new||^2 comes from factors whose terms may cancel."""
    dtype = torch.float32 if f32 else torch.float64
    g = torch.Generator().manual_seed(seed)
    W = (torch.randn(n, s, generator=g, dtype=torch.float64) * scale).to(dtype)
    bound = W.norm(dim=0) * (1.0 if on_boundary else 1.5)
    phi = torch.randn(L, n, generator=g, dtype=torch.float64).to(dtype)
    R = (torch.randn(L, s, generator=g, dtype=torch.float64) * scale).to(dtype)
    norm2 = None
    for _ in range(3):
        res = projected_step_factored(W, bound, phi, R, dt, norm2=norm2)
        assert bool(torch.isfinite(res.weight).all())
        assert_in_ball(res.weight, bound)
        W, norm2 = res.weight, res.norm2


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 40),
    s=st.integers(1, 3),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(1e-3, 1e6),
    dt=st.floats(1e-6, 10.0),
    on_boundary=st.booleans(),
    zero_bound=st.booleans(),
    f32=st.booleans(),
)
@example(n=3, s=1, seed=0, scale=1.0, dt=1e-6, on_boundary=True, zero_bound=False, f32=False)
@example(n=10, s=2, seed=8, scale=1e6, dt=1e-3, on_boundary=True, zero_bound=False, f32=True)
@example(n=30, s=2, seed=30, scale=1e6, dt=1e-3, on_boundary=True, zero_bound=False, f32=True)
def test_numpy_kernel_equals_torch_kernel_and_holds_the_bound(n, s, seed, scale, dt, on_boundary, zero_bound,
                                                              f32):
    """AdaptiveLaw.step on CPU runs eq. (17) in NumPy: the same cases and weights as projected_step."""
    from afnc_torch.adaptive.kernels import _projected_step_numpy

    dtype = torch.float32 if f32 else torch.float64
    g = torch.Generator().manual_seed(seed)
    W = (torch.randn(n, s, generator=g, dtype=torch.float64) * scale).to(dtype)
    if zero_bound:
        bound, W = torch.zeros(s, dtype=dtype), torch.zeros_like(W)
    elif on_boundary:
        bound = W.norm(dim=0)
    else:
        bound = W.norm(dim=0) * (1 + torch.rand(s, generator=g, dtype=torch.float64).to(dtype))
    G = (torch.randn(n, s, generator=g, dtype=torch.float64) * scale).to(dtype)
    for _ in range(3):
        ref = projected_step(W, bound, G, dt)
        W_np, cases = _projected_step_numpy(W.numpy(), bound.numpy(), G.numpy(), dt)
        W_new = torch.from_numpy(W_np)
        assert W_new.dtype == dtype and cases == ref.case.tolist()
        # a few ulp: the kernels share every formula and differ only in the order of the column sums
        # ||w||^2, w^T g, ||w_new||^2 (each <= gamma = (N + 8) eps relative), which move coef by 2 gamma and
        # the radial scale by gamma; elementwise, |dW| <= a few eps of the terms of W + dt (G - coef W),
        # plus those relative moves
        assert_within_law_rounding(W_new, ref.weight, W, G, dt, ref.case)
        assert_in_ball(W_new, bound)
        assert_in_ball(ref.weight, bound)
        W = W_new


def test_law_takes_the_torch_kernel_off_numpy(monkeypatch):
    """Tensors NumPy cannot take (here: requires_grad rates) go through projected_step, same result."""
    import afnc_torch.adaptive.kernels as adaptive

    nets = [_net(seed=4), _net(seed=4)]
    laws = [AdaptiveLaw(net, kappa=5.0, PB=_PB()) for net in nets]
    for law in laws:
        law.reset_bounds()
    rate = torch.randn(21, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    laws[0].step(None, None, 0.01, rate=rate)
    monkeypatch.setattr(adaptive, "_numpy_ok", lambda *a: False)
    laws[1].step(None, None, 0.01, rate=rate)
    torch.testing.assert_close(nets[0].weight, nets[1].weight, rtol=1e-13, atol=1e-13)
    for law, net in zip(laws, nets):
        assert law.state[net.weight]["case_counts"].sum().item() == 2


# ---------------------------------------------------------------- the Optimizer contract (issue 24)
def test_step_with_closure_or_stored_inputs_equals_the_direct_call_bit_for_bit():
    """AdaptiveLaw honours torch.optim's contract: step() after set_inputs, and step(closure) with the
    closure returning the inputs, take the very step of step(regressor, error, dt); the closure is called
    once per step, the stored inputs are used once."""
    PB = _PB()
    nets = [_net() for _ in range(4)]
    laws = [AdaptiveLaw(n, kappa=50.0, PB=PB) for n in nets]
    g = torch.Generator().manual_seed(9)
    calls = []
    for k in range(30):
        phi = torch.randn(21, generator=g, dtype=torch.float64)
        e = torch.randn(4, generator=g, dtype=torch.float64) * (1 + 5 * (k % 3))
        cases = [laws[0].step(phi, e, 0.01)]
        laws[1].set_inputs(phi, e, 0.01)
        cases.append(laws[1].step())
        cases.append(laws[2].step(lambda k=k, phi=phi, e=e: (calls.append(k), (phi, e, 0.01))[1]))
        cases.append(laws[3].step(lambda phi=phi, e=e: {"regressor": phi, "error": e, "dt": 0.01}))
        assert all(torch.equal(c, cases[0]) for c in cases)
        assert all(torch.equal(n.weight, nets[0].weight) for n in nets[1:])
    assert calls == list(range(30))
    assert all(torch.equal(law.state[n.weight]["case_counts"], laws[0].state[nets[0].weight]["case_counts"])
               for law, n in zip(laws, nets))
    assert isinstance(laws[0], torch.optim.Optimizer)
    with pytest.raises(RuntimeError, match="set_inputs"):  # the stored inputs were used once
        laws[1].step()


def test_step_refuses_bad_closures_and_mixed_forms():
    net, PB = _net(), _PB()
    law = AdaptiveLaw(net, kappa=1.0, PB=PB)
    phi, e = torch.zeros(21, dtype=torch.float64), torch.zeros(4, dtype=torch.float64)
    before = net.weight.detach().clone()
    with pytest.raises(RuntimeError, match="no inputs"):
        law.step()
    with pytest.raises(TypeError, match="closure must return"):
        law.step(lambda: 1.0)
    with pytest.raises(TypeError, match="'dt'"):
        law.step(lambda: {"regressor": phi, "error": e})
    with pytest.raises(TypeError, match="no other arguments"):
        law.step(lambda: (phi, e, 0.1), e)
    with pytest.raises(TypeError, match="needs dt"):
        law.step(phi, e)
    assert torch.equal(net.weight.detach(), before)


def test_error_of_another_dtype_is_named():
    net, PB = _net(), _PB()
    law = AdaptiveLaw(net, kappa=1.0, PB=PB)
    before = net.weight.detach().clone()
    with pytest.raises(TypeError, match=r"error has dtype torch.float32 but the law's PB is torch.float64"):
        law.step(torch.zeros(21, dtype=torch.float64), torch.zeros(4, dtype=torch.float32), 0.1)
    assert torch.equal(net.weight.detach(), before) and not law.state[net.weight]
