"""The `afnc` console script's top level."""

import pytest

from afnc_torch import __version__
from afnc_torch.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_subcommands(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "demo" in out


def test_demo_learns(capsys):
    assert main(["demo"]) == 0
    out = capsys.readouterr().out
    rmse = float(out.split("training RMSE ")[1].split()[0])
    assert rmse < 0.05


def test_demo_bad_args(capsys):
    assert main(["demo", "--rules", "0"]) == 2
    assert "error" in capsys.readouterr().err
