"""TensorBoard as a user reads it (issue 24), through TensorBoard's own ``EventAccumulator``: every
scalar's description gives its units and what its x axis is, the norm/bound identity under the defaults
is explained (and holds), the learner's cases and the network's rule count change at the same steps, and
an ``afnc tasks`` run carries HParams and its config as text."""

import json
from pathlib import Path

import pytest

from afnc_torch import jsonio
from afnc_torch.cli import main


def _events(run):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run), size_guidance={"scalars": 0, "histograms": 0, "tensors": 0})
    ea.Reload()
    return ea


def _run(logdir, argv):
    assert main(argv + ["--logdir", str(logdir)]) == 0
    (run,) = (Path(logdir) / argv[0]).iterdir()
    return run


def _description(ea, tag):
    return ea.SummaryMetadata(tag).summary_description


def _changes(events):
    out, prev = [], None
    for e in events:
        if e.value != prev:
            out.append((e.step, e.value))
            prev = e.value
    return out


@pytest.fixture(scope="module")
def reproduce_run(tmp_path_factory):
    # 0.8 s: the first rule at 10 ms, more added by case A at 340, 510 and 640 ms (the defaults)
    return _events(_run(tmp_path_factory.mktemp("tb"), ["reproduce", "--duration", "0.8"]))


UNITS = {"tracking/q1": "(rad)", "tracking/q_d2": "(rad)", "error/e1": "(rad)", "torque/tau1": "(N m)",
         "torque/tau2": "(N m)", "rules/count": "rules", "weights/norm_w1": "||w_1||, the norm of output 1",
         "weights/bound_w2": "bound", "weights/norm_over_bound_w1": "1.0 = on the projection bound",
         "cases/learner_A": "A adds a rule", "network/rules": "structure change"}


def test_every_reproduce_scalar_names_its_units_and_its_x_axis(reproduce_run):
    ea = reproduce_run
    for tag in ea.Tags()["scalars"]:
        if tag.startswith("hparam/"):  # the HParams tab's metrics (one point)
            continue
        text = _description(ea, tag)
        assert text, f"{tag} has no description"
        axis = "trial number" if tag.startswith("trial/") else "simulated time in ms"
        assert axis in text, (tag, text)
    for tag, unit in UNITS.items():
        assert unit in _description(ea, tag), (tag, _description(ea, tag))
    # the step is the time in ms: q_d1 = 1.5 sin(2 pi t) is 1.5 at t = 0.25 s, logged every 10 steps
    qd1 = {e.step: e.value for e in ea.Scalars("tracking/q_d1")}
    assert qd1[250] == pytest.approx(1.5, abs=1e-6) and sorted(qd1)[:3] == [0, 10, 20]
    assert len(ea.Scalars("torque/tau1")) == 80  # the description's "every 10 control steps"


def test_norm_equals_bound_under_the_defaults_and_the_description_says_why(reproduce_run, tmp_path):
    ea = reproduce_run
    for i in (1, 2):
        norm = [(e.step, e.value) for e in ea.Scalars(f"weights/norm_w{i}")]
        bound = [(e.step, e.value) for e in ea.Scalars(f"weights/bound_w{i}")]
        # at every point (the events hold float32: equal to its resolution)
        assert [s for s, _ in norm] == [s for s, _ in bound] and len(norm) > 10
        assert [v for _, v in norm] == pytest.approx([v for _, v in bound], rel=1e-6, abs=0)
        for tag in (f"weights/norm_w{i}", f"weights/bound_w{i}", f"weights/norm_over_bound_w{i}"):
            text = _description(ea, tag)
            assert 'w0_policy "every_sample"' in text and "margin 1" in text and "at every point" in text
    # the reason given is the reason: W(0) re-recorded only at structure changes separates them
    other = _events(_run(tmp_path, ["reproduce", "--duration", "0.8", "--set",
                                    "afnc.w0_policy=on_structure_change"]))
    norm = [e.value for e in other.Scalars("weights/norm_w1")]
    bound = [e.value for e in other.Scalars("weights/bound_w1")]
    assert any(n < b * (1 - 1e-4) for n, b in zip(norm, bound))


def test_learner_cases_and_network_rules_change_at_the_same_steps(reproduce_run):
    ea = reproduce_run
    count = _changes(ea.Scalars("rules/count"))
    net = _changes(ea.Scalars("network/rules"))
    assert len(count) >= 3  # the run adds rules: the test compares something
    # the same rule counts at the same ms, from the first rule on (both start at 0 rules: network/rules
    # at 0 ms, rules/count at the first block's end; the learner's first sample may come blocks later)
    assert net[0] == (0, 0.0) and count[0][1] <= 1.0

    def from_first_rule(changes):
        return [c for i, c in enumerate(changes) if any(v > 0 for _, v in changes[: i + 1])]

    assert from_first_rule(net) == from_first_rule(count)
    added = [e.step for e in ea.Scalars("cases/learner_A")]  # case A: a rule added, at these ms
    net_steps = {e.step: e.value for e in ea.Scalars("network/rules")}
    count_at = {e.step: e.value for e in ea.Scalars("rules/count")}
    assert added and all(s in net_steps and net_steps[s] == count_at[s] for s in added), (added, net)


def test_fit_run_scalars_say_their_x_axis_is_the_sample(tmp_path):
    ea = _events(_run(tmp_path, ["fit", "dsi"]))
    for tag in ("rules/num_rules", "errors/e_k", "thresholds/k_e", "thresholds/k_d", "network/rules"):
        assert "sample number k" in _description(ea, tag), tag
    steps = [e.step for e in ea.Scalars("rules/num_rules")]
    assert steps[0] == 1 and steps[-1] == 199  # 1-based, as described


def test_tasks_run_has_hparams_and_its_config_as_text(tmp_path):
    from tensorboard.plugins.hparams import plugin_data_pb2

    family = json.dumps({"trials": 5, "frequency": [5.0, 5.0], "me": [1.5, 2.5]})  # 1 s
    run = _run(tmp_path, ["tasks", "--n", "2", "--seed", "3", "--family", family, "--workers", "1",
                          "--set", "afnc.kappa=20"])
    ea = _events(run)
    text = ea.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert jsonio.loads("\n".join(line[4:] for line in text.splitlines())) == jsonio.read_json(
        run / "config.json")
    content = ea.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    hp = plugin_data_pb2.HParamsPluginData.FromString(content).session_start_info.hparams
    hp = {k: getattr(v, v.WhichOneof("kind")) for k, v in hp.items()}
    assert hp["afnc.kappa"] == 20.0 and hp["controller"] == "afnc" and hp["afnc.learn"] is True
    assert hp["tasks.n"] == 2 and hp["tasks.seed"] == 3 and hp["family.trials"] == 5
    assert hp["family.me[1]"] == 2.5
    # what each task sets itself is not a setting of the run
    assert not [k for k in hp if k.startswith(("plant.", "trajectory.", "disturbance.")) or k == "duration"]
    summary = jsonio.read_json(run / "summary.json")
    metric = ea.Scalars("hparam/share_meets_claims")
    assert [m.value for m in metric] == [pytest.approx(summary["meets_claims"]["share"])]
    assert _description(ea, "tasks/trial_rmse_q50").endswith("x axis: the trial number (1-based).")
