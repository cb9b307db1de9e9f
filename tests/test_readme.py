"""The README's Python examples run as written (so the API tour stays true)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index, capsys):
    exec(compile(BLOCKS[index], f"README.md example {index + 1}", "exec"), {})
    out = capsys.readouterr().out
    if "dsi_reference" in BLOCKS[index]:
        rules, rmse = out.split("\n")[0].split()
        assert int(rules) == 6 and abs(float(rmse) - 0.0170) <= 0.0002
