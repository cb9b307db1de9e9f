"""Offline inverse-model training: data generation, chunked least squares, fine-tune, the CLI."""

import dataclasses
import json
import math
import re

import pytest
import torch

from afnc_torch.checkpoints import load_model, read_model_card, resume
from afnc_torch.cli import main
from afnc_torch.linalg import ChunkedLeastSquares, lstsq
from afnc_torch.network.gfnn import GFNN
from afnc_torch.offline.excitation import ExcitationConfig, excitation_chunks
from afnc_torch.offline.training import (
    FineTuneConfig,
    TrainConfig,
    finetune,
    fit_consequents,
    torque_rmse,
    train_inverse,
)
from afnc_torch.plants import TwoLinkArm
from afnc_torch.trajectories import Disturbance


def tiny(**kw):
    base = dict(arms=4, duration=0.3, chunk_steps=100, record_every=10)
    base.update(kw)
    return ExcitationConfig(**base)


def tiny_train(**kw):
    base = dict(
        excitation=tiny(), heldout=tiny(arms=2, seed=7), structure_samples=60,
        gfnn={"max_rules": 6, "window": 40},
        finetune=FineTuneConfig(params="all", epochs=1, batch_size=64, lr=1e-3),
    )
    base.update(kw)
    return TrainConfig(**base)


# ---------------------------------------------------------------------------------------------- least squares
@pytest.mark.parametrize("rank_deficient", [False, True])
@pytest.mark.parametrize("mode", ["minnorm", "basic"])
def test_chunked_least_squares_equals_one_solve(rank_deficient, mode):
    g = torch.Generator().manual_seed(1)
    A = torch.randn(300, 8, generator=g, dtype=torch.float64)
    if rank_deficient:
        A[:, 7] = A[:, 0] - 2 * A[:, 3]
    B = torch.randn(300, 2, generator=g, dtype=torch.float64)
    ls = ChunkedLeastSquares(8, 2)
    for a in range(0, 300, 70):  # uneven chunks, one shorter than the unknowns
        ls.add(A[a:a + 70], B[a:a + 70])
    X = ls.solve(mode)
    ref = lstsq(A, B, mode)
    if mode == "minnorm" or not rank_deficient:
        torch.testing.assert_close(X, ref, rtol=1e-8, atol=1e-10)
    # the residual is the optimum's either way, and residual_rms computes it from the factor alone
    res = (A @ X - B).square().mean(0).sqrt()
    torch.testing.assert_close(res, (A @ ref - B).square().mean(0).sqrt(), rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(ls.residual_rms(X), res, rtol=1e-8, atol=1e-10)
    assert ls.num_rows == 300


def test_chunked_least_squares_ridge_matches_normal_equations():
    g = torch.Generator().manual_seed(2)
    A = torch.randn(50, 5, generator=g, dtype=torch.float64)
    B = torch.randn(50, 1, generator=g, dtype=torch.float64)
    ls = ChunkedLeastSquares(5, 1, ridge=0.7)
    ls.add(A[:20], B[:20])
    ls.add(A[20:], B[20:])
    ref = torch.linalg.solve(A.T @ A + 0.7 * torch.eye(5, dtype=torch.float64), A.T @ B)
    torch.testing.assert_close(ls.solve(), ref, rtol=1e-9, atol=1e-12)


def test_chunked_least_squares_rejects_bad_input():
    with pytest.raises(ValueError):
        ChunkedLeastSquares(3, 0)
    with pytest.raises(ValueError, match="ridge"):
        ChunkedLeastSquares(3, 1, ridge=-1.0)
    ls = ChunkedLeastSquares(3, 1)
    with pytest.raises(ValueError, match="shapes"):
        ls.add(torch.zeros(4, 2, dtype=torch.float64), torch.zeros(4, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        ls.add(torch.full((4, 3), float("nan"), dtype=torch.float64), torch.zeros(4, 1, dtype=torch.float64))
    assert ls.num_rows == 0


# ---------------------------------------------------------------------------------------------- data
@pytest.mark.parametrize("disturbance_arms", ["all", "task"])
def test_excitation_pairs_are_the_arms_inverse_dynamics(disturbance_arms):
    """Every recorded pair satisfies tau = M(q) q'' + Q(q, q') + tau_d(t) (eq. 25), disturbance included
    (on the arms that feel it: all, or only the task arms, the last half here)."""
    cfg = tiny(disturbance=0.8, task_arms=0.5, disturbance_arms=disturbance_arms)
    arm = TwoLinkArm()
    dist = Disturbance(scale=0.8)
    rec_dt = cfg.dt * cfg.record_every
    t_rec = torch.arange(cfg.num_steps // cfg.record_every, dtype=torch.float64) * rec_dt
    chunks = list(excitation_chunks(cfg))
    n_per_chunk = cfg.chunk_steps // cfg.record_every
    for c, (x, tau) in enumerate(chunks):
        times = t_rec[c * n_per_chunk:(c + 1) * n_per_chunk].repeat(cfg.arms)  # arm-major
        felt = torch.ones(cfg.arms, 1, dtype=torch.float64)
        if disturbance_arms == "task":
            felt[:2] = 0.0
        tau_d = dist(times) * felt.repeat_interleave(n_per_chunk, 0)
        ref = arm.inverse_dynamics(x[:, :2], x[:, 2:4], x[:, 4:], tau_d)
        torch.testing.assert_close(tau, ref, rtol=1e-9, atol=1e-8)
    assert sum(x.shape[0] for x, _ in chunks) == cfg.num_samples


def test_excitation_with_per_arm_parameters():
    """A plant with per-arm payloads: each arm's pairs are its own inverse dynamics."""
    cfg = tiny(arms=3)
    me = torch.tensor([1.0, 2.5, 4.0], dtype=torch.float64)
    arm = TwoLinkArm(me=me)
    for x, tau in excitation_chunks(cfg, plant=arm):
        for b in range(3):
            rows = slice(b * (x.shape[0] // 3), (b + 1) * (x.shape[0] // 3))
            ref = TwoLinkArm(me=float(me[b])).inverse_dynamics(x[rows, :2], x[rows, 2:4], x[rows, 4:])
            torch.testing.assert_close(tau[rows], ref, rtol=1e-9, atol=1e-8)


def test_excitation_is_deterministic_and_chunking_invariant():
    a = list(excitation_chunks(tiny(chunk_steps=100)))
    b = list(excitation_chunks(tiny(chunk_steps=300)))
    xa = torch.cat([x.view(4, -1, 6) for x, _ in a], 1)
    xb = torch.cat([x.view(4, -1, 6) for x, _ in b], 1)
    torch.testing.assert_close(xa, xb, rtol=0, atol=0)
    c = list(excitation_chunks(tiny(seed=5)))
    assert not torch.equal(c[0][0], a[0][0])


@pytest.mark.parametrize("per_arm", [False, True])
def test_arm_groups_give_the_stream_of_one_group(per_arm):
    """Simulating the arms in groups of ``arm_chunk`` yields the same pairs in the same order as all arms
    at once (generic and task arms, the disturbance on the task arms only, per-arm payloads), to the
    rounding of the batched kernels: measured 1e-12 on values up to 60 (a group of one arm takes the
    plant's scalar path); the tolerance is 1e-9."""
    kw = dict(arms=7, duration=0.3, chunk_steps=100, task_arms=0.3, disturbance=1.0, disturbance_arms="task",
              seed=3)
    me = torch.linspace(1.0, 4.0, 7, dtype=torch.float64)

    def stream(**extra):
        plant = TwoLinkArm(me=me) if per_arm else None
        cfg = ExcitationConfig(**kw, **extra)
        chunks = list(excitation_chunks(cfg, plant=plant))
        assert len(chunks) == cfg.num_chunks
        return torch.cat([x for x, _ in chunks]), torch.cat([t for _, t in chunks])

    x1, t1 = stream()  # arm_chunk 1024 >= 7 arms: one group
    for arm_chunk in (3, 2):  # groups 3 + 3 + 1 (the scalar path), 2 + 2 + 2 + 1
        x, t = stream(arm_chunk=arm_chunk)
        torch.testing.assert_close(x, x1, rtol=0, atol=1e-9)
        torch.testing.assert_close(t, t1, rtol=0, atol=1e-9)


def test_arm_groups_give_the_same_least_squares_and_structure_sample(monkeypatch):
    """The least-squares fold over a grouped stream equals the one-group fold (to rounding, measured
    ~1e-12 Nm on the residual), and the structure learning is handed the same pairs."""
    import afnc_torch.offline.training as off

    model, _ = load_model("two_link_inverse")
    one = tiny(arms=6, duration=0.5)
    grouped = dataclasses.replace(one, arm_chunk=4)
    assert grouped.num_chunks == 2 * one.num_chunks
    a = fit_consequents(model, excitation_chunks(one), ridge=1e-6)
    w1 = model.weight.detach().clone()
    b = fit_consequents(model, excitation_chunks(grouped), ridge=1e-6)
    assert a["rows"] == b["rows"] == one.num_samples
    torch.testing.assert_close(torch.tensor(b["train_rmse"]), torch.tensor(a["train_rmse"]), rtol=1e-8,
                               atol=1e-9)
    torch.testing.assert_close(model.weight, w1, rtol=1e-6, atol=1e-6)
    seen = []
    monkeypatch.setattr(off.GFNNLearner, "fit", lambda self, X, T, progress=None: seen.append(X) or [])
    for cfg in (one, grouped):
        off.learn_structure(GFNN(6, 2, dtype=torch.float64), TrainConfig(excitation=cfg).gfnn_config(),
                            excitation_chunks(cfg), 40, cfg.num_samples)
    assert seen[0].shape == (40, 6)
    torch.testing.assert_close(seen[1], seen[0], rtol=0, atol=1e-9)


def test_structure_sample_above_the_exact_threshold_is_uniform_and_distinct():
    """Above EXACT_SELECTION_MAX the structure sample is drawn by Floyd's algorithm (memory O(keep)):
    ``keep`` distinct sorted indices in range, each index chosen with probability keep / total (here
    1/4 over 2000 draws: 500 expected, sd 19; bound 5 sd)."""
    from afnc_torch.offline.training import _choose

    g = torch.Generator().manual_seed(0)
    hits = torch.zeros(20)
    for _ in range(2000):
        idx = _choose(20, 5, g, exact_max=0)
        assert idx.dtype == torch.long and idx.tolist() == sorted(set(idx.tolist())) and len(idx) == 5
        assert 0 <= int(idx.min()) and int(idx.max()) < 20
        hits[idx] += 1
    assert float((hits - 500).abs().max()) < 100
    assert _choose(30, 30, g, exact_max=0).tolist() == list(range(30))
    # below the threshold: randperm's subset, as models trained before arm groups drew it
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert _choose(1000, 10, g1).tolist() == torch.randperm(1000, generator=g2)[:10].sort().values.tolist()


def test_task_arms_follow_the_perturbed_ellipse():
    from afnc_torch.trajectories import EllipseTrajectory

    cfg = tiny(arms=4, duration=1.0, task_arms=0.5, task_perturbation=1e-3)
    x = torch.cat([x.view(4, -1, 6) for x, _ in excitation_chunks(cfg)], 1)  # (arms, T, 6)
    t = torch.arange(x.shape[1], dtype=torch.float64) * cfg.dt * cfg.record_every
    q = EllipseTrajectory()(t)[0]
    for arm in (2, 3):  # the last round(0.5 * 4) arms
        torch.testing.assert_close(x[arm, :, :2], q, rtol=0, atol=0.02)
    assert float((x[0, :, :2] - q).abs().max()) > 0.1  # a generic arm does not


def test_task_amplitude_scales_each_arms_ellipse_within_its_range():
    """Each task arm follows A_j sin / cos with A = (1.5, 0.7) * U[lo, hi] per arm and joint (perturbation
    1e-6: the ellipse alone): the ratio q_d / ellipse is the same factor at every time, inside the range;
    the default (1, 1) is the stream of a config without the field (older cards), bit for bit."""
    import math

    from afnc_torch.offline.excitation import _excitation_signal

    lo, hi = 0.6, 1.2
    cfg = tiny(arms=6, duration=1.0, task_arms=0.5, task_perturbation=1e-6, task_amplitude=(lo, hi))
    t = torch.linspace(0.01, 0.99, 50, dtype=torch.float64)
    q = _excitation_signal(cfg, torch.float64, None)(t.unsqueeze(-1))[0]  # (T, B, 2)
    w = 2 * math.pi * t.unsqueeze(-1)
    ref = torch.stack([1.5 * torch.sin(w), 0.7 * torch.cos(w)], -1)  # (T, 1, 2)
    mask = ref.abs() > 0.2
    factors = []
    for arm in (3, 4, 5):
        for j in (0, 1):
            ratio = (q[:, arm, j] / ref[:, 0, j])[mask[:, 0, j]]
            factors.append(float(ratio.mean()))
            assert float(ratio.max() - ratio.min()) < 1e-4
    assert all(lo <= f <= hi for f in factors) and max(factors) - min(factors) > 1e-3
    assert float((q[:, 0] - ref[:, 0]).abs().max()) > 0.1  # a generic arm does not follow it
    old = dataclasses.asdict(tiny(arms=4, task_arms=0.5))
    del old["task_amplitude"]
    a = torch.cat([x for x, _ in excitation_chunks(ExcitationConfig(**old))])
    b = torch.cat([x for x, _ in excitation_chunks(tiny(arms=4, task_arms=0.5, task_amplitude=(1.0, 1.0)))])
    assert torch.equal(a, b)
    # arm groups keep the stream (the per-arm amplitudes are cut like the sines)
    c = ExcitationConfig(**{**dataclasses.asdict(cfg), "arm_chunk": 2})
    x1 = torch.cat([x for x, _ in excitation_chunks(cfg)])
    x2 = torch.cat([x for x, _ in excitation_chunks(c)])
    assert x1.shape == x2.shape and float((x1.sort(0).values - x2.sort(0).values).abs().max()) < 1e-9


def test_default_train_config_is_the_commands_default():
    """`afnc train-inverse` without --config trains default_train_config(): the task family's ellipses,
    no disturbance, the refinement, no GD fine-tune; training, held-out and validation data share the
    distribution (each its own seed); flags apply to all three."""
    import argparse

    from afnc_torch.cli.train_inverse import add_parser, build_config
    from afnc_torch.offline.training import DEFAULT_EXCITATION, DEFAULT_REFINE, default_train_config

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    cfg = build_config(parser.parse_args(["train-inverse"]))
    assert dataclasses.asdict(cfg) == dataclasses.asdict(default_train_config())
    seeds = set()
    for exc in (cfg.excitation, cfg.heldout, cfg.validation):
        assert (exc.task_arms, exc.task_amplitude, exc.disturbance) == (1.0, (0.6, 1.2), 0.0)
        seeds.add(exc.seed)
    assert len(seeds) == 3 and cfg.refine == DEFAULT_REFINE and cfg.finetune is None
    assert DEFAULT_EXCITATION["task_amplitude"] == (0.6, 1.2)
    cfg = build_config(parser.parse_args(["train-inverse", "--task-amplitude", "0.8", "1.0", "--task-arms",
                                          "0.5", "--refine", "3"]))
    for exc in (cfg.excitation, cfg.heldout, cfg.validation):
        assert (exc.task_arms, exc.task_amplitude) == (0.5, (0.8, 1.0))
    assert cfg.refine["epochs"] == 3 and cfg.refine["lr"] == DEFAULT_REFINE["lr"]
    assert TrainConfig().refine is None and TrainConfig().excitation.task_arms == 0.0  # library defaults


def test_excitation_tracks_within_bounds():
    cfg = tiny(arms=8, duration=1.0)
    x = torch.cat([x for x, _ in excitation_chunks(cfg)])
    bounds = torch.tensor(cfg.q_max + cfg.qd_max + cfg.qdd_max, dtype=torch.float64)
    assert bool((x.abs() <= 1.1 * bounds).all())  # desired motions obey the bounds; tracking is tight


@pytest.mark.parametrize(
    "kw",
    [{"arms": 0}, {"dt": -1.0}, {"f_min": 3.0, "f_max": 1.0}, {"q_max": (1.0,)}, {"kp": (1.0, -1.0)},
     {"disturbance": -0.1}, {"chunk_steps": 105}, {"task_arms": 1.5}, {"task_perturbation": 0.0},
     {"disturbance_arms": "some"}, {"arm_chunk": 0}, {"task_amplitude": (1.2, 0.6)},
     {"task_amplitude": (0.0, 1.0)}, {"task_amplitude": (1.0,)}, {"task_amplitude": 1.0},
     {"task_amplitude": (0.5, float("inf"))}],
)
def test_excitation_config_rejects(kw):
    with pytest.raises(ValueError):
        ExcitationConfig(**kw)


@pytest.mark.parametrize(
    "kw", [{"params": "centres"}, {"init": "random"}, {"optimizer": "adagrad"}, {"lr": 0.0}, {"epochs": 0}]
)
def test_finetune_config_rejects(kw):
    with pytest.raises(ValueError):
        FineTuneConfig(**kw)


@pytest.mark.parametrize("kw", [{"structure_samples": 0}, {"ridge": -1.0}, {"dtype": "float16"},
                                {"gfnn": {"no_such_field": 1}}])
def test_train_config_rejects(kw):
    with pytest.raises(ValueError):
        TrainConfig(**kw)


# ---------------------------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def trained():
    return train_inverse(tiny_train())


def test_train_tiny_end_to_end(trained):
    m = trained.metrics
    assert trained.model.num_rules == m["rules"] >= 1
    for name in ("least_squares", "finetune"):
        for split in ("train_rmse", "heldout_rmse", "ellipse_rmse"):
            v = m[name][split]
            assert len(v) == 2 and all(torch.isfinite(torch.tensor(v)))
    # the least-squares residual (from the QR factor) is the model's RMSE over the same data
    cfg = tiny_train()
    ref = torque_rmse(trained.model, excitation_chunks(cfg.excitation))
    torch.testing.assert_close(torch.tensor(m["least_squares"]["train_rmse"]), torch.tensor(ref), rtol=1e-4,
                               atol=1e-6)
    assert m["train_samples"] == cfg.excitation.num_samples
    assert trained.structure["samples"] == cfg.structure_samples
    # the exported model's error relative to the torque's RMS, recomputed from the data
    held = torch.cat([t for _, t in excitation_chunks(cfg.heldout)])
    rms = held.square().mean(0).sqrt()
    ex = m["exported"]
    assert ex["stage"] == "least_squares"
    f64 = lambda v: torch.tensor(v, dtype=torch.float64)  # noqa: E731
    torch.testing.assert_close(f64(ex["heldout_rms_torque"]), rms, rtol=1e-12, atol=0)
    pct = 100 * f64(m["least_squares"]["heldout_rmse"]) / rms
    torch.testing.assert_close(f64(ex["heldout_percent"]), pct, rtol=1e-12, atol=0)


def test_least_squares_is_optimal_for_the_structure(trained):
    """Gradient descent on the consequents alone cannot beat least squares on the training data."""
    import copy

    cfg = tiny_train()
    gd = copy.deepcopy(trained.model)
    ft = FineTuneConfig(params="weights", init="ls", lr=1e-2, epochs=2, batch_size=32)
    finetune(gd, lambda: excitation_chunks(cfg.excitation), ft)
    ls_err = torch.tensor(torque_rmse(trained.model, excitation_chunks(cfg.excitation))).square().sum()
    gd_err = torch.tensor(torque_rmse(gd, excitation_chunks(cfg.excitation))).square().sum()
    assert float(gd_err) >= float(ls_err) * (1 - 1e-6)
    # and with the structure fixed, least squares again from the GD model's rules reproduces the LS model
    fit_consequents(gd, excitation_chunks(cfg.excitation), ridge=cfg.ridge)
    torch.testing.assert_close(gd.weight, trained.model.weight, rtol=1e-6, atol=1e-6)


def test_finetune_all_lowers_the_loss_and_keeps_widths_positive(trained):
    import copy

    cfg = tiny_train()
    model = copy.deepcopy(trained.model)
    model.weight.data.mul_(0.5)  # start away from the optimum
    hist = finetune(model, lambda: excitation_chunks(cfg.excitation),
                    FineTuneConfig(params="all", init="ls", lr=1e-2, epochs=3, batch_size=64))
    assert hist["steps"] == len(hist["loss"]) > 3
    assert sum(hist["loss"][-2:]) < sum(hist["loss"][:2])
    assert bool((model.widths > 0).all())
    zero = copy.deepcopy(trained.model)
    finetune(zero, lambda: [], FineTuneConfig(init="zeros"))
    assert bool((zero.weight == 0).all())


def test_export_round_trip_after_training(tmp_path, trained):
    from afnc_torch.checkpoints import export_model

    export_model(tmp_path / "m", trained.model, config=tiny_train(), metrics=trained.metrics)
    loaded, card = load_model(tmp_path / "m")
    x = torch.cat([x for x, _ in excitation_chunks(tiny(arms=2))])
    torch.testing.assert_close(loaded(x), trained.model(x), rtol=0, atol=0)
    assert card["config"]["excitation"]["arms"] == 4


def test_cli_train_inverse(tmp_path):
    out = tmp_path / "models" / "tiny"
    cfg = dataclasses.asdict(tiny_train())
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    argv = ["train-inverse", "--config", str(tmp_path / "cfg.json"), "--arms", "3", "--duration", "0.5",
            "--logdir", str(tmp_path / "runs"), "--out", str(out), "--finetune-epochs", "1",
            "--export-finetuned", "--arm-chunk", "2"]
    assert main(argv) == 0
    card = read_model_card(out)
    assert card["config"]["excitation"]["arms"] == 3 and card["data"]["arms"] == 3
    assert card["config"]["excitation"]["arm_chunk"] == 2
    assert {"least_squares", "finetune"} <= set(card["metrics"])
    load_model(out)
    load_model(str(out) + "_gd")
    run_dirs = list((tmp_path / "runs" / "train_inverse").iterdir())
    assert len(run_dirs) == 1 and (run_dirs[0] / "config.json").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in run_dirs[0].iterdir())
    model, learner, meta = resume(run_dirs[0] / "checkpoint.pt")
    assert model.num_rules == card["num_rules"] and learner.num_seen > 0
    # the card's config reproduces the model (same command, same numbers)
    out2 = tmp_path / "models" / "again"
    assert main(["train-inverse", "--config", str(out) + ".json", "--logdir", str(tmp_path / "runs"),
                 "--out", str(out2), "--finetune", "none"]) == 0
    again, _ = load_model(out2)
    torch.testing.assert_close(again.weight, model.weight, rtol=0, atol=0)


def test_cli_train_inverse_bad_config(tmp_path, capsys):
    (tmp_path / "c.json").write_text("[1, 2]")
    assert main(["train-inverse", "--config", str(tmp_path / "c.json"), "--logdir", str(tmp_path)]) == 2
    assert "JSON object" in capsys.readouterr().err
    assert main(["train-inverse", "--arms", "0", "--logdir", str(tmp_path)]) == 2


def test_reproduce_init_warm_starts_from_an_export(tmp_path, trained, capsys):
    """`afnc reproduce --init MODEL`: the controller starts from the model's rules and W(0); a corrupt
    file is refused with a clear error (exit 2) before anything runs."""
    from afnc_torch.checkpoints import export_model, model_paths

    export_model(tmp_path / "m", trained.model)
    argv = ["reproduce", "--duration", "0.05", "--init", str(tmp_path / "m"), "--logdir", str(tmp_path / "r"),
            "--set", "afnc.learn=false"]
    assert main(argv) == 0
    run = next((tmp_path / "r" / "reproduce").iterdir())
    summary = json.loads((run / "summary.json").read_text())
    assert summary["init"] == str(tmp_path / "m")
    assert summary["final_rules"] == trained.model.num_rules  # learning off: the model's rules, kept
    st, _ = model_paths(tmp_path / "m")
    st.write_bytes(st.read_bytes()[:-8])
    capsys.readouterr()
    assert main(argv) == 2
    assert "truncated" in capsys.readouterr().err


def test_the_shipped_model_meets_its_card_and_the_two_percent_target():
    """The shipped model, re-evaluated on its card's held-out arms (re-simulated from the card's config)
    and on the paper's ellipse: the card's exported RMSE and percentages, and <= 2 % of the RMS torque
    per joint on both (issue 12, item 4)."""
    from afnc_torch.offline.excitation import ellipse_data
    from afnc_torch.offline.training import torque_rms

    model, card = load_model("two_link_inverse")
    cfg = TrainConfig(**card["config"])
    held = list(excitation_chunks(cfg.heldout, dtype=model.centers.dtype))
    ellipse = ellipse_data(disturbance=cfg.excitation.disturbance, dtype=model.centers.dtype)
    ex = card["metrics"]["exported"]
    for data, key in ((held, "heldout"), (ellipse, "ellipse")):
        pct = [100 * e / r for e, r in zip(torque_rmse(model, data), torque_rms(data))]
        torch.testing.assert_close(torch.tensor(pct, dtype=torch.float64),
                                   torch.tensor(ex[f"{key}_percent"], dtype=torch.float64), rtol=1e-9, atol=0)
        assert max(pct) <= 2.0, (key, pct)


THREE_LINK_URDF = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "models" / "robots"
                      / "three_link.urdf")
SMALL_ROBOT_TRAINING = {
    "excitation": {"arms": 8, "duration": 1.0, "task_arms": 1.0, "task_amplitude": [0.6, 1.2], "seed": 0},
    "heldout": {"arms": 4, "duration": 1.0, "task_arms": 1.0, "task_amplitude": [0.6, 1.2], "seed": 12345},
    "validation": {"arms": 2, "duration": 1.0, "task_arms": 1.0, "task_amplitude": [0.6, 1.2], "seed": 777},
    "refine": {"epochs": 1, "lr": 1e-3, "batch_size": 1024, "patience": 10, "ridge": 1e-6},
    "finetune": None, "structure_samples": 300}


def test_robot_excitation_pairs_obey_the_forward_dynamics():
    """robot_excitation_chunks: x = [q, q', q''] (3m) and tau (m) of the nominal arm, arm-major, as many
    pairs as the config says; q'' is the forward dynamics (SerialArm.acceleration, an independent
    computation: M(q)^-1 (tau - h)) at the torque, and the path stays within the family's reach
    (pose +- 1.2 A (1 + task_perturbation))."""
    from afnc_torch.offline.excitation import ExcitationConfig, robot_excitation_chunks
    from afnc_torch.sim.experiment import load_arm, nominal_pose_of, robot_config

    robot = robot_config(THREE_LINK_URDF)
    cfg = ExcitationConfig(arms=3, duration=0.5, chunk_steps=200, arm_chunk=2, task_amplitude=(0.6, 1.2))
    chunks = list(robot_excitation_chunks(robot, cfg))
    assert len(chunks) == cfg.num_chunks and sum(x.shape[0] for x, _ in chunks) == cfg.num_samples
    x, tau = (torch.cat(c) for c in zip(*chunks))
    assert x.shape[1] == 9 and tau.shape[1] == 3
    arm = load_arm(robot)
    qdd = arm.acceleration(x[:, :3], x[:, 3:6], tau)
    torch.testing.assert_close(qdd, x[:, 6:], rtol=1e-9, atol=1e-8)
    reach = 1.2 * torch.tensor(robot.trajectory.amplitude, dtype=torch.float64) * (1 + cfg.task_perturbation)
    assert bool(((x[:, :3] - torch.tensor(nominal_pose_of(robot))).abs() <= reach + 1e-12).all())
    assert float(x[:, :3].std(0).min()) > 0.01  # (it moves every joint)
    # q' and q'' are q's time derivatives: central differences along arm 0's samples (10 ms apart; one
    # chunk of 20 samples), to the differences' truncation error
    a0 = chunks[0][0][:20]
    h = cfg.record_every * cfg.dt
    fd1 = (a0[2:, :3] - a0[:-2, :3]) / (2 * h)
    fd2 = (a0[2:, :3] - 2 * a0[1:-1, :3] + a0[:-2, :3]) / h ** 2
    torch.testing.assert_close(fd1, a0[1:-1, 3:6], rtol=0, atol=0.01 * float(a0[:, 3:6].abs().max()))
    torch.testing.assert_close(fd2, a0[1:-1, 6:], rtol=0, atol=0.01 * float(a0[:, 6:].abs().max()))


def test_train_inverse_cli_robot_writes_a_model_of_the_arm(tmp_path, capsys):
    """afnc train-inverse --robot (a small excitation): a G-FNN with 3m inputs and m outputs, the card's
    input names per joint, its held-out metrics those of the exported model on fresh held-out pairs, and
    bad input refused with one line before anything is written."""
    import json

    from afnc_torch.checkpoints import load_model
    from afnc_torch.cli import main
    from afnc_torch.offline.training import TrainConfig, robot_excitation_chunks, torque_rmse
    from afnc_torch.sim.experiment import robot_config

    conf = tmp_path / "train.json"
    conf.write_text(json.dumps(SMALL_ROBOT_TRAINING))
    out = tmp_path / "tl"
    assert main(["train-inverse", "--robot", THREE_LINK_URDF, "--config", str(conf), "--out", str(out),
                 "--logdir", str(tmp_path / "runs")]) == 0
    printed = capsys.readouterr().out.splitlines()
    table = printed[printed.index(next(x for x in printed if x.startswith("model"))):][:3]
    for line in table[1:]:  # each row's columns at least two spaces apart: label and three columns of m
        fields = [c for c in re.split(r"\s{2,}", line.strip()) if c]
        assert len(fields) == 4 and all(len(c.split(" / ")) == 3 for c in fields[1:]), line
    # the same for 7 joints of two-digit torques (the Panda's table ran its columns together before)
    from afnc_torch.cli.train_inverse import rmse_table

    seven = {k: [12.345] * 7 for k in ("train_rmse", "heldout_rmse", "ellipse_rmse")}
    for line in rmse_table([("least squares", seven), ("refined (60 ep)", seven)])[1:]:
        fields = [c for c in re.split(r"\s{2,}", line.strip()) if c]
        assert len(fields) == 4 and all(c.split(" / ") == ["12.35"] * 7 for c in fields[1:]), line
    model, card = load_model(str(out))
    assert (model.in_features, model.out_features) == (9, 3) and model.num_rules >= 1
    assert card["data"]["inputs"] == ["q1", "q2", "q3", "qd1", "qd2", "qd3", "qdd1", "qdd2", "qdd3"]
    assert card["data"]["outputs"] == ["tau1", "tau2", "tau3"] and "--robot" in card["reproduce"]
    held_cfg = TrainConfig(**SMALL_ROBOT_TRAINING).heldout
    held = list(robot_excitation_chunks(robot_config(THREE_LINK_URDF), held_cfg))
    got = torque_rmse(model.double(), held)
    want = card["metrics"]["refine"]["heldout_rmse"]
    assert got == pytest.approx(want, rel=1e-6)
    for argv, msg in ((["--robot", "nope"], "unknown robot 'nope'"),
                      (["--robot", THREE_LINK_URDF, "--plant", "mujoco"], "takes no --plant"),
                      (["--tip", "link3"], "need --robot")):
        capsys.readouterr()
        assert main(["train-inverse", "--config", str(conf), "--out", str(tmp_path / "bad"),
                     "--logdir", str(tmp_path / "runs2")] + argv) == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and "\n" not in err, err
    assert not (tmp_path / "runs2").exists() and not (tmp_path / "bad.json").exists()


def _three_link_training(scaling: str):
    import dataclasses

    from afnc_torch.offline.training import default_train_config, train_inverse
    from afnc_torch.sim.experiment import robot_config

    cfg = default_train_config()
    cfg = dataclasses.replace(
        cfg, excitation=dataclasses.replace(cfg.excitation, arms=16),
        heldout=dataclasses.replace(cfg.heldout, arms=16),
        validation=dataclasses.replace(cfg.validation, arms=8),
        refine={**cfg.refine, "epochs": 5}, joint_scaling=scaling)
    return cfg, train_inverse(cfg, robot=robot_config(THREE_LINK_URDF))


def test_joint_scaling_evens_the_joints_relative_errors():
    """``joint_scaling``: each stage learns each joint's torque over its RMS on the nominal path, so the
    error criterion and the refinement's loss weigh every joint's relative error alike; on the three-link
    arm (16 arms, 5 refinement epochs) the worst joint's held-out error (% of its RMS torque) falls from
    16.5 % unscaled to 11.5 % (measured; asserted: below 0.85 of the unscaled run's). The scaled model is
    exported in N m (its held-out metric is that of the exported model on the unscaled pairs), and the
    learner's window holds the nominal arm's torques in N m at its inputs."""
    from afnc_torch.offline.excitation import robot_excitation_chunks
    from afnc_torch.offline.training import torque_rmse
    from afnc_torch.sim.experiment import load_arm, robot_config

    (_, plain), (cfg, scaled) = _three_link_training("none"), _three_link_training("auto")  # (auto: scaled)
    worst = {k: max(r.metrics["exported"]["heldout_percent"]) for k, r in (("none", plain), ("rms", scaled))}
    assert worst["rms"] < 0.85 * worst["none"], worst
    assert "joint_scale" in scaled.metrics and "joint_scale" not in plain.metrics
    robot = robot_config(THREE_LINK_URDF)
    held = list(robot_excitation_chunks(robot, cfg.heldout))
    heldout_rmse = scaled.metrics["refine"]["heldout_rmse"]
    assert torque_rmse(scaled.model, held) == pytest.approx(heldout_rmse, rel=1e-9)
    st = scaled.learner.state_dict()
    X, T = st["data_x"][: st["count"]], st["data_t"][: st["count"]]
    tau = load_arm(robot).inverse_dynamics(X[:, :3], X[:, 3:6], X[:, 6:])
    torch.testing.assert_close(T, tau, rtol=1e-12, atol=1e-9)


def test_joint_scale_is_the_path_rms_and_bad_values_are_refused():
    """:func:`joint_scale`: the RMS of the nominal path's torque per joint for a robot ("auto" or
    "path_rms"), None for the paper's arm or "none"; the two-link unit is its own path's RMS torque; an
    unknown value, or "path_rms" without a robot, is refused with one line."""
    from afnc_torch.offline.excitation import ellipse_data, robot_path_data
    from afnc_torch.offline.training import TWO_LINK_PATH_RMS, TrainConfig, joint_scale, torque_rms
    from afnc_torch.sim.experiment import robot_config

    robot = robot_config(THREE_LINK_URDF)
    _, tau = robot_path_data(robot)
    assert joint_scale(TrainConfig(), robot).tolist() == pytest.approx(torque_rms((_, tau)), rel=1e-12)
    assert joint_scale(TrainConfig(joint_scaling="none"), robot) is None
    assert joint_scale(TrainConfig(), None) is None
    r = torque_rms(ellipse_data())
    assert TWO_LINK_PATH_RMS == pytest.approx(math.sqrt((r[0] ** 2 + r[1] ** 2) / 2), rel=1e-12)
    with pytest.raises(ValueError, match="joint_scaling must be one of"):
        TrainConfig(joint_scaling="per_joint")
    with pytest.raises(ValueError, match="needs a robot"):
        joint_scale(TrainConfig(joint_scaling="path_rms"), None)


def test_a_robots_offline_pairs_are_of_the_afncs_nominal_arm():
    """``afnc train-inverse --robot``: the torques are the AFNC's nominal arm's (the URDF's with the
    robot's nominal payload at the tip, as ``experiment.build`` gives the controller), not the empty
    arm's: for the Panda (rated 3 kg, nominal 0.56 kg) the path torques differ from the empty arm's, equal
    the nominal arm's, and the excitation's pairs too."""
    from afnc_torch.offline.excitation import (
        ExcitationConfig,
        robot_excitation_chunks,
        robot_nominal_arm,
        robot_path_data,
    )
    from afnc_torch.sim.experiment import load_arm, nominal_payload_of, robot_config

    robot = robot_config("panda")
    p = nominal_payload_of(robot)
    assert 0.0 < p < 3.0
    z, tau = robot_path_data(robot)
    m = 7
    want = load_arm(robot, payload=p).inverse_dynamics(z[:, :m], z[:, m:2 * m], z[:, 2 * m:])
    empty = load_arm(robot).inverse_dynamics(z[:, :m], z[:, m:2 * m], z[:, 2 * m:])
    torch.testing.assert_close(tau, want, rtol=0, atol=0)
    assert float((tau - empty).abs().max()) > 1.0  # N m: the payload's gravity and inertia
    x, t = next(iter(robot_excitation_chunks(robot, ExcitationConfig(arms=2, duration=0.2))))
    nominal = robot_nominal_arm(robot)
    got = nominal.inverse_dynamics(x[:, :m], x[:, m:2 * m], x[:, 2 * m:])
    torch.testing.assert_close(t, got, rtol=0, atol=0)


PANDA_MODEL = __import__("pathlib").Path(__file__).resolve().parents[1] / "models" / "panda_inverse"


def test_the_shipped_panda_model_is_the_cards_and_meets_the_target():
    """models/panda_inverse (``afnc train-inverse --robot panda``, the CLI's defaults): 21 inputs, 7
    outputs; its card's held-out error within 3 % of each joint's RMS torque (issue 22, item 5); and the
    card's nominal-path figures are the model's on the nominal path recomputed now (the AFNC's nominal
    arm, ``robot_path_data``): the export, its card and this code agree."""
    from afnc_torch.offline.excitation import robot_path_data
    from afnc_torch.offline.training import torque_rms
    from afnc_torch.sim.experiment import robot_config

    model, card = load_model(str(PANDA_MODEL))
    assert (model.in_features, model.out_features) == (21, 7)
    ex = card["metrics"]["exported"]
    assert max(ex["heldout_percent"]) <= 3.0, ex["heldout_percent"]
    path = [robot_path_data(robot_config("panda"))]
    rmse = torque_rmse(model.double(), path)
    assert rmse == pytest.approx(card["metrics"]["refine"]["ellipse_rmse"], rel=1e-6)
    assert torque_rms(path) == pytest.approx(ex["ellipse_rms_torque"], rel=1e-9)
