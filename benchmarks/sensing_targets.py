"""The targets of issue 20 (a real arm's sensing, actuation and faults) on the task family.

    python benchmarks/sensing_targets.py ROW [ROW ...] [--n 64] [--seed 1] [--workers 1] [--out DIR]

Each ROW runs one controller configuration on ``--n`` tasks of the default family (``afnc tasks``' draw of
``--seed``) and writes ``DIR/ROW_seedS.json`` (the family summary of ``afnc_torch.summarize_tasks``
and one result per task) and prints one line. Rows (``_exact``: the exact-model controller, pd_exact_ff,
under the same sensing, events and limits):

``realistic``, ``realistic_exact``: ``--sensing realistic``; ``ideal``, ``ideal_exact``: the true state;
``noisy10``, ``noisy10_exact``: x10 the noise (sigma_q 1e-3 rad, sigma_q' 0.1 rad/s);
``payload``, ``payload_exact``: realistic, +2 kg on the plant at t = 5 s (the exact-model row keeps its
model of the plant before the step: the fixed model);
``glitch``: realistic, a NaN reading of q1 at t = 3 s and a 0.5 rad outlier on q2 at t = 6.5 s (the same
noise as ``realistic``: compare per task);
``torque``, ``torque_exact``: realistic, torque limits 1.2 x the peak |torque| per joint that the
exact-model controller applies on that task (same sensing) after trial 1;
``law_off``, ``payload_law_off``: ``afnc.adapt=false`` on ``realistic`` / ``payload``;
``paper``, ``paper_payload``: ``--preset paper`` on ``realistic`` / ``payload``;
``plant_qdd``: realistic with the plant's q'' (``afnc.acceleration=plant``, the former default);
``payload_plant_qdd``, ``payload_n10``: the payload row with the plant's q'' / with ``afnc.filter_steps=10``;
``fd``: realistic with ``afnc.acceleration=finite_difference``; ``q_only``: noise on q only (sigma 1e-4);
``pd``: PD alone, realistic.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import sys
import time
from pathlib import Path

from afnc_torch import jsonio
from afnc_torch.sim.experiment import PRESETS, ReproduceConfig, apply_override
from afnc_torch.studies.tasks import TaskFamily, _run_packed, draw_tasks, summarize_tasks, worker_init

REALISTIC = ["sensing.counts_per_rev=131072", "sensing.q_noise=1e-4", "sensing.qd_noise=0.01",
             "sensing.max_jump=0.05"]
NOISY10 = ["sensing.counts_per_rev=131072", "sensing.q_noise=1e-3", "sensing.qd_noise=0.1",
           "sensing.max_jump=0.05"]
PAYLOAD = ['events.payload=[{"time": 5.0, "kg": 2.0}]']
GLITCH = ['events.glitches=[{"time": 3.0, "joint": 0, "kind": "nan"}, '
          '{"time": 6.5, "joint": 1, "kind": "outlier", "value": 0.5}]']
LAW_OFF = ["afnc.adapt=false"]
PAPER = list(PRESETS["paper"])

ROWS = {
    "realistic": (REALISTIC, None), "realistic_exact": (REALISTIC, "pd_exact_ff"),
    "ideal": ([], None), "ideal_exact": ([], "pd_exact_ff"),
    "noisy10": (NOISY10, None), "noisy10_exact": (NOISY10, "pd_exact_ff"),
    "payload": (REALISTIC + PAYLOAD, None), "payload_exact": (REALISTIC + PAYLOAD, "pd_exact_ff"),
    "glitch": (REALISTIC + GLITCH, None),
    "torque": (REALISTIC, None), "torque_exact": (REALISTIC, "pd_exact_ff"),
    "law_off": (REALISTIC + LAW_OFF, None), "payload_law_off": (REALISTIC + PAYLOAD + LAW_OFF, None),
    "paper": (REALISTIC + PAPER, None), "paper_payload": (REALISTIC + PAYLOAD + PAPER, None),
    "plant_qdd": (REALISTIC + ["afnc.acceleration=plant"], None),
    "payload_plant_qdd": (REALISTIC + PAYLOAD + ["afnc.acceleration=plant"], None),
    "payload_n10": (REALISTIC + PAYLOAD + ["afnc.filter_steps=10"], None),
    "fd": (REALISTIC + ["afnc.acceleration=finite_difference"], None),
    "q_only": (["sensing.q_noise=1e-4"], None),
    "pd": (REALISTIC, "pd"),
}


def config(sets: list[str]) -> ReproduceConfig:
    cfg = ReproduceConfig()
    for s in sets:
        cfg = apply_override(cfg, s)
    return cfg


def torque_limits(cfg: ReproduceConfig, tasks, pool_map) -> list[list[float]]:
    """1.2 x the exact-model controller's peak |torque| per joint after trial 1, per task (same config)."""
    from afnc_torch.sim.experiment import run
    from afnc_torch.studies.tasks import task_config

    out = []
    for t in tasks:
        c = task_config(cfg, t)
        rec, _ = run(c, "pd_exact_ff")
        per = int(round(c.trial_length / c.dt))
        out.append((rec.torque[per:, 0].abs().amax(0) * 1.2).tolist())
    return out


def run_row(name: str, n: int, seed: int, workers: int, extra: list[str] | None = None) -> dict:
    sets, controller = ROWS[name]
    sets = list(sets) + list(extra or [])
    cfg = config(sets)
    tasks = draw_tasks(TaskFamily(), n, seed)
    cfgs = [cfg.to_dict()] * n
    if name.startswith("torque"):
        lims = torque_limits(cfg, tasks, None)
        cfgs = []
        for lim in lims:
            c = cfg.to_dict()
            c["actuation"] = {"torque_limit": lim}
            cfgs.append(c)
    items = [(c, t.to_dict(), None, controller) for c, t in zip(cfgs, tasks)]
    if workers == 1:
        results = [_run_packed(x) for x in items]
    else:
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=worker_init) as pool:
            results = list(pool.map(_run_packed, items))
    results.sort(key=lambda r: r["index"])
    summary = summarize_tasks(results)
    if name.startswith("torque"):
        for r, lim in zip(results, [c["actuation"]["torque_limit"] for c in cfgs]):
            r["torque_limit"] = lim
    return {"row": name, "sets": sets, "controller": controller or "afnc", "seed": seed,
            "summary": summary, "tasks": results}


def payload_line(tasks: list[dict], trial: int = 7, bound: float = 0.05) -> dict:
    """The payload target (issue 20): the worse joint's RMSE in trial ``trial`` (the one after the step's,
    at t = 5 s) against ``bound``: how many tasks meet it, and its median and q90."""
    import numpy as np

    def worse(t):
        r = t["trial_rmse"]
        vals = [r[q][trial - 1] if len(r[q]) >= trial else None for q in r]
        return max(np.inf if x is None else float(x) for x in vals)

    v = np.array([worse(t) for t in tasks], dtype=float)
    v = np.where(np.isfinite(v), v, np.inf)
    return {f"t{trial}_within_{bound}": int((v <= bound).sum()), f"t{trial}_q50": float(np.median(v)),
            f"t{trial}_q90": float(np.quantile(v, 0.9))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rows", nargs="+", choices=sorted(ROWS))
    p.add_argument("--n", type=int, default=64)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", default="runs/sensing_targets")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="an override added to every row's (as afnc reproduce --set)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.rows:
        t0 = time.perf_counter()
        res = run_row(name, args.n, args.seed, args.workers, args.set)
        res["wall_s"] = time.perf_counter() - t0
        jsonio.write_json(out / f"{name}_seed{args.seed}.json", res)
        s = res["summary"]
        q = s["trial_rmse_worse_joint"][-1]
        line = {"row": name, "seed": args.seed, "n": s["n"], "meets": s["meets_claims"]["count"],
                "diverged": s["diverged"]["count"], "t10_q50": q["q50"], "t10_q90": q["q90"],
                "t10_max": q["max"], "wall_s": round(res["wall_s"], 1)}
        if name.startswith("payload"):
            line.update(payload_line(res["tasks"]))
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
