"""`afnc fit` and its data files: every malformed file is refused through the CLI (exit 2) with a message
that names the line and the column, before anything is learned or written."""

import warnings

import numpy as np
import pytest

from afnc_torch.cli import main

HEADER = "x1,x2,y"


def _rows(n=12):
    return [f"{i * 0.1:.3f},{(i % 4) * 0.2:.3f},{i * 0.05:.3f}" for i in range(n)]


def _csv(tmp_path, lines, name="d.csv"):
    path = tmp_path / name
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


CASES = [
    # (file lines, expected words in the message)
    (_rows(), ["line 1 is all numbers", "must be a header of column names", "e.g. x1,x2,y"]),
    ([HEADER, "0.1,0.2,0.3"], ["1 data row(s)", "at least 2"]),
    ([HEADER] + _rows()[:9] + ["1.0,2.0"] + _rows()[9:], ["line 11 has 2 values", "the header has 3 columns",
                                                         "(x1,x2,y)"]),
    ([HEADER] + _rows()[:8] + ["1.0,abc,3.0"] + _rows()[8:], ["line 10, column 'x2': 'abc' is not a number"]),
    ([HEADER] + _rows()[:8] + ["1.0,nan,3.0"] + _rows()[8:], ["line 10, column 'x2': 'nan' is not a finite"]),
    ([HEADER] + _rows()[:3] + ["inf,1,2"], ["line 5, column 'x1': 'inf' is not a finite"]),
    ([], ["the file is empty"]),
    ([HEADER], ["a header row (x1,x2,y) but no data rows"]),
    (["a,a,y"] + _rows(), ["header names must be non-empty and distinct"]),
]


@pytest.mark.parametrize("lines, words", CASES)
def test_bad_csv_files_are_refused_with_their_line(tmp_path, capsys, lines, words):
    path = _csv(tmp_path, lines)
    out = tmp_path / "res.json"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy warning printed before the message
        rc = main(["fit", str(path), "--out", str(out), "--logdir", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith("afnc fit: error: ") and err.count("\n") == 1  # one line
    for w in words:
        assert w in err, (w, err)
    assert "usecols" not in err  # numpy's advice named a flag afnc has not got
    assert not out.exists() and not (tmp_path / "runs").exists()


def test_good_csv_with_blank_lines_and_column_flags(tmp_path, capsys):
    path = _csv(tmp_path, [HEADER, ""] + _rows() + [""])
    assert main(["fit", str(path)]) == 0
    assert "after 12 samples" in capsys.readouterr().out
    assert main(["fit", str(path), "--inputs", "x9"]) == 2
    err = capsys.readouterr().err
    assert "--inputs: unknown column 'x9'" in err and "['x1', 'x2', 'y']" in err


def test_npz_with_nan_names_the_row(tmp_path, capsys):
    x = np.zeros((5, 2))
    x[3, 1] = np.nan
    np.savez(tmp_path / "d.npz", x=x, t=np.zeros(5))
    assert main(["fit", str(tmp_path / "d.npz")]) == 2
    assert "array 'x' row 3 (0-based) holds NaN or inf" in capsys.readouterr().err
    np.savez(tmp_path / "one.npz", x=np.zeros((1, 2)), t=np.zeros(1))
    assert main(["fit", str(tmp_path / "one.npz")]) == 2
    assert "at least 2" in capsys.readouterr().err
