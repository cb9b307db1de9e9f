"""Never a runaway arm: the AFNC's supervisor and the saturation of the learned feed-forward.

The sabotage tests break the learner three ways (a refit replaced by noise, targets replaced by noise, a
refit of the wrong sign and three times the size) and check that after trial 2 the arm's error stays in
the envelope PD alone gives on the same task, while the same sabotage without the supervisor and the
saturation runs the arm away (so the test can fail).
"""

import contextlib
import functools
import math

import pytest
import torch

from afnc_torch.control import AFNC, AFNCConfig, Supervisor
from afnc_torch.sim.experiment import (
    ReproduceConfig,
    apply_override,
    build,
    input_range_of,
    nominal_references,
)
from afnc_torch.sim.simulate import simulate
from afnc_torch.studies.tasks import Task, task_config

DURATION = 3.0  # trial 3 is "after trial 2"; the transient of a trip in trials 1-2 ends there


def _sabotage(ctrl, mode: str, seed: int = 0) -> None:
    gen = torch.Generator().manual_seed(seed)
    learner = ctrl.learner
    if mode == "noise_refit":  # every refit after a structure edit returns noise of 1000 N m
        def refit():
            w = learner.model.weight
            with torch.no_grad():
                w.copy_(torch.randn(w.shape, generator=gen, dtype=w.dtype) * 1e3)
        learner._refit_window = refit
    elif mode == "garbage_data":  # the learner is fed torques that are noise of 500 N m
        observe = learner.observe
        learner.observe = lambda x, t: observe(x, torch.randn(t.shape, generator=gen, dtype=t.dtype) * 500)
    elif mode == "flipped_refit":  # every refit comes out with the wrong sign, three times too large
        refit_window = learner._refit_window

        def refit():
            refit_window()
            with torch.no_grad():
                learner.model.weight.mul_(-3.0)
        learner._refit_window = refit
    else:
        raise AssertionError(mode)


def _run(cfg, controller=None, mode=None):
    plant, traj, ctrl = build(cfg, controller)
    if mode is not None:
        _sabotage(ctrl, mode)
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    rec = simulate(plant, ctrl, traj, DURATION, cfg.dt, initial_state=x0, trial_length=cfg.trial_length)
    per = int(round(cfg.trial_length / cfg.dt))
    if rec.diverged_at is not None:
        return ctrl, torch.full((2,), math.inf, dtype=torch.float64)
    return ctrl, rec.error[2 * per:, 0, :2].abs().amax(0)  # max |e_j| after trial 2


@functools.cache
def _pd_envelope(task_key: str):
    return _run(task_config(ReproduceConfig(), TASKS[task_key]), "pd")[1]


PAPER = Task.paper()
LIGHT = Task(index=1, me=1.0, amplitude=[0.9, 0.42], disturbance_scale=0.0, frequency=1.0)
TASKS = {"paper": PAPER, "light": LIGHT}


MECHANISMS_OFF = ("afnc.guard_ratio=inf", "afnc.ff_limit=inf", "afnc.model_gate=false")


def _without(cfg, *sets):
    for a in sets:
        cfg = apply_override(cfg, a)
    return cfg


@pytest.mark.parametrize("mode", ["noise_refit", "garbage_data", "flipped_refit"])
def test_sabotaged_learner_stays_in_pds_envelope_after_trial_2(mode):
    """The three sabotages from t = 0 on the paper's task. What acts, measured with the defaults of issue
    11's second pass: noise_refit and flipped_refit are held off by the model gate from the first structure
    edit on (PD alone while it is closed; the supervisor trips at 2.52 s on a switch's transient): max |e|
    after trial 2 1.0263 / 1.2978 rad against PD's 1.0247 / 1.2985 (0.15 % above on joint 1);
    garbage_data trips the supervisor at 0.048 s: 1.0306 / 1.2981 (0.6 %, the decay of PD's own start-up
    transient from the state of the trip). The bound allows 2 %; a runaway is 3-100 x PD's. Each sabotage
    with the spec's width rule (``afnc.gfnn.width_every=1``: a reshape, and so a refit, at any sample):
    under the seventh session's one shrink per filter window a refit is rarer, and flipped_refit without
    the mechanisms reaches only 1.7 / 1.9 x PD's (5.1 / 7.5 x with the spec's rule); the guarded runs
    are the same either way (measured: 1.0006 / 0.9995 x PD's)."""
    cfg = apply_override(task_config(ReproduceConfig(), PAPER), "afnc.gfnn.width_every=1")
    pd = _pd_envelope("paper")
    ctrl, guarded = _run(cfg, mode=mode)
    assert ctrl.gated_samples > 0 or (ctrl.guard.tripped and ctrl.guard.trip_time < 2.0)
    assert (guarded <= 1.02 * pd).all(), (guarded, pd)
    ctrl, unguarded = _run(_without(cfg, *MECHANISMS_OFF), mode=mode)
    assert ctrl.guard is None and ctrl.gated_samples == 0
    # the sabotage is real: a runaway arm without the mechanisms (measured: 9.0 / 19.7, 2.9 / 7.4 and 5.1 /
    # 7.5 x PD's for noise_refit, garbage_data, flipped_refit)
    assert (unguarded > 3 * pd).any(), (unguarded, pd)


@pytest.mark.parametrize("mode", ["noise_refit", "flipped_refit"])
def test_model_gate_alone_holds_a_broken_refit_off(mode):
    """Without the supervisor and the saturation, the gate alone: a refit whose model explains the window
    worse than no learned term is not used (PD alone while the gate is closed)."""
    cfg = _without(task_config(ReproduceConfig(), PAPER), "afnc.guard_ratio=inf", "afnc.ff_limit=inf")
    ctrl, gated = _run(cfg, mode=mode)
    assert ctrl.guard is None and ctrl.gated_samples > 0
    # measured: 1.0263 / 1.2978 rad against PD's 1.0247 / 1.2985 (the residue of the gate's switches)
    assert (gated <= 1.02 * _pd_envelope("paper")).all(), gated


def test_sabotage_on_a_light_arm_without_disturbance():
    """A task whose PD envelope is half the paper's (the nominal model's overestimates it)."""
    cfg = task_config(ReproduceConfig(), LIGHT)
    pd = _pd_envelope("light")
    ctrl, guarded = _run(cfg, mode="noise_refit")
    assert ctrl.guard.tripped or ctrl.gated_samples > 0
    assert (guarded <= 1.02 * pd).all(), (guarded, pd)  # measured: 0.56986 / 0.54565, PD's to 1e-6


def test_the_papers_task_does_not_trip_and_keeps_its_result():
    cfg = ReproduceConfig(duration=3.0)
    plant, traj, ctrl = build(cfg)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    plant, traj, free = build(_without(cfg, *MECHANISMS_OFF))
    ref = simulate(plant, free, traj, cfg.duration, cfg.dt)
    assert not ctrl.guard.tripped and ctrl.gated_samples == 0
    # neither mechanism acts on the paper's task: the same run step for step
    torch.testing.assert_close(rec.state, ref.state, rtol=0, atol=0)


def test_supervisor_trips_on_v_above_the_limit_and_latches():
    P = [[2.0, 0.5], [0.5, 1.0]]
    s = Supervisor(P, v_early=10.0, v_late=1.0, period=1.0)
    assert s.armed_from == 2.0 and not s.tripped
    e = [1.0, 2.0]
    assert s.value(e) == pytest.approx(2 * 1 + 2 * 0.5 * 1 * 2 + 1 * 4)  # e^T P e = 8
    assert s.alpha(0.5, e) == 1.0  # 8 <= v_early
    assert s.alpha(2.5, [0.1, 0.1]) == 1.0
    assert s.alpha(2.5, e) == 0.0 and s.trip_time == 2.5  # 8 > v_late
    assert s.alpha(3.0, [0.0, 0.0]) == 0.0  # latched
    s.reset()
    assert not s.tripped and s.alpha(0.1, [math.nan, 0.0]) == 0.0 and s.trip_time == 0.1  # NaN trips
    with pytest.raises(ValueError, match="v_late"):
        Supervisor(P, v_early=1.0, v_late=0.0, period=1.0)
    with pytest.raises(ValueError, match="period"):
        Supervisor(P, v_early=1.0, v_late=1.0, period=math.inf)


def test_limits_come_from_the_nominal_arm_only():
    """The references depend on the desired path and the gains, not on the true plant or disturbance."""
    base = task_config(ReproduceConfig(), PAPER)
    other = task_config(ReproduceConfig(), Task(index=0, me=3.0, amplitude=[1.5, 0.7], disturbance_scale=0.2,
                                                frequency=1.0, delta_e=0.1, Ie=0.4))
    _, _, a = build(base)
    _, _, b = build(other)
    assert a.guard.v_early == b.guard.v_early and a.guard.v_late == b.guard.v_late
    assert torch.equal(a._ff_limit, b._ff_limit)
    scale, (v12, v2) = nominal_references(base, a.K, a.G_hat)
    assert v12 >= v2 > 0 and a.guard.v_late == pytest.approx(base.afnc.guard_ratio ** 2 * v2)
    torch.testing.assert_close(a._ff_limit, base.afnc.ff_limit * torch.tensor(scale, dtype=torch.float64))


@pytest.mark.parametrize("grad", ["no_grad", "autograd"])
@pytest.mark.parametrize("prior", [None, "nominal"])
@pytest.mark.parametrize("path", ["tensor", "float"])
def test_saturation_and_trip_per_step(path, prior, grad):
    """tau = alpha (clamp(W^T Phi(z_bar_d), +-ff_limit tau_bar) [+ tau_nom(z_bar_d)]) + G_hat^-1 K e at every
    step, on both paths, with and without the nominal prior (tau_nom: the URDF arm's inverse dynamics); the
    trip happens at the same step on both. Under ``torch.no_grad`` (as ``simulate`` runs the loop) the block's
    regressor, product and saturation take the NumPy branch; with autograd on (the policy's parameters
    require grad), the tensor branch: both are checked."""
    with torch.no_grad() if grad == "no_grad" else contextlib.nullcontext():
        _saturation_and_trip_per_step(path, prior, grad)


def _saturation_and_trip_per_step(path, prior, grad):
    from afnc_torch.plants import TwoLinkArm

    cfg = ReproduceConfig() if prior is None else apply_override(ReproduceConfig(), "afnc.prior=nominal")
    _, _, ctrl = build(cfg)
    T = 600
    times = torch.arange(T, dtype=torch.float64) * cfg.dt
    from afnc_torch.sim.simulate import desired_signals
    from afnc_torch.trajectories import EllipseTrajectory

    desired = desired_signals(EllipseTrajectory(), times)
    ctrl.start(times, desired, cfg.dt)
    nominal = TwoLinkArm().inverse_dynamics(desired[:, :2], desired[:, 2:4], desired[:, 4:])
    if prior is None:
        nominal = torch.zeros_like(nominal)
    # a network with one rule and huge weights: its feed-forward saturates
    ctrl.policy.add_rules(torch.zeros(1, 6, dtype=torch.float64), torch.ones(1, 6, dtype=torch.float64))
    with torch.no_grad():
        ctrl.policy.weight.normal_(generator=torch.Generator().manual_seed(1)).mul_(1e5)
    ctrl._k0 = -1
    lim = ctrl._ff_limit
    tripped_at = None
    for k in range(T):
        off = 0.0 if k < 200 else 0.05 * (k - 200)  # an error growing from step 200: the trip
        state = desired[k:k + 1, :4] - off
        e = desired[k, :4] - state[0]
        ff = ctrl.policy(desired[k:k + 1])[0]
        expect_ff = torch.maximum(torch.minimum(ff, lim), -lim)
        was = ctrl.guard.tripped
        if path == "float":
            tau = torch.tensor(ctrl.act_float(k, state[0].tolist()), dtype=torch.float64)
        else:
            tau = ctrl.act(k, state)[0]
        if ctrl.guard.tripped and not was:
            tripped_at = k
        alpha = 0.0 if ctrl.guard.tripped else 1.0
        torch.testing.assert_close(tau, alpha * (nominal[k] + expect_ff) + ctrl.pd_gain_T.t() @ e, rtol=1e-12,
                                   atol=1e-9)
        if k < 200:
            assert (expect_ff.abs() == lim).any()  # the saturation acts
        # the branch the block took: the NumPy arrays without autograd, tensors with it
        assert (ctrl._phi_np is not None) == (grad == "no_grad"), k
    assert tripped_at is not None
    v = ctrl.guard.value((0.05 * (tripped_at - 200) * torch.ones(4, dtype=torch.float64)).tolist())
    v_before = ctrl.guard.value((0.05 * (tripped_at - 201) * torch.ones(4, dtype=torch.float64)).tolist())
    assert v > ctrl.guard.v_early >= v_before  # the first step above the limit


def test_afnc_without_references_has_neither_mechanism():
    from afnc_torch.control import pd_gain_matrix

    K = pd_gain_matrix([25.0, 25.0], [7.0, 7.0])
    ctrl = AFNC(K, None, AFNCConfig(), input_range=input_range_of(ReproduceConfig()))
    assert ctrl.guard is None and ctrl._ff_limit is None
    with pytest.raises(ValueError, match="torque_scale"):
        AFNC(K, None, AFNCConfig(), input_range=input_range_of(ReproduceConfig()), torque_scale=[1.0, -1.0])
    with pytest.raises(ValueError, match="pd_envelope"):
        AFNC(K, None, AFNCConfig(), input_range=input_range_of(ReproduceConfig()), pd_envelope=[1.0, 1.0])
    with pytest.raises(ValueError, match="guard_ratio"):
        AFNCConfig(guard_ratio=0.0)


def test_start_of_a_new_run_resets_a_tripped_supervisor():
    """The trip is latched within a run only: ``start`` (a new run, as ``simulate`` calls it) clears it, so
    a reused controller puts the learned term back at its first step (alpha = 1)."""
    from afnc_torch.sim.simulate import desired_signals
    from afnc_torch.trajectories import EllipseTrajectory

    cfg = ReproduceConfig()
    _, _, ctrl = build(cfg)
    T = 50
    times = torch.arange(T, dtype=torch.float64) * cfg.dt
    desired = desired_signals(EllipseTrajectory(), times)
    ctrl.policy.add_rules(torch.zeros(1, 6, dtype=torch.float64), torch.ones(1, 6, dtype=torch.float64))
    with torch.no_grad():
        ctrl.policy.weight.fill_(1.0)
    for run in range(2):
        ctrl.start(times, desired, cfg.dt)
        assert not ctrl.guard.tripped and ctrl.guard.trip_time is None, run
        on_path = desired[:1, :4]
        ff = torch.maximum(torch.minimum(ctrl.policy(desired[:1])[0], ctrl._ff_limit), -ctrl._ff_limit)
        assert bool((ff != 0).all())
        torch.testing.assert_close(ctrl.act(0, on_path)[0], ff, rtol=1e-12, atol=1e-12)  # alpha = 1, e = 0
        ctrl.act(1, on_path - 10.0)  # V far above the limit: the trip
        assert ctrl.guard.tripped and ctrl.guard.trip_time == pytest.approx(cfg.dt)
        torch.testing.assert_close(ctrl.act(2, desired[2:3, :4])[0], torch.zeros(2, dtype=torch.float64))


def test_pd_alone_on_the_rated_arm_never_trips_the_supervisor():
    """The supervisor's limits cover what its own fallback, PD alone, does on the heaviest arm the datasheet
    allows (the URDF's with the rated payload at the tip, no disturbance): V of that run stays within
    v_late over trial 2 and within v_early before. Without the rated arm in ``nominal_references`` (the
    limits from the payload-free URDF alone) the same run exceeds v_late (SO-101: 6.5x), so a payload within
    the rating tripped the supervisor on an AFNC still learning and already better than PD on that arm."""
    from afnc_torch.adaptive.lyapunov import lyap
    from afnc_torch.control import PDController
    from afnc_torch.sim.experiment import (
        RATED_PAYLOAD,
        desired_trajectory,
        load_arm,
        rated_payload_of,
        robot_config,
    )

    cfg = robot_config("so101")
    assert rated_payload_of(cfg) == RATED_PAYLOAD["so101"] > 0
    _, _, ctrl = build(cfg)
    heavy = load_arm(cfg, payload=RATED_PAYLOAD["so101"])  # independent of nominal_references' own run
    pd = PDController(ctrl.K, pd=cfg.afnc.pd, G_hat=ctrl.G_hat)
    n = int(round(cfg.trial_length / cfg.dt))
    rec = simulate(heavy, pd, desired_trajectory(cfg), 2 * n * cfg.dt, cfg.dt,
                   initial_state=torch.tensor([cfg.plant.initial_state], dtype=torch.float64))
    e = rec.error[:, 0]
    P = lyap(pd.A, cfg.afnc.Q_scale * torch.eye(ctrl.K.shape[1], dtype=torch.float64))
    V = torch.einsum("ti,ij,tj->t", e, P, e)
    assert float(V[n:].max()) <= ctrl.guard.v_late * (1 + 1e-9)
    assert float(V.max()) <= ctrl.guard.v_early * (1 + 1e-9)
    # the limits from the URDF alone (rated payload 0) do not cover it: the mechanism is what holds it
    _, _, light = build(apply_override(cfg, "robot.rated_payload=0"))
    assert float(V[n:].max()) > 2 * light.guard.v_late
    # and the paper's two-link arm (no robot name) keeps its limits: no rated payload beyond its URDF's
    assert rated_payload_of(ReproduceConfig()) == 0.0


def test_rated_payload_refused_when_not_a_mass():
    from afnc_torch.sim.experiment import robot_config

    for bad in ("-1", "nan", "true", "\"x\""):
        with pytest.raises(ValueError, match="robot.rated_payload must be null or a finite number") as e:
            apply_override(robot_config("so101"), f"robot.rated_payload={bad}")
        assert "\n" not in str(e.value)
