"""Run directories, written files and TensorBoard events, as a user reads them back.

Every command that writes a run writes ``<logdir>/<command>/<timestamp>[_<tag>]/``; every JSON file it
writes is standard JSON (``json.loads(..., parse_constant=...)`` refuses NaN and Infinity); a failed
command leaves no run behind; the events hold the paper's signals, the network's parameters, the config
and HParams of real types, read back with TensorBoard's ``EventAccumulator``.
"""

import dataclasses
import json
import math
import os
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from afnc_torch import GFNN, jsonio
from afnc_torch.cli import main

RUN_NAME = re.compile(r"^\d{8}-\d{6}(-\d+)?(_[A-Za-z0-9_.-]+)?$")


def _refuse(token):
    raise ValueError(f"not standard JSON: {token}")


def strict_json(path):
    return json.loads(Path(path).read_text(), parse_constant=_refuse)


def _the_run(logdir, command, tag="t"):
    root = Path(logdir)
    assert [p.name for p in root.iterdir()] == [command]  # nothing else under the logdir
    runs = list((root / command).iterdir())
    assert len(runs) == 1, runs
    assert RUN_NAME.match(runs[0].name) and runs[0].name.endswith(f"_{tag}"), runs[0].name
    for f in root.rglob("*.json"):  # every JSON file written is standard JSON
        strict_json(f)
    assert not list(root.rglob("*.tmp")), "a temporary file was left behind"
    return runs[0]


def _events(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run), size_guidance={"scalars": 0, "histograms": 0, "tensors": 0})
    ea.Reload()
    return ea


def _hparams(ea):
    from tensorboard.plugins.hparams import plugin_data_pb2

    content = ea.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    hp = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info.hparams
    return {k: getattr(v, v.WhichOneof("kind")) for k, v in hp.items()}


def _config_text(ea):
    text = ea.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    return jsonio.loads("\n".join(line[4:] for line in text.splitlines()))  # a Markdown code block


# ---------------------------------------------------------------------------------------------- layout
def test_reproduce_run_layout_events_and_config_round_trip(tmp_path, capsys):
    logdir = tmp_path / "runs"
    assert main(["reproduce", "--duration", "0.3", "--logdir", str(logdir), "--tag", "t"]) == 0
    run = _the_run(logdir, "reproduce")
    cfg = strict_json(run / "config.json")
    assert cfg["afnc"]["learn_gate"] == "Infinity"  # the default gate, in standard JSON
    # the reader takes back what the writer wrote
    assert main(["reproduce", "--config", str(run / "config.json"), "--duration", "0.05",
                 "--logdir", str(tmp_path / "again")]) == 0
    again = next((tmp_path / "again" / "reproduce").iterdir())
    assert jsonio.read_json(again / "config.json")["afnc"]["learn_gate"] == math.inf

    ea = _events(run)
    tags = ea.Tags()
    for i in (1, 2):
        for tag in (f"tracking/q{i}", f"tracking/q_d{i}", f"error/e{i}", f"weights/norm_over_bound_w{i}"):
            assert tag in tags["scalars"], tag
        q = {e.step: e.value for e in ea.Scalars(f"tracking/q{i}")}
        qd = {e.step: e.value for e in ea.Scalars(f"tracking/q_d{i}")}
        e = {s.step: s.value for s in ea.Scalars(f"error/e{i}")}
        for step in list(e)[:20]:  # e = q_d - q (float32 in the event file)
            assert e[step] == pytest.approx(qd[step] - q[step], abs=1e-5)
        ratio = [s.value for s in ea.Scalars(f"weights/norm_over_bound_w{i}")]
        assert ratio and max(ratio) <= 1 + 1e-6  # the projection keeps ||w_i|| on or inside its bound
    # Fig. 7's q_d1 is 1.5 sin(2 pi t): the scalar at 250 ms holds it
    qd1 = {s.step: s.value for s in ea.Scalars("tracking/q_d1")}
    assert qd1[250] == pytest.approx(1.5, abs=1e-6)
    for tag in ("network/weight", "network/centers", "network/widths"):
        assert tag in tags["histograms"], tag
    assert _config_text(ea) == jsonio.decode(cfg)
    hp = _hparams(ea)
    assert not [k for k in hp if k.startswith("rbf.")]  # an AFNC run: no RBF settings
    assert "None" not in hp.values() and "none" not in hp.values()
    assert hp["plant.me"] == pytest.approx(2.0) and hp["afnc.kappa"] == 14.0  # the URDF's payload mass
    assert hp["afnc.learn"] is True and hp["afnc.gfnn.rls_refit"] is True  # booleans, not 1.0
    assert "afnc.gfnn.beta" in hp and "afnc.gfnn.window" in hp  # recursive learner, exponential schedule
    from afnc_torch.viz import gfnn_applicable

    d = {"consequents": "recursive", "lstsq": "basic", "window": 5, "schedule": "exponential", "n_samples": 9,
         "beta": 0.9}
    kept = {"consequents": "recursive", "window": 5, "schedule": "exponential", "beta": 0.9}
    assert gfnn_applicable(d) == kept
    assert hp["gains.K2[0]"] == 25.0 and hp["controller"] == "afnc"
    for png in ("fig4_rules", "fig5_membership", "fig6_weight_norms", "fig7_tracking"):
        assert (run / f"{png}.png").stat().st_size > 1000


@pytest.mark.parametrize("argv", [
    ["compare", "--duration", "0.2", "--controllers", "pd"],
    ["evaluate", "--arms", "2", "--duration", "0.2", "--model", "none"],
    ["fit", "dsi"],
    ["demo"],
], ids=lambda a: a[0])
def test_every_command_writes_its_run_in_the_layout(tmp_path, capsys, argv):
    logdir = tmp_path / "runs"
    assert main(argv + ["--logdir", str(logdir), "--tag", "t"]) == 0
    run = _the_run(logdir, argv[0])
    assert (run / "config.json").is_file()
    ea = _events(run)
    assert "config/text_summary" in ea.Tags()["tensors"]
    assert _config_text(ea) == jsonio.read_json(run / "config.json")
    if argv[0] in ("fit", "demo"):
        tags = ea.Tags()
        assert {"network/weight", "network/centers", "network/widths"} <= set(tags["histograms"])
        assert "figures/membership" in tags["images"]
        hp = _hparams(ea)
        assert hp and "None" not in hp.values()
        assert strict_json(run / "summary.json")["rules"] >= 1
    if argv[0] == "fit":
        hp = _hparams(ea)
        assert hp["gfnn.lstsq"] == "minnorm" and hp["gfnn.scale_inputs"] is False
        # batch mode, three-phase schedule: the recursive and exponential settings do not apply
        assert not {"gfnn.window", "gfnn.rls_refit", "gfnn.forgetting", "gfnn.beta"} & set(hp)
        rules = [s.value for s in ea.Scalars("network/rules")]
        assert rules[0] == 0 and rules[-1] == 6  # dsi: 0 rules before the first sample, 6 at the end
    if argv[0] == "demo":
        target = ea.Scalars("demo/target")
        assert len(target) == 400 and target[0].value == pytest.approx(math.sin(-6) - 0.9, abs=1e-6)


def test_train_inverse_run_layout(tmp_path, capsys):
    from afnc_torch.offline.training import ExcitationConfig, FineTuneConfig, TrainConfig

    tiny = dict(arms=4, duration=0.5, chunk_steps=100, record_every=10)  # 200 pairs >= the parameters
    cfg = TrainConfig(excitation=ExcitationConfig(**tiny), heldout=ExcitationConfig(**{**tiny, "seed": 7}),
                      structure_samples=60, gfnn={"max_rules": 6, "window": 40},
                      finetune=FineTuneConfig(params="all", epochs=1, batch_size=64, lr=1e-3))
    jsonio.write_json(tmp_path / "cfg.json", dataclasses.asdict(cfg))
    logdir = tmp_path / "runs"
    assert main(["train-inverse", "--config", str(tmp_path / "cfg.json"), "--logdir", str(logdir),
                 "--out", str(tmp_path / "m" / "tiny"), "--tag", "t"]) == 0
    run = _the_run(logdir, "train_inverse")
    strict_json(tmp_path / "m" / "tiny.json")  # the model card too
    ea = _events(run)
    assert "network/centers" in ea.Tags()["histograms"]
    assert "config/text_summary" in ea.Tags()["tensors"]


# ---------------------------------------------------------------------------------------------- failures
@pytest.mark.parametrize("bad", [
    ["--set", "afnc.kappa=inf"],
    ["--set", "plant.me=-3"],
    ["--dt", "0.5", "--duration", "0.2"],
    ["--duration", "0.0005"],
    ["--set", "afnc.gfnn.window=0"],
])
def test_a_refused_reproduce_leaves_no_run(tmp_path, capsys, bad):
    logdir = tmp_path / "runs"
    assert main(["reproduce", "--logdir", str(logdir)] + bad) == 2
    err = capsys.readouterr().err
    assert err.startswith("afnc reproduce: error: ") and err.count("\n") == 1
    assert not list(logdir.rglob("*"))  # not even an empty run directory


def test_a_command_that_fails_midway_removes_its_run(tmp_path, monkeypatch, capsys):
    from afnc_torch import viz

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(viz, "write_reproduction", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        main(["reproduce", "--duration", "0.02", "--logdir", str(tmp_path / "r")])
    assert list((tmp_path / "r" / "reproduce").iterdir()) == []
    monkeypatch.setattr(viz, "write_fit_run", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        main(["fit", "dsi", "--logdir", str(tmp_path / "f")])
    assert list((tmp_path / "f" / "fit").iterdir()) == []


def test_two_runs_in_one_second_get_distinct_directories(tmp_path):
    from afnc_torch.cli._common import run_dir

    a, b = run_dir(tmp_path, "fit", "x"), run_dir(tmp_path, "fit", "x")
    assert a != b and a.parent == b.parent == tmp_path / "fit"
    assert RUN_NAME.match(a.name) and RUN_NAME.match(b.name)
    with pytest.raises(ValueError, match="plain name"):
        run_dir(tmp_path, "fit", "../escape")


# ---------------------------------------------------------------------------------------------- jsonio
def test_jsonio_writes_standard_json_and_reads_it_back(tmp_path, monkeypatch):
    obj = {"a": math.inf, "b": [-math.inf, math.nan, 1.5], "c": (1, 2), "t": torch.tensor([0.5, math.inf]),
           "p": tmp_path, "s": "text"}
    path = jsonio.write_json(tmp_path / "x.json", obj)
    raw = strict_json(path)
    assert raw["a"] == "Infinity" and raw["b"][:2] == ["-Infinity", "NaN"] and raw["c"] == [1, 2]
    back = jsonio.read_json(path)
    assert back["a"] == math.inf and back["b"][0] == -math.inf and math.isnan(back["b"][1])
    assert back["t"] == [0.5, math.inf] and back["p"] == str(tmp_path) and back["s"] == "text"
    # a value JSON cannot hold: TypeError, and the file already there is untouched (atomic write)
    with pytest.raises(TypeError, match="cannot write object"):
        jsonio.write_json(path, {"bad": object()})
    assert jsonio.read_json(path)["s"] == "text" and sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]
    # a failure after the temporary file is written (at the rename): no temporary file left, the old file
    # kept, and no new file where there was none
    old = path.read_bytes()
    real_replace, seen = os.replace, []

    def failing_replace(src, dst):
        seen.append(Path(src).read_text())
        raise OSError("disk full")

    monkeypatch.setattr(jsonio.os, "replace", failing_replace)
    for target in (path, tmp_path / "new.json"):
        with pytest.raises(OSError, match="disk full"):
            jsonio.write_json(target, {"s": "other"})
    assert len(seen) == 2 and all(json.loads(t) == {"s": "other"} for t in seen)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"] and path.read_bytes() == old
    # and a write that fails half-way through (the atomic writer's own callback)
    monkeypatch.setattr(jsonio.os, "replace", real_replace)

    def half(tmp):
        Path(tmp).write_text('{"s": ')
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        jsonio.atomic_write(path, half)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"] and path.read_bytes() == old


def test_configs_take_the_non_finite_strings_back():
    from afnc_torch import GFNNConfig, ReproduceConfig

    d = ReproduceConfig().to_dict()
    assert ReproduceConfig.from_dict(json.loads(jsonio.dumps(d))).afnc.learn_gate == math.inf
    g = GFNNConfig(rls_trace_max=10.0)
    text = jsonio.dumps(dataclasses.asdict(g))
    assert GFNNConfig.from_dict(json.loads(text)) == g


# ---------------------------------------------------------------------------------------------- figures
def test_fig5_labels_units_and_rule_legend():
    from afnc_torch.viz import figure_membership

    net = GFNN(6, 2, dtype=torch.float64)
    net.set_input_range([-1.0] * 6, [1.0] * 6)
    net.add_rules(torch.zeros(3, 6, dtype=torch.float64), torch.ones(3, 6, dtype=torch.float64))
    lo = [-1.8, -0.8, -11.3, -5.3, -71.1, -33.2]
    fig = figure_membership(net, lo, [-v for v in lo])
    axes = fig.axes
    assert [a.get_xlabel() for a in axes] == ["q1 (rad)", "q2 (rad)", "qd1 (rad/s)", "qd2 (rad/s)",
                                             "qdd1 (rad/s²)", "qdd2 (rad/s²)"]
    assert axes[0].get_ylabel() == "membership grade"
    # x axes in the inputs' own units: q1's axis spans its range (+10 %), not the scaled [-1.5, 1.5]
    x = axes[0].lines[0].get_xdata()
    assert x[0] == pytest.approx(-1.8 - 0.36) and x[-1] == pytest.approx(1.8 + 0.36)
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts == ["rule 1", "rule 2", "rule 3"]
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_fig6_plots_the_ratio_to_the_bound_with_its_caption():
    from afnc_torch.viz import figure_weight_norms

    rec = SimpleNamespace(block_times=torch.tensor([0.0, 0.1, 0.2]),
                          w_norm=torch.tensor([[1.0, 2.0], [3.0, 2.0], [3.0, 1.0]]),
                          bound=torch.tensor([[2.0, 2.0], [3.0, 4.0], [3.0, 4.0]]))
    fig = figure_weight_norms(rec)
    ax = fig.axes[0]
    assert ax.get_ylabel() == "||w_i|| / bound"
    assert list(ax.lines[0].get_ydata()) == [0.5, 1.0, 1.0]
    assert list(ax.lines[1].get_ydata()) == [1.0, 0.5, 0.25]
    assert any("1.0 = ||w_i|| on its bound" in t.get_text() for t in fig.texts)
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_python_dash_m_runs_the_cli():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "afnc_torch.cli", "--version"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.startswith("afnc-torch ")
