"""Batched frozen-structure evaluation: equals single-plant AFNC runs, invariants, summary, the CLI."""

import math

import pytest
import torch

from afnc_torch.checkpoints import export_model
from afnc_torch.cli import main
from afnc_torch.control import AFNC, AFNCConfig, pd_gain_matrix
from afnc_torch.network.gfnn import GFNN
from afnc_torch.sim.evaluate import (
    EvaluationResult,
    FrozenAFNCBatch,
    PopulationConfig,
    evaluate_population,
    population_plant,
    sample_population,
    summarize,
)
from afnc_torch.sim.simulate import simulate
from afnc_torch.trajectories import EllipseTrajectory

LO = (-2.0, -1.2, -10.0, -5.0, -65.0, -32.0)
HI = tuple(-v for v in LO)


def make_model(u=4, seed=0, scale=20.0):
    g = torch.Generator().manual_seed(seed)
    model = GFNN(6, 2, dtype=torch.float64)
    model.set_input_range(LO, HI)
    model.add_rules(torch.rand(u, 6, generator=g, dtype=torch.float64) * 2 - 1,
                    torch.full((u, 6), 1.5, dtype=torch.float64),
                    torch.randn(u, 7, 2, generator=g, dtype=torch.float64) * scale)
    return model


PARAMS = {
    "me": torch.tensor([2.0, 1.2, 3.8], dtype=torch.float64),
    "delta_e": torch.deg2rad(torch.tensor([30.0, 2.0, 58.0], dtype=torch.float64)),
    "disturbance": torch.tensor([1.0, 0.2, 1.45], dtype=torch.float64),
}


def nominal_gain():
    from afnc_torch.plants import TwoLinkArm

    q = torch.tensor([[0.0, math.pi / 2]], dtype=torch.float64)
    return torch.linalg.inv(TwoLinkArm().mass_matrix(q)[0])


@pytest.mark.parametrize("adapt,pd", [(True, "inverse_gain"), (True, "torque"), (False, "inverse_gain")])
def test_batched_equals_single_plant_runs(adapt, pd):
    """Each plant of the batch gives what the single-plant AFNC (learning off) gives under simulate()."""
    model = make_model()
    cfg = AFNCConfig(learn=False, adapt=adapt, pd=pd, kappa=300.0, margin=1.5)
    G_hat = nominal_gain()
    res = evaluate_population(model, PARAMS, config=cfg, G_hat=G_hat, duration=1.5, dt=2e-3,
                              dtype=torch.float64)
    assert res.trial_rmse.shape == (3, 2, 2)  # a trial and a half: the half counts (>= half a trial)
    K = pd_gain_matrix((25.0, 25.0), (7.0, 7.0))
    for b in (0, 2) if adapt and pd == "inverse_gain" else (2,):
        plant = population_plant({k: v[b:b + 1] for k, v in PARAMS.items()})
        ctrl = AFNC(K, G_hat, cfg, input_range=(LO, HI), model=model)
        rec = simulate(plant, ctrl, EllipseTrajectory(), 1.5, 2e-3)
        # a different arithmetic (the factored law, batched products) over a 1.5 s loop without learning:
        # measured relative differences <= 3.6e-15 (the loop amplifies rounding little without structure
        # learning); the tolerance leaves 1e5 of room for other machines and stays far below any real bug
        torch.testing.assert_close(res.trial_rmse[b], rec.trial_rmse[:, 0], rtol=1e-9, atol=1e-12)
        if adapt:
            w_single = ctrl.policy.weight.detach().reshape(-1, 2)
            ratio = (rec.w_norm / rec.bound).amax(0)
            torch.testing.assert_close(res.max_norm_ratio[b], ratio, rtol=1e-9, atol=1e-12)
            assert w_single.shape == (model.num_rules * 7, 2)


def test_group_size_does_not_change_the_result():
    model = make_model()
    pop = PopulationConfig(arms=5, seed=3)
    a = evaluate_population(model, pop, duration=0.5, dtype=torch.float64, group=5)
    b = evaluate_population(model, pop, duration=0.5, dtype=torch.float64, group=2)
    # groups of 5 and 2 plants: other matrix shapes, other rounding; measured <= 7e-16 relative over 0.5 s
    torch.testing.assert_close(a.trial_rmse, b.trial_rmse, rtol=1e-12, atol=1e-14)


def test_float32_close_to_float64_and_bound_holds():
    model = make_model()
    pop = PopulationConfig(arms=6, seed=1)
    cfg = AFNCConfig(learn=False, kappa=3000.0, margin=1.0)
    a = evaluate_population(model, pop, config=cfg, duration=1.0, dtype=torch.float64)
    b = evaluate_population(model, pop, config=cfg, duration=1.0, dtype=torch.float32)
    torch.testing.assert_close(b.trial_rmse, a.trial_rmse, rtol=2e-3, atol=1e-4)
    assert float(a.max_norm_ratio.max()) <= 1 + 1e-12  # Theorem 4.1 after every discrete step
    assert float(b.max_norm_ratio.max()) <= 1 + 1e-6
    assert a.arm_steps_per_s > 0 and a.steps == 1000


def test_adaptation_off_keeps_w0_and_no_rules_is_pd():
    model = make_model()
    ctrl = FrozenAFNCBatch(model, 2, pd_gain_matrix((25.0, 25.0), (7.0, 7.0)), None,
                           AFNCConfig(learn=False, adapt=False))
    times = torch.arange(20, dtype=torch.float64) * 1e-3
    from afnc_torch.sim.simulate import desired_signals

    ctrl.start(times, desired_signals(EllipseTrajectory(), times), 1e-3)
    x = torch.zeros(2, 4, dtype=torch.float64)
    for k in range(20):
        tau = ctrl.act(k, x)
        ctrl.update(k, x, tau, None)
    torch.testing.assert_close(ctrl.weight[1], model.weight.detach().reshape(-1, 2), rtol=0, atol=0)
    # zero rules: the PD-like term alone, the same for every plant parameter
    empty = GFNN(6, 2, dtype=torch.float64)
    res = evaluate_population(empty, PARAMS, duration=0.3, dtype=torch.float64)
    assert res.trial_rmse.shape == (3, 1, 2) and bool(torch.isfinite(res.trial_rmse).all())


def test_summarize_counts_plants_meeting_the_target():
    rmse = torch.tensor([
        [[0.5, 0.5], [0.04, 0.04], [0.01, 0.02], [0.01, 0.01]],   # meets from trial 3
        [[0.5, 0.5], [0.5, 0.04], [0.06, 0.02], [0.01, 0.01]],    # misses trial 3 (q1)
        [[0.5, 0.5], [0.3, 0.3], [0.02, 0.03], [0.05, 0.049]],    # meets (<= threshold)
        [[math.inf] * 2] * 4,                                      # diverged
    ], dtype=torch.float64)
    res = EvaluationResult(rmse, {}, torch.zeros(4, 2), torch.tensor([False, False, False, True]), 4000, 1.0,
                           16000.0)
    s = summarize(res)
    assert s["share_meeting"] == 0.5 and s["diverged"] == 1 and s["plants"] == 4
    q = torch.tensor(s["trial_quantiles"], dtype=torch.float64)  # (trials, joints, quantiles)
    assert q.shape == (4, 2, 7)
    torch.testing.assert_close(q[2, 0, 0], torch.tensor(0.01, dtype=torch.float64))
    assert math.isinf(float(q[0, 0, -1]))
    assert s["trials"] == 4 and summarize(res, from_trial=4)["share_meeting"] == 0.75
    assert summarize(res, from_trial=5)["share_meeting"] is None  # no trial 5: the metric does not exist


def test_sample_population_within_ranges():
    p = sample_population(PopulationConfig(arms=500, seed=4))
    assert float(p["me"].min()) >= 1 and float(p["me"].max()) <= 4
    assert float(p["delta_e"].min()) >= 0 and float(p["delta_e"].max()) <= math.radians(60)
    assert float(p["disturbance"].min()) >= 0 and float(p["disturbance"].max()) <= 1.5
    q = sample_population(PopulationConfig(arms=500, seed=4))
    assert all(torch.equal(p[k], q[k]) for k in p)


@pytest.mark.parametrize("kw", [{"arms": 0}, {"me_range": (2.0, 1.0)}, {"me_range": (0.0, 1.0)},
                                {"disturbance_range": (-1.0, 1.0)}, {"delta_e_range_deg": (0.0,)}])
def test_population_config_rejects(kw):
    with pytest.raises(ValueError):
        PopulationConfig(**kw)


def test_bad_arguments():
    model = make_model()
    K = pd_gain_matrix((25.0, 25.0), (7.0, 7.0))
    with pytest.raises(ValueError, match="shape"):
        bad = {"me": torch.ones(2), "delta_e": torch.ones(3), "disturbance": torch.ones(2)}
        evaluate_population(model, bad)
    for kw in ({"duration": 0.0}, {"dt": -1.0}, {"group": 0}, {"duration": 1e-4}):
        with pytest.raises(ValueError):
            evaluate_population(model, PARAMS, **kw)
    with pytest.raises(ValueError, match="inputs"):
        FrozenAFNCBatch(GFNN(4, 2, dtype=torch.float64), 2, K, None)
    with pytest.raises(TypeError, match="GFNN"):
        FrozenAFNCBatch(torch.nn.Linear(6, 2), 2, K, None)
    with pytest.raises(TypeError, match="AFNCConfig"):
        FrozenAFNCBatch(model, 2, K, None, config={"kappa": 1.0})
    with pytest.raises(ValueError, match="batch"):
        FrozenAFNCBatch(model, 0, K, None)
    with pytest.raises(ValueError, match="supports pd"):
        FrozenAFNCBatch(model, 2, K, None, AFNCConfig(pd="model"))
    ctrl = FrozenAFNCBatch(model, 2, K, None)
    times = torch.arange(5, dtype=torch.float64) * 1e-3
    from afnc_torch.sim.simulate import desired_signals

    ctrl.start(times, desired_signals(EllipseTrajectory(), times), 1e-3)
    with pytest.raises(ValueError, match="batch"):
        ctrl.act(0, torch.zeros(3, 4, dtype=torch.float64))


def test_cli_evaluate(tmp_path, capsys):
    export_model(tmp_path / "m", make_model(scale=5.0))
    argv = ["evaluate", "--arms", "4", "--duration", "1", "--model", str(tmp_path / "m"),
            "--logdir", str(tmp_path / "runs"), "--group", "3"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    # one trial: the share from trial 3 does not exist, and the command says so instead of "0.0% of 4"
    assert "does not exist" in out and "0.0% of" not in out and "arm-steps/s" in out
    run = next((tmp_path / "runs" / "evaluate").iterdir())
    import json

    summary = json.loads((run / "summary.json").read_text())
    assert summary["plants"] == 4 and len(summary["trial_quantiles"]) == 1
    assert summary["share_meeting"] is None and summary["trials"] == 1
    assert main(["evaluate", "--arms", "0", "--model", "none", "--logdir", str(tmp_path)]) == 2


def test_carried_weight_norms_equal_exact_norms():
    """The law's ||w_i||^2 carried from block to block (the factored kernel's) is the exact norm of W."""
    model = make_model()
    cfg = AFNCConfig(learn=False, kappa=3000.0, margin=1.0)
    ctrl = FrozenAFNCBatch(model, 3, pd_gain_matrix((25.0, 25.0), (7.0, 7.0)), nominal_gain(), cfg)
    from afnc_torch.sim.simulate import desired_signals

    T = 250
    times = torch.arange(T, dtype=torch.float64) * 1e-3
    ctrl.start(times, desired_signals(EllipseTrajectory(), times), 1e-3)
    plant = population_plant(PARAMS)
    x = torch.zeros(3, 4, dtype=torch.float64)
    for k in range(T):
        tau = ctrl.act(k, x)
        ctrl.update(k, x, tau, None)
        x = plant.step(x, tau, float(times[k]), 1e-3)
        if (k + 1) % 10 == 0:
            exact = ctrl.weight.norm(dim=1)
            torch.testing.assert_close(ctrl.weight_norms(), exact, rtol=1e-12, atol=0)
            assert bool((exact <= ctrl.bound * (1 + 1e-12)).all())
    assert int(ctrl.law_cases[1:].sum()) > 0  # the boundary was reached: the carried norm mattered


THREE_LINK_URDF = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "models" / "robots"
                      / "three_link.urdf")


def test_robot_population_equals_each_arm_run_alone():
    """evaluate_population on a robot (per-arm tip payload and disturbance factor, from the robot's pose)
    with no rules (the PD term through G_hat) equals afnc reproduce's PD run of each arm alone, its payload
    and disturbance scale set in the config (an independent build: experiment.build, simulate)."""
    from afnc_torch.network.gfnn import GFNN
    from afnc_torch.sim.evaluate import evaluate_population
    from afnc_torch.sim.experiment import apply_override, build, robot_config, run

    cfg = apply_override(robot_config(THREE_LINK_URDF), "duration=0.4")
    _, _, pd = build(cfg, "pd")
    params = {"payload": torch.tensor([0.0, 0.4], dtype=torch.float64),
              "disturbance": torch.tensor([1.0, 0.3], dtype=torch.float64)}
    res = evaluate_population(GFNN(9, 3, dtype=torch.float64), params, config=cfg.afnc, K2=cfg.gains.K2,
                              K1=cfg.gains.K1, G_hat=pd.G_hat, duration=0.4, dt=cfg.dt, dtype=torch.float64,
                              robot=cfg)
    assert res.trial_rmse.shape == (2, 1, 3)
    for b in range(2):
        one = apply_override(cfg, f"robot.payload={float(params['payload'][b])}")
        one = apply_override(one, f"disturbance.scale={float(params['disturbance'][b])}")
        rec, _ = run(one, "pd")
        torch.testing.assert_close(res.trial_rmse[b, 0], rec.trial_rmse[0, 0], rtol=1e-9, atol=1e-12)
    assert float((res.trial_rmse[0] - res.trial_rmse[1]).abs().max()) > 1e-4  # (the arms differ)


def test_evaluate_cli_robot_runs_and_refuses_bad_input(tmp_path, capsys):
    import json

    logdir = tmp_path / "runs"
    assert main(["evaluate", "--robot", THREE_LINK_URDF, "--model", "none", "--arms", "3", "--duration",
                 "0.2", "--payload", "0", "0.5", "--logdir", str(logdir)]) == 0
    (run_path,) = (logdir / "evaluate").iterdir()
    summary = json.loads((run_path / "summary.json").read_text())
    config = json.loads((run_path / "config.json").read_text())
    assert summary["plants"] == 3 and len(summary["trial_quantiles"][0]) == 3  # three joints
    assert config["population"]["payload_range"] == [0.0, 0.5] and config["robot"]["name"] == THREE_LINK_URDF
    for argv, msg in ((["--robot", "nope", "--model", "none"], "unknown robot 'nope'"),
                      (["--robot", THREE_LINK_URDF], "--robot needs --model"),
                      (["--robot", THREE_LINK_URDF, "--model", "none", "--plant", "mujoco"], "not supported"),
                      (["--payload", "0", "1", "--model", "none"], "need --robot")):
        capsys.readouterr()
        assert main(["evaluate", "--arms", "2", "--duration", "0.1", "--logdir", str(logdir)] + argv) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and "\n" not in err, err
    assert len(list((logdir / "evaluate").iterdir())) == 1  # nothing written by a refused run
