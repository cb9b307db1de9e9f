"""How well an early trial's RMSE ranks configurations by their last trial's: the pruning grace of
``afnc tune`` (cli/tune.py, DEFAULT_GRACE) is the first trial whose rank correlation reaches 0.9.

Runs ``afnc tune --sampler random --pruner none`` (N random configurations of a space file, every run to
the end) and computes Spearman's rank correlation of each trial's score (max-joint RMSE) with the last
trial's. Writes benchmarks/results/tune_grace.json and prints a table.

    python benchmarks/tune_grace.py --space train/spaces/coldstart_2.json --trials 16 --workers 2
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from afnc_torch.cli import main as afnc
from afnc_torch.jsonio import write_json
from afnc_torch.studies.tune import rank_correlation


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--space", default="train/spaces/coldstart_2.json")
    p.add_argument("--trials", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threshold", type=float, default=0.9)
    p.add_argument("--out", default="benchmarks/results/tune_grace.json")
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rc = afnc(["tune", "--space", a.space, "--trials", str(a.trials), "--workers", str(a.workers),
                   "--sampler", "random", "--pruner", "none", "--seed", str(a.seed), "--top",
                   str(a.trials), "--logdir", tmp])
        if rc:
            return rc
        summary = json.loads(next(Path(tmp).glob("tune/*/summary.json")).read_text())
    rows = summary["top_trials"]
    scores = []
    for r in rows:  # max-joint RMSE per trial (None: a non-finite trial of a diverged run)
        q1, q2 = r["rmse_q1"], r["rmse_q2"]
        scores.append([max(a_, b_) if a_ is not None and b_ is not None else float("inf")
                       for a_, b_ in zip(q1, q2)])
    n_trials = min(len(s) for s in scores)
    last = [s[n_trials - 1] for s in scores]
    rho = [rank_correlation([s[k] for s in scores], last) for k in range(n_trials)]
    grace = next((k + 1 for k, v in enumerate(rho) if v >= a.threshold), None)
    print(f"{len(scores)} configurations of {a.space}, {n_trials} trials each")
    print("trial k   " + " ".join(f"{k + 1:>5d}" for k in range(n_trials)))
    print("rho(k,N)  " + " ".join(f"{v:5.2f}" for v in rho))
    print(f"first trial with rho >= {a.threshold}: {grace}")
    write_json(a.out, {"space": a.space, "configs": len(scores), "trials": n_trials, "seed": a.seed,
                       "rank_correlation_with_last": rho, "threshold": a.threshold, "grace": grace,
                       "scores": scores, "params": [r["params"] for r in rows]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
