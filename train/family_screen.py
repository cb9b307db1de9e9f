"""Screen settings on a task family: each variant (a list of --set assignments) on the same N tasks.

    python train/family_screen.py --n 24 --seed 1 --variant "" --variant "afnc.w0_policy=every_sample"
    python train/family_screen.py --robot panda --sensing realistic --n 64 --seed 0 --indices 3,16,55 \
        --variant "" --variant "afnc.prior=nominal"

Prints one line per variant (meets both claims / within 0.05 rad from trial 5 / diverged, the
per-trial median and q90 of the worse joint's RMSE in trials 3 and 10, the peak rule count) and appends
JSON lines to --out (with every task's verdict and worse-joint RMSE in trials 3 and 10). The exact-model
row (pd_exact_ff) is added with --exact. ``--robot`` draws from the robot's family
(``tasks.robot_family``) with its config (``experiment.robot_config``), as ``afnc tasks --robot``;
``--sensing`` applies a measurement preset (``afnc tasks --sensing``); ``--indices`` keeps only those
draws of the N (draw i is the same for any N).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from afnc_torch.sensing import sensing_preset
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, robot_config
from afnc_torch.studies.tasks import TaskFamily, draw_tasks, robot_family, run_tasks, summarize_tasks


def base_config(args) -> ReproduceConfig:
    cfg = ReproduceConfig() if args.robot is None else robot_config(args.robot)
    if args.plant is not None:
        cfg = apply_override(cfg, f"robot.engine={args.plant}")
    if args.sensing is not None:
        cfg = dataclasses.replace(cfg, sensing=sensing_preset(args.sensing, seed=cfg.sensing.seed))
    return cfg


def worse(r: dict, trial: int) -> float | None:
    """The worse joint's RMSE in that trial (1-based), None where a joint's is not finite."""
    vals = [v[trial - 1] for v in r["trial_rmse"].values()]
    return None if any(v is None for v in vals) else max(vals)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=24)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--robot", default=None, help="a shipped robot or URDF (its family and config)")
    p.add_argument("--plant", default=None, choices=("torch", "mujoco"))
    p.add_argument("--sensing", default=None, help="a sensing preset (ideal, realistic, noisy10)")
    p.add_argument("--indices", default=None, help="comma-separated draw indices to keep")
    p.add_argument("--variant", action="append", default=[],
                   help="space-separated KEY=VALUE assignments ('' = defaults)")
    p.add_argument("--exact", action="store_true")
    p.add_argument("--out", default="runs/family_screen.jsonl")
    p.add_argument("--family", default=None)
    args = p.parse_args()
    base = base_config(args)
    if args.family is not None:
        family = TaskFamily.from_dict(json.loads(args.family))
    else:
        family = robot_family(base) if args.robot is not None else TaskFamily()
    tasks = draw_tasks(family, args.n, args.seed)
    if args.indices:
        keep = {int(i) for i in args.indices.split(",")}
        tasks = [t for i, t in enumerate(tasks) if i in keep]
    rows = [("pd_exact_ff", "pd_exact_ff", [])] if args.exact else []
    rows += [(v or "defaults", None, v.split()) for v in (args.variant or [""])]
    for label, controller, sets in rows:
        cfg = base
        for s in sets:
            cfg = apply_override(cfg, s)
        t0 = time.perf_counter()
        res = run_tasks(cfg, tasks, controller=controller, workers=args.workers)
        s = summarize_tasks(res)
        q = s["trial_rmse_worse_joint"]
        rm = s["rules_max"]
        line = (f"{label:60s} meets {s['meets_claims']['count']:2d}/{s['n']} "
                f"t5 {s['track_from_trial5']['count']:2d}"
                f" div {s['diverged']['count']:2d}  t3 q50 {q[2]['q50'] or float('inf'):.4f} q90 "
                f"{q[2]['q90'] or float('inf'):.3f}  t10 q50 {q[-1]['q50'] or float('inf'):.4f} q90 "
                f"{q[-1]['q90'] or float('inf'):.3f}  rules {rm['max'] if rm else '-'}  "
                f"nb {s['max_norm_over_bound']}  {time.perf_counter() - t0:.0f}s")
        print(line, flush=True)
        failing = [r["index"] for r in res if not r["meets_claims"]]
        diverged = [r["index"] for r in res if r["diverged"]]
        per_task = [{"index": r["index"], "meets": r["meets_claims"], "diverged": r["diverged"],
                     "t3": worse(r, 3), "t10": worse(r, len(r["trial_rmse"]["q1"]))} for r in res]
        with open(args.out, "a") as f:
            f.write(json.dumps({"label": label, "robot": args.robot, "sensing": args.sensing, "sets": sets,
                                "n": args.n, "seed": args.seed, "indices": args.indices, "summary": {
                                    k: s[k] for k in ("meets_claims", "track_from_trial5", "diverged",
                                                      "rules_max", "max_norm_over_bound",
                                                      "trial_rmse_worse_joint")},
                                "failing": failing, "diverged_tasks": diverged,
                                "tasks": per_task}, allow_nan=False, default=str) + "\n")


if __name__ == "__main__":
    main()
