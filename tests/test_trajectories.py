"""Tests for the desired trajectories, excitation signals and the disturbance (paper sec. 5)."""

import math

import pytest
import torch
from torch.testing import assert_close

from afnc_torch.trajectories import Disturbance, EllipseTrajectory, SumOfSines

from .conftest import tol


def test_ellipse_is_the_papers_trajectory(dtype):
    traj = EllipseTrajectory()
    t = torch.linspace(0, 2, 41, dtype=dtype)
    q, qd, qdd = traj(t)
    w = 2 * math.pi
    expect_q = torch.stack([1.5 * torch.sin(w * t), 0.7 * torch.cos(w * t)], -1)
    expect_qd = torch.stack([1.5 * w * torch.cos(w * t), -0.7 * w * torch.sin(w * t)], -1)
    expect_qdd = -(w**2) * expect_q
    rtol, atol = tol(dtype)
    assert_close(q, expect_q, rtol=rtol, atol=10 * atol)
    assert_close(qd, expect_qd, rtol=rtol, atol=100 * atol)
    assert_close(qdd, expect_qdd, rtol=rtol, atol=1000 * atol)
    qddd = traj.derivatives(t, order=3)[3]
    assert_close(qddd, -(w**2) * expect_qd, rtol=rtol, atol=1e4 * atol)
    assert q.dtype == dtype and q.shape == (41, 2)
    # a float time gives (m,)
    assert_close(traj(0.25)[0], torch.tensor([1.5, 0.0], dtype=torch.float64), rtol=0, atol=1e-15)


def test_derivatives_equal_autograd():
    traj = SumOfSines.random(4, 2, terms=3, generator=torch.Generator().manual_seed(0))
    t = torch.rand(4, dtype=torch.float64, requires_grad=True)
    values = traj.derivatives(t, order=4)
    for k in range(4):
        # the rows are independent in t, so the gradient of the sum is the per-arm derivative
        grads = torch.stack(
            [torch.autograd.grad(values[k][:, j].sum(), t, create_graph=True)[0] for j in range(2)], -1
        )
        assert_close(grads, values[k + 1])


def test_random_signals_respect_the_bounds(dtype):
    g = torch.Generator().manual_seed(1)
    center = torch.tensor([0.5, -0.2])
    traj = SumOfSines.random(
        64,
        2,
        terms=4,
        position=torch.tensor([1.0, 0.5]),
        center=center,
        velocity=2.0,
        acceleration=torch.tensor([8.0, 4.0]),
        frequency=(0.2, 2.0),
        generator=g,
        dtype=dtype,
    )
    assert traj.batch_size == 64 and traj.m == 2
    t = torch.linspace(0, 10, 2001, dtype=dtype).unsqueeze(-1)  # (T, 1) against (B,) arms -> (T, B, m)
    q, qd, qdd = traj(t)
    assert q.shape == (2001, 64, 2)
    eps = 1e-5 if dtype == torch.float32 else 1e-12
    assert bool(((q - center.to(dtype)).abs() <= torch.tensor([1.0, 0.5], dtype=dtype) + eps).all())
    assert bool((qd.abs() <= 2.0 + eps).all())
    assert bool((qdd.abs() <= torch.tensor([8.0, 4.0], dtype=dtype) + eps).all())
    pos, vel, acc = traj.bounds()
    assert bool((pos <= torch.tensor([1.0, 0.5], dtype=dtype) + eps).all())
    assert bool((vel <= 2.0 + eps).all()) and bool((acc <= torch.tensor([8.0, 4.0], dtype=dtype) + eps).all())
    # the binding bound is reached by each signal and output (the scale is the largest that fits)
    ratio = torch.maximum(
        torch.maximum(pos / torch.tensor([1.0, 0.5], dtype=dtype), vel / 2.0),
        acc / torch.tensor([8.0, 4.0], dtype=dtype),
    )
    assert_close(ratio, torch.ones_like(ratio))
    # the signals differ from arm to arm
    assert float((q[:, 0] - q[:, 1]).abs().max()) > 1e-3


def test_random_signals_are_reproducible_with_a_generator():
    a = SumOfSines.random(8, generator=torch.Generator().manual_seed(42))
    b = SumOfSines.random(8, generator=torch.Generator().manual_seed(42))
    c = SumOfSines.random(8, generator=torch.Generator().manual_seed(43))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.amplitude, c.amplitude)


def test_batched_signal_batch_equals_loop(dtype):
    traj = SumOfSines.random(5, 3, terms=2, generator=torch.Generator().manual_seed(3), dtype=dtype)
    t = torch.linspace(0, 1, 5, dtype=dtype)
    batched = traj.derivatives(t, order=2)
    for i in range(5):
        single = SumOfSines(traj.amplitude[i], traj.frequency[i], traj.phase[i], traj.offset[i], dtype=dtype)
        for k in range(3):
            assert_close(single.derivatives(t[i], order=2)[k], batched[k][i])


def test_state_dict_round_trip():
    a = SumOfSines.random(3, generator=torch.Generator().manual_seed(4))
    b = SumOfSines(torch.zeros(3, 3, 2), 1.0)
    b.load_state_dict(a.state_dict())
    assert_close(b(0.3)[0], a(0.3)[0], rtol=0, atol=0)


def test_disturbance_defaults_are_the_papers(dtype):
    d = Disturbance()
    t = torch.linspace(0, 1, 11, dtype=dtype)
    expect = torch.stack([100 * torch.sin(2 * math.pi * t), 50 * torch.sin(2 * math.pi * t)], -1)
    assert_close(d(t), expect, rtol=tol(dtype)[0], atol=1e3 * tol(dtype)[1])
    assert d(t).dtype == dtype
    assert d.depends_on_state is False and d.m == 2 and d.batch_size is None
    state = torch.zeros(11, 4, dtype=dtype)
    assert d(0.1, state).dtype == dtype
    floats = torch.tensor(d.evaluate_float(0.1, 0.3), dtype=torch.float64)
    assert_close(floats, torch.stack([d(0.1), d(0.3)]).double(), rtol=1e-14, atol=1e-12)


def test_disturbance_configurable_and_none():
    d = Disturbance(amplitude=(10.0, 20.0), frequency=(0.5, 2.0), phase=(0.0, 0.5))
    t = 0.3
    expect = [10 * math.sin(math.pi * t), 20 * math.sin(4 * math.pi * t + 0.5)]
    assert d(t).tolist() == pytest.approx(expect, rel=1e-14)
    assert Disturbance.none()(torch.rand(7, dtype=torch.float64)).abs().max() == 0
    scale = torch.tensor([0.0, 0.5, 1.5], dtype=torch.float64)
    per_arm = Disturbance(scale=scale)
    assert per_arm.batch_size == 3
    t = torch.tensor([0.25, 0.25, 0.25], dtype=torch.float64)
    assert_close(per_arm(t), scale.unsqueeze(-1) * torch.tensor([100.0, 50.0], dtype=torch.float64))
    assert_close(Disturbance(scale=0.5)(0.25), torch.tensor([50.0, 25.0], dtype=torch.float64))


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match=r"amplitude must have shape \(K, m\)"):
        SumOfSines(torch.ones(3), 1.0)
    with pytest.raises(ValueError, match="must broadcast to amplitude"):
        SumOfSines(torch.ones(2, 2), torch.ones(3))
    with pytest.raises(ValueError, match="frequency must be non-negative"):
        SumOfSines(torch.ones(2, 2), -1.0)
    with pytest.raises(ValueError, match="offset"):
        SumOfSines(torch.ones(2, 2), 1.0, offset=torch.ones(3))
    with pytest.raises(ValueError, match="amplitude must be finite"):
        SumOfSines(torch.full((1, 2), float("nan")), 1.0)
    with pytest.raises(TypeError, match="amplitude must be a number"):
        SumOfSines("abc", 1.0)
    with pytest.raises(TypeError, match="got bool"):
        SumOfSines(True, 1.0)
    traj = SumOfSines.random(4)
    with pytest.raises(ValueError, match="does not broadcast"):
        traj(torch.zeros(3))
    with pytest.raises(ValueError, match="order must be"):
        traj.derivatives(0.0, order=-1)
    with pytest.raises(TypeError, match="t must be a float"):
        traj("now")
    for kw, match in [
        (dict(batch=0), "batch must be"),
        (dict(batch=2, m=0), "m must be"),
        (dict(batch=2, terms=0), "terms must be"),
        (dict(batch=2, frequency=(0.0, 1.0)), "frequency must be a range"),
        (dict(batch=2, frequency=(2.0, 1.0)), "frequency must be a range"),
        (dict(batch=2, velocity=0.0), "velocity bounds must be positive"),
        (dict(batch=2, position=-1.0), "position half-range bounds must be positive"),
        (dict(batch=2, acceleration=torch.tensor([1.0, -1.0])), "acceleration bounds must be positive"),
    ]:
        with pytest.raises(ValueError, match=match):
            SumOfSines.random(**kw)
    with pytest.raises(ValueError, match="amplitude must be a pair"):
        EllipseTrajectory(amplitude=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match=r"amplitude must have shape \(m,\)"):
        Disturbance(amplitude=torch.ones(2, 2, 2))
    with pytest.raises(ValueError, match="scale must be"):
        Disturbance(scale=torch.ones(2, 2))
    with pytest.raises(ValueError, match="must broadcast to amplitude"):
        Disturbance(frequency=torch.ones(3))
    with pytest.raises(ValueError, match="frequency must be non-negative"):
        Disturbance(frequency=-1.0)
    with pytest.raises(ValueError, match="t must be a float or have shape"):
        Disturbance()(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="evaluate_float needs an unbatched"):
        Disturbance(scale=torch.ones(3)).evaluate_float(0.0)
