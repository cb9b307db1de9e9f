"""Issue 20: the measurement and actuation model (afnc_torch.sensing), its place in the loop, the events,
and the AFNC's "filtered" learner target (no q'' from the plant)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from afnc_torch.control import AFNC
from afnc_torch.control.float_plan import smoothing_kernels
from afnc_torch.sensing import (
    ActuationConfig,
    Actuator,
    EventsConfig,
    Measurement,
    SensingConfig,
    sensing_preset,
)
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build, run, run_models
from afnc_torch.sim.simulate import simulate
from afnc_torch.studies.tasks import TaskFamily, draw_tasks, run_task

DT = 1e-3


def _true_states(T: int, seed: int = 0) -> list:
    """A smooth true trajectory [q1, q2, qd1, qd2] (T rows)."""
    t = np.arange(T) * DT
    q = np.stack([1.5 * np.sin(2 * np.pi * t), 0.7 * np.cos(2 * np.pi * t)], 1)
    qd = np.stack([1.5 * 2 * np.pi * np.cos(2 * np.pi * t), -0.7 * 2 * np.pi * np.sin(2 * np.pi * t)], 1)
    return np.concatenate([q, qd], 1).tolist()


def _measure_all(cfg: SensingConfig, xs: list, glitches=None, general: bool = False) -> np.ndarray:
    m = Measurement(cfg, 2, DT, glitches=glitches)
    m.start(len(xs))
    f = m._measure if general else m.measure
    return np.array([f(k, x) for k, x in enumerate(xs)]), m


# ---- the measurement against its definition ---------------------------------------------------------

def test_noise_variance_and_whiteness_match_the_configured_sigmas():
    """sigma_q 1e-3 rad, sigma_v 0.05 rad/s, no quantisation: the sample variance of (measured - true) over
    40000 steps is sigma^2 within 4 % (the sample variance's relative sd is sqrt(2 / n) = 0.7 %), the
    joints and steps uncorrelated (|r| < 0.03, 6 sd of a correlation of white noise)."""
    xs = _true_states(40000)
    y, _ = _measure_all(SensingConfig(q_noise=1e-3, qd_noise=0.05, seed=3), xs)
    e = y - np.array(xs)
    for cols, sigma in (((0, 1), 1e-3), ((2, 3), 0.05)):
        for c in cols:
            assert abs(e[:, c].var() / sigma ** 2 - 1) < 0.04
            assert abs(np.corrcoef(e[1:, c], e[:-1, c])[0, 1]) < 0.03  # white in time
        assert abs(np.corrcoef(e[:, cols[0]], e[:, cols[1]])[0, 1]) < 0.03


def test_quantisation_is_the_encoder_step():
    """17 bits, no noise: every reading is an integer multiple of Delta = 2 pi / 2^17, within Delta / 2 of
    the true angle (the nearest count), the velocity untouched."""
    delta = 2 * math.pi / 2 ** 17
    xs = _true_states(3000)
    y, _ = _measure_all(SensingConfig(counts_per_rev=2 ** 17), xs)
    x = np.array(xs)
    counts = y[:, :2] / delta
    assert np.abs(counts - np.round(counts)).max() < 1e-6
    assert np.abs(y[:, :2] - x[:, :2]).max() <= delta / 2 * (1 + 1e-9)
    assert np.array_equal(y[:, 2:], x[:, 2:])
    assert np.abs(y[:, :2] - x[:, :2]).max() > 0.4 * delta  # (it does round)


def test_delay_hands_the_previous_steps_measurement():
    xs = _true_states(500)
    cfg = SensingConfig(q_noise=1e-4, qd_noise=0.01, counts_per_rev=2 ** 17, seed=5)
    now, _ = _measure_all(cfg, xs)
    late, _ = _measure_all(SensingConfig(**{**cfg.__dict__, "delay": 1}), xs)
    assert np.array_equal(late[1:], now[:-1]) and np.array_equal(late[0], now[0])


def test_velocity_by_difference_is_the_backward_difference_of_the_measured_positions():
    xs = _true_states(400)
    y, _ = _measure_all(SensingConfig(velocity="difference", counts_per_rev=2 ** 17, q_noise=1e-4), xs)
    assert np.array_equal(y[0, 2:], [0.0, 0.0])
    assert np.allclose(y[1:, 2:], (y[1:, :2] - y[:-1, :2]) / DT, rtol=0, atol=1e-12)


def test_written_out_measurement_equals_the_general_one_and_is_seeded():
    xs = _true_states(3000)
    glitches = [{"time": 0.5, "joint": 0, "kind": "nan"}, {"time": 1.2, "joint": 1, "kind": "outlier",
                                                           "value": 0.5}]
    cfg = sensing_preset("realistic", seed=11)
    fast, m1 = _measure_all(cfg, xs, glitches)
    slow, m2 = _measure_all(cfg, xs, glitches, general=True)
    assert np.array_equal(fast, slow) and m1.rejected == m2.rejected == 2
    again, _ = _measure_all(cfg, xs, glitches)
    other, _ = _measure_all(sensing_preset("realistic", seed=12), xs, glitches)
    assert np.array_equal(again, fast) and not np.array_equal(other, fast)


def test_the_loops_step_function_equals_the_written_out_and_the_general_measurement():
    """``step_function()`` (the function of the run the loop calls: two joints, velocity sensor, no delay)
    and ``measure`` (its own copy of that function) against the general :meth:`Measurement._measure`,
    bit for bit with
    the same rejections: noise, quantisation, glitches, a lasting jump that outlasts ``hold_limit``, a NaN
    first reading, and without max_jump."""
    xs = _true_states(1500)
    xs[0] = [math.nan, 0.7, 0.0, 0.0]
    for k in range(900, 1500):  # (a lasting offset of joint 2: held, then accepted again)
        xs[k] = [xs[k][0], xs[k][1] + 0.2] + xs[k][2:]
    glitches = [{"time": 0.5, "joint": 0, "kind": "nan"}, {"time": 0.7, "joint": 1, "kind": "outlier",
                                                           "value": 0.5}]
    for cfg in (sensing_preset("realistic", seed=3), sensing_preset("noisy10", seed=4),
                SensingConfig(q_noise=1e-4, qd_noise=0.01, velocity="sensor", seed=5),
                SensingConfig(counts_per_rev=2 ** 12, velocity="sensor", max_jump=0.05, hold_limit=3)):
        out = {}
        for name in ("step", "written", "general"):
            m = Measurement(cfg, 2, DT, glitches=glitches)
            m.start(len(xs))
            f = m.step_function() if name == "step" else m.measure if name == "written" else m._measure
            y = [f(k, x) for k, x in enumerate(xs)]
            out[name] = (np.array(y), m.rejected, list(m.rejected_steps))
        assert out["step"][1] == out["written"][1] == out["general"][1]
        assert out["step"][2] == out["written"][2] == out["general"][2]
        for name in ("written", "general"):
            a, b = out["step"][0], out[name][0]
            assert np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))
    assert out["step"][1] > 3  # (the last config rejected the NaN, the glitches and the held offset)


def test_a_glitch_is_replaced_by_the_prediction_and_counted():
    xs = _true_states(2000)
    glitches = [{"time": 0.5, "joint": 0, "kind": "nan"}, {"time": 1.2, "joint": 1, "kind": "outlier",
                                                           "value": 0.5}]
    y, m = _measure_all(sensing_preset("realistic"), xs, glitches)
    assert np.isfinite(y).all() and m.rejected == 2 and m.rejected_steps == [500, 1200]
    for k in (500, 1200):
        assert np.allclose(y[k, :2], y[k - 1, :2] + y[k - 1, 2:] * DT, rtol=0, atol=1e-15)
        assert np.abs(y[k, :2] - np.array(xs[k])[:2]).max() < 1e-3  # (not the glitch)


# ---- the loop ------------------------------------------------------------------------------------------

def _short(sets=(), duration=2.0) -> ReproduceConfig:
    cfg = apply_override(ReproduceConfig(), f"duration={duration}")
    for s in sets:
        cfg = apply_override(cfg, s)
    return cfg


def test_the_sensed_loop_with_the_ideal_sensor_is_the_plain_loop_bit_for_bit():
    """The sensed loop (a Measurement of the ideal config forced on) against the loop without one: the
    same states, torques and learner, bit for bit; and the default config measures nothing."""
    cfg = _short(duration=1.5)
    recs = []
    for forced in (False, True):
        plant, traj, ctrl = build(cfg)
        meas = Measurement(SensingConfig(), 2, cfg.dt) if forced else None
        recs.append((simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas), ctrl))
    (a, ca), (b, cb) = recs
    assert torch.equal(a.state, b.state) and torch.equal(a.torque, b.torque)
    assert torch.equal(ca.model.weight, cb.model.weight) and torch.equal(b.measured, b.state)
    assert a.measured is None and run_models(ReproduceConfig(), build(cfg)[0]) == (None, None, [])


def test_the_controller_sees_the_measurement_and_the_metrics_the_true_state():
    cfg = _short(["sensing.q_noise=1e-3", "sensing.qd_noise=0.1"], duration=0.5)
    seen = []
    plant, traj, ctrl = build(cfg, "pd")
    act = ctrl.act_float

    def spy(k, x):
        seen.append(list(x))
        return act(k, x)

    ctrl.act_float = spy
    meas, _, _ = run_models(cfg, plant)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas)
    assert np.array_equal(np.array(seen), rec.measured[:, 0].numpy())
    assert float((rec.measured - rec.state).abs().max()) > 1e-3
    assert torch.equal(rec.error, rec.desired[:, None, :4] - rec.state)


@pytest.mark.parametrize("float_path", [True, False])
def test_torque_limits_hold_at_every_step(float_path):
    """Limits below what the AFNC asks for (realistic sensing): every applied torque within them, the
    limit reached (clipping happened), on the float branch simulate takes and on the tensor branch."""
    lim = [120.0, 40.0]
    cfg = _short(["actuation.torque_limit=[120, 40]"], duration=1.0)
    cfg.sensing = sensing_preset("realistic")
    plant, traj, ctrl = build(cfg)
    meas, act, _ = run_models(cfg, plant)
    with torch.no_grad():
        rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas, actuator=act,
                       float_path=float_path)
    tau = rec.torque[:, 0]
    assert bool((tau.abs() <= torch.tensor(lim, dtype=tau.dtype)).all())
    assert rec.info["actuation"]["saturated_steps"] > 0
    assert float(tau[:, 0].abs().max()) == lim[0]


def test_payload_step_changes_the_plant_at_exactly_the_given_time():
    """A payload step at t = 0.0105 s (inside step 10) against a hand-made loop: the same PD torques, step
    10 split at 0.0005 s with the old me and the rest with me + 2; before, the plant's own steps; the
    plant's me restored after the run."""
    cfg = _short(['events.payload=[{"time": 0.0105, "kg": 2.0}]'], duration=0.05)
    plant, traj, ctrl = build(cfg, "pd")
    me0 = float(plant.me)
    _, _, events = run_models(cfg, plant)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, plant_events=events)
    assert float(plant.me) == me0
    # the hand-made loop
    _, _, ctrl2 = build(cfg, "pd")
    times = torch.arange(50, dtype=torch.float64) * cfg.dt
    from afnc_torch.sim.simulate import desired_signals

    ctrl2.start(times, desired_signals(traj, times), cfg.dt)
    step, _ = plant.float_functions()
    x = [0.0] * 4
    for k in range(50):
        assert x == rec.state[k, 0].tolist(), k
        tau = ctrl2.act_float(k, x)
        t = k * cfg.dt
        if k == 10:
            x = step(x, tau, t, 0.0105 - t)
            plant.set_parameters(me=me0 + 2.0)
            step, _ = plant.float_functions()
            x = step(x, tau, 0.0105, t + cfg.dt - 0.0105)
        else:
            x = step(x, tau, t, cfg.dt)
    plant.set_parameters(me=me0)


def test_payload_step_on_the_grid_takes_effect_at_that_step():
    cfg = _short(['events.payload=[{"time": 0.01, "kg": 2.0}]'], duration=0.02)
    base = _short(duration=0.02)
    a, _ = run(cfg, "pd")
    b, _ = run(base, "pd")
    assert torch.equal(a.state[:11], b.state[:11]) and not torch.equal(a.state[11], b.state[11])


def test_a_glitch_never_reaches_the_learner():
    """A NaN reading of q1 and a 0.5 rad outlier on q2 under realistic sensing: the loop goes on, both are
    rejected and counted, the torques stay finite, every learner sample is finite; the samples equal
    those of the same run without the glitches bit for bit up to the first glitch, and the ones whose
    window (2N = 40 residuals) holds a glitch step differ from them by < 1.5 N m (measured: <= 0.6 N m, the
    held prediction instead of the noisy reading and the loops' drift after it; the 0.5 rad outlier through
    the PD term moves the torque by ~100 N m at that step, several N m through the kernel), and what the
    controller saw holds neither glitch. Later the two closed loops drift apart (the learner's structure
    edits), which says nothing of the glitch."""
    glitch = ('events.glitches=[{"time": 0.6, "joint": 0, "kind": "nan"}, '
              '{"time": 0.8, "joint": 1, "kind": "outlier", "value": 0.5}]')
    samples = []
    recs = []
    for sets in ([], [glitch]):
        cfg = _short(sets, duration=1.2)
        cfg.sensing = sensing_preset("realistic")
        plant, traj, ctrl = build(cfg)
        got = []
        own = ctrl.learner.observe

        def hook(x, t, own=own, got=got):
            got.append((x.tolist(), t.tolist()))
            return own(x, t)

        ctrl.learner.observe = hook
        meas, _, _ = run_models(cfg, plant)
        recs.append(simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas))
        samples.append(got)
    clean, glitched = samples
    assert recs[1].info["sensing"]["rejected"] == 2 and recs[1].diverged_at is None
    assert bool(torch.isfinite(recs[1].torque).all())
    assert len(clean) == len(glitched) > 100
    assert all(all(map(math.isfinite, x + t)) for x, t in glitched)
    seen = recs[1].measured[:, 0]
    assert bool(torch.isfinite(seen).all()) and float((seen - recs[1].state[:, 0])[:, :2].abs().max()) < 0.01
    first = next(i for i, (a, b) in enumerate(zip(clean, glitched)) if a != b)
    # sample i is taken at step k = 10 (i + 1) + 2N - 1 = 10 i + 49 and holds the residuals of steps
    # k - 40..k - 1: the glitch at step 600 is in samples 56-59, the one at step 800 in samples 76-79
    assert first == 56, first
    for g in (56, 76):
        for i in range(g, g + 4):
            assert np.allclose(clean[i][1], glitched[i][1], rtol=0, atol=1.5), (i, clean[i], glitched[i])


# ---- the learner's target without q'' -----------------------------------------------------------------

@pytest.mark.parametrize("degree", [2, 4])
def test_smoothing_kernels_are_a_derivative_and_the_same_filter_on_both_sides(degree):
    """d: exact on polynomials up to its degree (the slope at the centre); w: sums to 1, and W applied to
    the step differences (v_(i+1) - v_i) / dt is d applied to v, for any v (one filter on both sides)."""
    n = 7
    d, w = (np.array(a) for a in smoothing_kernels(n, DT, degree))
    j = np.arange(-n, n + 1) * DT
    for p in range(degree + 1):
        assert abs(d @ j ** p - (p * 0.0 ** (p - 1) if p else 0.0)) < 1e-6 * max(1, p)
    assert abs(w.sum() - 1) < 1e-12
    v = np.random.default_rng(1).standard_normal(2 * n + 1)
    assert abs(w @ (np.diff(v) / DT) - d @ v) < 1e-9 * np.abs(d @ v + 1)


def test_the_default_learner_never_reads_the_plants_acceleration():
    cfg = _short(duration=1.0)
    assert cfg.afnc.acceleration == "filtered"
    plant, traj, ctrl = build(cfg)
    assert isinstance(ctrl, AFNC) and not any(ctrl.needs_acceleration(k) for k in range(1000))

    class NoAcceleration(type(plant)):
        def float_functions(self):
            step, _ = super().float_functions()

            def acceleration(*a):
                raise AssertionError("the plant's acceleration was read")

            return step, acceleration

    plant2 = NoAcceleration(disturbance=plant.disturbance, me=float(plant.me))
    rec = simulate(plant2, ctrl, traj, cfg.duration, cfg.dt)
    assert ctrl.learner.num_seen > 50 and rec.diverged_at is None


def test_regression_guard_two_family_tasks_under_realistic_sensing():
    """The default AFNC (the "filtered" target) on tasks 1 and 7 of the default family (seed 1) under
    --sensing realistic: both claims met, no divergence, no reading rejected. Measured (issue 20): worst
    RMSE from trial 3 0.0047 / 0.0062 rad (claim 0.05), trial 10 0.0038 / 0.0043 rad (claim 0.01)."""
    cfg = ReproduceConfig()
    cfg.sensing = sensing_preset("realistic")
    tasks = draw_tasks(TaskFamily(), 8, 1)
    for t in (tasks[1], tasks[7]):
        r = run_task(cfg, t)
        assert r["meets_claims"] and not r["diverged"], r["trial_rmse"]
        assert r["sensing"]["rejected"] == 0
        worst = max(max(r["trial_rmse"][q][2:]) for q in ("q1", "q2"))
        assert worst <= 0.02 and max(r["trial_rmse"][q][-1] for q in ("q1", "q2")) <= 0.0065


# ---- bad values -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("assignment, field", [
    ("sensing.q_noise=-1", "sensing.q_noise"),
    ("sensing.qd_noise=NaN", "sensing.qd_noise"),
    ("sensing.counts_per_rev=1.5", "sensing.counts_per_rev"),
    ("sensing.velocity=camera", "sensing.velocity"),
    ("sensing.delay=2", "sensing.delay"),
    ("sensing.max_jump=0", "sensing.max_jump"),
    ("sensing.hold_limit=0", "sensing.hold_limit"),
    ("sensing.seed=-3", "sensing.seed"),
    ("actuation.torque_limit=[100, -1]", "actuation.torque_limit"),
    ("actuation.torque_limit=[100]", "actuation.torque_limit"),
    ('events.payload=[{"time": -1, "kg": 2}]', "events.payload"),
    ('events.payload=[{"t": 1, "kg": 2}]', "events.payload"),
    ('events.glitches=[{"time": 1, "joint": 2, "kind": "nan"}]', "events.glitches"),
    ('events.glitches=[{"time": 1, "joint": 0, "kind": "spike"}]', "events.glitches"),
    ('events.glitches=[{"time": 1, "joint": 0, "kind": "outlier"}]', "events.glitches"),
    ("afnc.filter_steps=0", "filter_steps"),
    ("afnc.filter_degree=3", "filter_degree"),
    ("afnc.acceleration=observer", "acceleration"),
])
def test_bad_values_are_refused_in_one_line(assignment, field):
    cfg = ReproduceConfig()
    with pytest.raises(ValueError) as e:
        apply_override(cfg, assignment)
    assert field in str(e.value) and "\n" not in str(e.value)
    assert cfg.to_dict() == ReproduceConfig().to_dict()  # (unchanged)


def test_bad_objects_are_refused():
    with pytest.raises(ValueError, match="sensing preset"):
        sensing_preset("perfect")
    with pytest.raises(ValueError, match="torque limits"):
        Actuator([1.0, math.inf])
    with pytest.raises(ValueError, match="joint 1 of an arm with 1"):
        Measurement(SensingConfig(), 1, DT, glitches=[{"time": 0.0, "joint": 1, "kind": "nan"}])
    with pytest.raises(ValueError, match="me would be"):
        cfg = _short(['events.payload=[{"time": 1.0, "kg": -5.0}]'])
        run_models(cfg, build(cfg, "pd")[0])
    with pytest.raises(ValueError, match="effort"):
        run_models(_short(['actuation.torque_limit="urdf"']), build(_short(), "pd")[0])
    assert ActuationConfig().torque_limit is None and EventsConfig().payload == []


# ---- the CLI and TensorBoard ---------------------------------------------------------------------------

def test_cli_reproduce_sensing_writes_measured_and_true_signals(tmp_path, capsys):
    """``afnc reproduce --sensing realistic --set sensing.seed=4 --preset paper``: the config holds the
    preset's sensing (the --set after it), the paper preset's settings, and TensorBoard the measured and
    true signals."""
    import json

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from afnc_torch.cli import main

    rc = main(["reproduce", "--duration", "0.3", "--logdir", str(tmp_path), "--sensing", "realistic",
               "--set", "sensing.seed=4", "--preset", "paper"])
    assert rc == 0
    run_dir = next((tmp_path / "reproduce").iterdir())
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["sensing"] == {**sensing_preset("realistic").__dict__, "seed": 4}
    assert cfg["afnc"]["sample_at"] == "actual" and cfg["afnc"]["w0_policy"] == "on_structure_change"
    # what the AFNC took from the sensor: the noisy window, the floor (below the two-link e_min 1.6)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["filter_steps"] == 20 and 0.5 < summary["noise_floor"] < 1.6
    assert summary["learner_e_min"] == 1.6
    tags = set(EventAccumulator(str(run_dir), size_guidance={"scalars": 0}).Reload().Tags()["scalars"])
    for i in (1, 2):
        assert {f"sensing/q{i}_true", f"sensing/q{i}_measured", f"sensing/qd{i}_measured",
                f"sensing/q{i}_measurement_error"} <= tags
    assert "sensing/rejected_readings" in tags
    with pytest.raises(SystemExit):
        main(["reproduce", "--sensing", "perfect", "--logdir", str(tmp_path)])
    capsys.readouterr()


def test_filtered_residual_written_out_equals_the_nominal_models(monkeypatch):
    """The "filtered" reading's per-step residual through the two-link arm's coefficients written out
    (math.cos) against the nominal model's own float inverse dynamics (torch's cos): the same learner
    samples to 1e-9 relative over 0.4 s (cos differs in the last bit for a few arguments)."""
    import afnc_torch.control.afnc as control

    runs = []
    for written in (True, False):
        if not written:
            monkeypatch.setattr(control, "two_link_coefficients", lambda nominal: None)
        cfg = _short(duration=0.4)
        plant, traj, ctrl = build(cfg)
        got = []
        own = ctrl.learner.observe
        ctrl.learner.observe = lambda x, t, own=own, got=got: (got.append(x.tolist() + t.tolist()),
                                                               own(x, t))[1]
        simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
        runs.append(np.array(got))
    assert runs[0].shape == runs[1].shape and runs[0].shape[0] > 30
    assert np.allclose(runs[0], runs[1], rtol=1e-9, atol=1e-9)


def test_cli_tasks_sensing(tmp_path, capsys):
    """``afnc tasks --sensing realistic``: the config carries the preset, each task its own noise stream
    (the record of rejected readings per task is there), the exact-model row under the same sensing."""
    import json

    from afnc_torch.cli import main

    rc = main(["tasks", "--n", "2", "--family", json.dumps({"trials": 5}), "--sensing", "realistic",
               "--controller", "pd_exact_ff", "--workers", "1", "--logdir", str(tmp_path)])
    assert rc == 0
    run_dir = next((tmp_path / "tasks").iterdir())
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["sensing"] == sensing_preset("realistic").__dict__
    s = json.loads((run_dir / "summary.json").read_text())
    assert [t["sensing"]["rejected"] for t in s["tasks"]] == [0, 0] and s["meets_claims"]["count"] == 2
    capsys.readouterr()
    a, b = (ReproduceConfig.from_dict(cfg), ReproduceConfig.from_dict(cfg))
    from afnc_torch.studies.tasks import task_config

    tasks = draw_tasks(TaskFamily(trials=5), 2, 0)
    assert task_config(a, tasks[0]).sensing.seed != task_config(b, tasks[1]).sensing.seed


def test_the_filters_length_follows_the_sensor():
    """``afnc.filter_steps`` None (the default): the "filtered" reading's half-width N is 10 where the
    controller reads the true state (``experiment.build`` under the ideal sensor) and 20 under any noisy
    sensor or for an AFNC built without being told (a real arm's sensor); a number in the config wins
    under every sensor. The learner's sample is the desired signals of step k - N at the block end k
    (its input matched exactly against the desired path), first once 2N residuals are held."""
    from afnc_torch.control.sensor_rules import FILTER_STEPS_IDEAL, FILTER_STEPS_NOISY
    from afnc_torch.sim.experiment import desired_trajectory
    from afnc_torch.sim.simulate import desired_signals

    assert (FILTER_STEPS_IDEAL, FILTER_STEPS_NOISY) == (10, 20)
    base = ReproduceConfig(duration=0.3)
    assert base.afnc.filter_steps is None
    for sensing, want in (("ideal", 10), ("realistic", 20), ("noisy10", 20)):
        cfg = ReproduceConfig.from_dict(base.to_dict())
        cfg.sensing = sensing_preset(sensing)
        assert build(cfg)[2].filter_steps == want, sensing
        assert build(apply_override(cfg, "afnc.filter_steps=15"))[2].filter_steps == 15, sensing
    _, _, built = build(base)
    kw = dict(input_range=(built.learner.input_min.tolist(), built.learner.input_max.tolist()),
              nominal=built.nominal)
    assert AFNC(built.K, built.G_hat, built.config, **kw).filter_steps == FILTER_STEPS_NOISY
    ideal = AFNC(built.K, built.G_hat, built.config, ideal_sensor=True, **kw)
    assert ideal.filter_steps == FILTER_STEPS_IDEAL
    with pytest.raises(TypeError, match="ideal_sensor"):
        AFNC(built.K, built.G_hat, built.config, ideal_sensor=1, **kw)
    for sensing, N in (("ideal", 10), ("realistic", 20)):
        cfg = ReproduceConfig.from_dict(base.to_dict())
        cfg.sensing = sensing_preset(sensing)
        seen = []

        def hook(ctrl, seen=seen):
            own = ctrl.learner.observe

            def observe(inputs, targets, own=own):
                seen.append([float(v) for v in inputs])
                return own(inputs, targets)

            ctrl.learner.observe = observe

        _, ctrl = run(cfg, on_build=hook)
        assert ctrl.filter_steps == N
        T = int(round(cfg.duration / cfg.dt))
        zd = desired_signals(desired_trajectory(cfg), torch.arange(T, dtype=torch.float64) * cfg.dt).tolist()
        blocks = [k for k in range(9, T, 10) if k >= 2 * N]
        assert len(seen) == len(blocks) > 0
        for i, k in enumerate(blocks):
            assert seen[i] == zd[k - N], (sensing, k)



def test_velocity_noise_is_the_measured_velocitys_sigma():
    """SensingConfig.velocity_noise(dt): the sensor's qd_noise; for the backward difference of 17-bit
    noisy positions sqrt(2 (sigma_q^2 + Delta^2 / 12)) / dt, against the sample standard deviation of the
    measured velocity minus the backward difference of the true positions over 40000 steps (within 4 %;
    the noise, without the difference's own lag q'' dt / 2). The ideal sensor's is 0."""
    assert SensingConfig().velocity_noise(DT) == 0.0
    assert sensing_preset("realistic").velocity_noise(DT) == 0.01
    assert sensing_preset("noisy10").velocity_noise(DT) == 0.1
    cfg = SensingConfig(counts_per_rev=2 ** 17, q_noise=2e-5, velocity="difference", seed=4)
    delta = 2 * math.pi / 2 ** 17
    want = math.sqrt(2 * (2e-5 ** 2 + delta ** 2 / 12)) / DT
    assert cfg.velocity_noise(DT) == pytest.approx(want, rel=1e-12)
    xs = _true_states(40000)
    y, _ = _measure_all(cfg, xs)
    x = np.array(xs)
    e = y[1:, 2:] - (x[1:, :2] - x[:-1, :2]) / DT
    for c in (0, 1):
        assert abs(e[:, c].std() / want - 1) < 0.04, e[:, c].std() / want


def test_target_noise_is_the_filtered_targets_noise():
    """target_noise against a Monte Carlo of its definition: white velocity noise (sigma 0.1 rad/s, 2
    joints) through the "filtered" reading's derivative kernel d and an inertia M (the two-link arm's at
    q2 = 0.3), the RMS over the joints of M sum_j d_j v_j, over 20000 draws (within 3 %); a batch of
    inertias gives the root of their mean square norm."""
    from afnc_torch.control.sensor_rules import target_noise
    from afnc_torch.plants import TwoLinkArm

    N, degree, sigma = 20, 2, 0.1
    d = np.array(smoothing_kernels(N, DT, degree)[0])
    M = TwoLinkArm().mass_matrix(torch.tensor([[0.0, 0.3]], dtype=torch.float64))[0]
    rng = np.random.default_rng(7)
    v = rng.normal(0.0, sigma, size=(20000, 2 * N + 1, 2))
    a = np.einsum("j,bji->bi", d, v)  # the reading's acceleration noise per draw and joint
    tau = a @ M.numpy().T
    mc = math.sqrt(float((tau ** 2).mean()))  # RMS over draws and joints
    got = target_noise(sigma, N, degree, DT, M)
    assert abs(got / mc - 1) < 0.03, (got, mc)
    M2 = torch.stack([M, 2 * M])
    assert target_noise(sigma, N, degree, DT, M2) == pytest.approx(got * math.sqrt(2.5), rel=1e-12)


def test_the_learners_error_floor_follows_the_velocity_noise():
    """Under a noisy velocity reading the AFNC's learner e_min is max(the config's e_min, NOISE_MULTIPLE
    target_noise(sigma_v, N, degree, dt, M on the desired path)), checked against the plant's own mass
    matrix at the same path points (not the AFNC's inverse-dynamics columns): the two-link arm under
    noisy10 (the floor ~11 N m above e_min 1.6), under realistic (~1.1 N m: e_min kept, the run the
    same), ideal (no floor), an explicit e_min above the floor kept, the plant's q'' (no floor), and
    never above e_max."""
    from afnc_torch.control.sensor_rules import NOISE_MULTIPLE, NOISE_PATH_POINTS, target_noise
    from afnc_torch.plants import TwoLinkArm
    from afnc_torch.sim.simulate import desired_signals

    def built(sensing, *sets):
        cfg = ReproduceConfig(duration=0.05)
        cfg.sensing = sensing_preset(sensing)
        for s in sets:
            cfg = apply_override(cfg, s)
        plant, traj, ctrl = build(cfg)
        T = int(round(cfg.trial_length / cfg.dt))
        desired = desired_signals(traj, torch.arange(T, dtype=torch.float64) * cfg.dt)
        ctrl.start(torch.arange(T, dtype=torch.float64) * cfg.dt, desired, cfg.dt)
        return cfg, ctrl, desired

    cfg, ctrl, desired = built("noisy10")
    idx = torch.linspace(0, desired.shape[0] - 1, NOISE_PATH_POINTS).round().long()
    M = TwoLinkArm().mass_matrix(desired[idx, :2])
    want = NOISE_MULTIPLE * target_noise(0.1, 20, cfg.afnc.filter_degree, cfg.dt, M)
    assert 8.0 < want < 16.0
    assert ctrl.noise_floor == pytest.approx(want, rel=1e-9)
    assert ctrl.learner.config.e_min == ctrl.gfnn_config.e_min == pytest.approx(want, rel=1e-9)
    _, ctrl, _ = built("realistic")
    assert 0.5 < ctrl.noise_floor < 1.6 and ctrl.learner.config.e_min == 1.6
    _, ctrl, _ = built("ideal")
    assert ctrl.noise_floor == 0.0 and ctrl.learner.config.e_min == 1.6
    _, ctrl, _ = built("noisy10", "afnc.gfnn.e_min=30.0")
    assert ctrl.learner.config.e_min == 30.0
    _, ctrl, _ = built("noisy10", "afnc.acceleration=plant")
    assert ctrl.noise_floor == 0.0 and ctrl.learner.config.e_min == 1.6
    _, ctrl, _ = built("noisy10", "afnc.gfnn.e_max=5.0")
    assert ctrl.learner.config.e_min == 5.0
    with pytest.raises(ValueError, match="velocity_noise"):
        AFNC(ctrl.K, ctrl.G_hat, ctrl.config, input_range=(ctrl.learner.input_min.tolist(),
                                                           ctrl.learner.input_max.tolist()),
             nominal=ctrl.nominal, velocity_noise=-1.0)


def test_the_noise_floor_is_what_makes_a_x10_noise_task_converge(monkeypatch):
    """Regression guard and ablation (sixth session): family task 19 of seed 2 under x10 noise (noisy10:
    sigma_q 1e-3 rad, sigma_v 0.1 rad/s). With the learner's error floor (e_min ~11 N m, 2 sigma of the
    target's noise) trial 10's worse joint is 0.0027 rad (measured); with the floor removed
    (NOISE_MULTIPLE = 0, e_min 1.6 N m: the learner fits the noise, adding rules and reshaping widths)
    0.036 rad. Asserted: <= 0.006 against > 0.015 (each a 10 s run, ~1 s). With one width shrink per
    sample (``afnc.gfnn.width_every=1``), the learner it was measured with: the seventh session's one
    shrink per filter window also keeps this task from fitting the noise (0.0025 rad without the floor;
    the floor still halves the learner's work under noise, docs/sensing.md, "After a change")."""
    import afnc_torch.control.sensor_rules as rules

    cfg = apply_override(ReproduceConfig(), "afnc.gfnn.width_every=1")
    cfg.sensing = sensing_preset("noisy10")
    task = draw_tasks(TaskFamily(), 64, 2)[19]

    def worse(r):
        return max(v[-1] for v in r["trial_rmse"].values())

    with_floor = run_task(cfg, task)
    monkeypatch.setattr(rules, "NOISE_MULTIPLE", 0.0)
    without = run_task(cfg, task)
    assert with_floor["diverged_at"] is None and without["diverged_at"] is None
    assert worse(with_floor) <= 0.006 < 0.015 < worse(without), (worse(with_floor), worse(without))


def test_path_inertia_is_the_nominal_arms_mass_matrix_under_gravity():
    """sensor_rules.path_inertia on a robot (the Panda's nominal arm, gravity on, so tau_nom(q, 0, 0) is
    not zero): M(q) at NOISE_PATH_POINTS points of the desired path equals SerialArm.mass_matrix there
    (to 1e-9 relative: the RNEA's columns against the CRBA); without a nominal model, G_hat^-1."""
    from afnc_torch.control.sensor_rules import NOISE_PATH_POINTS, path_inertia
    from afnc_torch.sim.experiment import desired_trajectory, robot_config
    from afnc_torch.sim.simulate import desired_signals

    cfg = robot_config("panda")
    _, _, ctrl = build(cfg)
    desired = desired_signals(desired_trajectory(cfg), torch.arange(1000, dtype=torch.float64) * cfg.dt)
    M = path_inertia(ctrl.nominal, ctrl.G_hat, desired, 7)
    idx = torch.linspace(0, 999, NOISE_PATH_POINTS).round().long()
    want = ctrl.nominal.__self__.arm.mass_matrix(desired[idx, :7])  # (FloatNominal.inverse_dynamics)
    assert M.shape == (NOISE_PATH_POINTS, 7, 7)
    torch.testing.assert_close(M, want, rtol=1e-9, atol=1e-12)
    G = torch.diag(torch.tensor([0.5, 0.25], dtype=torch.float64))
    torch.testing.assert_close(path_inertia(None, G, desired, 2)[0], torch.diag(torch.tensor(
        [2.0, 4.0], dtype=torch.float64)))
