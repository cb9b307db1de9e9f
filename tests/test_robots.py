"""The AFNC and its experiment on any serial arm (issue 22): m joints through SerialArm, robot configs,
robot task families, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from afnc_torch.control import AFNC, InverseDynamicsController, PDController
from afnc_torch.plants import SerialArm, TwoLinkArm
from afnc_torch.sim.experiment import (
    ReproduceConfig,
    apply_override,
    build,
    robot_config,
    run,
)
from afnc_torch.sim.simulate import simulate
from afnc_torch.studies.tasks import draw_tasks, robot_family, task_config, task_flags

ROOT = Path(__file__).resolve().parents[1]
THREE_LINK = str(ROOT / "models" / "robots" / "three_link.urdf")
try:
    import pinocchio  # noqa: F401
    HAVE_PIN = True
except ImportError:
    HAVE_PIN = False


def test_two_link_urdf_through_serial_arm_equals_the_two_link_path():
    """The paper's AFNC run on SerialArm(models/two_link.urdf) and on TwoLinkArm (eq. 25): the same
    closed loop to the integrators' rounding (tolerance 1e-8 rad over 1 s: the learner's first rules
    and the law's steps included), each on its float path (Pinocchio's ABA against eq. 25 written out)."""
    cfg = apply_override(ReproduceConfig(), "duration=1.0")
    plant, traj, _ = build(cfg)
    serial = SerialArm.from_name("two_link", disturbance=plant.disturbance)
    recs = []
    for p in (plant, serial):
        _, _, ctrl = build(cfg)
        recs.append(simulate(p, ctrl, traj, cfg.duration, cfg.dt))
    assert recs[0].rules.tolist() == recs[1].rules.tolist()
    diff = float((recs[0].state - recs[1].state).abs().max())
    assert diff < 1e-8, diff
    assert float(recs[0].state.abs().max()) > 0.5  # (a run that moved)


def test_serial_arm_m7_batch_equals_loop():
    """Panda (m = 7): PD and the exact inverse-dynamics controller on 3 arms at once equal each arm
    alone (tensor path, the same per-step map), and the float path equals the tensor path."""
    cfg = robot_config("panda")
    plant, traj, ctrl = build(cfg, "pd_exact_ff")
    m = plant.dof
    assert m == 7 and isinstance(ctrl, InverseDynamicsController)
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    offsets = torch.linspace(-0.05, 0.05, 3, dtype=torch.float64)[:, None] * torch.ones(1, 2 * m)
    xb = x0 + offsets
    for c in (ctrl, PDController(ctrl.K, G_hat=ctrl.G_hat)):
        batch = simulate(plant, c, traj, 0.02, cfg.dt, initial_state=xb, float_path=False)
        for b in range(3):
            one = simulate(plant, c, traj, 0.02, cfg.dt, initial_state=xb[b:b + 1], float_path=False)
            assert torch.allclose(batch.state[:, b], one.state[:, 0], rtol=0, atol=1e-12)
    pytest.importorskip("pinocchio")
    fl = simulate(plant, ctrl, traj, 0.02, cfg.dt, initial_state=x0, float_path=True)
    tn = simulate(plant, ctrl, traj, 0.02, cfg.dt, initial_state=x0, float_path=False)
    assert float((fl.state - tn.state).abs().max()) < 1e-10


def test_afnc_m7_float_path_equals_tensor_path():
    """The AFNC's general-m float path (act_float, update_float) against its tensor path on the Panda
    over 0.05 s (learner samples, the first rules, law steps): the same rules, states to 1e-9 rad."""
    pytest.importorskip("pinocchio")
    cfg = apply_override(robot_config("panda"), "duration=0.05")
    recs = []
    for fp in (True, False):
        plant, traj, ctrl = build(cfg)
        assert isinstance(ctrl, AFNC) and ctrl.m == 7 and ctrl.P.shape == (14, 14)
        x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
        recs.append(simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0, float_path=fp))
    assert recs[0].rules.tolist() == recs[1].rules.tolist() and int(recs[0].rules.max()) > 0
    assert float((recs[0].state - recs[1].state).abs().max()) < 1e-9


def test_robot_config_rules():
    """The derived settings: pose at rest, the path within the position and velocity limits, the
    nominal arm's path torque within the effort limits, the PD rule, the paper's m = 2 weights."""
    cfg = robot_config("panda")
    arm = SerialArm.from_name("panda")
    m = arm.dof
    pose, amp = cfg.robot.nominal_pose, cfg.trajectory.amplitude
    assert cfg.plant.initial_state == pose + [0.0] * m
    for j in range(m):
        assert arm.limits.lower[j] < pose[j] - 1.2 * amp[j] and pose[j] + 1.2 * amp[j] < arm.limits.upper[j]
        assert amp[j] * 2 * math.pi * 1.0 <= arm.limits.velocity[j]
    times = torch.arange(1000, dtype=torch.float64) / 1000
    _, traj, _ = build(cfg, "pd")
    q, qd, qdd = traj(times)
    tau = arm.inverse_dynamics(q, qd, qdd).abs().amax(0)
    assert all(t <= e for t, e in zip(tau.tolist(), arm.limits.effort))
    w = cfg.gains.K2[0] ** 0.5
    assert cfg.gains.K1 == [pytest.approx(2 * 0.7 * w)] * m and w >= 5.0
    assert cfg.input_range_weights == [1.0] + [10.0] * 6 + [1.0] + [10.0] * 6 + [10.0] * 7
    assert cfg.robot.payload == 1.5  # half the rated 3 kg
    # the rule through the two-link arm (no gravity): the paper's gains
    two = robot_config("two_link")
    assert two.gains.K2 == [25.0, 25.0] and two.gains.K1 == [7.0, 7.0]


def test_robot_gains_cover_the_path_gravity():
    """The PD stiffness exceeds the gravity's negative stiffness by OMEGA^2 everywhere on the family's
    largest path with the rated payload (the SO-101's 0.5 rad path met 843 s^-2 against K2 = 204 at the
    pose's rule and PD plus the exact model diverged); the Panda's and UR5's gains stay the pose's rule."""
    from afnc_torch.sim.experiment import OMEGA, RATED_PAYLOAD, desired_signals, gravity_stiffness, load_arm
    from afnc_torch.trajectories import SumOfSines

    pose_rule = {"panda": 93.5610201535563, "ur5": 206.82787239115584}
    for name in ("so101", "panda", "ur5"):
        cfg = robot_config(name)
        m = len(cfg.trajectory.amplitude)
        heavy = load_arm(cfg, payload=RATED_PAYLOAD[name])
        M0 = load_arm(cfg).mass_matrix(torch.tensor([cfg.robot.nominal_pose], dtype=torch.float64))[0]
        wide = SumOfSines([[1.2 * a for a in cfg.trajectory.amplitude]], 1.0, [cfg.robot.phase],
                          cfg.robot.nominal_pose)
        q = desired_signals(wide, torch.arange(200, dtype=torch.float64) / 200)[:, :m]
        assert cfg.gains.K2[0] - gravity_stiffness(heavy, M0, q) >= OMEGA ** 2 - 1e-9
        if name in pose_rule:
            assert cfg.gains.K2 == [pytest.approx(pose_rule[name], rel=1e-12)] * m


def test_bad_robot_and_mismatched_config_refused():
    with pytest.raises(ValueError, match="unknown robot 'nope'") as e:
        robot_config("nope")
    assert "\n" not in str(e.value)
    cfg = robot_config("so101")
    with pytest.raises(ValueError, match="plant.initial_state must be 10 finite numbers") as e:
        apply_override(cfg, "plant.initial_state=[0, 0, 0, 0]")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="gains.K2 must be 5 numbers"):
        apply_override(cfg, "gains.K2=[25, 25]")
    bad = ReproduceConfig.from_dict(cfg.to_dict())
    bad.robot.name = "panda"  # 5 amplitudes for a 7-joint arm
    with pytest.raises(ValueError, match="amplitude has 5 entries, the robot 'panda' has 7 joints"):
        build(bad)


def test_three_link_arm_converges_under_the_defaults():
    """Regression guard: a shipped 3-link URDF (upright, gravity pulling it over) under robot_config's
    defaults; 4 trials: the AFNC within the paper's 0.05 rad from trial 2 and 0.01 rad in trial 4, rules
    added, and better than PD alone (which sags under gravity)."""
    cfg = apply_override(robot_config(THREE_LINK), "duration=4.0")
    rec, ctrl = run(cfg)
    worst = rec.trial_rmse[:, 0].amax(1)
    assert rec.diverged_at is None and int(rec.rules.max()) >= 1
    assert float(worst[1:].max()) <= 0.05 and float(worst[-1]) <= 0.01
    pd, _ = run(cfg, "pd")
    assert float(pd.trial_rmse[-1, 0].amax()) > 2 * float(worst[-1])


def test_robot_family_draws_and_task_config():
    cfg = robot_config("ur5")
    fam = robot_family(cfg)
    assert fam.joints == 6 and fam.tip_payload == [0.0, 5.0] and fam.frequency == [0.5, 1.5]
    tasks = draw_tasks(fam, 3, 7)
    assert [t.to_dict() for t in tasks] == [t.to_dict() for t in draw_tasks(fam, 3, 7)]
    t = tasks[1]
    assert 0 <= t.tip_payload <= 5 and len(t.amplitude_scale) == 6
    assert all(0.6 <= f <= 1.2 for f in t.amplitude_scale)
    c = task_config(cfg, t)
    assert c.robot.payload == t.tip_payload and c.trial_length == pytest.approx(1 / t.frequency)
    assert c.trajectory.amplitude == [a * f for a, f in zip(cfg.trajectory.amplitude, t.amplitude_scale)]
    assert c.disturbance.scale == t.disturbance_scale
    with pytest.raises(ValueError, match="needs a robot config"):
        task_config(ReproduceConfig(), t)


def test_task_flags_cover_every_joint():
    ok = [0.02, 0.01, 0.004, 0.004, 0.004]
    rm = {"q1": ok, "q2": ok, "q3": [0.02, 0.01, 0.004, 0.004, 0.02]}
    mx = {k: [0.1] * 5 for k in rm}
    f = task_flags(rm, mx)
    assert f["claim_track"] and not f["claim_final"]  # joint 3's last trial fails the 0.01 claim
    mx["q3"] = [0.1, 0.1, 0.6, 0.1, 0.1]
    assert task_flags(rm, mx)["diverged"]


def test_two_link_arm_is_the_default():
    cfg = ReproduceConfig()
    assert cfg.robot.name is None
    plant, _, _ = build(cfg, "pd")
    assert isinstance(plant, TwoLinkArm)


def test_robot_input_range_is_centred_on_the_pose():
    """The learner's range of a robot's angles is the path's: pose +- factor A (not +- factor A about 0)."""
    from afnc_torch.sim.experiment import input_range

    cfg = robot_config("panda")
    lo, hi = input_range(cfg)
    m = 7
    for j in range(m):
        assert (lo[j] + hi[j]) / 2 == pytest.approx(cfg.robot.nominal_pose[j], abs=1e-12)
        assert hi[j] - lo[j] == pytest.approx(2 * 1.2 * cfg.trajectory.amplitude[j])
        assert lo[m + j] == -hi[m + j]


def test_limit_based_input_range_is_the_urdfs_limits_and_reaches_the_learner():
    """input_range_source="limits" (the measured alternative of issue 22 item 1): the angles' range is the
    URDF's position limits, the velocities' its velocity limits, the accelerations' the path's, each
    times the weights about its centre; the AFNC's learner scales by that range. The paper's arm (no
    limits) and an unknown source are refused."""
    from afnc_torch.sim.experiment import input_range, load_arm

    cfg = apply_override(robot_config("ur5"), "input_range_source=limits")
    lim = load_arm(cfg).limits
    lo, hi = input_range(cfg)
    path_lo, path_hi = input_range(robot_config("ur5"))
    m = 6
    for j in range(m):
        assert lo[j] == pytest.approx(float(lim.lower[j])) and hi[j] == pytest.approx(float(lim.upper[j]))
        assert hi[m + j] == pytest.approx(float(lim.velocity[j])) and lo[m + j] == -hi[m + j]
        assert (lo[2 * m + j], hi[2 * m + j]) == (path_lo[2 * m + j], path_hi[2 * m + j])
    wlo, whi = input_range(cfg, weighted=True)
    w = cfg.input_range_weights
    for j in range(3 * m):
        assert whi[j] - wlo[j] == pytest.approx(w[j] * (hi[j] - lo[j]))
    _, _, ctrl = build(cfg)
    assert ctrl.learner.input_max.tolist() == pytest.approx(whi)
    with pytest.raises(ValueError, match="needs a robot"):
        apply_override(ReproduceConfig(), "input_range_source=limits")
    with pytest.raises(ValueError, match="input_range_source must be one of"):
        apply_override(robot_config("ur5"), "input_range_source=joints")


def test_mujoco_plant_steps_as_serial_arm():
    """MuJoCo's RK4 on the same URDF (fingers fixed, the payload a fused point mass): forward dynamics to
    1e-12 relative of SerialArm's, one step without disturbance equal to SerialArm's RK4 (Pinocchio's
    ABA) to 1e-10; a rerun on the same plant object gives the same record (a fresh MjData per run)."""
    pytest.importorskip("mujoco")
    pytest.importorskip("pinocchio")
    from afnc_torch.plants.mujoco_arm import MujocoArm

    arm = SerialArm.from_name("panda", payload={"mass": 1.3})
    mj = MujocoArm(SerialArm.from_name("panda"), payload=1.3)
    g = torch.Generator().manual_seed(3)
    q, qd, tau = (torch.rand(4, 7, generator=g, dtype=torch.float64) - 0.5 for _ in range(3))
    a_ref = arm.acceleration(q, qd, tau)
    assert float((mj.acceleration(q, qd, tau) - a_ref).abs().max() / a_ref.abs().max()) < 1e-12
    s1, _ = arm.float_functions()
    s2, _ = mj.float_functions()
    x = torch.cat([q[0], qd[0]]).tolist()
    u = tau[0].tolist()
    diff = max(abs(a - b) for a, b in zip(s1(x, u, 0.0, 1e-3), s2(x, u, 0.0, 1e-3)))
    assert diff < 1e-10
    cfg = apply_override(apply_override(robot_config("panda"), "robot.engine=mujoco"), "duration=0.2")
    plant, traj, ctrl = build(cfg, "pd_exact_ff")
    assert isinstance(plant, MujocoArm)
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    r1 = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0)
    r2 = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0)
    assert torch.equal(r1.state, r2.state)
    torch_plant, _, _ = build(apply_override(cfg, "robot.engine=torch"), "pd_exact_ff")
    r3 = simulate(torch_plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0)
    # tau_d held at the step's midpoint: measured 6.5e-6 (a velocity) over 0.2 s
    assert float((r1.state - r3.state).abs().max()) < 3e-5


def test_mujoco_engine_needs_a_robot():
    with pytest.raises(ValueError, match="needs a robot"):
        apply_override(ReproduceConfig(), "robot.engine=mujoco")


@pytest.mark.slow
def test_mujoco_tasks_workers_2_equal_workers_1():
    pytest.importorskip("mujoco")
    from afnc_torch.studies.tasks import run_tasks

    cfg = apply_override(robot_config("panda"), "robot.engine=mujoco")
    fam = robot_family(cfg, trials=5)
    tasks = draw_tasks(fam, 2, 0)
    one = run_tasks(cfg, tasks, controller="pd_exact_ff", workers=1)
    two = run_tasks(cfg, tasks, controller="pd_exact_ff", workers=2)
    for a, b in zip(one, two):
        assert a["trial_rmse"] == b["trial_rmse"] and a["trial_max_error"] == b["trial_max_error"]


def test_robot_nominal_has_a_float_form_equal_to_the_tensor_rnea():
    """The AFNC's nominal model of a robot takes its float form (Pinocchio's rnea: the 1 kHz loop's learner
    samples without tensors) and it equals SerialArm's RNEA to 1e-12 relative."""
    pytest.importorskip("pinocchio")
    cfg = robot_config("panda")
    _, _, ctrl = build(cfg)
    fn = ctrl._nominal_function()
    assert fn is not None
    g = torch.Generator().manual_seed(5)
    z = torch.rand(3, 21, generator=g, dtype=torch.float64) - 0.5
    ref = ctrl.nominal(z[:, :7], z[:, 7:14], z[:, 14:])
    got = torch.tensor([fn(row) for row in z.tolist()], dtype=torch.float64)
    assert float((got - ref).abs().max() / ref.abs().max()) < 1e-12


def test_frozen_afnc_batch_m7_equals_each_arm_alone():
    """FrozenAFNCBatch (one W per plant, the law per plant) on 3 Panda arms with different payloads equals
    three B = 1 runs, each arm alone (0.02 s: two law steps, from an AFNC's learned structure)."""
    from afnc_torch.sim.evaluate import FrozenAFNCBatch

    cfg = apply_override(robot_config("panda"), "duration=0.05")
    rec, afnc = run(cfg)
    assert afnc.policy.num_rules > 0
    _, traj, _ = build(cfg, "pd")
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    masses = [0.0, 1.0, 2.5]
    dist = build(cfg, "pd")[0].disturbance
    batch_arm = SerialArm.from_name("panda", payload={"mass": torch.tensor(masses, dtype=torch.float64)},
                                    disturbance=dist)
    ctrl = FrozenAFNCBatch(afnc.policy, 3, afnc.K, afnc.G_hat, cfg.afnc)
    both = simulate(batch_arm, ctrl, traj, 0.02, cfg.dt, initial_state=x0.expand(3, -1).clone())
    for b, mass in enumerate(masses):
        arm = SerialArm.from_name("panda", payload={"mass": mass}, disturbance=dist)
        one = simulate(arm, FrozenAFNCBatch(afnc.policy, 1, afnc.K, afnc.G_hat, cfg.afnc), traj, 0.02,
                       cfg.dt, initial_state=x0, float_path=False)
        assert float((both.state[:, b] - one.state[:, 0]).abs().max()) < 1e-12
    assert float((both.state[:, 0] - both.state[:, 2]).abs().max()) > 1e-6  # (the payloads differ)


def test_warm_start_threshold_in_the_robots_units():
    """--init on a robot: WARM_START's e_min (4 N m on the two-link arm) scaled by the robot config's
    threshold factor (e_max / the default's), as robot_config scales the defaults; the two-link arm
    keeps 4."""
    import argparse

    from afnc_torch.cli.reproduce import load_config
    from afnc_torch.sim.experiment import DEFAULT_GFNN

    def cfg(robot):
        return load_config(argparse.Namespace(config=None, robot=robot, base=None, tip=None, plant=None,
                                              duration=None, dt=None, seed=None, init="m", preset=None,
                                              sensing=None, set=[]))

    base = robot_config(THREE_LINK)
    ratio = base.afnc.gfnn["e_max"] / DEFAULT_GFNN["e_max"]
    assert abs(ratio - 1) > 0.1
    warm = cfg(THREE_LINK)
    assert warm.afnc.gfnn["e_min"] == pytest.approx(4.0 * ratio, rel=1e-12)
    assert warm.afnc.prior is None and warm.afnc.gfnn["e_max"] == base.afnc.gfnn["e_max"]
    assert cfg(None).afnc.gfnn["e_min"] == 4.0


def test_a_payload_within_the_rating_does_not_trip_the_supervisor():
    """Regression guard (issue 22): SO-101 family task 28 of seed 0 (0.248 kg of its rated 0.25 kg, 0.76 Hz)
    under the defaults, 3.5 s. With the supervisor's limits from the payload-free URDF alone
    (``robot.rated_payload=0``) it trips at 2.71 s, just after arming (2.64 s), into PD alone, which sags
    under the wrist's gravity (the family's "diverged" tasks); with the rated arm in the envelope its V
    stays below an eighth of the limit (0.124 measured; asserted <= 0.5). (Before the memory in periods,
    UR5 task 16 tripped likewise at 4.1 s; with it, the UR5's tasks no longer reach the old limit.)
    Run with the noisy sensors' window N = 20 (``afnc.filter_steps=20``), the case it was measured in:
    under the ideal sensor's N = 10 (the default there since the sixth session) the payload-free envelope
    no longer trips on this task. And with one width shrink per sample (``afnc.gfnn.width_every=1``), the
    learner of that case: with the seventh session's one shrink per filter window the payload-free
    envelope does not trip here either (docs/sensing.md, "After a change")."""
    base = apply_override(robot_config("so101"), "afnc.filter_steps=20")
    base = apply_override(base, "afnc.gfnn.width_every=1")
    task = draw_tasks(robot_family(base), 64, 0)[28]
    assert 0.24 < task.tip_payload <= 0.25 and 0.7 < task.frequency < 0.8
    for rated in (None, 0):
        cfg = base if rated is None else apply_override(base, f"robot.rated_payload={rated}")
        rec, ctrl = run(apply_override(task_config(cfg, task), "duration=3.5"))
        g = ctrl.guard
        e = rec.error[:, 0]
        V = torch.einsum("ti,ij,tj->t", e, torch.tensor(g.P, dtype=e.dtype), e)
        armed = V[int(round(g.armed_from / cfg.dt)):]
        if rated is None:
            assert g.trip_time is None and float(armed.max()) <= 0.5 * g.v_late
        else:
            assert g.trip_time is not None and g.armed_from <= g.trip_time < 3.0


def test_the_balanced_payload_equalises_the_inertia_error_at_both_ends_of_the_rating():
    """balanced_payload against its definition: a scalar joint (M(p) = a + p u) has the closed form
    p = R a / (2 a + R u); on the shipped arms, with mass matrices of arms loaded with the payload itself
    (not the affine form the function assumes), rho(I - M(p) M(0)^-1) = rho(I - M(p) M(R)^-1) to 1e-6,
    and p is in (0, R / 2] (R / 2 only where the payload is light against the arm)."""
    from afnc_torch.sim.experiment import RATED_PAYLOAD, load_arm, nominal_payload_of
    from afnc_torch.sim.nominal import balanced_payload

    for a, u, R in ((2.0, 0.5, 3.0), (0.01, 0.04, 0.25), (1.0, 1e-6, 5.0)):
        got = balanced_payload(torch.tensor([[a]]), torch.tensor([[a + R * u]]), R)
        assert got == pytest.approx(R * a / (2 * a + R * u), rel=1e-6)
    assert balanced_payload(torch.eye(2), torch.eye(2), 0.0) == 0.0

    def rho(A):
        return float(torch.linalg.eigvals(A).abs().max())

    for name in ("panda", "ur5", "so101"):
        cfg = robot_config(name)
        R, p = RATED_PAYLOAD[name], nominal_payload_of(cfg)
        q = torch.tensor([cfg.robot.nominal_pose], dtype=torch.float64)
        M = {kg: load_arm(cfg, payload=kg).mass_matrix(q)[0] for kg in (0.0, p, R)}
        eye = torch.eye(M[0.0].shape[0], dtype=torch.float64)
        lo, hi = rho(eye - M[p] @ torch.linalg.inv(M[0.0])), rho(eye - M[p] @ torch.linalg.inv(M[R]))
        assert lo == pytest.approx(hi, abs=1e-6) and 0 < p <= R / 2, (name, p, lo, hi)


def test_the_nominal_arm_carries_the_nominal_payload():
    """The AFNC's nominal model (the shift of its learner's samples to the path, and its prior) is the URDF's
    arm with ``nominal_payload_of`` at the tip: the balanced payload by default, ``robot.nominal_payload``
    when set, the URDF alone for the paper's arm; G_hat stays the URDF arm's."""
    from afnc_torch.sim.experiment import load_arm, nominal_payload_of

    cfg = robot_config("so101")
    z = torch.tensor([cfg.robot.nominal_pose], dtype=torch.float64)
    qd, qdd = torch.full_like(z, 0.3), torch.full_like(z, -2.0)
    balanced = nominal_payload_of(cfg)
    assert 0.07 < balanced < 0.09  # (0.0801 kg of the rated 0.25)
    for setting, kg in ((None, balanced), ("0.2", 0.2), ("0", 0.0)):
        c = cfg if setting is None else apply_override(cfg, f"robot.nominal_payload={setting}")
        assert nominal_payload_of(c) == kg
        _, _, ctrl = build(c)
        want = load_arm(c, payload=kg).inverse_dynamics(z, qd, qdd)
        got = torch.as_tensor(ctrl.nominal(z, qd, qdd), dtype=torch.float64).reshape(want.shape)
        assert torch.allclose(got, want, rtol=0, atol=1e-12), (setting, got, want)
        if HAVE_PIN:  # the float form the loop takes (Pinocchio's RNEA) carries the same payload
            x = z[0].tolist() + qd[0].tolist() + qdd[0].tolist()
            fl = torch.tensor(ctrl.nominal.__self__.float_inverse_dynamics()(x), dtype=torch.float64)
            assert torch.allclose(fl, want[0], rtol=0, atol=1e-10)
        assert torch.equal(ctrl.G_hat, build(cfg)[2].G_hat)
    assert nominal_payload_of(ReproduceConfig()) == 0.0
    assert nominal_payload_of(apply_override(cfg, "robot.rated_payload=0")) == 0.0
    with pytest.raises(ValueError, match="robot.nominal_payload must be null or a finite number >= 0") as e:
        apply_override(cfg, "robot.nominal_payload=-0.1")
    assert "\n" not in str(e.value)


def _worse_joint_by_setting(base, task, key, values, *, trials):
    """{value: the worse joint's RMSE in the last of ``trials`` trials} of a family task, per value."""
    worse = {}
    for v in values:
        cfg = apply_override(task_config(base, task), f"{key}={v}")
        rec, _ = run(apply_override(cfg, f"duration={trials / task.frequency!r}"))
        worse[v] = float(rec.trial_rmse[trials - 1, 0].max())
    return worse


def test_the_shift_with_the_balanced_payload_converges_where_the_urdf_alone_stalls():
    """Regression guard (issue 22): SO-101 family task 39 of seed 0 (0.187 kg of its rated 0.25 kg, 0.73 Hz)
    under the defaults, 4 trials. The learner's samples are moved to the desired path by the nominal arm
    (``afnc.sample_at="desired"``); with the URDF's payload-free arm (``robot.nominal_payload=0``) the
    shift's error, the payload's torque change across the tracking error, keeps the error from falling
    (trial 4: 0.099 rad measured, 0.066 in trial 10); with the balanced nominal payload (0.080 kg, a
    mismatch of 0.107 kg) trial 4 is 0.0005 rad. Asserted: <= 0.01 against > 0.05. With the noisy sensors'
    window N = 20 (``afnc.filter_steps=20``), the case it was measured in; under the ideal sensor's N = 10
    the payload-free arm stalls less (trial 4: 0.023 rad), the balanced payload still better. And with one
    width shrink per sample (``afnc.gfnn.width_every=1``), the learner of that case: under the seventh
    session's one shrink per filter window the payload-free arm no longer stalls here (trial 4: 0.0026
    rad, the balanced payload 0.0006; docs/sensing.md, "After a change")."""
    base = apply_override(robot_config("so101"), "afnc.filter_steps=20")
    base = apply_override(base, "afnc.gfnn.width_every=1")
    task = draw_tasks(robot_family(base), 64, 0)[39]
    assert 0.18 < task.tip_payload < 0.19 and 0.7 < task.frequency < 0.75
    worse = _worse_joint_by_setting(base, task, "robot.nominal_payload", ("null", "0"), trials=4)
    assert worse["null"] <= 0.01 < 0.05 < worse["0"], worse


def test_the_learners_memory_in_periods_where_it_was_needed():
    """``afnc.memory_period`` in the case it was made for (issue 22, second pass; an option in the third,
    the default again since the sixth session, docs/robots.md): UR5 family task 44 of seed 0 (4.0 kg,
    0.55 Hz: a 1.8 s trial), 3 trials, with the URDF's payload-free nominal arm (``robot.nominal_payload=0``,
    the defaults of that pass). With the forgetting per sample of the 1 Hz paper task (a memory of 0.2 s, a
    ninth of this trial) rules are pruned and re-added and the error grows (trial 3: 0.087 rad measured);
    with ``memory_period=1`` (a fifth of the trial) trial 3 is 0.0031 rad. Asserted: <= 0.01 against > 0.05.
    Under the defaults (the balanced nominal payload) the task needs neither: 0.0006 rad without it.
    With the noisy sensors' window N = 20 (``afnc.filter_steps=20``), the case it was made in (under the
    ideal sensor's N = 10: 0.0015 against 0.046 rad). With the learner it was measured with
    (``afnc.gfnn.width_evidence=sample``, the spec's per-sample width test, as before the eighth session;
    under that session's default the same comparison gives 0.012 against 0.074 rad)."""
    base = apply_override(robot_config("ur5"), "robot.nominal_payload=0")
    base = apply_override(base, "afnc.filter_steps=20")
    base = apply_override(base, "afnc.gfnn.width_evidence=sample")
    task = draw_tasks(robot_family(base), 64, 0)[44]
    assert task.frequency < 0.6 and task.tip_payload > 3.5
    worse = _worse_joint_by_setting(base, task, "afnc.memory_period", ("1.0", "null"), trials=3)
    assert worse["1.0"] <= 0.01 < 0.05 < worse["null"], worse


def test_the_family_draws_payloads_up_to_the_configured_rating():
    """robot.rated_payload is the one rating: the family's payload range follows it (default the shipped
    robot's RATED_PAYLOAD), as the supervisor's envelope does."""
    from afnc_torch.sim.experiment import RATED_PAYLOAD

    base = robot_config("so101")
    assert robot_family(base).tip_payload == [0.0, RATED_PAYLOAD["so101"]]
    assert robot_family(apply_override(base, "robot.rated_payload=0.5")).tip_payload == [0.0, 0.5]


def test_warm_start_benchmark_builds_the_configs_of_afnc_reproduce(tmp_path):
    """benchmarks/warm_start.py's cold and warm configs are those of ``afnc reproduce --robot R --set
    plant.initial_state=[q_d(0), q_d'(0)]`` without and with ``--init MODEL`` (the CLI's
    ``load_config``: WARM_START and its e_min in the robot's units), and the initial state is the desired
    path's at t = 0."""
    import importlib.util
    import json
    from pathlib import Path

    import torch

    from afnc_torch.cli import build_parser
    from afnc_torch.cli.reproduce import load_config
    from afnc_torch.sim.experiment import desired_trajectory

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "warm_start.py"
    spec = importlib.util.spec_from_file_location("warm_start_bench", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    robot = THREE_LINK
    cold = bench.config_for(robot, "cold", [])
    q, qd, _ = desired_trajectory(cold)(torch.zeros(1, dtype=torch.float64))
    assert cold.plant.initial_state == q[0].tolist() + qd[0].tolist()
    x0 = json.dumps(cold.plant.initial_state)
    for mode, extra in (("cold", []), ("warm", ["--init", str(tmp_path / "m")])):
        args = build_parser().parse_args(["reproduce", "--robot", robot, "--set", f"plant.initial_state={x0}"]
                                         + extra)
        assert bench.config_for(robot, mode, []).to_dict() == load_config(args).to_dict(), mode


def test_learner_dimension_replay_is_the_closed_loops_learner():
    """benchmarks/learner_dimension.py replays the closed loop's learner samples (three_link, 2 s):
    the default variant's replay ends in the loop's own model bit for bit (else the benchmark raises),
    and every variant's path error is finite."""
    import importlib.util

    path = ROOT / "benchmarks" / "learner_dimension.py"
    spec = importlib.util.spec_from_file_location("learner_dimension_bench", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cfg = robot_config(THREE_LINK)
    cfg = apply_override(cfg, "duration=2.0")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # (as the benchmark runs: with 2 threads the loop's and the replay's
    try:  # reductions may split differently, ~1e-12 relative apart)
        out = bench.measure_task(cfg)
    finally:
        torch.set_num_threads(threads)
    assert out["m"] == 3 and out["samples"] > 100
    for name in bench.VARIANTS:
        assert math.isfinite(out[name]["worse_joint_pct"]) and out[name]["rules"] >= 1
    # the recorded stream is every sample the learner saw
    xs, ts, ctrl = bench.record_samples(cfg)
    assert len(xs) == ctrl.learner.num_seen
