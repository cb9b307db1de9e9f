"""The refined G-FNN's Mackey-Glass row (issue 12, deliverable 3): settings chosen on validation only."""

import json
from pathlib import Path

import pytest
import torch

from afnc_torch import GFNNConfig
from afnc_torch.cli import main
from afnc_torch.cli.fit import split_config
from afnc_torch.offline.refinement import RefineConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_mackey_glass_config_is_complete():
    cfg = json.loads((ROOT / "benchmarks" / "configs" / "mackey_glass.json").read_text())
    gfnn, network, ref = split_config(cfg)
    GFNNConfig.from_dict(gfnn)
    RefineConfig(**ref)
    assert gfnn["max_rules"] <= 16 and "test part unused" in cfg["selection"]["protocol"]
    assert str(ref["epochs"]) in cfg["selection"]["command"]


@pytest.mark.slow
def test_mackey_glass_row_reproduces(tmp_path):
    """The command of the config's "selection" (the refined row of benchmarks/README.md), one torch
    thread as in the search: 13 rules, the search's validation RMSE (0.001772) and test RMSE 0.00207.

    The refinement amplifies rounding (chaotic in its settings): the same command with two threads gave
    validation 0.00214 (+20 %) and test 0.00234 (+13 %), measured, so the thread count is pinned and the
    figures are checked to 10 % (other BLAS builds round differently). (The issue's target, test RMSE
    0.0015, is not reached.)"""
    cfg_path = ROOT / "benchmarks" / "configs" / "mackey_glass.json"
    cfg = json.loads(cfg_path.read_text())
    out = tmp_path / "r.json"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["fit", "mackey_glass", "--config", str(cfg_path), "--refine",
                     str(cfg["refine"]["epochs"]), "--validation", "100", "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(threads)
    res = json.loads(out.read_text())
    s = res["summary"]
    assert s["rules"] == cfg["selection"]["rules"] <= 16
    assert s["val_rmse"] == pytest.approx(cfg["selection"]["val_rmse"], rel=0.1)
    assert s["test_rmse"] == pytest.approx(0.00207, rel=0.1)
