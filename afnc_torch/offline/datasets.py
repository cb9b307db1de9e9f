"""Reference data sets of the G-FNN benchmarks (spec section 4, and the peers benchmark).

Every generator returns a :class:`Dataset` of float tensors (default float64, CPU) with inputs (n, r)
and targets (n, s), in the order the learner must see them.

* :func:`dsi_reference` — nonlinear dynamic system identification, the reference scripts' data (§4.1).
* :func:`dsi_plant` — the same plant from y(0) = y(1) = 0 (the textbook set-up), with a test set.
* :func:`jang_grid` — Jang's three-input function on the grid (§4.2).
* :func:`mackey_glass_discrete` — the discrete Mackey-Glass map of the reference scripts (§4.3).
* :func:`mackey_glass_delay` — the Mackey-Glass delay equation integrated by RK4 (peers benchmark).

:func:`load_table` reads a user's data file (CSV with a header row, or .npz), as ``afnc fit`` does.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "DATASETS",
    "Dataset",
    "dsi_plant",
    "dsi_reference",
    "jang_grid",
    "load_table",
    "mackey_glass_delay",
    "mackey_glass_discrete",
    "mackey_glass_series",
]


class Dataset(NamedTuple):
    """Training inputs (n, r) and targets (n, s); test ones, or None where the benchmark has none."""

    x_train: Tensor
    t_train: Tensor
    x_test: Tensor | None = None
    t_test: Tensor | None = None


def _dsi_step(y1: float, y0: float, u: float) -> float:
    """y(k+1) = y(k) y(k-1) (y(k) + 2.5) / (1 + y(k)^2 + y(k-1)^2) + u(k)."""
    return y1 * y0 * (y1 + 2.5) / (1.0 + y1 * y1 + y0 * y0) + u


def dsi_reference(dtype: torch.dtype = torch.float64) -> Dataset:
    """The nonlinear dynamic system identification data of the reference scripts (spec §4.1).

    With 1-based y: y(1) = 0, y(2) = 1, y(3) = 0, and y(k+1) = f(y(k), y(k-1)) + sin(2πk/25) for
    k = 3..200. Sample 1 is input [0, 0, 0] with target sin(4π/25); sample j = 2..199 is input
    [y(j+1), y(j), sin(2π(j+1)/25)] with target y(j+2).

    Returns:
        Dataset with x_train (199, 3), t_train (199, 1); no test set.
    """
    y = [0.0] * 202
    y[2] = 1.0
    for k in range(3, 201):
        y[k + 1] = _dsi_step(y[k], y[k - 1], math.sin(2 * math.pi * k / 25))
    xs = [[0.0, 0.0, 0.0]]
    ts = [math.sin(4 * math.pi / 25)]
    for j in range(2, 200):
        xs.append([y[j + 1], y[j], math.sin(2 * math.pi * (j + 1) / 25)])
        ts.append(y[j + 2])
    return Dataset(torch.tensor(xs, dtype=dtype), torch.tensor(ts, dtype=dtype).unsqueeze(1))


def dsi_plant(n_train: int = 200, n_test: int = 200, dtype: torch.dtype = torch.float64) -> Dataset:
    """The plant of §4.1 from y(0) = y(1) = 0 (the textbook set-up), u(k) = sin(2πk/25).

    Sample k = 1, 2, ... has input [y(k), y(k-1), u(k)] and target y(k+1); the first ``n_train`` samples
    (from k = 1) train, the next ``n_test`` test.

    Returns:
        Dataset with x (n, 3) and t (n, 1) for both parts.
    """
    if n_train < 1 or n_test < 0:
        raise ValueError(f"need n_train >= 1 and n_test >= 0, got {n_train}, {n_test}")
    n = n_train + n_test
    y = [0.0] * (n + 2)
    xs, ts = [], []
    for k in range(1, n + 1):
        u = math.sin(2 * math.pi * k / 25)
        y[k + 1] = _dsi_step(y[k], y[k - 1], u)
        xs.append([y[k], y[k - 1], u])
        ts.append(y[k + 1])
    x = torch.tensor(xs, dtype=dtype)
    t = torch.tensor(ts, dtype=dtype).unsqueeze(1)
    return Dataset(x[:n_train], t[:n_train], x[n_train:], t[n_train:])


def _jang_f(x: Tensor) -> Tensor:
    return (1 + x[:, 0].sqrt() + x[:, 1].reciprocal() + x[:, 2].pow(-1.5)).square().unsqueeze(1)


def jang_grid(dtype: torch.dtype = torch.float64) -> Dataset:
    """Jang's three-input function f = (1 + x^0.5 + y^-1 + z^-1.5)^2 (spec §4.2).

    Training: the grid {1..6}^3 in lexicographic order (x slowest, z fastest), 216 points; test: the grid
    {1.5..5.5}^3 in the same order, 125 points.

    Returns:
        Dataset with x (n, 3) and t (n, 1).
    """

    def grid(values):
        v = torch.tensor(values, dtype=dtype)
        return torch.cartesian_prod(v, v, v)

    x_tr = grid([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    x_te = grid([1.5, 2.5, 3.5, 4.5, 5.5])
    return Dataset(x_tr, _jang_f(x_tr), x_te, _jang_f(x_te))


def _embed(series: Tensor, t0: int, t1: int, lags: tuple[int, ...], horizon: int) -> tuple[Tensor, Tensor]:
    """Inputs [series(t - lag) for lag in lags] and target series(t + horizon), t = t0..t1 (indices)."""
    t = torch.arange(t0, t1 + 1)
    x = torch.stack([series[t - lag] for lag in lags], dim=1)
    return x, series[t + horizon].unsqueeze(1)


def mackey_glass_discrete(dtype: torch.dtype = torch.float64) -> Dataset:
    """The discrete Mackey-Glass map of the reference scripts (spec §4.3).

    x(t+1) = 0.9 x(t) + 0.2 x(t-17) / (1 + x(t-17)^10), 1-based, with x(1) = 1.2 and x(2..18) = 1.
    Inputs [x(t), x(t-6), x(t-12), x(t-18)], target x(t+6); training t = 136..635, test t = 636..1135.

    Returns:
        Dataset with x (500, 4) and t (500, 1) for both parts.
    """
    n = 1141
    x = [0.0] * (n + 1)  # 1-based
    x[1] = 1.2
    for t in range(2, 19):
        x[t] = 1.0
    for t in range(18, n):
        d = x[t - 17]
        x[t + 1] = 0.9 * x[t] + 0.2 * d / (1.0 + d**10)
    s = torch.tensor(x, dtype=dtype)
    lags = (0, 6, 12, 18)
    x_tr, t_tr = _embed(s, 136, 635, lags, 6)
    x_te, t_te = _embed(s, 636, 1135, lags, 6)
    return Dataset(x_tr, t_tr, x_te, t_te)


def mackey_glass_series(t_end: int, *, h: float = 0.01, tau: float = 17.0, x0: float = 1.2) -> list[float]:
    """x(t) at integer t = 0..t_end of dx/dt = 0.2 x(t-τ) / (1 + x(t-τ)^10) - 0.1 x(t) by RK4.

    x(0) = x0 and x(t < 0) = 0. The delayed value at a stage time between grid points (the RK4 half
    step) is the mean of its two grid neighbours; τ must be a multiple of h.
    """
    steps_per_unit = round(1.0 / h)
    if abs(steps_per_unit * h - 1.0) > 1e-12:
        raise ValueError(f"h must divide 1, got {h}")
    lag = round(tau / h)
    if abs(lag * h - tau) > 1e-9:
        raise ValueError(f"tau must be a multiple of h, got tau={tau}, h={h}")
    n_steps = t_end * steps_per_unit
    xs = [0.0] * (n_steps + 1)
    xs[0] = x0

    def delayed(i: int) -> float:  # x at grid index i (negative: the zero history)
        return xs[i] if i >= 0 else 0.0

    def f(x: float, d: float) -> float:
        return 0.2 * d / (1.0 + d**10) - 0.1 * x

    for i in range(n_steps):
        d0 = delayed(i - lag)
        d1 = delayed(i + 1 - lag)
        dh = 0.5 * (d0 + d1)
        x = xs[i]
        k1 = f(x, d0)
        k2 = f(x + 0.5 * h * k1, dh)
        k3 = f(x + 0.5 * h * k2, dh)
        k4 = f(x + h * k3, d1)
        xs[i + 1] = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return xs[::steps_per_unit]


def mackey_glass_delay(
    *, n_train: int = 500, scale: bool = True, h: float = 0.01, dtype: torch.dtype = torch.float64
) -> Dataset:
    """Mackey-Glass from the delay equation (the peers benchmark), inputs [x(t-18), x(t-12), x(t-6), x(t)].

    :func:`mackey_glass_series` sampled at integer t; target x(t+6) for t = 118..1117 (1000 samples);
    the first ``n_train`` train, the rest test. With ``scale``, every column (inputs and target) is
    min-max scaled to [0, 1] with the training part's statistics.

    Returns:
        Dataset with x (n, 4) and t (n, 1) for both parts.
    """
    if not 1 <= n_train < 1000:
        raise ValueError(f"n_train must be in 1..999, got {n_train}")
    s = torch.tensor(mackey_glass_series(1123, h=h), dtype=dtype)
    x, t = _embed(s, 118, 1117, (18, 12, 6, 0), 6)
    if scale:
        lo_x, hi_x = x[:n_train].amin(0), x[:n_train].amax(0)
        lo_t, hi_t = t[:n_train].amin(0), t[:n_train].amax(0)
        x = (x - lo_x) / (hi_x - lo_x)
        t = (t - lo_t) / (hi_t - lo_t)
    return Dataset(x[:n_train], t[:n_train], x[n_train:], t[n_train:])


DATASETS = {
    "dsi": dsi_reference,
    "dsi_plant": dsi_plant,
    "jang": jang_grid,
    "mackey_glass_discrete": mackey_glass_discrete,
    "mackey_glass": mackey_glass_delay,
}


#: the fewest data rows :func:`load_table` accepts (one sample defines no input range to learn over)
MIN_ROWS = 2


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _columns(spec: str, header: list[str], flag: str) -> list[int]:
    out = []
    for item in spec.split(","):
        item = item.strip()
        if item in header:
            out.append(header.index(item))
        elif item.lstrip("-").isdigit() and -len(header) <= int(item) < len(header):
            out.append(int(item) % len(header))
        else:
            raise ValueError(f"{flag}: unknown column {item!r}; columns are {header} "
                             "(names or 0-based indices)")
    return out


def _read_csv(path: Path) -> tuple[list[str], list[list[float]], list[int]]:
    """Header names, rows of floats and each row's line number (1-based) of a CSV file, validated."""
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header, rows, lines = None, [], []
        for cells in reader:
            if not cells or all(not c.strip() for c in cells):
                continue  # blank line
            cells = [c.strip() for c in cells]
            if header is None:
                if all(_is_number(c) for c in cells):
                    example = ",".join([f"x{i + 1}" for i in range(len(cells) - 1)] + ["y"])
                    raise ValueError(
                        f"{path}: line {reader.line_num} is all numbers ({','.join(cells)}); the first row "
                        f"must be a header of column names, e.g. {example}"
                    )
                if any(not c for c in cells) or len(set(cells)) != len(cells):
                    raise ValueError(f"{path}: line {reader.line_num}: header names must be non-empty and "
                                     f"distinct, got {cells}")
                header = cells
                continue
            if len(cells) != len(header):
                raise ValueError(f"{path}: line {reader.line_num} has {len(cells)} values, the header has "
                                 f"{len(header)} columns ({','.join(header)})")
            row = []
            for name, c in zip(header, cells):
                try:
                    v = float(c)
                except ValueError:
                    raise ValueError(f"{path}: line {reader.line_num}, column {name!r}: {c!r} is not a "
                                     "number") from None
                if not math.isfinite(v):
                    raise ValueError(f"{path}: line {reader.line_num}, column {name!r}: {c!r} is not a "
                                     "finite number (NaN and inf cannot be learned from)")
                row.append(v)
            rows.append(row)
            lines.append(reader.line_num)
    if header is None:
        raise ValueError(f"{path}: the file is empty (expected a header row of column names, then data rows)")
    if not rows:
        raise ValueError(f"{path}: a header row ({','.join(header)}) but no data rows")
    return header, rows, lines


def load_table(path, inputs: str | None = None, targets: str | None = None,
               dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor, list[str], list[str]]:
    """Inputs (n, r), targets (n, s) and their column names from a data file.

    * CSV (``.csv``): a header row of distinct column names, then one row of numbers per sample (blank
      lines skipped). ``inputs`` / ``targets``: comma-separated column names or 0-based indices (default:
      the last column is the target, all others inputs).
    * ``.npz``: arrays ``inputs`` (default key ``x``, (n, r) or (n,)) and ``targets`` (default ``t``).

    Raises:
        FileNotFoundError: no such file.
        ValueError: another suffix; a CSV without a header row (its first row all numbers), an empty
            file, a header without data rows, fewer than :data:`MIN_ROWS` rows, a row with too few or
            too many values, a cell that is not a finite number (each named by its line and column),
            an unknown column, inputs and targets that do not pair up, NaN or inf in an .npz array
            (named by its row).
    """
    import numpy as np

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such data file: {path}")
    if p.suffix == ".npz":
        with np.load(p) as z:
            kx, kt = inputs or "x", targets or "t"
            for k in (kx, kt):
                if k not in z:
                    raise ValueError(f"{path} has no array {k!r}; it has {sorted(z.files)} (choose with "
                                     f"--inputs/--targets)")
            x, t = np.asarray(z[kx], dtype=float), np.asarray(z[kt], dtype=float)
        x = x[:, None] if x.ndim == 1 else x
        t = t[:, None] if t.ndim == 1 else t
        if x.ndim != 2 or t.ndim != 2 or x.shape[0] != t.shape[0]:
            raise ValueError(f"{path}: inputs {x.shape} and targets {t.shape} do not pair up")
        for key, a in ((kx, x), (kt, t)):
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
            if bad.size:
                raise ValueError(f"{path}: array {key!r} row {int(bad[0])} (0-based) holds NaN or inf "
                                 f"({bad.size} such rows)")
        x_names = [f"{kx}[{i}]" for i in range(x.shape[1])]
        t_names = [f"{kt}[{i}]" for i in range(t.shape[1])]
    elif p.suffix == ".csv":
        header, rows, _ = _read_csv(p)
        data = np.asarray(rows, dtype=float)
        ti = _columns(targets, header, "--targets") if targets else [len(header) - 1]
        if inputs:
            xi = _columns(inputs, header, "--inputs")
        else:
            xi = [i for i in range(len(header)) if i not in ti]
        if not xi:
            raise ValueError(f"{path}: no input columns (columns {header}, targets "
                             f"{[header[i] for i in ti]})")
        x, t = data[:, xi], data[:, ti]
        x_names, t_names = [header[i] for i in xi], [header[i] for i in ti]
    else:
        raise ValueError(f"{path}: data must be .csv or .npz")
    if x.shape[0] < MIN_ROWS:
        raise ValueError(f"{path}: {x.shape[0]} data row(s); learning needs at least {MIN_ROWS}")
    return torch.as_tensor(x, dtype=dtype), torch.as_tensor(t, dtype=dtype), x_names, t_names
