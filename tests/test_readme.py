"""The README's Python examples run as written and give what their comments say (so the API tour stays
true): each block has a checker below, keyed by a name it defines, and a new block without one fails."""

import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def _check_api_tour(ns, out):
    # the comments: phi (128, u), Phi (128, u*(r+1)) rule-major, y (128, 2) = W^T Phi, one rule removed
    net, x = ns["net"], ns["x"]
    assert ns["phi"].shape == (128, 1) and ns["Phi"].shape == (128, 4) and ns["y"].shape == (128, 2)
    c = torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(ns["phi"][:, 0], torch.exp(-((x - c) ** 2).sum(-1)))  # widths 1, centre 0
    torch.testing.assert_close(ns["y"], torch.zeros(128, 2, dtype=torch.float64))  # W defaults to zeros
    assert net.num_rules == 0  # remove_rules([0]) in place


def _check_learner_plant_loop(ns, out):
    # "print(net.num_rules, rmse)  # 6 0.016992..." (spec §4.1 with basic least squares)
    rules, rmse = out.split("\n")[0].split()
    assert int(rules) == 6 and abs(float(rmse) - 0.016992) < 1e-5
    assert ns["state"].shape == (4096, 4)
    rec = ns["record"]
    assert rec.trial_rmse.squeeze(1).shape == (2, 2)  # two 1 s trials of two joints
    assert rec.diverged_at is None and bool((rec.trial_rmse[1] < rec.trial_rmse[0]).all())


def _check_torch_training(ns, out):
    # Adam over net.parameters() reaches centres, log-widths and consequents; the added rule's state
    # follows (the opt.step() after add_rules ran); refine's best validation RMSE is no worse than its start
    net, opt, result = ns["net"], ns["opt"], ns["result"]
    names = {n for n, _ in net.named_parameters()}
    assert {"weight", "centers"} <= names and any("width" in n for n in names), names
    tracked = {id(p) for g in opt.param_groups for p in g["params"]}
    assert all(id(p) in tracked for p in net.parameters())
    assert all(opt.state[p]["exp_avg"].shape == p.shape for p in net.parameters() if p in opt.state)
    rules, best, improved = out.split("\n")[0].split()
    assert int(rules) == net.num_rules and int(best) == result.best_epoch and improved == "True"


CHECKS = {"phi": _check_api_tour, "record": _check_learner_plant_loop, "opt": _check_torch_training}


def test_every_readme_example_has_a_check():
    assert BLOCKS, "README has no Python examples"
    for i, block in enumerate(BLOCKS):
        assert any(re.search(rf"^{name}\b", block, flags=re.M) for name in CHECKS), f"block {i + 1} unchecked"


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index, capsys):
    ns: dict = {}
    exec(compile(BLOCKS[index], f"README.md example {index + 1}", "exec"), ns)
    out = capsys.readouterr().out
    for name, check in CHECKS.items():
        if re.search(rf"^{name}\b", BLOCKS[index], flags=re.M):
            check(ns, out)
            return
    pytest.fail(f"README example {index + 1} has no check")


def test_readme_jang_command_gives_the_readme_row(tmp_path):
    # the README's `afnc fit jang --config '...'` run through the CLI gives the rules and APEs it states
    import json

    from afnc_torch.cli import main

    text = " ".join(README.read_text().split())  # the command may wrap across lines
    cmd = re.search(r"`afnc fit jang --config '(\{.*?\})'`", text)
    row = re.search(r"(\d+) rules, APE ([\d.]+) % train and ([\d.]+) % test", text)
    assert cmd and row, "README lost the Jang command or its row"
    out = tmp_path / "r.json"
    assert main(["fit", "jang", "--config", cmd.group(1), "--out", str(out)]) == 0
    summary = json.loads(out.read_text())["summary"]
    assert summary["rules"] == int(row.group(1))
    for key, stated in (("train_ape_percent", row.group(2)), ("test_ape_percent", row.group(3))):
        # to the README's digits (half a unit in the last place, plus rounding room)
        assert abs(summary[key] - float(stated)) <= 10 ** -len(stated.split(".")[1]), (key, summary[key])


def test_readme_states_no_test_count():
    # a count of the tests goes stale with every new test: the README says none
    assert not re.search(r"\b\d+ tests\b", README.read_text())
