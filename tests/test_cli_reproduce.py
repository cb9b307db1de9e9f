"""`afnc reproduce` and `afnc compare` write every file they promise; configs round trip; bad input."""

import argparse
import json
import math
from pathlib import Path

import pytest

from afnc_torch import jsonio
from afnc_torch.cli import main
from afnc_torch.sim.experiment import WARM_START, ReproduceConfig, apply_override


def _refuse(token):
    raise ValueError(f"not standard JSON: {token}")


def test_reproduce_writes_every_file(tmp_path, capsys):
    rc = main(["reproduce", "--duration", "1", "--logdir", str(tmp_path), "--set", "afnc.kappa=500"])
    assert rc == 0
    runs = list((tmp_path / "reproduce").iterdir())
    assert len(runs) == 1
    run = runs[0]
    names = {p.name for p in run.iterdir()}
    for f in (
        "config.json",
        "summary.json",
        "fig4_rules.png",
        "fig5_membership.png",
        "fig6_weight_norms.png",
        "fig7_tracking.png",
    ):
        assert f in names, f
    assert any(n.startswith("events.out.tfevents") for n in names)
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["trial_rmse"]["q1"]) == 1 and len(summary["trial_rmse"]["q2"]) == 1
    assert summary["final_rules"] >= 1
    assert summary["max_norm_over_bound"] <= 1.0
    assert summary["wall_time_s"] > 0
    cfg = json.loads((run / "config.json").read_text(), parse_constant=_refuse)  # standard JSON
    assert cfg["afnc"]["kappa"] == 500 and cfg["duration"] == 1
    assert cfg["afnc"]["learn_gate"] == "Infinity"  # a non-finite value, as jsonio writes it
    # the written config is reusable
    again = ReproduceConfig.from_dict(cfg)
    assert again.afnc.learn_gate == math.inf and again.to_dict() == jsonio.decode(cfg)
    assert "q1 rms" in capsys.readouterr().out


def test_compare_table(tmp_path, capsys):
    rc = main(["compare", "--duration", "0.5", "--logdir", str(tmp_path), "--controllers", "pd,pd_exact_ff"])
    assert rc == 0
    run = next((tmp_path / "compare").iterdir())
    rows = json.loads((run / "table.json").read_text())
    assert [r["controller"] for r in rows] == ["pd", "pd_exact_ff"]
    assert (run / "table.md").read_text().startswith("| controller")
    assert any(p.name.startswith("events.out.tfevents") for p in run.iterdir())
    assert "pd_exact_ff" in capsys.readouterr().out


def test_compare_table_shows_every_joint_of_a_robot():
    from afnc_torch.cli.compare import _table

    row = {"controller": "afnc", "parameters": 7, "loop_wall_time_s": 1.0,
           "control_effort_rms": [1.0, 2.0, 3.0],
           "trial_rmse": {"q1": [0.1, 0.2, 0.3], "q2": [0.4, 0.05, 0.06], "q3": [0.01, 0.02, 0.5]}}
    head, _, line = _table([row]).splitlines()
    assert head.split(" | ")[1:4] == ["worst t1", "worst t2", "worst t3"]
    assert [c for c in head.split(" | ") if c.startswith("q")] == ["q1 t3", "q2 t3", "q3 t3"]
    cells = line.strip("| ").split(" | ")
    assert cells[1:4] == ["0.4000", "0.2000", "0.5000"]  # the worse joint in each trial
    assert cells[4:7] == ["0.3000", "0.0600", "0.5000"] and cells[7] == "1.0 / 2.0 / 3.0"
    two = dict(row, control_effort_rms=[1.0, 2.0], trial_rmse={k: row["trial_rmse"][k] for k in ("q1", "q2")})
    assert _table([two]).splitlines()[0].split(" | ")[1:4] == ["q1 t1", "q1 t2", "q1 t3"]  # the paper's table


def test_overrides_and_unknown_keys(tmp_path, capsys):
    cfg = apply_override(ReproduceConfig(), "plant.me=3.5")
    assert cfg.plant.me == 3.5
    cfg = apply_override(cfg, "afnc.gfnn.e_min=7")
    assert cfg.afnc.gfnn["e_min"] == 7
    cfg = apply_override(cfg, "afnc.learn_gate=inf")
    assert cfg.afnc.learn_gate == float("inf")
    cfg = apply_override(cfg, "trajectory.amplitude=[1.0, 0.5]")
    assert cfg.trajectory.amplitude == [1.0, 0.5]
    for bad in ("nokey=1", "afnc.nokey=1", "plant.me.x=1", "afnc.gfnn.bogus=1", "afnc.pd=velocity", "kappa"):
        with pytest.raises(ValueError):
            apply_override(ReproduceConfig(), bad)
    with pytest.raises(ValueError, match="unknown config key"):
        ReproduceConfig.from_dict({"afnc": {"kapa": 1.0}})
    with pytest.raises(TypeError):
        ReproduceConfig.from_dict({"afnc": 3})
    # through the CLI: a clear error and exit code 2, nothing run
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"durration": 1}))
    assert main(["reproduce", "--config", str(bad), "--logdir", str(tmp_path)]) == 2
    assert "durration" in capsys.readouterr().err
    assert main(["reproduce", "--config", str(tmp_path / "missing.json"), "--logdir", str(tmp_path)]) == 2
    assert (
        main(["reproduce", "--set", "gains.K2=[-25, 25]", "--duration", "0.1", "--logdir", str(tmp_path)])
        == 2
    )
    assert "Hurwitz" in capsys.readouterr().err
    notjson = tmp_path / "x.json"
    notjson.write_text("{")
    assert main(["reproduce", "--config", str(notjson), "--logdir", str(tmp_path)]) == 2
    assert main(["compare", "--controllers", "pd,foo", "--logdir", str(tmp_path)]) == 2
    for bad_cfg in (
        {"duration": -1},
        {"controller": "x"},
        {"plant": {"initial_state": [0, 0]}},
        {"gains": {"nominal_gain": "x"}},
    ):
        with pytest.raises(ValueError):
            ReproduceConfig.from_dict(bad_cfg)


SHIPPED = Path(__file__).resolve().parents[1] / "models" / "two_link_inverse"


def _run_dir(logdir):
    runs = sorted((logdir / "reproduce").iterdir())
    assert len(runs) == 1
    return runs[0]


def test_init_adds_the_warm_start_settings(tmp_path, capsys):
    """--init adds experiment.WARM_START before the user's --set (which overrides them); a config.json
    given with --config is taken as it is; without --init nothing is added (the cold start)."""
    argv = ["reproduce", "--duration", "0.05", "--init", str(SHIPPED), "--set", "afnc.learn_gate=0.1"]
    assert main(argv + ["--logdir", str(tmp_path / "a")]) == 0
    run = _run_dir(tmp_path / "a")
    cfg = jsonio.read_json(run / "config.json")
    expect = ReproduceConfig()
    for s in WARM_START:
        expect = apply_override(expect, s)
    expect = apply_override(apply_override(expect, "duration=0.05"), "afnc.learn_gate=0.1")
    assert cfg == expect.to_dict()
    assert cfg["afnc"]["prior"] is None and cfg["afnc"]["learn_gate"] == 0.1
    summary = json.loads((run / "summary.json").read_text())
    from afnc_torch.checkpoints import read_model_card

    assert summary["final_rules"] == read_model_card(SHIPPED)["num_rules"] and summary["init"] == str(SHIPPED)
    capsys.readouterr()
    # a config.json with another value, given with --config: not overwritten by WARM_START
    from afnc_torch.cli.reproduce import load_config

    cfg["afnc"]["warm_p0"] = 0.5  # (a value WARM_START does not set: --config is taken as it is)
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    ns = argparse.Namespace(config=str(tmp_path / "c.json"), init=str(SHIPPED), set=[], duration=None,
                            dt=None, seed=None)
    assert load_config(ns).to_dict() == cfg
    # the cold start is unchanged
    ns = argparse.Namespace(config=None, init=None, set=[], duration=None, dt=None, seed=None)
    assert load_config(ns).to_dict() == ReproduceConfig().to_dict()


def test_init_from_a_resume_file(tmp_path, capsys):
    """--init FILE.pt: the network and its learner's state (covariance, window, sample count) continue."""
    import torch

    from afnc_torch.checkpoints import load_model, save_checkpoint
    from afnc_torch.cli.reproduce import load_init
    from afnc_torch.learning import GFNNConfig, GFNNLearner
    from afnc_torch.sim.experiment import DEFAULT_GFNN, input_range_of

    model = load_model(SHIPPED, dtype=torch.float64)[0]
    learner = GFNNLearner(model, GFNNConfig.from_dict(dict(DEFAULT_GFNN, input_range=input_range_of(
        ReproduceConfig()))))
    learner.P = 0.5 * torch.eye(learner.P.shape[0], dtype=torch.float64)
    learner.num_seen = 1234
    save_checkpoint(tmp_path / "w.pt", model, learner)
    loaded, state = load_init(tmp_path / "w.pt")
    torch.testing.assert_close(loaded.weight, model.weight)
    torch.testing.assert_close(state["P"], learner.P)
    argv = ["reproduce", "--duration", "0.05", "--init", str(tmp_path / "w.pt"), "--logdir", str(tmp_path)]
    assert main(argv) == 0
    summary = json.loads((_run_dir(tmp_path) / "summary.json").read_text())
    assert summary["final_rules"] == model.num_rules  # no structure edit in 50 ms
    # an export gives no learner state; a resume file without a learner neither
    assert load_init(SHIPPED)[1] is None
    save_checkpoint(tmp_path / "n.pt", model)
    assert load_init(tmp_path / "n.pt")[1] is None
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert main(["reproduce", "--init", str(tmp_path / "bad.pt"), "--logdir", str(tmp_path / "x")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # refused before any run directory was made
