"""The refined G-FNN's Mackey-Glass row (issue 12, deliverable 3): settings chosen on validation only."""

import json
from pathlib import Path

import pytest

from afnc_torch import GFNNConfig
from afnc_torch.cli import main
from afnc_torch.cli.fit import split_config
from afnc_torch.refinement import RefineConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_mackey_glass_config_is_complete():
    cfg = json.loads((ROOT / "benchmarks" / "configs" / "mackey_glass.json").read_text())
    gfnn, network, ref = split_config(cfg)
    GFNNConfig.from_dict(gfnn)
    RefineConfig(**ref)
    assert gfnn["max_rules"] <= 16 and "test part unused" in cfg["selection"]["protocol"]


@pytest.mark.slow
def test_mackey_glass_row_reproduces(tmp_path):
    """The command of the config's "selection" (the refined row of benchmarks/README.md): 13 rules, test
    RMSE 0.00188 with one torch thread. 800 gradient epochs amplify rounding: two threads gave 0.00181
    (measured), so the figure is checked to 10 %. (The issue's target, 0.0015, is not reached.)"""
    cfg_path = ROOT / "benchmarks" / "configs" / "mackey_glass.json"
    cfg = json.loads(cfg_path.read_text())
    out = tmp_path / "r.json"
    assert main(["fit", "mackey_glass", "--config", str(cfg_path), "--refine", str(cfg["refine"]["epochs"]),
                 "--validation", "100", "--out", str(out)]) == 0
    s = json.loads(out.read_text())["summary"]
    assert s["rules"] == cfg["selection"]["rules"] <= 16
    assert s["val_rmse"] == pytest.approx(cfg["selection"]["val_rmse"], rel=0.1)
    assert s["test_rmse"] == pytest.approx(0.00188, rel=0.1)
