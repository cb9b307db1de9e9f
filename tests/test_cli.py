"""The `afnc` console script's top level."""

import re

import pytest

from afnc_torch import __version__
from afnc_torch.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_subcommands(capsys):
    from afnc_torch.cli import _SUBCOMMANDS

    assert main([]) == 0
    out = capsys.readouterr().out
    # the COMMAND section lists each subcommand at a 4-space indent, in _SUBCOMMANDS order, with its help
    listed = re.findall(r"^    ([a-z][a-z-]*)(?:\s+\S|$)", out.split("options:")[0], flags=re.M)
    names = [n.replace("_", "-") for n in _SUBCOMMANDS]
    assert listed == names, out
    for name in names:  # each one's own help parses and names its command
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert f"usage: afnc {name}" in capsys.readouterr().out


def test_demo_learns(capsys):
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    rmse = float(out.split("training RMSE ")[1].split()[0])
    assert rmse < 0.05


def test_demo_bad_args(capsys):
    assert main(["demo", "--rules", "0"]) == 2
    assert "error" in capsys.readouterr().err


def test_config_inline_json_equals_file(tmp_path, capsys):
    """--config takes a JSON file or inline JSON; both give the spec §4.1 basic-LS reference result."""
    import json

    cfg = tmp_path / "basic.json"
    cfg.write_text('{"lstsq": "basic"}')
    outs = []
    for value in (str(cfg), '{"lstsq": "basic"}'):
        out = tmp_path / f"r{len(outs)}.json"
        assert main(["fit", "dsi", "--config", value, "--out", str(out)]) == 0
        outs.append(json.loads(out.read_text()))
    capsys.readouterr()
    for out in outs:
        assert out["summary"]["rules"] == 6
        assert abs(out["summary"]["train_rmse"] - 0.0170) <= 0.0002
    assert outs[0]["summary"]["train_rmse"] == outs[1]["summary"]["train_rmse"]


def test_config_inline_json_errors(capsys):
    assert main(["fit", "dsi", "--config", "{not json"]) == 2
    assert "inline JSON is not valid JSON" in capsys.readouterr().err
