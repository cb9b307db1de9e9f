"""Safe files (issue 12, deliverable 6): the default model ships in the package, exports are not replaced
without --force, and too little data for the model is refused."""

import dataclasses
import json
import sys
from pathlib import Path

import pytest
import torch

from afnc_torch import GFNN
from afnc_torch.checkpoints import PACKAGE_MODELS, find_model, load_model
from afnc_torch.cli import main
from afnc_torch.offline.training import (
    ExcitationConfig,
    TrainConfig,
    check_enough_pairs,
    num_parameters,
    train_inverse,
)

ROOT = Path(__file__).resolve().parents[1]


def test_the_default_model_ships_inside_the_package():
    for suffix in (".json", ".safetensors"):
        shipped = PACKAGE_MODELS / ("two_link_inverse" + suffix)
        assert shipped.is_file()
        assert shipped.read_bytes() == (ROOT / "models" / ("two_link_inverse" + suffix)).read_bytes()
    if sys.version_info >= (3, 11):
        import tomllib

        data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
        assert {"_models/*.json", "_models/*.safetensors"} <= set(data["afnc_torch"])


def test_the_default_model_loads_from_any_directory(tmp_path, monkeypatch):
    ref, _ = load_model(ROOT / "models" / "two_link_inverse")
    monkeypatch.chdir(tmp_path)
    for name in ("two_link_inverse", "models/two_link_inverse"):
        model, card = load_model(name)
        assert find_model(name) == PACKAGE_MODELS / "two_link_inverse"
        assert torch.equal(model.weight, ref.weight) and torch.equal(model.widths, ref.widths)
    # a local file of the same name wins over the shipped one
    (tmp_path / "models").mkdir()
    for suffix in (".json", ".safetensors"):
        (tmp_path / "models" / ("two_link_inverse" + suffix)).write_bytes(
            (ROOT / "models" / ("two_link_inverse" + suffix)).read_bytes())
    assert find_model("models/two_link_inverse") == Path("models/two_link_inverse")
    with pytest.raises(FileNotFoundError, match="ships with the package"):
        find_model("no_such_model")
    with pytest.raises(FileNotFoundError, match="no model card"):
        find_model(tmp_path / "elsewhere" / "two_link_inverse")


def test_afnc_evaluate_and_init_work_from_another_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--arms", "2", "--duration", "0.05", "--logdir", str(tmp_path / "runs")]) == 0
    assert main(["reproduce", "--duration", "0.05", "--init", "two_link_inverse", "--logdir",
                 str(tmp_path / "runs"), "--set", "afnc.learn=false"]) == 0
    run = next((tmp_path / "runs" / "reproduce").iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["final_rules"] == load_model("two_link_inverse")[0].num_rules


def _tiny_cfg(arms=3, duration=0.5):
    exc = ExcitationConfig(arms=arms, duration=duration, chunk_steps=100, record_every=10)
    return TrainConfig(excitation=exc, heldout=ExcitationConfig(arms=2, duration=0.3, chunk_steps=100,
                                                                record_every=10, seed=7),
                       structure_samples=60, gfnn={"max_rules": 6, "window": 40}, finetune=None)


def test_train_inverse_refuses_to_replace_an_export_without_force(tmp_path, capsys):
    out = tmp_path / "models" / "m"
    out.parent.mkdir()
    card = out.with_suffix(".json")
    card.write_text("{}")
    (tmp_path / "cfg.json").write_text(json.dumps(dataclasses.asdict(_tiny_cfg())))
    argv = ["train-inverse", "--config", str(tmp_path / "cfg.json"), "--logdir", str(tmp_path / "runs"),
            "--out", str(out)]
    assert main(argv) == 2
    assert "--force" in capsys.readouterr().err
    assert card.read_text() == "{}" and not (tmp_path / "runs").exists()  # refused before any work
    assert main(argv + ["--force"]) == 0
    assert load_model(out)[0].num_rules >= 1


def test_fewer_pairs_than_parameters_are_refused():
    net = GFNN(6, 2, dtype=torch.float64)
    net.add_rules(torch.zeros(3, 6, dtype=torch.float64), torch.ones(3, 6, dtype=torch.float64))
    n = num_parameters(net)
    assert n == 3 * (6 + 6 + 7 * 2)
    check_enough_pairs(net, n)
    with pytest.raises(ValueError, match=f"{n - 1} training pairs are fewer than the model's {n} parameters"):
        check_enough_pairs(net, n - 1)
    # the pipeline: 2 arms x 0.1 s at one pair per 10 ms = 20 pairs, for a model of >= 1 rule (26 parameters)
    with pytest.raises(ValueError, match="fewer than the model's"):
        train_inverse(_tiny_cfg(arms=2, duration=0.1))


def test_a_refused_training_leaves_no_run_directory(tmp_path, capsys):
    (tmp_path / "cfg.json").write_text(json.dumps(dataclasses.asdict(_tiny_cfg(arms=2, duration=0.1))))
    assert main(["train-inverse", "--config", str(tmp_path / "cfg.json"), "--logdir", str(tmp_path / "runs"),
                 "--out", str(tmp_path / "m")]) == 2
    assert "fewer than the model's" in capsys.readouterr().err
    assert list((tmp_path / "runs" / "train_inverse").iterdir()) == []
    assert not (tmp_path / "m.json").exists()
