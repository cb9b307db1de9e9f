"""SerialArm's generated batched tensor path (``rbd_codegen.generate_batched_forward_dynamics``, on by
``SerialArm.tensor_codegen``): the ``rbd`` kernels' trace emitted as straight-line ``out=`` tensor code on a
reused workspace, checked against the eager kernels (float64, 1e-12 relative) on every shipped robot and a
random chain with prismatic joints, with payload and friction; batch equals loop; workspace reuse across
batch sizes; the fallbacks (per-arm parameters, gradients)."""

import pytest
import torch

from afnc_torch.plants import rbd_codegen

from .serial_helpers import (
    ARM_SETTINGS,
    ROBOT_NAMES,
    arm_setting,
    random_states,
    serial_arm,
)


def _rel(got, ref) -> float:
    return float((got - ref).abs().max() / ref.abs().max().clamp_min(1e-300))


_arm = serial_arm


def _pair(name, **kwargs):
    fast, eager = _arm(name, **kwargs), _arm(name, **kwargs)
    eager.tensor_codegen = False
    return fast, eager


def _uses_codegen(arm, like) -> bool:
    return isinstance(arm._params(like, like.shape[0]).batched, rbd_codegen.BatchedDynamics)


SETTINGS = ARM_SETTINGS


@pytest.mark.parametrize("setting", sorted(SETTINGS))
@pytest.mark.parametrize("name", [*ROBOT_NAMES, "chain"])
def test_codegen_acceleration_and_step_equal_eager_kernels(name, setting):
    kwargs = arm_setting(name, setting)
    fast, eager = _pair(name, **kwargs)
    q, qd, _, tau = random_states(fast, 33, seed=41)
    tau_d = 0.2 * tau.flip(0)
    got, ref = fast.acceleration(q, qd, tau, tau_d), eager.acceleration(q, qd, tau, tau_d)
    assert _uses_codegen(fast, q) and eager._params(q, 33).batched is False  # each ran its own path
    assert got.shape == ref.shape and got.is_contiguous()
    assert _rel(got, ref) < 1e-12, _rel(got, ref)
    x = torch.cat([q, qd], -1)
    got, ref = fast.step(x, tau, 0.0, 1e-3, tau_d), eager.step(x, tau, 0.0, 1e-3, tau_d)
    assert _rel(got - x, ref - x) < 1e-12
    f = fast.F(x)
    assert _rel(f, eager.F(x)) < 1e-12


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_codegen_batch_equals_loop_and_workspace_reuse(dtype):
    arm = _arm("panda", dtype=dtype, friction={"viscous": [0.3] * 7, "coulomb": [0.5] * 7})
    q, qd, _, tau = random_states(arm, 9, seed=5, dtype=dtype)
    full = arm.acceleration(q, qd, tau)
    for i in range(9):  # B = 1 rows (a workspace of another size), then the full batch again
        assert torch.equal(arm.acceleration(q[i : i + 1], qd[i : i + 1], tau[i : i + 1])[0], full[i])
    assert torch.equal(arm.acceleration(q, qd, tau), full)
    assert torch.equal(arm.acceleration(q[:4], qd[:4], tau[:4]), full[:4])
    # the result is not a view of the workspace: a later call leaves it alone
    keep = full.clone()
    arm.acceleration(qd, q, -tau)
    assert torch.equal(full, keep)


def test_codegen_falls_back_for_per_arm_parameters_and_gradients():
    arm = _arm("two_link", payload={"mass": torch.tensor([0.5, 1.0, 1.5])})
    q, qd, _, tau = random_states(arm, 3, seed=2)
    arm.acceleration(q, qd, tau)
    assert arm._params(q, 3).batched is None  # per-arm payload: the eager kernels
    fast, eager = _pair("ur5")
    q, qd, _, tau = random_states(fast, 4, seed=3)
    q.requires_grad_(True)
    got = fast.acceleration(q, qd, tau)
    got.sum().backward()
    g = q.grad.clone()
    q.grad = None
    eager.acceleration(q, qd, tau).sum().backward()
    assert torch.equal(g, q.grad)


def test_codegen_cache_follows_set_parameters():
    fast, eager = _pair("panda")
    q, qd, _, tau = random_states(fast, 6, seed=8)
    fast.acceleration(q, qd, tau)
    for arm in (fast, eager):
        arm.set_parameters(payload={"mass": 2.0}, friction={"viscous": [0.5] * 7})
    assert _rel(fast.acceleration(q, qd, tau), eager.acceleration(q, qd, tau)) < 1e-12
