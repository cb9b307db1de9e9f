"""Hybrid refinement (issue 12, deliverable 3): least squares for the consequents, gradient steps for the
premises, validation split, early stopping, streaming."""

import copy
import json
import math
from pathlib import Path

import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner, refine
from afnc_torch.cli import main
from afnc_torch.cli.fit import split_config
from afnc_torch.offline.refinement import RefineConfig

F64 = torch.float64
ROOT = Path(__file__).resolve().parents[1]


def _data(n=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=F64) * 2 - 1
    return x, torch.sin(2 * x[:, :1]) * torch.cos(2 * x[:, 1:])


def _net(x, t, **kw):
    net = GFNN(2, 1, dtype=F64, **kw)
    GFNNLearner(net, GFNNConfig(e_max=0.5, e_min=0.05, max_rules=6)).fit(x, t)
    assert net.num_rules >= 2
    return net


def _assert_least_squares(net, x, t):
    """The consequents are a least-squares solution for the premises: the fitted values equal those of
    torch.linalg.lstsq (an independent solver; fitted values are unique even where W is not)."""
    with torch.no_grad():
        Phi = net.regressor(x)
    ref = torch.linalg.lstsq(Phi, t, driver="gelsd").solution
    torch.testing.assert_close(Phi @ net.weight.detach().reshape(-1, 1), Phi @ ref, rtol=0, atol=1e-9)


def test_epoch_zero_is_least_squares_and_every_epoch_ends_with_it():
    x, t = _data()
    net = _net(x, t)
    res = refine(net, x, t, epochs=0, ridge=0.0)
    _assert_least_squares(net, x, t)
    assert res.epochs == 0 and res.best_epoch == 0 and res.val_rmse is None
    res = refine(net, x, t, epochs=3, lr=0.01, batch_size=32, ridge=0.0)
    assert res.epochs == 3 and res.best_epoch == 3 and len(res.train_rmse) == 4
    # the consequents are the least-squares optimum for the final premises
    _assert_least_squares(net, x, t)
    # the reported training RMSE is the model's
    with torch.no_grad():
        rmse = float((net(x) - t).square().mean().sqrt())
    assert res.train_rmse[-1] == pytest.approx(rmse, rel=1e-6)


def test_refinement_beats_the_one_pass_model_on_unseen_data():
    x, t = _data(400)
    xv, tv = _data(200, seed=1)
    net = _net(x, t)
    res = refine(net, x, t, epochs=60, validation=(xv, tv), lr=0.02, batch_size=400, patience=None)
    # measured: the validation RMSE falls from ~0.05 (least squares on the found rules) to ~0.01
    assert min(res.val_rmse) < 0.5 * res.val_rmse[0]
    with torch.no_grad():
        v = float((net(xv) - tv).square().mean().sqrt())
    assert v == pytest.approx(min(res.val_rmse), rel=1e-12)  # the best epoch is the one kept
    assert bool((net.widths > 0).all())


def test_early_stopping_keeps_the_best_epoch():
    x, t = _data(300)
    g = torch.Generator().manual_seed(3)
    xv = torch.rand(100, 2, generator=g, dtype=F64) * 2 - 1
    tv = torch.randn(100, 1, generator=g, dtype=F64)  # unlearnable: no improvement to find
    net = _net(x, t)
    res = refine(net, x, t, epochs=200, validation=(xv, tv), lr=0.05, batch_size=64, patience=3)
    assert res.stopped_early and res.epochs < 200
    assert res.epochs - res.best_epoch == 3
    with torch.no_grad():
        v = float((net(xv) - tv).square().mean().sqrt())
    assert v == pytest.approx(res.val_rmse[res.best_epoch], rel=1e-12)


def _replay(val, min_delta, patience):
    """(best epoch, last epoch run) by RefineConfig's definition, from the validation RMSE of epochs 0..:
    an epoch counts as an improvement when its RMSE is below (1 - min_delta) times the best so far."""
    best, at, since = val[0], 0, 0
    for e, v in enumerate(val[1:], 1):
        if v < best * (1 - min_delta):
            best, at, since = v, e, 0
        else:
            since += 1
        if patience is not None and since >= patience:
            return at, e
    return at, len(val) - 1


def test_min_delta_counts_only_relative_improvements_of_at_least_it():
    """min_delta = 0.1: the kept epoch and the early stop follow the definition replayed on the run's own
    validation curve; the curve is one where that choice differs from min_delta = 0's and from counting any
    RMSE below (1 + min_delta) times the best (so the test can fail)."""
    x, t = _data(300)
    xv, tv = _data(100, seed=5)
    net = _net(x, t)
    res = refine(copy.deepcopy(net), x, t, epochs=30, validation=(xv, tv), lr=0.02, patience=None,
                 min_delta=0.1)
    val = res.val_rmse
    assert (res.best_epoch, res.epochs) == _replay(val, 0.1, None) and not res.stopped_early
    assert res.best_epoch not in (_replay(val, 0.0, None)[0], _replay(val, -0.1, None)[0])
    stopped = refine(net, x, t, epochs=30, validation=(xv, tv), lr=0.02, patience=5, min_delta=0.1)
    assert stopped.val_rmse == val[: stopped.epochs + 1]  # the same curve up to the stop
    assert (stopped.best_epoch, stopped.epochs) == _replay(val, 0.1, 5) and stopped.stopped_early
    with torch.no_grad():
        v = float((net(xv) - tv).square().mean().sqrt())
    assert v == pytest.approx(val[stopped.best_epoch], rel=1e-12)  # the network holds the kept epoch


def test_val_fraction_is_the_last_part_and_streaming_equals_tensors():
    x, t = _data(300)
    a, b = _net(x, t), _net(x, t)
    ra = refine(a, x, t, epochs=4, val_fraction=0.2, lr=0.01, batch_size=50, patience=None)
    n = 240
    rb = refine(b, lambda: [(x[:n], t[:n])], None, epochs=4, validation=lambda: [(x[n:], t[n:])],
                lr=0.01, batch_size=50, patience=None)
    for p, q in zip(a.parameters(), b.parameters()):
        assert torch.equal(p, q)
    assert ra.val_rmse == rb.val_rmse


def test_frozen_flags_are_restored_and_bad_input_changes_nothing():
    x, t = _data(300)
    net = _net(x, t, train_premises=False)
    before = {k: v.clone() for k, v in net.state_dict().items() if torch.is_tensor(v)}
    with pytest.raises(ValueError, match="shape"):
        refine(net, x, t[:10], epochs=2)
    with pytest.raises(ValueError, match="fewer than the model's"):
        refine(net, x[:10], t[:10], epochs=2)
    with pytest.raises(ValueError, match="lr"):
        refine(net, x, t, epochs=2, lr=-1.0)
    with pytest.raises(ValueError, match="with rules"):
        refine(GFNN(2, 1, dtype=F64), x, t, epochs=1)
    for k, v in net.state_dict().items():
        if torch.is_tensor(v):
            assert torch.equal(v, before[k])
    refine(net, x, t, epochs=2, lr=0.01)
    assert not net.centers.requires_grad and not net.log_widths.requires_grad
    assert not torch.equal(net.centers.detach(), before["centers"])  # trained though frozen for users


def test_refine_config_rejects():
    for kw in ({"epochs": -1}, {"optimizer": "lbfgs"}, {"batch_size": 0}, {"patience": 0},
               {"val_fraction": 1.0}, {"lstsq": "qr"}):
        with pytest.raises(ValueError):
            RefineConfig(**kw)
    for kw in ({"lr_end": 0.0}, {"lr_end": 1.5}, {"lr_end": True}, {"lr_end": float("nan")}):
        with pytest.raises(ValueError, match="lr_end"):
            RefineConfig(**kw)
    for kw in ({"premise_decay": -1e-9}, {"premise_decay": float("inf")}, {"premise_decay": "0"}):
        with pytest.raises(ValueError, match="premise_decay"):
            RefineConfig(**kw)


def _manual_refine(net, x, t, *, epochs, lr, batch, ridge, lr_end=1.0, decay=0.0, seed=0):
    """refine() with plain SGD written out: the cosine learning-rate schedule and the premise penalty
    from their formulas, the consequents from the ridge normal equations (Phi^T Phi + lambda I) W =
    Phi^T t (closed form, not the library's QR fold)."""
    from afnc_torch.network import gfnn_forward

    m = copy.deepcopy(net)
    c, lw = m.centers.detach().clone(), m.log_widths.detach().clone()
    c0, lw0 = c.clone(), lw.clone()
    u, p, s = m.weight.shape

    def solve():
        with torch.no_grad():
            m.centers.copy_(c)
            m.log_widths.copy_(lw)
            Phi = m.regressor(x)
        A = Phi.T @ Phi + ridge * torch.eye(Phi.shape[1], dtype=F64)
        return torch.linalg.solve(A, Phi.T @ t).view(u, p, s)

    W = solve()
    g = torch.Generator().manual_seed(seed)
    xn = m.scale_input(x)
    for e in range(1, epochs + 1):
        rate = lr * (lr_end + (1 - lr_end) * 0.5 * (1 + math.cos(math.pi * (e - 1) / epochs)))
        perm = torch.randperm(x.shape[0], generator=g)
        for b in range(0, x.shape[0], batch):
            idx = perm[b:b + batch]
            cc, ll = c.clone().requires_grad_(True), lw.clone().requires_grad_(True)
            y = gfnn_forward(xn[idx], cc, ll.exp(), W, order=m.order, normalize=m.normalize)
            penalty = (cc - c0).square().sum() + (ll - lw0).square().sum()
            loss = (y - t[idx]).square().mean() + decay * penalty
            gc, gl = torch.autograd.grad(loss, (cc, ll))
            c, lw = c - rate * gc, lw - rate * gl
        W = solve()
    return c, lw, W


@pytest.mark.parametrize("lr_end, decay", [(1.0, 0.0), (0.2, 0.0), (1.0, 1.0), (0.3, 1.0)])
def test_schedule_and_premise_decay_equal_their_formulas(lr_end, decay):
    x, t = _data(120)
    net = _net(x, t)
    start = copy.deepcopy(net)
    kw = dict(epochs=3, lr=0.05, batch=60, ridge=1e-6)
    c, lw, W = _manual_refine(start, x, t, **kw, lr_end=lr_end, decay=decay)
    res = refine(net, x, t, epochs=3, lr=0.05, batch_size=60, ridge=1e-6, optimizer="sgd", patience=None,
                 lr_end=lr_end, premise_decay=decay)
    assert res.best_epoch == 3
    torch.testing.assert_close(net.centers.detach(), c, rtol=0, atol=1e-10)
    torch.testing.assert_close(net.log_widths.detach(), lw, rtol=0, atol=1e-10)
    torch.testing.assert_close(net.weight.detach(), W, rtol=0, atol=1e-7)
    if (lr_end, decay) != (1.0, 0.0):  # and the options do change the run (the checks are not vacuous)
        c1, lw1, _ = _manual_refine(start, x, t, **kw)
        assert (c - c1).abs().max() > 1e-6


def test_cli_fit_refine(tmp_path):
    out = tmp_path / "r.json"
    cfg = {"gfnn": {"e_max": 0.5, "e_min": 0.01, "max_rules": 8}, "network": {"normalize": False},
           "refine": {"lr": 0.01, "batch_size": 64, "patience": 5}}
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    assert main(["fit", "dsi_plant", "--config", str(tmp_path / "c.json"), "--refine", "5",
                 "--validation", "40", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    r = res["refine"]
    assert r["config"]["epochs"] == 5 and len(r["val_rmse"]) == r["epochs"] + 1
    assert res["summary"]["samples"] == 160 and "val_rmse" in res["summary"]
    assert res["summary"]["val_rmse"] == pytest.approx(min(r["val_rmse"]), rel=1e-9)
    assert "test_rmse" in r["online_one_pass"]
    with pytest.raises(ValueError, match="unknown config keys"):
        split_config({"gfnn": {}, "bogus": 1})


def test_train_inverse_refine_streams_and_keeps_the_best_epoch():
    from afnc_torch.offline.training import ExcitationConfig, TrainConfig, train_inverse

    def exc(arms, seed, duration=0.5):
        return ExcitationConfig(arms=arms, duration=duration, chunk_steps=100, record_every=10, seed=seed)

    cfg = TrainConfig(excitation=exc(3, 0), heldout=exc(2, 7, 0.3), validation=exc(2, 8, 0.3),
                      structure_samples=60, gfnn={"max_rules": 3, "window": 40}, finetune=None,
                      refine={"epochs": 2, "lr": 1e-3, "batch_size": 50, "patience": None})
    res = train_inverse(cfg)
    r = res.metrics["refine"]
    assert r["epochs"] == 2 and len(r["val_rmse"]) == 3 and r["pairs_per_second"] > 0
    # the exported model is the refined one (its held-out figure is the model's)
    from afnc_torch.offline.training import excitation_chunks, torque_rmse

    assert torque_rmse(res.model, list(excitation_chunks(cfg.heldout))) == r["heldout_rmse"]
    with pytest.raises(ValueError):
        TrainConfig(refine={"epochs": -1})


def test_tied_membership_functions_stay_shared_and_equal_untied_when_distinct():
    x, t = _data(200)
    net = _net(x, t)
    shared = GFNN(2, 1, dtype=F64)
    c = net.centers.detach().clone()
    c[1, 0] = c[0, 0]  # rules 0 and 1 share input 0's membership function
    w = net.widths.clone()
    w[1, 0] = w[0, 0]
    shared.add_rules(c, w)
    refine(shared, x, t, epochs=3, lr=0.02, batch_size=200, tie_premises=True)
    assert shared.centers[0, 0] == shared.centers[1, 0] and shared.widths[0, 0] == shared.widths[1, 0]
    assert shared.centers[0, 0] != c[0, 0]  # and it moved
    # all membership functions distinct: tying changes nothing but the layout
    g = torch.Generator().manual_seed(4)
    c, w = torch.rand(5, 2, generator=g, dtype=F64) * 2 - 1, 0.3 + torch.rand(5, 2, generator=g, dtype=F64)
    a, b = GFNN(2, 1, dtype=F64), GFNN(2, 1, dtype=F64)
    a.add_rules(c, w)
    b.add_rules(c, w)
    refine(a, x, t, epochs=3, lr=0.02, batch_size=200, tie_premises=True)
    refine(b, x, t, epochs=3, lr=0.02, batch_size=200)
    torch.testing.assert_close(a.centers, b.centers, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(a.widths, b.widths, rtol=1e-12, atol=1e-14)
