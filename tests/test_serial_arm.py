"""SerialArm (any serial arm from its URDF): the two-link arm as a special case of eq. (25), invariants
(M symmetric positive definite, energy conserved by RK4 at its order, inverse of forward dynamics),
batch equals loop, float32, payload and friction, bad input. Pinocchio and MuJoCo: the other two files."""

import math

import pytest
import torch
from torch.testing import assert_close

from afnc_torch import SerialArm, TwoLinkArm
from afnc_torch.cli import main
from afnc_torch.plants import DEFAULT_URDF, ROBOTS, rk4_step

from .serial_helpers import ROBOT_NAMES, random_chain_urdf, random_states


@pytest.fixture(scope="module")
def arms():
    return {name: SerialArm.from_name(name) for name in ROBOT_NAMES}


# ---- the two-link arm: eq. (25) ------------------------------------------------------------------------
def test_two_link_urdf_equals_eq25():
    arm, ref = SerialArm(DEFAULT_URDF), TwoLinkArm()
    assert arm.joint_names == ["joint1", "joint2"] and arm.tip_link == "end_effector"
    q, qd, qdd, tau = random_states(arm, 200, seed=1, speed=3.0)
    tau_d = torch.randn(200, 2, dtype=torch.float64)
    tight = dict(rtol=1e-12, atol=1e-12)
    assert_close(arm.mass_matrix(q), ref.mass_matrix(q), **tight)
    g = arm.gravity_torque(q)
    assert_close(g, torch.zeros_like(g), **tight)  # horizontal arm: gravity along the joint axes
    assert_close(arm.bias(q, qd) - g, ref.bias(q, qd), **tight)  # C q'
    assert_close(arm.inverse_dynamics(q, qd, qdd, tau_d), ref.inverse_dynamics(q, qd, qdd, tau_d), **tight)
    assert_close(arm.acceleration(q, qd, tau, tau_d), ref.acceleration(q, qd, tau, tau_d), **tight)
    state = torch.cat([q, qd], -1)
    assert_close(arm.step(state, tau, 0.0, 1e-3, tau_d), ref.step(state, tau, 0.0, 1e-3, tau_d), **tight)
    assert_close(arm.kinetic_energy(q, qd), ref.kinetic_energy(q, qd), **tight)


def test_two_link_payload_equals_eq25_with_me():
    # a point payload at link 2's centre of mass: eq. (25) with me + mass (lce and delta_e unchanged)
    com = [0.519615242270663, -0.3, 0.0]
    arm = SerialArm(DEFAULT_URDF, payload={"mass": 0.7, "com": com, "link": "link2"})
    ref = TwoLinkArm(me=torch.tensor(2.7, dtype=torch.float64))  # (a Python float override goes via float32)
    q, qd, _, tau = random_states(arm, 50, seed=2)
    assert_close(arm.acceleration(q, qd, tau), ref.acceleration(q, qd, tau), rtol=1e-12, atol=1e-12)
    arm.set_parameters(payload=None)
    assert_close(arm.acceleration(q, qd, tau), TwoLinkArm().acceleration(q, qd, tau), rtol=1e-12, atol=1e-12)


# ---- invariants ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_mass_matrix_symmetric_positive_definite(arms, name):
    arm = arms[name]
    q = random_states(arm, 100, seed=4)[0]
    mass = arm.mass_matrix(q)
    assert torch.equal(mass, mass.transpose(-1, -2))
    assert bool((torch.linalg.eigvalsh(mass) > 0).all())


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_forward_and_inverse_dynamics_are_inverse(arms, name):
    arm = arms[name]
    q, qd, _, tau = random_states(arm, 100, seed=5)
    tau_d = torch.randn_like(tau)
    qdd = arm.acceleration(q, qd, tau, tau_d)
    assert_close(arm.inverse_dynamics(q, qd, qdd, tau_d), tau, rtol=1e-10, atol=1e-10)
    # M qdd + (C q' + g) = tau - tau_d
    lhs = (arm.mass_matrix(q) @ qdd.unsqueeze(-1)).squeeze(-1) + arm.bias(q, qd)
    assert_close(lhs, tau - tau_d, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "name, dt, duration", [("panda", 4e-3, 0.2), ("ur5", 4e-3, 0.2), ("so101", 1e-3, 0.05)]
)
def test_energy_conserved_by_rk4_at_fourth_order(arms, name, dt, duration):
    """tau = 0, no friction: the drift of T + V after a fixed time falls as dt^4 (measured order 3.5-4.5;
    the SO-101's light wrist needs the smaller steps to be in RK4's asymptotic range)."""
    arm = arms[name]
    q, qd, _, _ = random_states(arm, 4, seed=6, speed=1.0)
    e0 = arm.energy(q, qd)
    drift = []
    for h in (dt, dt / 2):
        state, zero = torch.cat([q, qd], -1), torch.zeros_like(q)
        for k in range(int(round(duration / h))):
            state = arm.step(state, zero, k * h, h)
        drift.append(float((arm.energy(state[:, : arm.dof], state[:, arm.dof :]) - e0).abs().max()))
    order = math.log2(drift[0] / drift[1])
    assert 3.5 < order < 4.5, (drift, order)
    assert drift[1] < 1e-6 * float(e0.abs().max() + 1.0)


def test_step_equals_generic_rk4_and_other_integrators(arms):
    arm = arms["so101"]
    q, qd, _, tau = random_states(arm, 16, seed=7)
    state = torch.cat([q, qd], -1)
    assert_close(
        arm.step(state, tau, 0.1, 1e-3), rk4_step(arm, state, tau, 0.1, 1e-3), rtol=1e-14, atol=1e-14
    )
    out = arm.step(state, tau, 0.1, 1e-3, method="semi_implicit_euler")
    qdd = arm.acceleration(q, qd, tau)
    assert_close(out[:, arm.dof :], qd + 1e-3 * qdd, rtol=1e-14, atol=1e-14)
    assert_close(out[:, : arm.dof], q + 1e-3 * out[:, arm.dof :], rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_batch_equals_loop(arms, name):
    """Each arm's row of a batched call is the one-arm call bit for bit (elementwise kernels on (B,) rows)."""
    arm = arms[name]
    q, qd, qdd, tau = random_states(arm, 6, seed=8)
    state = torch.cat([q, qd], -1)
    batched = (
        arm.mass_matrix(q),
        arm.inverse_dynamics(q, qd, qdd),
        arm.acceleration(q, qd, tau),
        arm.step(state, tau, 0.0, 1e-3),
    )
    for i in range(6):
        s = slice(i, i + 1)
        one = (
            arm.mass_matrix(q[s]),
            arm.inverse_dynamics(q[s], qd[s], qdd[s]),
            arm.acceleration(q[s], qd[s], tau[s]),
            arm.step(state[s], tau[s], 0.0, 1e-3),
        )
        for a, b in zip(batched, one):
            assert torch.equal(a[s], b)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_float32_within_its_tolerance(arms, name):
    """float32 against float64 (relative to the largest entry): M, tau and q'' within 1e-5 (measured
    5e-8 to 6e-7 over the four robots, cond(M) up to 1e3)."""
    arm = arms[name]
    q, qd, qdd, tau = random_states(arm, 100, seed=9)
    q32, qd32, qdd32, tau32 = (x.float() for x in (q, qd, qdd, tau))
    mass, mass32 = arm.mass_matrix(q), arm.mass_matrix(q32)
    assert mass32.dtype == torch.float32

    def rel(a, b):
        return float((a.double() - b).abs().max() / b.abs().max())

    assert rel(mass32, mass) < 1e-5
    assert rel(arm.inverse_dynamics(q32, qd32, qdd32), arm.inverse_dynamics(q, qd, qdd)) < 1e-5
    assert rel(arm.acceleration(q32, qd32, tau32), arm.acceleration(q, qd, tau)) < 1e-5


def test_prismatic_and_continuous_chain_invariants():
    arm = SerialArm(random_chain_urdf(3), tip_link="tool")
    q, qd, _, tau = random_states(arm, 50, seed=10)
    qdd = arm.acceleration(q, qd, tau)
    assert_close(arm.inverse_dynamics(q, qd, qdd), tau, rtol=1e-10, atol=1e-10)
    assert arm.limits.lower[2] == -math.inf  # the continuous joint
    # power balance with no friction: d(T + V)/dt = qd . tau, by one small RK4 step
    dt = 1e-5
    after = arm.step(torch.cat([q, qd], -1), tau, 0.0, dt)
    rate = (arm.energy(after[:, : arm.dof], after[:, arm.dof :]) - arm.energy(q, qd)) / dt
    assert_close(rate, (qd * tau).sum(-1), rtol=1e-3, atol=1e-3)


def test_companion_form_maps_of_eq1(arms):
    """F + G u + D (eq. 1, the generic base-class formula) equals the fused forward dynamics."""
    from afnc_torch.plants import CompanionSystem

    arm = SerialArm.from_name("so101", friction={"viscous": [0.1] * 5, "coulomb": [0.05] * 5})
    q, qd, _, tau = random_states(arm, 10, seed=15)
    state, tau_d = torch.cat([q, qd], -1), torch.randn_like(tau)
    generic = CompanionSystem.highest_derivative(arm, state, tau, tau_d)
    assert_close(generic, arm.highest_derivative(state, tau, tau_d), rtol=1e-10, atol=1e-10)
    assert_close(arm.G(state) @ arm.mass_matrix(q), torch.eye(5, dtype=torch.float64).expand(10, 5, 5),
                 rtol=1e-10, atol=1e-10)  # fmt: skip


# ---- parameters: payload, friction, state dict -----------------------------------------------------------
def test_friction_enters_inverse_and_forward_dynamics():
    arm = SerialArm.from_name("ur5", friction={"viscous": [0.5] * 6, "coulomb": [1.0, 0, 2.0, 0, 0, 0.3]})
    plain = SerialArm.from_name("ur5")
    q, qd, qdd, tau = random_states(arm, 20, seed=11)
    expected = (
        torch.tensor([0.5] * 6, dtype=torch.float64) * qd
        + torch.tensor([1.0, 0, 2.0, 0, 0, 0.3], dtype=torch.float64) * qd.sign()
    )
    assert_close(arm.inverse_dynamics(q, qd, qdd) - plain.inverse_dynamics(q, qd, qdd), expected)
    assert_close(arm.friction_torque(qd), expected)
    assert_close(arm.acceleration(q, qd, tau), plain.acceleration(q, qd, tau - expected))
    arm.set_parameters(friction=None)
    assert_close(arm.acceleration(q, qd, tau), plain.acceleration(q, qd, tau))


def test_payload_changes_between_steps_and_state_dict_round_trip():
    arm = SerialArm.from_name("panda")
    q, qd, _, tau = random_states(arm, 3, seed=12)
    state = torch.cat([q, qd], -1)
    before = arm.step(state, tau, 0.0, 1e-3)
    arm.set_parameters(
        payload={"mass": torch.tensor([0.5, 1.0, 2.0]), "inertia": [1e-3, 1e-3, 1e-3, 0, 0, 0]}
    )
    after = arm.step(state, tau, 0.0, 1e-3)
    assert not torch.equal(before, after) and arm.batch_size == 3
    other = SerialArm.from_name("panda")
    other.load_state_dict(arm.state_dict())
    assert torch.equal(other.step(state, tau, 0.0, 1e-3), after)
    with pytest.raises(ValueError, match="B = 3"):
        arm.step(state[:2], tau[:2], 0.0, 1e-3)


def test_state_dict_keeps_the_payload_link_and_refuses_bad_values():
    arm = SerialArm.from_name("panda", payload={"mass": 2.0, "com": [0.0, 0.0, 0.1], "link": "panda_link5"})
    other = SerialArm.from_name("panda")
    other.load_state_dict(arm.state_dict())
    assert other.payload_link == "panda_link5"
    q, qd, _, tau = random_states(arm, 3, seed=16)
    assert torch.equal(other.acceleration(q, qd, tau), arm.acceleration(q, qd, tau))
    bad = arm.state_dict()
    bad["payload_mass"] = torch.tensor(-1.0, dtype=torch.float64)
    fresh = SerialArm.from_name("panda")
    before = fresh.acceleration(q, qd, tau)
    with pytest.raises(RuntimeError, match="payload mass must be >= 0"):
        fresh.load_state_dict(bad)
    assert torch.equal(fresh.acceleration(q, qd, tau), before) and fresh.payload_link == "panda_hand_tcp"
    fresh.set_parameters(gravity=(0.0, 0.0, 0.0))
    assert torch.equal(fresh.gravity_torque(q), torch.zeros_like(q))


def test_failed_set_parameters_changes_nothing():
    arm = SerialArm.from_name("ur5", payload={"mass": 1.0})
    q, qd, _, tau = random_states(arm, 2, seed=13)
    expected = arm.acceleration(q, qd, tau)
    bad = [
        dict(payload={"mass": -1.0}),
        dict(payload={"mass": 1.0, "link": "nowhere"}),
        dict(payload={"mass": 1.0, "inertia": [[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]}),
        dict(payload={"mass": 1.0, "colour": 1}),
        dict(friction={"viscous": [-1.0] * 6}),
        dict(friction={"viscous": [1.0] * 5}),
        dict(gravity=(0.0, 1.0)),
        dict(payload={"mass": torch.ones(3)}, friction={"viscous": torch.ones(2, 6)}),
    ]
    for kwargs in bad:
        with pytest.raises((ValueError, TypeError)):
            arm.set_parameters(**kwargs)
        assert_close(arm.acceleration(q, qd, tau), expected, rtol=0, atol=0)


def test_devices_and_dtypes_follow_the_inputs(device):
    arm = SerialArm.from_name("so101", dtype=torch.float32).to(device)
    q, qd, _, tau = (x.float().to(device) for x in random_states(arm, 4, seed=14))
    assert arm.acceleration(q, qd, tau).device == q.device
    assert arm.mass_matrix(q.double()).dtype == torch.float64


# ---- bad input --------------------------------------------------------------------------------------------
CHAIN = """<robot name="r"><link name="base"/>
<link name="a"><inertial><mass value="1"/>
<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
<link name="b">{b_inertial}</link><link name="c"/>
<joint name="ja" type="{ja}"><parent link="base"/><child link="a"/><axis xyz="0 0 1"/></joint>
<joint name="jb" type="revolute"><parent link="a"/><child link="b"/><axis xyz="1 0 0"/>
<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
<joint name="jc" type="fixed"><parent link="a"/><child link="c"/></joint></robot>"""
GOOD_B = (
    '<inertial><mass value="{m}"/><inertia ixx="{i}" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>'
)


def chain(ja="continuous", b_inertial=None):
    return CHAIN.format(ja=ja, b_inertial=GOOD_B.format(m=1, i=1) if b_inertial is None else b_inertial)


def test_good_chain_builds():
    arm = SerialArm(chain(), tip_link="b")
    assert arm.joint_names == ["ja", "jb"] and arm.merged_links == []
    assert arm.limits.upper == (math.inf, 1.0) and arm.limits.effort == (math.inf, 1.0)


@pytest.mark.parametrize(
    "text, tip, match",
    [
        ("<robot name='r'><link name='a'/", None, "not XML"),
        ("<html/>", None, "not a URDF"),
        (chain(), None, r"2 leaves \['b', 'c'\]"),
        (chain(), "nowhere", r"no link 'nowhere'.*leaves below 'base' are \['b', 'c'\]"),
        (chain(ja="floating"), "b", "joint 'ja' on the chain is 'floating'"),
        (chain(ja="planar"), "b", "joint 'ja' on the chain is 'planar'"),
        (chain(ja="spherical"), "b", "joint 'ja' has type 'spherical'"),
        (chain(b_inertial=""), "b", "link 'b' on the chain .* has no <inertial>"),
        (chain(b_inertial=GOOD_B.format(m=-1, i=1)), "b", "link 'b' has a negative mass"),
        (chain(b_inertial=GOOD_B.format(m=1, i=-1)), "b", "link 'b' on the chain needs .* positive definite"),
    ],
)
def test_bad_urdf_one_clear_message(text, tip, match):
    with pytest.raises(ValueError, match=match):
        SerialArm(text, tip_link=tip)


def test_file_that_is_not_xml(tmp_path):
    path = tmp_path / "robot.urdf"
    path.write_text("this is not a URDF")
    with pytest.raises(ValueError, match="robot.urdf: not XML"):
        SerialArm(path)


def test_no_chain_between_links_lists_the_leaves():
    with pytest.raises(ValueError, match=r"no chain from the base to 'a'.*below 'b' are \['b'\]"):
        SerialArm(chain(), base_link="b", tip_link="a")
    with pytest.raises(FileNotFoundError):
        SerialArm("/no/such/file.urdf")
    with pytest.raises(ValueError, match="unknown robot 'pr2'"):
        SerialArm.from_name("pr2")


def test_bad_off_chain_link_is_named():
    text = chain().replace('<link name="c"/>', '<link name="c">' + GOOD_B.format(m=1, i=-1) + "</link>")
    with pytest.raises(ValueError, match="link 'c' has an inertia that is not positive definite"):
        SerialArm(text, tip_link="b")


def test_bad_call_inputs(arms):
    arm = arms["ur5"]
    q = torch.zeros(2, 6, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"q must have shape \(B, 6\)"):
        arm.mass_matrix(torch.zeros(2, 5, dtype=torch.float64))
    with pytest.raises(TypeError, match="qd has dtype"):
        arm.bias(q, q.float())
    with pytest.raises(ValueError, match="tau contains NaN"):
        arm.acceleration(q, q, torch.full_like(q, math.nan))


# ---- shipped robots and the CLI ---------------------------------------------------------------------------
def test_shipped_robots_dof_and_cli(capsys):
    dof = {name: SerialArm.from_name(name).dof for name in ROBOTS}
    assert dof == {"panda": 7, "ur5": 6, "so101": 5, "two_link": 2}
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "| panda | 7 | panda_link0 -> panda_hand_tcp |" in out and "(gripper)" in out
    import json

    assert main(["robots", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["dof"] for r in rows] == [7, 6, 5, 2]
