"""The task family (studies.tasks) and `afnc tasks`: draws, claims, determinism across workers, files."""

import json
import math

import pytest
import torch

from afnc_torch.cli import main
from afnc_torch.sim.experiment import ReproduceConfig, build
from afnc_torch.studies.tasks import (
    Task,
    TaskFamily,
    draw_tasks,
    run_task,
    run_tasks,
    summarize_tasks,
    task_config,
    task_flags,
)

# tiny tasks: 5 trials of 0.2 s (a 5 Hz ellipse), 1 s of simulated time each
TINY = {"trials": 5, "frequency": [5.0, 5.0], "me": [1.5, 2.5]}


def _strict_loads(text):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


def test_default_family_is_the_issues():
    f = TaskFamily()
    assert f.me == [1.0, 3.0] and f.disturbance_scale == [0.0, 1.5] and f.frequency == [1.0, 1.0]
    assert f.amplitude1 == pytest.approx([1.5 * 0.6, 1.5 * 1.2])
    assert f.amplitude2 == pytest.approx([0.7 * 0.6, 0.7 * 1.2])
    assert f.trials == 10 and f.delta_e is None and f.Ie is None and f.initial_offset is None


def test_family_json_round_trip():
    f = TaskFamily(me=[2.0, 2.5], delta_e=[0.4, 0.6], Ie=[0.2, 0.3], initial_offset=[0.1, 0.1, 0.0, 0.0],
                   trials=6, name="x")
    again = TaskFamily.from_dict(_strict_loads(json.dumps(f.to_dict(), allow_nan=False)))
    assert again == f
    assert TaskFamily.from_dict({}) == TaskFamily()  # missing keys take the defaults


@pytest.mark.parametrize("bad, message", [
    ({"payload": [1, 2]}, "unknown key(s) ['payload']"),
    ({"me": [3, 1]}, "low > high"),
    ({"me": [1, 2, 3]}, "me must be a range"),
    ({"amplitude1": ["a", 1]}, "amplitude1 must be a range"),
    ({"me": [0, 1]}, "me must be > 0"),
    ({"disturbance_scale": [-1, 1]}, "disturbance_scale must be >= 0"),
    ({"frequency": [1, float("inf")]}, "frequency must be a range"),
    ({"initial_offset": [0.1, 0.1]}, "initial_offset must be null or 4"),
    ({"trials": 3}, "trials must be an int >= 5"),
    ([1, 2], "must be a JSON object"),
])
def test_bad_family_rejected(bad, message):
    with pytest.raises(ValueError) as info:
        TaskFamily.from_dict(bad)
    assert message in str(info.value)


def test_bad_family_file_through_the_cli(tmp_path, capsys):
    path = tmp_path / "f.json"
    path.write_text(json.dumps({"me": [1, 3], "payload_kg": 2}))
    assert main(["tasks", "--n", "2", "--family", str(path), "--logdir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "unknown key(s) ['payload_kg']" in err
    path.write_text("{not json")
    assert main(["tasks", "--n", "2", "--family", str(path), "--logdir", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert "--family" in err and "not valid JSON" in err
    assert main(["tasks", "--n", "2", "--family", str(tmp_path / "none.json"),
                 "--logdir", str(tmp_path / "runs")]) == 2
    assert "no such config file" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # nothing written by a failed command


def test_draws_are_deterministic_in_range_and_prefix_stable():
    f = TaskFamily(delta_e=[0.4, 0.6], initial_offset=[0.1, 0.2, 0.0, 0.3])
    a, b = draw_tasks(f, 8, 3), draw_tasks(f, 8, 3)
    assert [t.to_dict() for t in a] == [t.to_dict() for t in b]
    assert [t.to_dict() for t in draw_tasks(f, 3, 3)] == [t.to_dict() for t in a[:3]]
    assert draw_tasks(f, 1, 4)[0].to_dict() != a[0].to_dict()
    for i, t in enumerate(a):
        assert t.index == i and t.trials == 10 and t.Ie is None
        assert 1.0 <= t.me <= 3.0 and 0.9 <= t.amplitude[0] <= 1.8 and 0.42 <= t.amplitude[1] <= 0.84
        assert 0.0 <= t.disturbance_scale <= 1.5 and t.frequency == 1.0 and 0.4 <= t.delta_e <= 0.6
        assert all(abs(x) <= h for x, h in zip(t.initial_state, (0.1, 0.2, 0.0, 0.3)))
    with pytest.raises(ValueError, match="n must be a positive int"):
        draw_tasks(f, 0, 1)


def test_task_config_sets_the_task_and_the_controller_stays_nominal():
    t = Task(index=0, me=3.0, amplitude=[1.0, 0.5], disturbance_scale=0.3, frequency=2.0, delta_e=0.7, Ie=0.3,
             initial_state=[0.1, 0.0, 0.0, 0.0], trials=6)
    base = ReproduceConfig()
    cfg = task_config(base, t)
    assert cfg.plant.me == 3.0 and cfg.plant.delta_e == 0.7 and cfg.plant.Ie == 0.3
    assert cfg.trajectory.amplitude == [1.0, 0.5] and cfg.trajectory.frequency == 2.0
    assert cfg.disturbance.frequency == 2.0 and cfg.disturbance.scale == 0.3
    assert cfg.trial_length == 0.5 and cfg.duration == 3.0 and cfg.plant.initial_state == [0.1, 0, 0, 0]
    assert cfg.gains == base.gains and cfg.dt == base.dt and cfg.afnc == base.afnc
    assert base.plant.me is None  # the given config is not changed
    plant, _, ctrl = build(cfg)
    _, _, nominal = build(base)
    assert float(plant.me) == 3.0
    assert torch.equal(ctrl.G_hat, nominal.G_hat)  # the controller knows the URDF's arm only


def test_flags_against_hand_made_trials():
    ok = {"q1": [0.5, 0.1, 0.05, 0.02, 0.01, 0.009], "q2": [0.5, 0.1, 0.04, 0.02, 0.01, 0.01]}
    small = {"q1": [0.6, 0.4, 0.1, 0.1, 0.1, 0.1], "q2": [0.6, 0.4, 0.1, 0.1, 0.1, 0.1]}
    f = task_flags(ok, small)
    assert f == {"meets_claims": True, "claim_track": True, "claim_final": True, "track_from_trial5": True,
                 "diverged": False}
    late = {"q1": [0.5, 0.1, 0.051, 0.02, 0.01, 0.009], "q2": ok["q2"]}
    f = task_flags(late, small)
    assert not f["claim_track"] and f["claim_final"] and not f["meets_claims"] and f["track_from_trial5"]
    final = {"q1": ok["q1"], "q2": ok["q2"][:-1] + [0.0101]}
    assert not task_flags(final, small)["claim_final"]
    big = {"q1": small["q1"], "q2": [0.6, 0.4, 0.51, 0.1, 0.1, 0.1]}
    assert task_flags(ok, big)["diverged"]
    assert not task_flags(ok, {"q1": small["q1"], "q2": [0.6, 0.9, 0.1, 0.1, 0.1, 0.1]})["diverged"]
    gone = {"q1": ok["q1"][:4] + [None, None], "q2": ok["q2"]}
    f = task_flags(gone, small, diverged_at=4.5)
    assert f["diverged"] and not f["meets_claims"] and not f["track_from_trial5"]


def test_exact_model_meets_the_claims_and_pd_does_not_on_the_papers_task():
    cfg = ReproduceConfig()
    exact = run_task(cfg, Task.paper(), controller="pd_exact_ff")
    assert exact["controller"] == "pd_exact_ff" and exact["meets_claims"] and not exact["diverged"]
    assert exact["rules"] is None and exact["max_norm_over_bound"] is None
    pd = run_task(cfg, Task.paper(), controller="pd")
    assert not pd["claim_track"] and len(pd["trial_rmse"]["q1"]) == 10
    json.dumps(exact, allow_nan=False)


def test_results_do_not_depend_on_the_workers():
    cfg = ReproduceConfig()
    tasks = draw_tasks(TaskFamily.from_dict(TINY), 3, 11)
    one = run_tasks(cfg, tasks, workers=1)
    two = run_tasks(cfg, tasks, workers=2)
    own = run_tasks(cfg, list(reversed(tasks)), map=lambda fn, xs: reversed([fn(x) for x in xs]))

    def strip(rs):
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rs]

    assert [r["index"] for r in one] == [0, 1, 2]
    assert strip(one) == strip(two) == strip(own)
    assert one[0]["rules"]["max"] >= 1 and one[0]["max_norm_over_bound"] <= 1.0


def test_summary_quantiles_and_shares():
    rows = []
    for i, (a, d) in enumerate([(0.004, False), (0.02, False), (None, True)]):
        last = [a, a]
        rmse = {"q1": [0.5, last[0]], "q2": [0.4, last[1]]}
        rows.append({"index": i, "task": {"me": 1.0}, "trial_rmse": rmse,
                     "rules": {"max": 3 + i, "final": 2, "q50": 2.0, "q90": 3.0}, "max_norm_over_bound": 1.0,
                     "meets_claims": i == 0, "track_from_trial5": i < 2, "diverged": d, "claim_track": i < 2,
                     "claim_final": i == 0, "wall_time_s": 1.0})
    s = summarize_tasks(rows)
    assert s["meets_claims"] == {"count": 1, "share": 1 / 3} and s["diverged"]["count"] == 1
    assert s["trial_rmse_worse_joint"][0] == {"q10": 0.5, "q50": 0.5, "q90": 0.5, "max": 0.5}
    assert s["trial_rmse_worse_joint"][1]["q10"] == 0.004 and s["trial_rmse_worse_joint"][1]["max"] is None
    assert s["rules_max"]["max"] == 5 and [w["index"] for w in s["worst"]] == [2, 1, 0]
    _strict_loads(json.dumps(s, allow_nan=False))


def test_cli_writes_summary_config_and_tensorboard(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    family = tmp_path / "tiny.json"
    family.write_text(json.dumps(TINY))
    rc = main(["tasks", "--n", "2", "--seed", "5", "--family", str(family), "--workers", "1",
               "--set", "afnc.kappa=20", "--logdir", str(tmp_path), "--tag", "t"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "meets both claims" in out and "worst tasks" in out
    run = next((tmp_path / "tasks").iterdir())
    assert run.name.endswith("_t")
    s = _strict_loads((run / "summary.json").read_text())
    for key in ("n", "trials", "meets_claims", "track_from_trial5", "diverged", "trial_rmse_worse_joint",
                "rules_max", "rules_final", "max_norm_over_bound", "worst", "controller", "seed", "family",
                "workers", "tasks", "wall_time_total_s"):
        assert key in s, key
    assert s["n"] == 2 and s["trials"] == 5 and s["controller"] == "afnc" and s["seed"] == 5
    assert len(s["trial_rmse_worse_joint"]) == 5 and set(s["trial_rmse_worse_joint"][0]) == {
        "q10", "q50", "q90", "max"}
    assert {"count", "share"} == set(s["meets_claims"])
    row = s["tasks"][0]
    for key in ("index", "task", "controller", "trial_rmse", "trial_max_error", "rules",
                "max_norm_over_bound", "diverged", "diverged_at", "meets_claims", "claim_track",
                "claim_final", "track_from_trial5", "guard_trip_time", "gated_samples"):
        assert key in row, key
    assert len(row["trial_rmse"]["q1"]) == 5 and all(
        v is None or (isinstance(v, float) and math.isfinite(v)) for v in row["trial_rmse"]["q2"])
    written = _strict_loads((run / "family.json").read_text())
    assert TaskFamily.from_dict(written) == TaskFamily.from_dict(TINY)
    cfg = _strict_loads((run / "config.json").read_text())
    assert cfg["afnc"]["kappa"] == 20 and cfg["afnc"]["learn_gate"] == "Infinity"
    acc = EventAccumulator(str(run), size_guidance={"histograms": 0, "images": 0, "tensors": 0}).Reload()
    tags = acc.Tags()
    assert {"tasks/last_trial_rmse_q1", "tasks/last_trial_rmse_q2"} <= set(tags["histograms"])
    assert "figures/trial_rmse_bands" in tags["images"]
    assert any(t.startswith("tasks/per_task") for t in tags["tensors"])


def test_cli_exact_model_row(tmp_path, capsys):
    rc = main(["tasks", "--n", "2", "--family", json.dumps(TINY), "--controller", "pd_exact_ff",
               "--workers", "1", "--logdir", str(tmp_path)])
    assert rc == 0
    s = json.loads(next((tmp_path / "tasks").iterdir()).joinpath("summary.json").read_text())
    assert s["controller"] == "pd_exact_ff" and s["rules_max"] is None
    assert "pd_exact_ff" in capsys.readouterr().out


def test_regression_guard_two_family_tasks_meet_the_claims():
    """The default AFNC on two tasks of the default family (seed 1, tasks 1 and 7: me 1.66 / 1.72 kg,
    other amplitudes and disturbances than the paper's). Claims-level tolerances: measured with the
    defaults of issue 11's second pass, the worst RMSE from trial 3 was 0.0044 / 0.0052 rad (claim 0.05)
    and trial 10 <= 0.0033 rad (claim 0.01), 6 / 7 rules at the peak (limit 12), the gate never closed
    (first pass: 0.0094 / 0.022, 0.0040 / 0.0039, 9 / 11 rules)."""
    tasks = draw_tasks(TaskFamily(), 8, 1)
    for r in run_tasks(ReproduceConfig(), [tasks[1], tasks[7]], workers=1):
        assert r["meets_claims"] and not r["diverged"], r["trial_rmse"]
        assert r["rules"]["max"] <= 12 and r["max_norm_over_bound"] <= 1.0
        assert r["guard_trip_time"] is None and r["gated_samples"] == 0


def test_warm_vs_cold_bar_counts_tasks_by_the_issues_definition(tmp_path):
    """train/warm_vs_cold.py: per task, in every trial from 2 on and both joints, (a) warm <= cold and (b)
    warm <= 2 exact + 0.005; a diverged (None) trial fails both. Hand-made runs with known answers."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "train" / "warm_vs_cold.py"
    spec = importlib.util.spec_from_file_location("warm_vs_cold", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def run(rows):
        return {i: {"index": i, "trial_rmse": {"q1": list(r), "q2": list(r)}} for i, r in enumerate(rows)}

    cold = run([[1.0, 0.02, 0.01], [1.0, 0.02, 0.01], [1.0, 0.02, 0.01], [1.0, 0.02, 0.01]])
    exact = run([[1.0, 0.001, 0.001]] * 4)
    warm = run([[9.0, 0.02, 0.005],     # trial 1 does not count; (a) holds, (b) fails in trial 2
                [1.0, 0.006, 0.006],    # (a) and (b)
                [1.0, 0.006, 0.011],    # (b) fails in trial 3 (0.011 > 0.007), (a) too (> 0.01)
                [1.0, None, None]])     # diverged
    r = mod.bar(cold, warm, exact)
    assert r["meets"] == {"no_worse_than_cold": 2, "within_2x_exact": 1, "both": 1}
    assert r["failing_per_trial"]["within_2x_exact"] == {2: 2, 3: 2}
    assert r["failing_per_trial"]["no_worse_than_cold"] == {2: 1, 3: 2}
    # from files: a logdir with tasks/<run>/summary.json
    d = tmp_path / "tasks" / "20260101-000000"
    d.mkdir(parents=True)
    (d / "summary.json").write_text(json.dumps({"tasks": list(warm.values())}))
    assert mod.load(str(tmp_path)) == {int(k): v for k, v in warm.items()}


# ------------------------------------------------------------------------ mutation round 2 (issue 24)
def test_draws_follow_the_documented_stream_order():
    """Task i's values are lo + (hi - lo) U_k with U_k the k-th uniform of default_rng([seed, i]), in the
    documented order me, A1, A2, disturbance scale, frequency, delta_e, Ie, initial offset (wide,
    distinct ranges: a swap of two draws moves values out of their place)."""
    import numpy as np

    f = TaskFamily(me=[1.0, 3.0], amplitude1=[0.9, 1.8], amplitude2=[0.42, 0.84],
                   disturbance_scale=[0.0, 1.5], frequency=[0.5, 4.0], delta_e=[0.4, 0.6], Ie=[0.2, 0.5],
                   initial_offset=[0.1, 0.2, 0.3, 0.4])
    ranges = [f.me, f.amplitude1, f.amplitude2, f.disturbance_scale, f.frequency, f.delta_e, f.Ie] + [
        [-h, h] for h in f.initial_offset]
    for i, t in enumerate(draw_tasks(f, 4, 7)):
        u = np.random.default_rng([7, i]).uniform(0.0, 1.0, size=len(ranges))
        want = [lo + (hi - lo) * float(x) for (lo, hi), x in zip(ranges, u)]
        got = [t.me, *t.amplitude, t.disturbance_scale, t.frequency, t.delta_e, t.Ie, *t.initial_state]
        assert got == pytest.approx(want, rel=1e-15, abs=0)


def test_summary_takes_the_largest_norm_ratio():
    """``max_norm_over_bound`` of the family is the largest of the tasks' (one ratio above 1 shows)."""
    rows = []
    for i, ratio in enumerate([0.5, 1.7, 1.0]):
        rows.append({"index": i, "task": {}, "trial_rmse": {"q1": [0.1], "q2": [0.1]},
                     "rules": {"max": 3, "final": 2, "q50": 2.0, "q90": 3.0}, "max_norm_over_bound": ratio,
                     "meets_claims": False, "track_from_trial5": False, "diverged": False,
                     "claim_track": False, "claim_final": False, "wall_time_s": 1.0})
    assert summarize_tasks(rows)["max_norm_over_bound"] == 1.7
    rows[0]["max_norm_over_bound"] = None  # a diverged task's ratio (not finite): the family's is unknown
    assert summarize_tasks(rows)["max_norm_over_bound"] is None


def test_a_divergence_keeps_the_whole_trials_before_it_at_any_frequency(monkeypatch):
    """A trial lasts 1/f: a run that diverged at t s reached floor(t f) whole trials; the partial one and
    those never reached are None (here f = 2 Hz, t = 1.7 s: three whole trials of 0.5 s)."""
    from types import SimpleNamespace

    from afnc_torch.sim import experiment

    reached = 4  # trials 1-3 whole, trial 4 cut at 1.7 s
    rmse = torch.arange(1, reached * 2 + 1, dtype=torch.float64).view(reached, 1, 2) / 100

    def fake_run(cfg, controller=None, **kw):
        assert cfg.trial_length == 0.5
        rec = SimpleNamespace(trial_rmse=rmse, trial_max=rmse * 10, diverged_at=1.7,
                              rules=torch.zeros(0), w_norm=torch.zeros(0),
                              torque=torch.zeros(4, 1, 2, dtype=torch.float64), info={})
        return rec, SimpleNamespace(name="fake")

    monkeypatch.setattr(experiment, "run", fake_run)
    task = Task(index=0, me=2.0, amplitude=[1.5, 0.7], disturbance_scale=1.0, frequency=2.0, trials=6)
    res = run_task(ReproduceConfig(), task)
    assert res["trial_rmse"]["q1"][:3] == pytest.approx([0.01, 0.03, 0.05])
    assert res["trial_rmse"]["q1"][3:] == [None] * 3
    assert res["trial_max_error"]["q2"][:3] == pytest.approx([0.2, 0.4, 0.6])
    assert res["trial_max_error"]["q2"][3:] == [None] * 3 and res["diverged"] and not res["meets_claims"]


def test_meets_claims_needs_the_final_claim_too():
    """``meets_claims`` is claim_track and claim_final: tracking from trial 3 alone is not enough."""
    track = {"q1": [0.5, 0.1, 0.05, 0.03, 0.02, 0.02], "q2": [0.5, 0.1, 0.04, 0.03, 0.02, 0.02]}
    small = {"q1": [0.1] * 6, "q2": [0.1] * 6}
    f = task_flags(track, small)
    assert f["claim_track"] and not f["claim_final"] and not f["meets_claims"]
    done = {"q1": track["q1"][:-1] + [0.01], "q2": track["q2"][:-1] + [0.009]}
    assert task_flags(done, small)["meets_claims"]


def test_a_partial_family_replaces_only_its_keys_of_the_robots_family(tmp_path):
    """``afnc tasks --robot R --family '{"trials": 5}'``: the robot's family with 5 trials per task (before,
    the keys replaced the two-link family, whose 2-joint amplitudes the robot refused)."""
    from afnc_torch.sim.experiment import robot_config
    from afnc_torch.studies.tasks import robot_family

    logdir = tmp_path / "runs"
    assert main(["tasks", "--robot", "so101", "--n", "1", "--workers", "1", "--family",
                 json.dumps({"trials": 5}), "--logdir", str(logdir)]) == 0
    (fam,) = list(logdir.glob("tasks/*/family.json"))
    got = json.loads(fam.read_text())
    want = robot_family(robot_config("so101")).to_dict()
    assert got == dict(want, trials=5) and want["trials"] != 5
    summary = json.loads(next(logdir.glob("tasks/*/summary.json")).read_text())
    assert summary["trials"] == 5
    # the two-link default the same way, and a key the family does not know refused as before
    assert main(["tasks", "--n", "1", "--workers", "1", "--family", json.dumps({"trials": 5}),
                 "--logdir", str(tmp_path / "two")]) == 0
    got = json.loads(next((tmp_path / "two").glob("tasks/*/family.json")).read_text())
    assert got == dict(TaskFamily().to_dict(), trials=5)
