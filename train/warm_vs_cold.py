"""Issue 12, item 4's bar for a warm start on the task family, from three `afnc tasks` runs of one seed.

    afnc tasks --n 64 --seed 1 --logdir runs/wc/cold
    afnc tasks --n 64 --seed 1 --logdir runs/wc/exact --controller pd_exact_ff
    afnc tasks --n 64 --seed 1 --logdir runs/wc/warm --init two_link_inverse
    python train/warm_vs_cold.py runs/wc/cold runs/wc/warm runs/wc/exact [--out FILE.json]

Each argument is a run directory (``summary.json``) or a logdir holding one ``tasks/<timestamp>/`` run
(the newest is taken). The bar, per task, in every trial from 2 on and for both joints: (a) the warm
run's per-trial RMSE no worse than the cold run's; (b) <= 2 x the exact-model controller's + 0.005 rad.
Prints the counts of tasks meeting (a), (b) and both, and per trial the number of tasks failing each
(the bar asks for >= 90 % of the tasks). Any run can stand in any place: ``warm = exact`` measures the
exact-model controller against the cold start, ``warm = cold`` the cold start against (b).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from afnc_torch import jsonio  # noqa: E402

FROM_TRIAL = 2
JOINTS = ("q1", "q2")


def load(path: str) -> dict[int, dict]:
    p = Path(path)
    if p.is_dir() and not (p / "summary.json").is_file():
        runs = sorted((p / "tasks").glob("*/summary.json"))
        if not runs:
            raise SystemExit(f"{path}: no summary.json and no tasks/<run>/summary.json")
        p = runs[-1]
    elif p.is_dir():
        p = p / "summary.json"
    return {t["index"]: t for t in json.loads(p.read_text())["tasks"]}


def bar(cold: dict, warm: dict, exact: dict) -> dict:
    if set(cold) != set(warm) or set(cold) != set(exact):
        raise SystemExit("the three runs hold different tasks (same --n and --seed?)")
    trials = len(next(iter(cold.values()))["trial_rmse"]["q1"])
    fail_a = {k: 0 for k in range(FROM_TRIAL, trials + 1)}
    fail_b = dict(fail_a)
    meets = {"no_worse_than_cold": 0, "within_2x_exact": 0, "both": 0}
    for i in cold:
        c, w, e = (d[i]["trial_rmse"] for d in (cold, warm, exact))
        ok_a = ok_b = True
        for k in range(FROM_TRIAL - 1, trials):
            wa = [w[j][k] for j in JOINTS]
            if any(v is None for v in wa):  # a diverged run fails every later trial
                a = b = False
            else:
                a = all(w[j][k] <= c[j][k] for j in JOINTS if c[j][k] is not None)
                b = all(w[j][k] <= 2 * e[j][k] + 0.005 for j in JOINTS)
            fail_a[k + 1] += not a
            fail_b[k + 1] += not b
            ok_a &= a
            ok_b &= b
        meets["no_worse_than_cold"] += ok_a
        meets["within_2x_exact"] += ok_b
        meets["both"] += ok_a and ok_b
    return {"tasks": len(cold), "meets": meets, "failing_per_trial": {"no_worse_than_cold": fail_a,
                                                                     "within_2x_exact": fail_b}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cold")
    p.add_argument("warm")
    p.add_argument("exact")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    r = bar(load(args.cold), load(args.warm), load(args.exact))
    n, m = r["tasks"], r["meets"]
    print(f"{n} tasks: no worse than cold in every trial from {FROM_TRIAL} on: {m['no_worse_than_cold']}; "
          f"<= 2 x exact + 0.005: {m['within_2x_exact']}; both: {m['both']} (bar: >= {0.9 * n:.1f})")
    for name, f in r["failing_per_trial"].items():
        print(f"  tasks failing {name} per trial: " + ", ".join(f"{k}: {v}" for k, v in f.items()))
    if args.out:
        runs = {"cold": args.cold, "warm": args.warm, "exact": args.exact}
        jsonio.write_json(args.out, {**r, "runs": runs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
