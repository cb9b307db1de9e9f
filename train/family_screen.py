"""Screen settings on a task family: each variant (a list of --set assignments) on the same N tasks.

    python train/family_screen.py --n 24 --seed 1 --variant "" --variant "afnc.w0_policy=every_sample"

Prints one line per variant (meets both claims / within 0.05 rad from trial 5 / diverged, the
per-trial median and q90 of the worse joint's RMSE in trials 3 and 10, the peak rule count) and appends
JSON lines to --out. The exact-model row (pd_exact_ff) is added with --exact.
"""

from __future__ import annotations

import argparse
import json
import time

from afnc_torch.sim.experiment import ReproduceConfig, apply_override
from afnc_torch.studies.tasks import TaskFamily, draw_tasks, run_tasks, summarize_tasks


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, default=24)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--variant", action="append", default=[],
                   help="space-separated KEY=VALUE assignments ('' = defaults)")
    p.add_argument("--exact", action="store_true")
    p.add_argument("--out", default="runs/family_screen.jsonl")
    p.add_argument("--family", default=None)
    args = p.parse_args()
    family = TaskFamily() if args.family is None else TaskFamily.from_dict(json.loads(args.family))
    tasks = draw_tasks(family, args.n, args.seed)
    rows = [("pd_exact_ff", "pd_exact_ff", [])] if args.exact else []
    rows += [(v or "defaults", None, v.split()) for v in (args.variant or [""])]
    for label, controller, sets in rows:
        cfg = ReproduceConfig()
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
        with open(args.out, "a") as f:
            f.write(json.dumps({"label": label, "sets": sets, "n": args.n, "seed": args.seed, "summary": {
                k: s[k] for k in ("meets_claims", "track_from_trial5", "diverged", "rules_max",
                                  "max_norm_over_bound", "trial_rmse_worse_joint")},
                "failing": failing, "diverged_tasks": diverged}) + "\n")


if __name__ == "__main__":
    main()
