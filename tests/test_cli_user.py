"""The CLI as a user meets it (issue 24): errors name the subcommand and what is known, Ctrl-C is one
line, ``fit --refine`` needs a validation split, ``tune --study NAME`` resumes under the same --logdir."""

import json

import pytest

from afnc_torch.cli import main


@pytest.mark.parametrize("command", [["fit", "dsi"], ["reproduce"], ["tasks"], ["tune"], ["evaluate"]])
def test_unknown_flag_prints_the_subcommands_usage(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main(command + ["--bogus", "1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: afnc {command[0]} ")
    assert f"afnc {command[0]}: error: unrecognized arguments: --bogus 1" in err


def test_unknown_flag_before_a_subcommand_prints_the_top_level_usage(capsys):
    with pytest.raises(SystemExit):
        main(["--bogus"])
    err = capsys.readouterr().err
    assert err.startswith("usage: afnc [-h]") and "unrecognized arguments: --bogus" in err


@pytest.mark.parametrize("key, listed", [
    ("afnc.kapa", ["'afnc.kappa'", "'afnc.learn_gate'"]),  # a field of a section: that section's keys
    ("afnx.kappa", ["'afnc'", "'duration'", "'plant'"]),  # an unknown section: the top level's
    ("plant.me.x", []),  # not a section: said so
])
def test_set_with_an_unknown_key_lists_the_known_keys(key, listed, tmp_path, capsys):
    for cmd in (["reproduce"], ["tasks", "--n", "1"]):
        assert main(cmd + ["--set", f"{key}=3", "--logdir", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and key.split(".")[0] in err
        for name in listed:
            assert name in err.split("known:")[1], err
    assert not any(tmp_path.iterdir())


def test_ctrl_c_is_one_line_and_removes_the_run(tmp_path, capsys, monkeypatch):
    import afnc_torch.viz as viz

    def interrupted(run, *a, **k):  # Ctrl-C while the run directory is being written
        (run / "partial").touch()
        raise KeyboardInterrupt

    monkeypatch.setattr(viz, "write_fit_run", interrupted)
    try:
        rc = main(["fit", "dsi", "--logdir", str(tmp_path)])
    except KeyboardInterrupt:  # re-raised would stop pytest itself: a failure of this test instead
        pytest.fail("main let KeyboardInterrupt through (a traceback for the user)")
    assert rc == 130
    err = capsys.readouterr().err
    assert err == "afnc fit: interrupted\n"
    assert list((tmp_path / "fit").iterdir()) == []  # the half-written run is gone


def test_fit_refine_without_validation_is_refused(tmp_path, capsys):
    cfg = json.dumps({"gfnn": {"e_max": 0.5, "e_min": 0.01, "max_rules": 8}})
    out = tmp_path / "r.json"
    assert main(["fit", "dsi_plant", "--config", cfg, "--refine", "3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--refine needs a validation split" in err and "--validation N" in err and "val_fraction" in err
    assert not out.exists()


def test_fit_refine_with_the_configs_val_fraction_refines_on_that_split(tmp_path, capsys):
    cfg = json.dumps({"gfnn": {"e_max": 0.5, "e_min": 0.01, "max_rules": 8},
                      "refine": {"val_fraction": 0.2, "patience": 2}})
    out = tmp_path / "r.json"
    assert main(["fit", "dsi_plant", "--config", cfg, "--refine", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    r = json.loads(out.read_text())["refine"]
    assert r["val_rmse"] is not None and len(r["val_rmse"]) == r["epochs"] + 1
    assert f"best epoch {r['best_epoch']} by the validation RMSE on the last 0.2" in text


def test_tune_study_resumes_by_name_under_the_same_logdir(tmp_path, capsys):
    optuna = pytest.importorskip("optuna")
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"afnc.kappa": {"scale": "log", "low": 5, "high": 60}}))
    logdir = tmp_path / "runs"
    common = ["--startup", "1", "--grace", "1", "--logdir", str(logdir), "--set", "duration=1"]
    assert main(["tune", "--space", str(space), "--trials", "1", "--study", "s"] + common) == 0
    (first,) = (logdir / "tune").iterdir()
    capsys.readouterr()
    assert main(["tune", "--study", "s", "--trials", "2"] + common) == 0  # no --space, no --storage
    url = f"sqlite:///{(first / 'study.db').resolve()}"
    assert f"resuming study 's' found in {url}" in capsys.readouterr().out
    study = optuna.load_study(study_name="s", storage=f"sqlite:///{first / 'study.db'}")
    assert len([t for t in study.trials if t.state.name in ("COMPLETE", "PRUNED")]) == 2
    assert len(list((logdir / "tune").iterdir())) == 2  # the resumed run's own directory
    # a name in no study database there: the error says how
    assert main(["tune", "--study", "other", "--logdir", str(logdir)]) == 2
    err = capsys.readouterr().err
    assert "'other'" in err and "--space" in err and "--storage" in err


def test_workers_spawned_for_tasks_ignore_sigint():
    # a terminal's Ctrl-C goes to the whole process group: the workers must leave it to the parent
    import concurrent.futures as cf
    import multiprocessing
    import signal

    from afnc_torch.studies.tasks import _sigint_ignored

    before = signal.getsignal(signal.SIGINT)
    pool = cf.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
    try:
        with _sigint_ignored():
            future = pool.submit(signal.getsignal, signal.SIGINT)  # (a builtin: nothing to import)
        assert signal.getsignal(signal.SIGINT) is before  # restored here
        assert future.result(timeout=120) == signal.SIG_IGN
    finally:
        pool.shutdown()


def test_workers_spawned_for_tasks_load_no_gl_backend(monkeypatch):
    # With MuJoCo installed, importing pytorch-kinematics loads MuJoCo's GL backend, whose glfw probe is a
    # Python subprocess that outlives a terminated worker and prints a BrokenPipeError traceback on a
    # Ctrl-C (seen in CI): the workers are spawned with MUJOCO_GL=disable, this process's env restored.
    import concurrent.futures as cf
    import multiprocessing
    import os

    from afnc_torch.studies.tasks import _headless_children

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    pool = cf.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
    try:
        with _headless_children():
            future = pool.submit(os.getenv, "MUJOCO_GL")  # (a builtin: nothing to import)
        assert "MUJOCO_GL" not in os.environ  # restored here
        assert future.result(timeout=120) == "disable"
    finally:
        pool.shutdown()
    monkeypatch.setenv("MUJOCO_GL", "egl")  # a user's own choice is kept
    with _headless_children():
        assert os.environ["MUJOCO_GL"] == "egl"


def test_the_cli_process_loads_no_gl_backend():
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["PYTHONPATH"] = str(root)
    code = ("import os, sys; from afnc_torch.cli import main; main(['robots']); "
            "print(os.environ.get('MUJOCO_GL'), 'glfw' in sys.modules, file=sys.stderr)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=root,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stderr.strip().splitlines()[-1] == "disable False"


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(__import__("os"), "killpg"), reason="process groups (POSIX)")
def test_ctrl_c_of_a_tasks_run_with_workers_is_one_line(tmp_path):
    # the real thing: SIGINT to the process group of `afnc tasks --workers 2` while its workers run
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "afnc_torch.cli", "tasks", "--n", "4", "--workers", "2",
                          "--logdir", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True, env=env, cwd=root)
    children = Path(f"/proc/{p.pid}/task/{p.pid}/children")
    deadline = time.time() + 120
    while time.time() < deadline and not (children.exists() and len(children.read_text().split()) >= 2):
        time.sleep(0.2)
    time.sleep(3)  # the workers are importing or running tasks
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and err == "afnc tasks: interrupted\n", err[-2000:]
    assert not (tmp_path / "tasks").exists() or not list((tmp_path / "tasks").iterdir())
