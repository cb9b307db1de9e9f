"""afnc tune: the space file (every bad entry rejected with its key path), the task objective against a
direct run, a tiny SQLite study that resumes, the retry of a killed worker's trial (heartbeat), the family
objective's ordering, the rank correlation against scipy, and a Dask LocalCluster giving the local
study's trials exactly."""

import json
import math
import time

import pytest
import torch

optuna = pytest.importorskip("optuna")

from afnc_torch import jsonio  # noqa: E402
from afnc_torch.cli import main  # noqa: E402
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, run  # noqa: E402
from afnc_torch.studies import tune as T  # noqa: E402

SPACE = {
    "afnc.kappa": {"scale": "log", "low": 5, "high": 60},
    "afnc.gfnn.window": {"scale": "int", "low": 200, "high": 400, "step": 100},
    "afnc.learn_gate": {"scale": "categorical", "choices": ["inf", 1.0]},
}


def _base(duration=2.0):
    return apply_override(ReproduceConfig(), f"duration={duration}")


def _strict(text):
    def refuse(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("entry, match", [
    ({"afnc.kapa": {"scale": "log", "low": 1, "high": 2}}, "afnc.kapa"),
    ({"afnc.gfnn.bogus": {"scale": "linear", "low": 1, "high": 2}}, "bogus"),
    ({"nosuch.section.key": {"scale": "linear", "low": 1, "high": 2}}, "nosuch"),
    ({"afnc.kappa": {"scale": "cubic", "low": 1, "high": 2}}, "scale must be one of"),
    ({"afnc.kappa": {"scale": "log", "low": 0, "high": 2}}, "low > 0"),
    ({"afnc.kappa": {"scale": "linear", "low": 3, "high": 2}}, "low < high"),
    ({"afnc.kappa": {"scale": "linear", "low": 1, "high": 2, "chioces": [1]}}, "unknown field"),
    ({"afnc.w0_policy": {"scale": "categorical", "choices": ["never"]}}, "never"),
    ({"afnc.w0_policy": {"scale": "categorical", "choices": []}}, "non-empty"),
    ({"afnc.gfnn.window": {"scale": "int", "low": 1.5, "high": 4}}, "integers"),
    ({"afnc.kappa": {"scale": "linear", "low": -5, "high": 2}}, "afnc.kappa"),  # refused by the config
])
def test_space_rejects_bad_entries(entry, match):
    space = T.SearchSpace.from_dict(entry)
    with pytest.raises(ValueError, match=match):
        space.check(_base())


def test_cli_rejects_unknown_key_before_writing(tmp_path, capsys):
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"afnc.kapa": {"scale": "log", "low": 1, "high": 2}}))
    assert main(["tune", "--space", str(space), "--logdir", str(tmp_path / "runs")]) == 2
    assert "afnc.kapa" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_task_objective_equals_a_direct_run():
    cfg = T.apply_params(_base(), {"afnc.kappa": 20.0, "afnc.learn_gate": "inf"})
    assert cfg.afnc.kappa == 20.0 and cfg.afnc.learn_gate == math.inf
    value, attrs = T.task_objective(cfg)
    rec, _ = run(cfg)
    assert value == float(rec.trial_rmse[-1, 0].max())
    assert attrs["rmse_q1"] == rec.trial_rmse[:, 0, 0].tolist()


def _settings(tmp_path, **kw):
    base = dict(storage=f"sqlite:///{tmp_path / 'study.db'}", study="s", space=SPACE,
                base=_base().to_dict(), trials=4, startup=1, grace=1, heartbeat_interval=1, grace_period=2)
    base.update(kw)
    return T.TuneSettings(**base)


def test_tiny_study_resumes_and_writes_a_reusable_config(tmp_path):
    space = tmp_path / "space.json"
    space.write_text(json.dumps(SPACE))
    logdir = tmp_path / "runs"
    common = ["--startup", "1", "--grace", "1", "--logdir", str(logdir)]
    assert main(["tune", "--space", str(space), "--set", "duration=2", "--trials", "2", "--study", "s",
                 "--storage", f"sqlite:///{tmp_path / 'study.db'}"] + common) == 0
    # resume: the same study, two more finished trials (the first two are not rerun)
    assert main(["tune", "--study", "s", "--storage", f"sqlite:///{tmp_path / 'study.db'}",
                 "--trials", "4"] + common) == 0
    study = optuna.load_study(study_name="s", storage=f"sqlite:///{tmp_path / 'study.db'}")
    finished = [t for t in study.trials if t.state.name in ("COMPLETE", "PRUNED")]
    assert len(finished) == 4
    assert len({tuple(sorted(t.params.items())) for t in study.trials}) == 4  # new points after resume
    runs = sorted((logdir / "tune").iterdir())
    assert len(runs) == 2
    summary = _strict((runs[-1] / "summary.json").read_text())
    assert summary["counts"]["COMPLETE"] + summary["counts"].get("PRUNED", 0) == 4
    assert summary["best"]["value"] == study.best_value
    # the best config is the base config with the best trial's settings, and reproduce takes it
    cfg_text = (runs[-1] / "config.json").read_text()
    _strict(cfg_text)
    cfg = ReproduceConfig.from_dict(jsonio.loads(cfg_text))
    assert cfg.afnc.kappa == pytest.approx(study.best_params["afnc.kappa"])
    assert cfg.duration == 2.0
    assert len(list((runs[-1] / "trials").iterdir())) == 4  # one HParams session per finished trial
    assert (runs[-1] / "optimization_history.png").is_file()


def test_pruned_trials_stop_early_and_report_each_trial(tmp_path):
    s = _settings(tmp_path, trials=5, startup=1, grace=1)
    T.optimize_worker(s)
    study = optuna.load_study(study_name="s", storage=s.storage)
    for t in study.trials:
        n = len(t.user_attrs["rmse_q1"])
        assert sorted(t.intermediate_values) == list(range(1, n + 1))
        scores = [max(a, b) for a, b in zip(t.user_attrs["rmse_q1"], t.user_attrs["rmse_q2"])]
        assert [t.intermediate_values[k + 1] for k in range(n)] == scores
        # a complete run has both trials; a pruned one stops at the trial the pruner judged (1 or 2)
        assert n == 2 if t.state.name == "COMPLETE" else t.state.name == "PRUNED" and 1 <= n <= 2


def test_resumed_study_with_other_settings_is_refused(tmp_path):
    T.load_or_create_study(_settings(tmp_path, trials=1))
    with pytest.raises(ValueError, match="space"):
        T.load_or_create_study(_settings(tmp_path, space={"afnc.kappa": SPACE["afnc.kappa"]}))


@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used")  # our study.ask()
def test_stale_trial_of_a_killed_worker_is_retried(tmp_path):
    # a worker that died mid-trial: a RUNNING trial whose heartbeat stopped. The next worker fails it once
    # the grace period has passed and Optuna's retry callback queues the same settings again.
    s = _settings(tmp_path, trials=2)
    study = T.load_or_create_study(s)
    dead = study.ask({"afnc.kappa": optuna.distributions.FloatDistribution(5, 60, log=True)})
    storage = study._storage
    storage.record_heartbeat(dead._trial_id)
    # SQLite's CURRENT_TIMESTAMP, which Optuna compares the heartbeat with, has whole seconds: the
    # difference it sees can be up to 1 s less than the time slept, and it must exceed grace_period when
    # the worker's first trial starts (with grace + 0.5 s this failed once in CI: the trials were short)
    time.sleep(s.grace_period + 1.5)
    T.optimize_worker(s)
    study = optuna.load_study(study_name="s", storage=s.storage)
    states = {t.number: t.state.name for t in study.trials}
    assert states[dead.number] == "FAIL"
    retry = [t for t in study.trials if t.system_attrs.get("failed_trial") == dead.number]
    assert len(retry) == 1 and retry[0].state.name in ("COMPLETE", "PRUNED")
    assert retry[0].params["afnc.kappa"] == dead.params["afnc.kappa"]


def test_family_value_orders_share_then_rmse():
    n = 8
    assert T.family_value(8, n, 0.5) < T.family_value(7, n, 0.0)  # one more task meeting beats any RMSE
    assert T.family_value(7, n, 0.002) < T.family_value(7, n, 0.004)  # tie-break on RMSE
    assert T.family_value(7, n, math.inf) < T.family_value(6, n, 0.0)
    v = T.family_value(5, n, 0.01)
    assert 1 - math.floor(v * n) / n == 5 / n
    with pytest.raises(ValueError):
        T.family_value(9, n, 0.0)


def test_rank_correlation_equals_scipy():
    stats = pytest.importorskip("scipy.stats")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(20, generator=g)
    y = x + 0.7 * torch.randn(20, generator=g)
    y[3] = y[5]  # a tie
    assert T.rank_correlation(x.tolist(), y.tolist()) == pytest.approx(stats.spearmanr(x, y)[0], abs=1e-12)


def test_dask_local_cluster_runs_the_same_study(tmp_path):
    distributed = pytest.importorskip("distributed")
    T.optimize_worker(_settings(tmp_path, study="local", trials=2))
    (tmp_path / "space.json").write_text(json.dumps(SPACE))
    # in-process cluster: no sockets (inproc transport), shut down by the test; the CLI sends the study's
    # worker there and the trials land in the same SQLite file
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(["tune", "--space", str(tmp_path / "space.json"), "--set", "duration=2", "--trials", "2",
                     "--startup", "1", "--grace", "1", "--heartbeat", "1", "--study", "dask", "--storage",
                     f"sqlite:///{tmp_path / 'study.db'}", "--scheduler", cluster.scheduler_address,
                     "--workers", "1", "--logdir", str(tmp_path / "runs")]) == 0
    a = optuna.load_study(study_name="local", storage=f"sqlite:///{tmp_path / 'study.db'}").trials
    b = optuna.load_study(study_name="dask", storage=f"sqlite:///{tmp_path / 'study.db'}").trials
    assert [t.params for t in a] == [t.params for t in b]
    assert [t.intermediate_values for t in a] == [t.intermediate_values for t in b]  # bit for bit
    assert [t.value for t in a] == [t.value for t in b]
    summary = _strict(next((tmp_path / "runs").glob("tune/*/summary.json")).read_text())
    assert summary["scheduler"] == cluster.scheduler_address


FAMILY = {"trials": 5, "me": [1.5, 2.5]}


def test_family_objective_equals_the_tasks_it_runs(tmp_path):
    from afnc_torch.studies.tasks import TaskFamily, draw_tasks, run_task

    s = _settings(tmp_path, objective="family", family=FAMILY, n=2, family_seed=3, trials=1,
                  space={"afnc.kappa": SPACE["afnc.kappa"]})
    T.optimize_worker(s)
    t = optuna.load_study(study_name="s", storage=s.storage).trials[0]
    cfg = T.apply_params(ReproduceConfig.from_dict(s.base), t.params)
    # independent: each task run directly, the claims counted by hand
    res = [run_task(cfg, task) for task in draw_tasks(TaskFamily.from_dict(FAMILY), 2, 3)]
    met = sum(r["meets_claims"] for r in res)
    last = sorted(max(r["trial_rmse"]["q1"][-1] or math.inf, r["trial_rmse"]["q2"][-1] or math.inf)
                  for r in res)
    assert t.value == T.family_value(met, 2, last[0])  # the median of two by the inverted CDF: the lower
    assert t.user_attrs["meets_claims"] == met / 2


def test_tasks_on_a_dask_local_cluster_equal_the_local_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    fam = tmp_path / "family.json"
    fam.write_text(json.dumps(FAMILY))
    common = ["tasks", "--n", "2", "--seed", "5", "--family", str(fam)]
    assert main(common + ["--workers", "1", "--logdir", str(tmp_path / "local")]) == 0
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  dashboard_address=None) as cluster:
        assert main(common + ["--scheduler", cluster.scheduler_address,
                              "--logdir", str(tmp_path / "dask")]) == 0
    a, b = (_strict(next((tmp_path / d).glob("tasks/*/summary.json")).read_text()) for d in ("local", "dask"))
    for key in ("trial_rmse", "trial_max_error", "rules", "max_norm_over_bound", "meets_claims", "task"):
        assert [r[key] for r in a["tasks"]] == [r[key] for r in b["tasks"]]  # bit for bit
    assert b["scheduler"] == cluster.scheduler_address


def test_scheduler_that_does_not_answer_is_a_clear_error(tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    from afnc_torch.studies import cluster

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", "1s")
    assert main(["tasks", "--n", "1", "--scheduler", "tcp://127.0.0.1:1", "--logdir", str(tmp_path)]) == 2
    assert "tcp://127.0.0.1:1" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_missing_optional_dependencies_say_how_to_install(monkeypatch, tmp_path, capsys):
    import sys

    from afnc_torch.studies import cluster

    monkeypatch.setitem(sys.modules, "optuna", None)  # as if not installed
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ModuleNotFoundError, match=r"afnc-torch\[tune\]"):
        T.require_optuna()
    with pytest.raises(ModuleNotFoundError, match=r"afnc-torch\[dask\]"):
        cluster.require_distributed()
    space = tmp_path / "space.json"
    space.write_text(json.dumps(SPACE))
    assert main(["tune", "--space", str(space), "--logdir", str(tmp_path / "runs")]) == 2
    assert "afnc-torch[tune]" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_grid_sweep_runs_each_point_once_and_a_refused_combination_fails_alone(tmp_path):
    # each value alone is valid; (update_every 50, learn_every 10) is not (learn_every must be a multiple)
    space = {"afnc.update_every": {"scale": "categorical", "choices": [10, 50]},
             "afnc.learn_every": {"scale": "categorical", "choices": [10, 50]}}
    (tmp_path / "grid.json").write_text(json.dumps(space))
    assert main(["tune", "--space", str(tmp_path / "grid.json"), "--sampler", "grid", "--pruner", "none",
                 "--set", "duration=1", "--set", "afnc.learn_every=50", "--study", "g",
                 "--storage", f"sqlite:///{tmp_path / 'g.db'}",
                 "--logdir", str(tmp_path / "runs")]) == 0
    trials = optuna.load_study(study_name="g", storage=f"sqlite:///{tmp_path / 'g.db'}").trials
    points = sorted((t.params["afnc.update_every"], t.params["afnc.learn_every"]) for t in trials)
    assert points == [(10, 10), (10, 50), (50, 10), (50, 50)]
    state = {(t.params["afnc.update_every"], t.params["afnc.learn_every"]): t.state.name for t in trials}
    assert state.pop((50, 10)) == "FAIL" and set(state.values()) == {"COMPLETE"}
    with pytest.raises(ValueError, match="grid"):
        T.SearchSpace.from_dict(SPACE).grid()


def test_grid_with_two_workers_runs_each_point_exactly_once(tmp_path):
    import threading

    space = {"afnc.kappa": {"scale": "categorical", "choices": [10, 14, 20, 30]}}
    s = _settings(tmp_path, space=space, sampler="grid", pruner="none", trials=4,
                  base=_base(1.0).to_dict())
    T.load_or_create_study(s)  # creates the study and queues the grid (what the CLI does first)
    errors = []

    def worker(w):
        try:
            T.optimize_worker(s.to_dict(), w)
        except BaseException as exc:  # (a worker that dies is a failure, not a thread warning)
            errors.append(exc)

    workers = [threading.Thread(target=worker, args=(w,)) for w in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert errors == []
    trials = optuna.load_study(study_name="s", storage=s.storage).trials
    ran = sorted(t.params["afnc.kappa"] for t in trials if t.state.name == "COMPLETE")
    assert ran == [10, 14, 20, 30]
    assert all(t.state.name in ("COMPLETE", "FAIL") for t in trials)  # FAIL: a worker found the queue empty


def test_a_worker_goes_on_when_another_finished_its_trial_first(tmp_path, monkeypatch):
    """The race of two workers on one queued trial, made to happen: the storage refuses this worker's
    result because the trial has already finished (optuna's UpdateFinishedTrialError, which a CI run
    once hit in the two-worker test above); the worker goes on with the next grid point, and every point
    runs once."""
    from optuna.storages._rdb.storage import RDBStorage

    space = {"afnc.kappa": {"scale": "categorical", "choices": [10, 14, 20]}}
    s = _settings(tmp_path, space=space, sampler="grid", pruner="none", trials=3,
                  base=_base(1.0).to_dict())
    T.load_or_create_study(s)
    real = RDBStorage.set_trial_state_values
    raced = []

    def racing(self, trial_id, state, values=None):
        done = real(self, trial_id, state, values)
        if not raced and state == optuna.trial.TrialState.COMPLETE:  # "the other worker" wrote it first
            raced.append(trial_id)
            raise optuna.exceptions.UpdateFinishedTrialError(f"Trial#{trial_id} has already finished")
        return done

    monkeypatch.setattr(RDBStorage, "set_trial_state_values", racing)
    T.optimize_worker(s.to_dict(), 0)
    trials = optuna.load_study(study_name="s", storage=s.storage).trials
    ran = sorted(t.params["afnc.kappa"] for t in trials if t.state.name == "COMPLETE")
    assert raced and ran == [10, 14, 20]


@pytest.mark.slow  # a fresh interpreter importing torch: seconds (CI runs the slow tests too)
def test_core_and_cli_import_neither_optuna_nor_dask():
    import subprocess
    import sys

    code = ("import sys, afnc_torch.studies.tune, afnc_torch.studies.cluster; from afnc_torch.cli import "
            "build_parser; build_parser(); print('optuna' in sys.modules, 'distributed' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


THREE_LINK_URDF = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "models" / "robots"
                      / "three_link.urdf")


def test_tune_robot_base_config_and_family(tmp_path, capsys):
    """--robot: the study's base config is robot_config's (with --set after it) and the family objective's
    default family is the robot's (tasks.robot_family), not the two-link one; a bad name is one line."""
    from afnc_torch.cli import tune as cli_tune
    from afnc_torch.sim.experiment import robot_config
    from afnc_torch.studies.tasks import TaskFamily, robot_family

    space = tmp_path / "space.json"
    space.write_text(json.dumps({"afnc.kappa": SPACE["afnc.kappa"]}))
    logdir = tmp_path / "runs"
    assert main(["tune", "--robot", THREE_LINK_URDF, "--space", str(space), "--set", "duration=1",
                 "--trials", "1", "--study", "r", "--storage", f"sqlite:///{tmp_path / 'study.db'}",
                 "--logdir", str(logdir)]) == 0
    study = optuna.load_study(study_name="r", storage=f"sqlite:///{tmp_path / 'study.db'}")
    want = apply_override(robot_config(THREE_LINK_URDF), "duration=1").to_dict()
    assert study.user_attrs["base"] == jsonio.loads(jsonio.dumps(want))
    (run_path,) = (logdir / "tune").iterdir()
    best = ReproduceConfig.from_dict(jsonio.loads((run_path / "config.json").read_text()))
    assert best.robot.name == THREE_LINK_URDF and len(best.trajectory.amplitude) == 3
    base = robot_config(THREE_LINK_URDF)
    assert cli_tune._family(None, base) == robot_family(base).to_dict()
    assert cli_tune._family(None, ReproduceConfig()) == TaskFamily().to_dict()
    capsys.readouterr()
    assert main(["tune", "--robot", "nope", "--space", str(space), "--logdir", str(logdir)]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown robot 'nope'" in err and "\n" not in err
