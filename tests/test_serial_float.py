"""SerialArm's generated single-arm float path (afnc_torch/plants/rbd_codegen.py): the ``rbd`` kernels traced
into straight-line Python floats, checked against the tensor path (float64) on every shipped robot and a
random chain with prismatic joints, with payload and friction; RK4 steps, ``simulate``, the cache, and the
path chosen with Pinocchio absent."""

import math
import sys

import pytest
import torch

from afnc_torch import Disturbance
from afnc_torch.plants import SerialArm, rbd
from afnc_torch.plants.serial import _Params

from .serial_helpers import (
    ARM_SETTINGS,
    ROBOT_NAMES,
    arm_setting,
    float_and_tensor_runs,
    random_states,
    serial_arm,
)


def _rel(got, ref) -> float:
    got, ref = torch.as_tensor(got, dtype=torch.float64), torch.as_tensor(ref, dtype=torch.float64)
    return float((got - ref).abs().max() / ref.abs().max().clamp_min(1e-300))


_arm = serial_arm
SETTINGS = ARM_SETTINGS


@pytest.mark.parametrize("setting", sorted(SETTINGS))
@pytest.mark.parametrize("name", [*ROBOT_NAMES, "chain"])
def test_generated_acceleration_equals_tensor_path(name, setting):
    kwargs = arm_setting(name, setting)
    arm = _arm(name, **kwargs)
    gen = arm.generated_dynamics()
    q, qd, _, tau = random_states(arm, 20, seed=31)
    ref = arm.acceleration(q, qd, tau)
    worst = max(
        _rel(gen.acc(q[i].tolist(), qd[i].tolist(), tau[i].tolist()), ref[i]) for i in range(q.shape[0])
    )
    assert worst < 1e-12, worst
    # the constants 0 and +-1 folded (no product with them left), no tensor in the generated code
    for dead in ("* 0.0)", "* 1.0)", "* -1.0)", "(0.0 *", "(1.0 *", "(-1.0 *", "torch"):
        assert dead not in gen.source


def _kernels_on_floats(model, q, qd, r, viscous, coulomb):
    """q'' by the rbd kernels run on Python floats (they take floats as they take tensors)."""
    r = [rk - (v * a + math.copysign(1.0, v) * b if v else v * a)
         for rk, v, a, b in zip(r, qd, viscous, coulomb)]  # fmt: skip
    kin = rbd.kinematics(model, q)
    rhs = [rbd.sub(a, b) for a, b in zip(r, rbd.rnea(model, kin, qd, None))]
    return [rbd.force(x) for x in rbd.cholesky_solve(rbd.crba(model, kin), rhs)]


@pytest.mark.parametrize("name", [*ROBOT_NAMES, "chain"])
def test_generated_code_is_the_kernels_on_floats_bit_for_bit(name):
    # the generated code performs the kernels' own float operations: equal bit for bit to rbd on floats
    m = _arm(name).dof
    viscous, coulomb = [0.3 + 0.1 * j for j in range(m)], [0.5 + 0.2 * j for j in range(m)]
    arm = _arm(name, payload={"mass": 0.9, "com": [0.01, 0.02, -0.03]},
               friction={"viscous": viscous, "coulomb": coulomb})  # fmt: skip
    gen = arm.generated_dynamics()
    model = _Params(arm, torch.float64, torch.device("cpu")).model
    q, qd, _, tau = random_states(arm, 20, seed=33)
    for i in range(20):
        args = q[i].tolist(), qd[i].tolist(), tau[i].tolist()
        assert gen.acc(*args) == _kernels_on_floats(model, *args, viscous, coulomb)


@pytest.mark.parametrize("name", ["panda", "chain"])
def test_generated_rk4_step_equals_tensor_step(name):
    # payload, friction and a disturbance model, as the tensor RK4 of SerialArm.step
    m = _arm(name).dof
    arm = _arm(
        name,
        payload={"mass": 0.8, "com": [0.0, 0.01, 0.03]},
        friction={"viscous": [0.5] * m, "coulomb": [0.2] * m},
        disturbance=Disturbance(amplitude=[1.0] * m, frequency=[0.5] * m, phase=[0.1] * m),
    )
    step, acceleration = arm.float_functions(float_backend="generated")
    q, qd, _, tau = random_states(arm, 3, seed=5)
    for i in range(3):
        state = torch.cat([q[i : i + 1], qd[i : i + 1]], -1)
        expected = arm.step(state, tau[i : i + 1], 0.3, 1e-3)
        got = step(state[0].tolist(), tau[i].tolist(), 0.3, 1e-3)
        assert _rel(got, expected[0]) < 1e-12
        tau_d = arm.disturbance_input(0.3, state)
        acc = acceleration(state[0].tolist(), tau[i].tolist(), 0.3)
        assert _rel(acc, arm.acceleration(q[i : i + 1], qd[i : i + 1], tau[i : i + 1], tau_d)[0]) < 1e-12
    with pytest.raises(ValueError, match="state"):
        step([float("nan")] * (2 * m), tau[0].tolist(), 0.0, 1e-3)
    with pytest.raises(ValueError, match="u contains"):
        step(state[0].tolist(), [math.inf] * m, 0.0, 1e-3)


@pytest.mark.parametrize("backend", ["generated", "pinocchio"])
def test_float_paths_equal_rk4_step(backend):
    """Each single-arm float path (plants/serial_float.py) against the reference RK4 of the same arm,
    ``rk4_step`` over the eager ``rbd`` kernels (not ``SerialArm.step``, which shares the float paths'
    stage layout): payload, friction and a time-varying disturbance model, several steps."""
    from afnc_torch.plants import rk4_step

    if backend == "pinocchio":
        pytest.importorskip("pinocchio")
    m = _arm("ur5").dof
    arm = _arm(
        "ur5",
        payload={"mass": 0.8, "com": [0.0, 0.01, 0.03]},
        friction={"viscous": [0.5] * m, "coulomb": [0.2] * m},
        disturbance=Disturbance(amplitude=[1.0] * m, frequency=[0.5] * m, phase=[0.1] * m),
    )
    arm.tensor_codegen = False  # the eager kernels: the reference
    step, _ = arm.float_functions(float_backend=backend)
    q, qd, _, tau = random_states(arm, 1, seed=11)
    x = torch.cat([q, qd], -1)
    xs = x[0].tolist()
    for k in range(5):
        t = 0.2 + k * 1e-3
        x = rk4_step(arm, x, tau, t, 1e-3)
        xs = step(xs, tau[0].tolist(), t, 1e-3)
        assert _rel(xs, x[0]) < 1e-12, (k, _rel(xs, x[0]))


def test_blowing_up_stage_gives_nan_as_the_tensor_path():
    arm = SerialArm.from_name("ur5")
    step, acceleration = arm.float_functions(float_backend="generated")
    state = [0.1] * 6 + [1e300] * 6  # finite, but the RK4 stages overflow: cos(inf) in a stage
    zero = torch.zeros(1, 6, dtype=torch.float64)
    ref = arm.step(torch.tensor([state], dtype=torch.float64), zero, 0.0, 1.0)
    assert not bool(torch.isfinite(ref).all())
    assert not all(map(math.isfinite, step(state, [0.0] * 6, 0.0, 1.0)))
    assert all(map(math.isnan, acceleration([math.inf] * 12, [0.0] * 6, 0.0)))


def test_cache_per_arm_invalidated_by_set_parameters_and_load():
    arm = SerialArm.from_name("panda")
    gen = arm.generated_dynamics()
    assert arm.generated_dynamics() is gen  # generated once per arm
    q, qd, _, tau = random_states(arm, 1, seed=8)
    x, u = torch.cat([q, qd], -1)[0].tolist(), tau[0].tolist()
    before = arm.float_functions(float_backend="generated")[0](x, u, 0.0, 1e-3)
    payload = {"mass": 2.0, "com": [0.0, 0.0, 0.1]}
    friction = {"viscous": [0.3] * 7}
    arm.set_parameters(payload=payload, friction=friction)
    after = arm.float_functions(float_backend="generated")[0](x, u, 0.0, 1e-3)
    # against an arm built with the payload from the start (independent of any cache)
    fresh = SerialArm.from_name("panda", payload=payload, friction=friction)
    expected = fresh.float_functions(float_backend="generated")[0](x, u, 0.0, 1e-3)
    assert after == expected
    assert max(abs(a - b) for a, b in zip(after, before)) > 1e-6
    assert arm.generated_dynamics() is not gen
    # a state-dict load brings the first parameters back: the cache follows
    arm.load_state_dict(SerialArm.from_name("panda").state_dict())
    assert arm.float_functions(float_backend="generated")[0](x, u, 0.0, 1e-3) == before


def test_without_pinocchio_the_generated_path_is_used(monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # `import pinocchio` raises ImportError
    with pytest.raises(ImportError):
        import pinocchio  # noqa: F401
    arm = SerialArm.from_name("so101", friction={"coulomb": [0.1] * 5})
    assert arm.supports_float_path()
    assert arm._float_backend() == "generated"
    step, _ = arm.float_functions()
    q, qd, _, tau = random_states(arm, 1, seed=9)
    state = torch.cat([q, qd], -1)
    got = step(state[0].tolist(), tau[0].tolist(), 0.0, 1e-3)
    assert _rel(got, arm.step(state, tau, 0.0, 1e-3)[0]) < 1e-12
    with pytest.raises(ValueError, match="Pinocchio"):
        arm.float_functions(float_backend="pinocchio")
    arm.float_backend = "pinocchio"
    assert not arm.supports_float_path()
    arm.float_backend = "fast"
    with pytest.raises(ValueError, match="float_backend"):
        arm.float_functions()
    batched = SerialArm.from_name("so101", payload={"mass": torch.tensor([0.1, 0.2], dtype=torch.float64)})
    assert not batched.supports_float_path()
    with pytest.raises(ValueError, match="one set of parameters"):
        batched.generated_dynamics()


def test_with_pinocchio_auto_is_pinocchio():
    pytest.importorskip("pinocchio")
    arm = SerialArm.from_name("ur5")
    assert arm._float_backend() == "pinocchio"
    assert arm._float_backend("generated") == "generated"
    pin_step, _ = arm.float_functions()
    gen_step, _ = arm.float_functions(float_backend="generated")
    q, qd, _, tau = random_states(arm, 1, seed=10)
    x, u = torch.cat([q, qd], -1)[0].tolist(), tau[0].tolist()
    assert _rel(gen_step(x, u, 0.0, 1e-3), pin_step(x, u, 0.0, 1e-3)) < 1e-12


def test_simulate_on_the_generated_float_path_equals_the_tensor_path(monkeypatch):
    # the closed loop of simulate, Pinocchio absent: float path (generated code) against tensors
    monkeypatch.setitem(sys.modules, "pinocchio", None)
    arm = SerialArm.from_name("ur5", payload={"mass": 0.5}, friction={"viscous": [0.2] * 6})
    records = float_and_tensor_runs(arm, 0.05)
    assert records[0].diverged_at is None and records[0].state.shape[0] == 50
    # measured: states agree to 4e-16 relative over the 50 steps (trial RMSE to 2e-18)
    assert _rel(records[0].state, records[1].state) < 1e-12
    torch.testing.assert_close(records[0].trial_rmse, records[1].trial_rmse, rtol=1e-9, atol=1e-12)


def test_per_arm_parameters_of_one_arm_take_the_generated_path():
    # B = 1 per-arm payload and friction: one set of parameters, folded in as constants
    arm = SerialArm.from_name(
        "panda",
        payload={"mass": torch.tensor([0.7], dtype=torch.float64)},
        friction={"viscous": torch.full((1, 7), 0.3, dtype=torch.float64)},
    )
    assert arm.batch_size == 1 and arm.supports_float_path()
    step, _ = arm.float_functions(float_backend="generated")
    x = torch.linspace(-1.0, 1.0, 14, dtype=torch.float64)[None]
    u = torch.ones(1, 7, dtype=torch.float64)
    assert _rel(step(x[0].tolist(), u[0].tolist(), 0.0, 1e-3), arm.step(x, u, 0.0, 1e-3)[0]) < 1e-12
