"""Sensitivity and ablation sweeps of ``afnc reproduce``'s configuration (docs/reproduce.md's tables).

Each variant is a list of ``--set`` overrides applied to the default ReproduceConfig (or ``--config``);
every run appends one JSON line (the variant, per-trial RMSE, rules over time, max ||w_i||/bound, wall
time) to ``--out`` and prints a row. Runs go in parallel processes (``--jobs``), one torch thread each.

    python train/sensitivity.py --sweep ablation --out runs/sweeps/ablation.jsonl
    python train/sensitivity.py --variant "afnc.kappa=300" --variant "afnc.kappa=3000"
    python train/sensitivity.py --grid afnc.kappa=100,1000,10000 --grid afnc.margin=1,1.5

Named sweeps: ``ablation`` (learning only, adaptation only, both, neither), ``pd`` (the two readings of
the PD-like term), ``policy`` (the W(0) policies), ``kappa``, ``learner`` (the G-FNN thresholds and RLS).
``--warm`` starts every run from a G-FNN fitted offline on one period of the desired path (what the
faithful online design lacks; see docs/reproduce.md); ``--warm-nominal`` fits it on the nominal task
and runs the variant (e.g. a heavier payload), where the adaptive law has something to correct.
"""

from __future__ import annotations

import argparse
import itertools
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

SWEEPS = {
    "ablation": [
        ["afnc.learn=true", "afnc.adapt=true"],
        ["afnc.learn=true", "afnc.adapt=false"],
        ["afnc.learn=false", "afnc.adapt=true"],
        ["afnc.learn=false", "afnc.adapt=false"],
    ],
    "pd": [["afnc.pd=inverse_gain"], ["afnc.pd=torque"]],
    "policy": [
        ["afnc.w0_policy=on_structure_change"],
        ["afnc.w0_policy=every_sample"],
        ["afnc.w0_policy=learning_phase", "afnc.learning_phase_s=3"],
    ],
    "kappa": [[f"afnc.kappa={k}"] for k in (10, 100, 1000, 10000)],
    "learner": [
        [],
        ["afnc.gfnn.forgetting=1.0"],
        ["afnc.gfnn.forgetting=0.999"],
        ["afnc.gfnn.rls_p0=100"],
        ["afnc.gfnn.max_rules=6"],
        ["afnc.learn_every=50", "afnc.update_every=50"],
        ["afnc.gfnn.e_min=30"],
    ],
}


def grid_variants(grid: list[str]) -> list[list[str]]:
    """``["a=1,2", "b=x,y"]`` -> the cartesian product as override lists ``[["a=1", "b=x"], ...]`` ([] if
    no grid)."""
    if not grid:
        return []
    axes = []
    for g in grid:
        key, values = g.split("=", 1)
        axes.append([f"{key}={v}" for v in values.split(",")])
    return [list(c) for c in itertools.product(*axes)]


def warm_model(cfg, samples: int = 200):
    """A G-FNN fitted offline (batch least squares, three-phase thresholds) on one period of the desired
    path with the exact inverse-dynamics targets (M q_d'' + Q + tau_d): the 'perfect W(0)' reference."""
    import torch

    from afnc_torch.experiment import DEFAULT_GFNN, _input_range, build
    from afnc_torch.gfnn import GFNN
    from afnc_torch.learning import GFNNConfig, GFNNLearner

    plant, traj, _ = build(cfg, "pd")
    t = torch.arange(samples, dtype=torch.float64) / samples / float(cfg.trajectory.frequency)
    q, qd, qdd = traj(t)
    X = torch.cat([q, qd, qdd], -1)
    T = plant.inverse_dynamics(q, qd, qdd, plant.disturbance(t))
    lo, hi = _input_range(cfg)
    g = dict(DEFAULT_GFNN)
    g.update(consequents="batch", schedule="three_phase", n_samples=samples,
             input_range=(tuple(lo), tuple(hi)), e_max=50.0, e_min=2.0, max_rules=None,
             prune_underdetermined=False, forgetting=1.0)
    net = GFNN(6, 2, dtype=torch.float64)
    GFNNLearner(net, GFNNConfig.from_dict(g)).fit(X, T)
    return net


def run_variant(job) -> dict:
    base, overrides, warm = job
    import torch

    torch.set_num_threads(1)
    from afnc_torch.experiment import ReproduceConfig, apply_override, run

    try:
        cfg = ReproduceConfig.from_dict(base) if base else ReproduceConfig()
        for s in overrides:
            cfg = apply_override(cfg, s)
    except (ValueError, TypeError) as exc:
        return {"overrides": overrides, "warm": warm, "error": f"{type(exc).__name__}: {exc}"}
    model = None
    if warm == "nominal":  # fitted on the nominal task, then run on the variant (payload, disturbance...)
        model = warm_model(ReproduceConfig())
    elif warm:
        model = warm_model(cfg)
    t0 = time.perf_counter()
    try:
        rec, ctrl = run(cfg, model=model)
    except Exception as exc:  # a failing variant is a result too
        return {"overrides": overrides, "warm": warm, "error": f"{type(exc).__name__}: {exc}"}
    rmse = rec.trial_rmse[:, 0]
    every = max(1, int(round(1.0 / (cfg.dt * getattr(ctrl, "update_every", 10)))))
    return {
        "overrides": overrides,
        "warm": warm,
        "rmse_q1": [round(v, 5) for v in rmse[:, 0].tolist()],
        "rmse_q2": [round(v, 5) for v in rmse[:, 1].tolist()],
        "rules_per_s": rec.rules[every - 1::every].tolist() if rec.rules.numel() else [],
        "max_rules": int(rec.rules.max()) if rec.rules.numel() else 0,
        "max_norm_over_bound": rec.max_norm_ratio() if rec.w_norm.numel() else None,
        "diverged_at": rec.diverged_at,
        "wall_s": round(time.perf_counter() - t0, 2),
        "info": {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in rec.info.items()},
    }


def _fmt(row: dict) -> str:
    if "error" in row:
        return f"{' '.join(row['overrides']) or '(default)'}: {row['error']}"
    r1, r2 = row["rmse_q1"], row["rmse_q2"]
    pick = [i for i in (0, 1, 2, 4, len(r1) - 1) if i < len(r1)]
    cells = " ".join(f"t{i + 1} {r1[i]:.4f}/{r2[i]:.4f}" for i in sorted(set(pick)))
    ratio = row["max_norm_over_bound"]
    ratio = "n/a" if ratio is None or (isinstance(ratio, float) and math.isnan(ratio)) else f"{ratio:.3f}"
    return (f"{' '.join(row['overrides']) or '(default)'}{' [warm]' if row['warm'] else ''}: {cells} | "
            f"rules/s {row['rules_per_s']} | max|w|/b {ratio} | {row['wall_s']} s")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", choices=sorted(SWEEPS), action="append", default=[])
    p.add_argument("--variant", action="append", default=[], help="space-separated overrides of one run")
    p.add_argument("--grid", action="append", default=[], help="key=v1,v2,...: cartesian product")
    p.add_argument("--base", action="append", default=[], help="overrides applied to every variant")
    p.add_argument("--config", default=None, help="base config.json")
    p.add_argument("--warm", action="store_true", help="start from the offline desired-path model")
    p.add_argument("--warm-nominal", action="store_true",
                   help="start from the desired-path model of the nominal task (not the variant's)")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--out", default="runs/sweeps/sensitivity.jsonl")
    args = p.parse_args(argv)
    variants = []
    for name in args.sweep:
        variants += SWEEPS[name]
    variants += [v.split() for v in args.variant]
    variants += grid_variants(args.grid)
    if not variants:
        variants = [[]]
    variants = [args.base + v for v in variants]
    from afnc_torch import jsonio

    base = jsonio.read_json(args.config) if args.config else None
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    warm = "nominal" if args.warm_nominal else args.warm
    jobs = [(base, v, warm) for v in variants]
    ctx = mp.get_context("spawn")
    with ctx.Pool(max(1, args.jobs)) as pool, out.open("a") as f:
        for row in pool.imap(run_variant, jobs):
            f.write(jsonio.dumps(row, indent=None))
            f.flush()
            print(_fmt(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
