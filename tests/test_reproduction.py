"""The reference numbers of spec section 4, reproduced by GFNNLearner in float64 (batch mode)."""

import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.learning import case_counts
from afnc_torch.offline.datasets import dsi_reference, jang_grid


def _rmse(model, x, t):
    with torch.no_grad():
        return float((model(x) - t).square().mean().sqrt())


def _ape(model, x, t):
    with torch.no_grad():
        return float(((t - model(x)).abs() / t.abs()).mean() * 100)


def _dsi(lstsq):
    data = dsi_reference()
    model = GFNN(3, 1, dtype=torch.float64)
    # spec §3, nonlinear system identification; n = 199 comes from the data
    cfg = GFNNConfig(
        e_max=1.0,
        e_min=0.03,
        eps_min=0.5,
        eps_max=0.8,
        k_overlap=1.35,
        k_mf=0.8,
        k_err=0.01,
        schedule="three_phase",
        lstsq=lstsq,
    )
    history = GFNNLearner(model, cfg).fit(data.x_train, data.t_train)
    return model, history, data


def test_dsi_data_matches_the_spec():
    x, t = dsi_reference()[:2]
    assert x.shape == (199, 3) and t.shape == (199, 1)
    torch.testing.assert_close(x[0], torch.zeros(3, dtype=torch.float64))
    torch.testing.assert_close(
        x[1], torch.tensor([0.0, 1.0, torch.sin(torch.tensor(6 * torch.pi / 25)).item()], dtype=torch.float64)
    )
    # the targets follow the recursion: target j = f(input j) with u = input j[2]
    y1, y0, u = x[1:, 0], x[1:, 1], x[1:, 2]
    torch.testing.assert_close(t[1:, 0], y1 * y0 * (y1 + 2.5) / (1 + y1**2 + y0**2) + u)
    torch.testing.assert_close(t[1:-1, 0], x[2:, 0])  # sample 1 (target sin(4π/25)) stands apart


def test_dsi_basic_reproduces_reference():
    model, history, data = _dsi("basic")
    assert model.num_rules == 6
    assert abs(_rmse(model, data.x_train, data.t_train) - 0.0170) <= 0.0002
    changes = [(r.k, r.num_rules) for prev, r in zip(history, history[1:]) if r.num_rules != prev.num_rules]
    assert changes == [(5, 2), (6, 3), (8, 4), (18, 5), (138, 6)]
    assert case_counts(history) == {"A": 7, "B": 78, "C": 8, "D": 105}
    assert history[0].case == "first" and history[0].num_rules == 1
    assert sum(r.added - r.removed for r in history) == model.num_rules


def test_dsi_minnorm_reproduces_reference():
    model, history, data = _dsi("minnorm")
    assert model.num_rules == 6
    assert abs(_rmse(model, data.x_train, data.t_train) - 0.0252) <= 0.0002


@pytest.mark.parametrize("lstsq", ["basic", "minnorm"])
def test_jang_grid_reproduces_reference(lstsq):
    data = jang_grid()
    assert data.x_train.shape == (216, 3) and data.x_test.shape == (125, 3)
    assert data.x_train[:2].tolist() == [[1.0, 1.0, 1.0], [1.0, 1.0, 2.0]]  # x slowest, z fastest
    model = GFNN(3, 1, dtype=torch.float64)
    cfg = GFNNConfig(
        e_max=float(data.t_train.max()) / 2, e_min=0.8, k_overlap=4.0, k_mf=0.65, k_err=0.002, lstsq=lstsq
    )
    GFNNLearner(model, cfg).fit(data.x_train, data.t_train)
    assert model.num_rules == 9
    assert abs(_ape(model, data.x_train, data.t_train) - 2.96) <= 0.02
    assert abs(_ape(model, data.x_test, data.t_test) - 4.44) <= 0.02
