"""Reading a model (issue 24): GFNN.rule_table and `afnc inspect MODEL`."""

import json
from pathlib import Path

import pytest
import torch

from afnc_torch import GFNN
from afnc_torch.checkpoints import export_model, load_model
from afnc_torch.cli import main

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def _net(order=1, normalize=False, seed=0):
    g = torch.Generator().manual_seed(seed)
    net = GFNN(3, 2, order=order, normalize=normalize, dtype=F64)
    net.set_input_range([-2.0, 0.0, 10.0], [2.0, 5.0, 30.0])
    u, p = 4, net.num_terms
    net.add_rules(torch.rand(u, 3, generator=g, dtype=F64) * 2 - 1,
                  0.3 + torch.rand(u, 3, generator=g, dtype=F64),
                  torch.randn(u, p, 2, generator=g, dtype=F64))
    return net


def _x(n=50, seed=1):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-2.0, 0.0, 10.0], dtype=F64), torch.tensor([2.0, 5.0, 30.0], dtype=F64)
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=F64)


@pytest.mark.parametrize("order, normalize", [(1, False), (0, False), (1, True)])
def test_rule_table_in_raw_units_reproduces_the_network(order, normalize):
    """The table's rules, read as written (Gaussians in raw x, consequents linear in raw x), give the
    network's outputs: the input scaling is folded in correctly."""
    net, x = _net(order, normalize), _x()
    t = net.rule_table(x, ["a", "b", "c"])
    phi = torch.exp(-(((x[:, None, :] - t.centers) / t.widths) ** 2).sum(-1))  # (n, u)
    if normalize:
        phi = phi / phi.sum(-1, keepdim=True)
    one = torch.ones(x.shape[0], 1, dtype=F64)
    terms = torch.cat([one, x], 1) if order == 1 else one
    y = torch.einsum("nu,np,ups->ns", phi, terms, t.consequents)
    torch.testing.assert_close(y, net(x).detach(), rtol=1e-11, atol=1e-11)
    assert t.names == ("a", "b", "c") and t.normalize == normalize


def test_rule_table_firing_shares():
    net, x = _net(), _x(200)
    t = net.rule_table(x)
    phi = net.firing(x).detach()
    expect = torch.stack([(phi[:, j] / phi.sum(1)).mean() for j in range(net.num_rules)])
    torch.testing.assert_close(t.firing_share, expect, rtol=1e-13, atol=0)
    assert abs(float(t.firing_share.sum()) - 1) < 1e-12 and t.names == ("x1", "x2", "x3")
    assert net.rule_table().firing_share is None
    empty = GFNN(3, 2, dtype=F64).rule_table(x)
    assert empty.num_rules == 0 and empty.firing_share.shape == (0,) and empty.consequents.shape == (0, 4, 2)
    rows = net.rule_table(x).rows()
    assert len(rows) == 4 and rows[0]["rule"] == 1 and set(rows[0]["centers"]) == {"x1", "x2", "x3"}
    assert rows[2]["consequents"] == t.consequents[2].t().tolist()
    json.dumps(rows)


def test_rule_table_refuses_bad_names_and_inputs():
    net = _net()
    with pytest.raises(ValueError, match="names must be 3"):
        net.rule_table(names=["a", "b"])
    with pytest.raises(ValueError, match="shape"):
        net.rule_table(torch.zeros(5, 2, dtype=F64))
    with pytest.raises(TypeError, match="dtype"):
        net.rule_table(torch.zeros(5, 3))


def test_inspect_prints_rules_in_the_cards_names_and_units_and_plots(tmp_path, capsys):
    png, js = tmp_path / "mf.png", tmp_path / "rules.json"
    stem = ROOT / "models" / "two_link_inverse"
    assert main(["inspect", str(stem), "--plot", str(png), "--json", str(js), "--samples", "500"]) == 0
    out = capsys.readouterr().out
    model, _ = load_model(stem)
    t = model.rule_table()
    assert f"{model.num_rules} rules, 6 inputs (q1, q2, qd1, qd2, qdd1, qdd2), 2 outputs (tau1, tau2)" in out
    assert out.count("Rule ") == model.num_rules and out.count("  IF q1 is about") == model.num_rules
    assert f"IF q1 is about {float(t.centers[0, 0]):.4g} rad (width {float(t.widths[0, 0]):.4g} rad)" in out
    assert f"AND qd1 is about {float(t.centers[0, 2]):.4g} rad/s" in out
    assert f"THEN tau1 = {float(t.consequents[0, 0, 0]):.4g} " in out and "[N m]" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = json.loads(js.read_text())["rules"]
    assert len(rows) == model.num_rules
    assert abs(sum(r["firing_share"] for r in rows) - 1) < 1e-9


def test_inspect_without_names_and_with_data(tmp_path, capsys, monkeypatch):
    net = _net()
    export_model(tmp_path / "m", net)
    x = _x(30)
    csv = tmp_path / "d.csv"
    csv.write_text("a,b,c,y\n" + "\n".join(",".join(str(v) for v in row) + ",0" for row in x.tolist()))
    monkeypatch.chdir(tmp_path)
    assert main(["inspect", str(tmp_path / "m"), "--data", str(csv)]) == 0
    out = capsys.readouterr().out
    assert "firing shares on 30 samples of" in out and "IF x1 is about" in out and "THEN y1 = " in out
    share = net.rule_table(x).firing_share[0]
    assert f"Rule 1 (firing share {100 * float(share):.1f} %)" in out
    assert (tmp_path / "m_membership.png").is_file()  # the default plot path
    assert main(["inspect", str(tmp_path / "m"), "--plot", "none", "--samples", "0"]) == 2
    assert main(["inspect", str(tmp_path / "nothing")]) == 2
