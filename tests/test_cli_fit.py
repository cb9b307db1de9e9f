"""`afnc fit`: CSV, .npz and built-in data; result JSON; TensorBoard run; errors."""

import json

import numpy as np
import pytest

from afnc_torch.cli import main
from afnc_torch.offline.datasets import dsi_reference


def _write_dsi_csv(path):
    d = dsi_reference()
    table = np.concatenate([d.x_train.numpy(), d.t_train.numpy()], axis=1)
    np.savetxt(path, table, delimiter=",", header="y1,y0,u,target", comments="")


def test_fit_csv_reproduces_dsi_and_writes_result(tmp_path, capsys):
    csv = tmp_path / "dsi.csv"
    _write_dsi_csv(csv)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"lstsq": "basic"}))
    out = tmp_path / "res.json"
    assert main(["fit", str(csv), "--config", str(cfg), "--out", str(out), "--targets", "target"]) == 0
    text = capsys.readouterr().out
    assert "6 rules" in text and "7/78/8/105" in text
    res = json.loads(out.read_text())
    assert res["summary"]["rules"] == 6 and abs(res["summary"]["train_rmse"] - 0.0170) < 2e-4
    assert res["summary"]["cases"] == {"A": 7, "B": 78, "C": 8, "D": 105}
    assert len(res["rules_over_samples"]) == 199 and res["config"]["lstsq"] == "basic"


def test_fit_npz_with_test_set_logdir_and_save(tmp_path, capsys):
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (60, 2))
    t = np.sin(2 * x[:, :1]) + x[:, 1:] ** 2
    np.savez(tmp_path / "train.npz", x=x, t=t)
    np.savez(tmp_path / "test.npz", x=x[:10], t=t[:10])
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"consequents": "recursive", "window": 30, "e_min": 0.05, "k_mf": 0.2}))
    args = [
        "fit",
        str(tmp_path / "train.npz"),
        "--config",
        str(cfg),
        "--test",
        str(tmp_path / "test.npz"),
        "--logdir",
        str(tmp_path / "runs"),
        "--tag",
        "t",
        "--save",
        str(tmp_path / "m.pt"),
    ]
    assert main(args) == 0
    assert "test_rmse" in capsys.readouterr().out
    runs = list((tmp_path / "runs" / "fit").iterdir())  # <logdir>/<command>/<timestamp>_<tag>
    assert len(runs) == 1 and runs[0].name.endswith("_t")
    assert (runs[0] / "config.json").exists() and list(runs[0].glob("events.out.tfevents.*"))
    assert (tmp_path / "m.pt").exists()


def test_fit_builtin_dataset_with_test_part(capsys):
    assert main(["fit", "dsi_plant", "--dtype", "float64"]) == 0
    assert "test_rmse" in capsys.readouterr().out


def test_fit_errors(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "missing.csv")]) == 2
    (tmp_path / "d.txt").write_text("1,2\n")
    assert main(["fit", str(tmp_path / "d.txt")]) == 2
    csv = tmp_path / "d.csv"
    csv.write_text("a,b\n1,2\n3,4\n")
    assert main(["fit", str(csv), "--inputs", "zz"]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main(["fit", str(csv), "--config", str(bad)]) == 2
    bad.write_text(json.dumps({"e_maxx": 1}))
    assert main(["fit", str(csv), "--config", str(bad)]) == 2
    assert main(["fit", str(csv), "--config", str(tmp_path / "none.json")]) == 2
    np.savez(tmp_path / "d.npz", x=np.zeros((3, 2)))
    assert main(["fit", str(tmp_path / "d.npz")]) == 2
    np.savez(tmp_path / "e.npz", x=np.zeros((3, 2)), t=np.zeros(4))
    assert main(["fit", str(tmp_path / "e.npz")]) == 2
    (tmp_path / "f.csv").write_text("a,b,c\n1,2\n")
    assert main(["fit", str(tmp_path / "f.csv")]) == 2
    np.savez(tmp_path / "g.npz", x=np.zeros((3, 3)), t=np.zeros(3))
    assert main(["fit", str(csv), "--test", str(tmp_path / "g.npz")]) == 2
    (tmp_path / "h.csv").write_text("a\n1\n2\n")
    assert main(["fit", str(tmp_path / "h.csv")]) == 2
    err = capsys.readouterr().err
    for text in (
        "no such data file",
        ".csv or .npz",
        "unknown column",
        "not valid JSON",
        "unknown GFNNConfig",
        "no such config",
        "no array",
        "do not pair up",
        "line 2 has 2 values, the header has 3 columns",
        "test inputs",
        "no input",
    ):
        assert text in err, text


@pytest.mark.parametrize("spec, picked", [("0,1", "ab"), ("a,b", "ab"), ("b,a", "ba"), ("-4,-3", "ab"),
                                           ("c,-4", "ca")])
def test_fit_csv_column_selection(tmp_path, spec, picked, capsys):
    """The chosen columns (names, 0-based indices, negative indices down to -len(header)), in the order
    given, are what the learner is fed: its stored samples are those columns' values, and the fit equals
    the learner's own fit of them (an unused column c stays out)."""
    import torch

    from afnc_torch import GFNN, GFNNConfig, GFNNLearner

    cols = {"a": [float(i) for i in range(12)], "b": [float(i % 3) for i in range(12)],
            "y": [i * 0.1 for i in range(12)], "c": [100.0 + 7 * (i % 4) for i in range(12)]}
    csv = tmp_path / "d.csv"
    rows = "\n".join(",".join(repr(cols[k][i]) for k in "abyc") for i in range(12))
    csv.write_text("a,b,y,c\n" + rows + "\n")
    out, save = tmp_path / "r.json", tmp_path / "m.pt"
    # (--inputs=SPEC: argparse takes a lone "-4,-3" for an option)
    assert main(["fit", str(csv), f"--inputs={spec}", "--targets", "2", "--out", str(out), "--save",
                 str(save)]) == 0
    x = torch.tensor([cols[k] for k in picked], dtype=torch.float64).t()
    t = torch.tensor(cols["y"], dtype=torch.float64)[:, None]
    saved = torch.load(save, weights_only=False)["learner"]
    n = saved["count"]
    assert torch.equal(saved["data_x"][:n], x) and torch.equal(saved["data_t"][:n], t)
    net = GFNN(2, 1, dtype=torch.float64)
    GFNNLearner(net, GFNNConfig()).fit(x, t)
    res = json.loads(out.read_text())
    assert res["centers"] == net.centers.tolist() and res["summary"]["samples"] == 12
