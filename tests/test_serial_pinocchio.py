"""SerialArm against Pinocchio (an independent implementation): M(q), RNEA and forward dynamics of every
shipped robot, the two-link arm and a random chain with prismatic joints, at 100 random states each, to
1e-10 relative in float64. Pinocchio builds its model from the same URDF file; joints off the chain are
locked at zero with ``pin.buildReducedModel``. Payloads are added to Pinocchio's model independently."""

import math

import numpy as np
import pytest
import torch

from afnc_torch import SerialArm
from afnc_torch.plants import robot_path
from afnc_torch.trajectories import Disturbance

from .serial_helpers import ROBOT_NAMES, float_and_tensor_runs, random_chain_urdf, random_states

pin = pytest.importorskip("pinocchio")

N = 100
RTOL = 1e-10


def pin_model(arm: SerialArm, urdf_text: str):
    """Pinocchio's model of the URDF, the off-chain joints locked at 0, with the arm's gravity."""
    full = pin.buildModelFromXML(urdf_text)
    lock = [full.getJointId(name) for name in arm.locked_joints]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
    model.gravity.linear = arm.gravity.double().numpy()
    assert model.nv == arm.dof
    return model


def pin_q(model, arm, q):
    """Pinocchio's configuration of q (continuous joints have nq = 2: cos, sin)."""
    out = []
    for k, name in enumerate(arm.joint_names):
        joint = model.joints[model.getJointId(name)]
        out += [np.cos(q[k]), np.sin(q[k])] if joint.nq == 2 else [q[k]]
    return np.array(out)


def rel(a, b) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def worst_errors(arm, model, batch=N, seed=0):
    q, qd, qdd, tau = random_states(arm, batch, seed)
    mass = arm.mass_matrix(q).numpy()
    inv = arm.inverse_dynamics(q, qd, qdd).numpy()
    acc = arm.acceleration(q, qd, tau).numpy()
    data = model.createData()
    err = {"M": 0.0, "rnea": 0.0, "aba": 0.0}
    for i in range(batch):
        qi = pin_q(model, arm, q[i].numpy())
        m_ref = pin.crba(model, data, qi)
        m_ref = np.triu(m_ref) + np.triu(m_ref, 1).T
        err["M"] = max(err["M"], rel(mass[i], m_ref))
        err["rnea"] = max(err["rnea"], rel(inv[i], pin.rnea(model, data, qi, qd[i].numpy(), qdd[i].numpy())))
        err["aba"] = max(err["aba"], rel(acc[i], pin.aba(model, data, qi, qd[i].numpy(), tau[i].numpy())))
    return err


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_shipped_robot_matches_pinocchio(name):
    arm = SerialArm.from_name(name)
    err = worst_errors(arm, pin_model(arm, robot_path(name).read_text()))
    assert max(err.values()) < RTOL, err


@pytest.mark.parametrize("seed", [0, 1])
def test_random_chain_with_prismatic_joints_matches_pinocchio(seed):
    text = random_chain_urdf(seed)
    arm = SerialArm(text, tip_link="tool", gravity=(0.3, -2.0, -9.0))
    assert arm.joint_types.count("prismatic") == 2 and arm.locked_joints == ["finger_joint"]
    err = worst_errors(arm, pin_model(arm, text))
    assert max(err.values()) < RTOL, err


def test_payload_matches_pinocchio_with_the_payload_appended():
    com, inertia = (
        [0.01, -0.02, 0.05],
        np.array([[0.01, 0.001, 0.0], [0.001, 0.02, 0.002], [0.0, 0.002, 0.015]]),
    )
    arm = SerialArm.from_name("panda", payload={"mass": 1.5, "com": com, "inertia": torch.tensor(inertia)})
    model = pin_model(arm, robot_path("panda").read_text())
    # the tip frame panda_hand_tcp hangs on joint 7: append the payload there through its frame placement
    frame = model.frames[model.getFrameId("panda_hand_tcp")]
    model.appendBodyToJoint(frame.parentJoint, pin.Inertia(1.5, np.array(com), inertia), frame.placement)
    err = worst_errors(arm, model, batch=20)
    assert max(err.values()) < RTOL, err


def test_per_arm_payload_equals_one_arm_at_a_time():
    masses = torch.tensor([0.0, 0.5, 2.0, 3.0], dtype=torch.float64)
    arm = SerialArm.from_name("ur5", payload={"mass": masses, "com": [0.0, 0.0, 0.1]})
    q, qd, _, tau = random_states(arm, 4, seed=3)
    acc = arm.acceleration(q, qd, tau)
    for i in range(4):
        one = SerialArm.from_name("ur5", payload={"mass": float(masses[i]), "com": [0.0, 0.0, 0.1]})
        torch.testing.assert_close(
            acc[i : i + 1],
            one.acceleration(q[i : i + 1], qd[i : i + 1], tau[i : i + 1]),
            rtol=1e-13,
            atol=1e-13,
        )
    assert arm.batch_size == 4


def test_float_path_equals_tensor_step():
    # the one-arm float path (pin.aba per RK4 stage) and the tensor RK4, with payload, friction, tau_d
    arm = SerialArm.from_name(
        "panda",
        payload={"mass": 0.8},
        friction={"viscous": [0.5] * 7, "coulomb": [0.2] * 7},
        disturbance=Disturbance(amplitude=[1.0] * 7, frequency=[0.5] * 7, phase=[0.0] * 7),
    )
    assert arm.supports_float_path()
    step, acceleration = arm.float_functions()
    q, qd, _, tau = random_states(arm, 1, seed=5)
    state = torch.cat([q, qd], -1)
    expected = arm.step(state, tau, 0.3, 1e-3)
    got = torch.tensor([step(state[0].tolist(), tau[0].tolist(), 0.3, 1e-3)], dtype=torch.float64)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    acc = acceleration(state[0].tolist(), tau[0].tolist(), 0.3)
    tau_d = arm.disturbance_input(0.3, state)
    torch.testing.assert_close(
        torch.tensor([acc], dtype=torch.float64), arm.acceleration(q, qd, tau, tau_d), rtol=1e-11, atol=1e-11
    )
    with pytest.raises(ValueError, match="state"):
        step([float("nan")] * 14, tau[0].tolist(), 0.0, 1e-3)


def test_simulate_drop_in_float_path_equals_tensor_path():
    # SerialArm in simulate's loop: the float path (pin.aba) and the tensor path give the same run
    records = float_and_tensor_runs(SerialArm.from_name("ur5"), 0.02)
    assert records[0].diverged_at is None
    torch.testing.assert_close(records[0].trial_rmse, records[1].trial_rmse, rtol=1e-9, atol=1e-12)


def _per_stage_rk4(arm, state, u, t, dt):
    """The Pinocchio float step's reference: RK4 written stage by stage on fresh NumPy arrays (the q and v
    halves, the torque rows u - a sin(w t + phase) in floats, friction subtracted where not zero), the
    slopes summed K1 + 2 K2 + 2 K3 + K4 left to right."""
    import pinocchio as pin

    m = arm.dof
    model = arm.pinocchio_model()
    data = model.createData()
    vis, cou = (x.detach().double().reshape(-1, m)[0].numpy() for x in (arm.friction_viscous,
                                                                      arm.friction_coulomb))
    terms = None if arm.disturbance is None else list(arm.disturbance.float_terms())

    def tau(tt):
        if terms is None:
            return np.array(u, dtype=float)
        return np.array([x - a * math.sin(w * tt + ph) for x, (a, w, ph) in zip(u, terms)], dtype=float)

    def acc(q, v, r):
        if vis.any():
            r = r - vis * v
        if cou.any():
            r = r - cou * np.sign(v)
        return pin.aba(model, data, q, v, r)

    X = np.array(state, dtype=float)
    r0, r1, r2 = tau(t), tau(t + 0.5 * dt), tau(t + dt)
    h = 0.5 * dt
    K1 = np.concatenate([X[m:], acc(X[:m], X[m:], r0)])
    X2 = X + h * K1
    K2 = np.concatenate([X2[m:], acc(X2[:m], X2[m:], r1)])
    X3 = X + h * K2
    K3 = np.concatenate([X3[m:], acc(X3[:m], X3[m:], r1)])
    X4 = X + dt * K3
    K4 = np.concatenate([X4[m:], acc(X4[:m], X4[m:], r2)])
    return (X + (dt / 6.0) * (K1 + 2.0 * K2 + 2.0 * K3 + K4)).tolist()


@pytest.mark.parametrize("kind", ["plain", "friction", "shared", "per_joint"])
def test_float_step_in_its_buffers_equals_the_per_stage_form_bit_for_bit(kind):
    # the float step writes its stages into one (4, 3m) buffer and its torque rows into another (no arrays
    # made per stage): the same IEEE operations as the per-stage form, so the same bits, step after step
    m = 7
    kw = {"friction": {"viscous": [0.5] * m, "coulomb": [0.2] * m}} if kind == "friction" else {}
    if kind == "shared":  # (one frequency and phase: the one-sine-per-time branch)
        kw["disturbance"] = Disturbance(amplitude=[1.0 + i for i in range(m)], frequency=[0.5] * m,
                                        phase=[0.3] * m)
    elif kind == "per_joint":
        kw["disturbance"] = Disturbance(amplitude=[1.0] * m, frequency=[0.5 + 0.1 * i for i in range(m)],
                                        phase=[0.1] * m)
    arm = SerialArm.from_name("panda", **kw)
    step, _ = arm.float_functions(float_backend="pinocchio")
    rng = np.random.default_rng(3)
    for i in range(300):
        x = (rng.standard_normal(2 * m) * rng.choice([0.1, 1.0, 3.0])).tolist()
        u = (rng.standard_normal(m) * rng.choice([1.0, 10.0, 50.0])).tolist()
        t, dt = float(rng.integers(0, 10000)) * 1e-3, (1e-3, 2e-3, 3.7e-4)[i % 3]
        got, ref = step(x, u, t, dt), _per_stage_rk4(arm, x, u, t, dt)
        assert np.array_equal(np.array(got), np.array(ref)), (kind, i)
        assert np.array_equal(np.signbit(got), np.signbit(ref))
