"""Batched evaluation throughput: controlled arm-steps per second of the frozen-structure AFNC.

One controlled arm-step = one control step of one plant: the G-FNN feed-forward, the PD-like term, the
adaptive law (17) (once per block of ``update_every`` steps, as the AFNC runs it) and one RK4 step of
the arm (eq. 25) with its own payload and disturbance. Measured for ``afnc_torch.evaluate_population``
at several B, beside the baseline in the same process: a Python loop over single plants, each run by
the single-plant ``AFNC`` (learning off, adaptation on) under ``afnc_torch.simulate``.

    python benchmarks/evaluate.py --threads 1                # B in 1024, 8192, 65536; float32; shipped model
    python benchmarks/evaluate.py --threads 1 --arms 65536 --group 8192 --compile

Each measurement (the loop included) is repeated ``--repeat`` times, interleaved; the table gives the
best and the median rate (the machine may be shared: compare rows of one run, and quote the load).

Prints a table and writes benchmarks/results/evaluate.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="models/two_link_inverse")
    p.add_argument("--arms", type=int, nargs="+", default=[1024, 8192, 65536])
    p.add_argument("--steps", type=int, default=200, help="control steps per batched run")
    p.add_argument("--group", type=int, default=16384,
                   help="plants simulated together (default 16384, evaluate_population's)")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--loop-plants", type=int, default=4, help="single plants in the baseline loop")
    p.add_argument("--loop-steps", type=int, default=500)
    p.add_argument("--compile", action="store_true", help="also time the law compiled (torch.compile)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default torch's)")
    p.add_argument("--repeat", type=int, default=3, help="runs of each measurement (best and median kept)")
    p.add_argument("--out", default="benchmarks/results/evaluate.json")
    args = p.parse_args(argv)

    import torch

    from afnc_torch.checkpoints import load_model
    from afnc_torch.control import AFNC, pd_gain_matrix
    from afnc_torch.sim.evaluate import (
        PopulationConfig,
        evaluate_population,
        population_plant,
        sample_population,
    )
    from afnc_torch.sim.experiment import ReproduceConfig, build, input_range_of
    from afnc_torch.sim.simulate import simulate
    from afnc_torch.trajectories import EllipseTrajectory

    if args.threads:
        torch.set_num_threads(args.threads)
    model, card = load_model(args.model, dtype=torch.float64)
    dtype = getattr(torch, args.dtype)
    rcfg = ReproduceConfig()  # the controller of afnc reproduce, structure learning off
    cfg = dataclasses.replace(rcfg.afnc, learn=False)
    G_hat = build(rcfg, "pd")[2].G_hat
    dt = 1e-3
    rows = []

    # baseline: a loop over single plants, the single-plant AFNC under simulate()
    params = sample_population(PopulationConfig(arms=args.loop_plants, seed=0))
    K = pd_gain_matrix((25.0, 25.0), (7.0, 7.0))
    rng = input_range_of(ReproduceConfig())
    def loop(plants: int = args.loop_plants, steps: int = args.loop_steps) -> float:
        t0 = time.perf_counter()
        for b in range(plants):
            plant = population_plant({k: v[b:b + 1] for k, v in params.items()})
            ctrl = AFNC(K, G_hat, cfg, input_range=rng, model=model)
            simulate(plant, ctrl, EllipseTrajectory(), steps * dt, dt)
        return plants * steps / (time.perf_counter() - t0)

    # warm-up outside the timing (lazy imports and first-call costs: about 1 s, which a timed first
    # loop would otherwise count)
    loop(1, 20)
    evaluate_population(model, PopulationConfig(arms=min(args.arms), seed=1), config=cfg, G_hat=G_hat,
                        duration=20 * dt, dt=dt, dtype=dtype, group=args.group)

    variants = [("eager", False)] + ([("compiled law", True)] if args.compile else [])
    jobs = [("loop", 1, False)] + [(label, B, c) for B in args.arms for label, c in variants]
    kws = {}
    for label, B, compiled in jobs[1:]:
        kws[label, B] = dict(config=cfg, G_hat=G_hat, duration=args.steps * dt, dt=dt, dtype=dtype,
                             group=args.group, compile=compiled)
        if compiled:  # compile once outside the timing
            evaluate_population(model, PopulationConfig(arms=min(B, args.group), seed=1),
                                **{**kws[label, B], "duration": 20 * dt})
    rates: dict = {(label, B): [] for label, B, _ in jobs}
    for rep in range(args.repeat):  # interleaved, so a burst of load hits every row alike
        for label, B, _ in jobs:
            if label == "loop":
                rate = loop()
            else:
                pop = PopulationConfig(arms=B, seed=0)
                rate = evaluate_population(model, pop, **kws[label, B]).arm_steps_per_s
            rates[label, B].append(rate)
            print(f"run {rep + 1}: B={B} {label}: {rate:.3g} arm-steps/s", file=sys.stderr)
    for label, B, _ in jobs:
        r = sorted(rates[label, B])
        method = ("loop over single plants (AFNC + simulate, float64)" if label == "loop"
                  else f"evaluate_population ({label}, {args.dtype})")
        rows.append({"method": method, "B": B, "group": None if label == "loop" else min(B, args.group),
                     "arm_steps_per_s": r[-1], "median": r[len(r) // 2], "runs": r})
    loop_rate = rows[0]["arm_steps_per_s"]

    print(f"model {args.model}: {model.num_rules} rules; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; load average {os.getloadavg()[0]:.1f}")
    print(f"{'method':<54}{'B':>7}{'group':>7}{'best/s':>10}{'median/s':>10}{'x loop':>8}")
    for r in rows:
        rate = r["arm_steps_per_s"]
        print(f"{r['method']:<54}{r['B']:>7}{r['group'] or '-':>7}{rate:>10.3g}{r['median']:>10.3g}"
              f"{rate / loop_rate:>8.0f}")
    target = [r for r in rows if r["B"] == 65536]
    if target:
        best = max(r["arm_steps_per_s"] for r in target)
        med = max(r["median"] for r in target)
        verdict = {True: "met", False: "NOT met"}
        print(f"target >= 5e6 arm-steps/s at B = 65536: best {verdict[best >= 5e6]} ({best:.3g}), "
              f"median {verdict[med >= 5e6]} ({med:.3g})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from afnc_torch import jsonio
    jsonio.write_json(out, {"rows": rows, "rules": model.num_rules, "torch": torch.__version__,
                               "load_average": os.getloadavg(),
                               "threads": torch.get_num_threads(), "machine": platform.machine(),
                               "steps": args.steps, "dtype": args.dtype, "group": args.group,
                               "repeat": args.repeat})
    return 0


if __name__ == "__main__":
    sys.exit(main())
