"""Batched evaluation throughput: controlled arm-steps per second of the frozen-structure AFNC.

One controlled arm-step = one control step of one plant: the G-FNN feed-forward, the PD-like term, the
adaptive law (17) (once per block of ``update_every`` steps, as the AFNC runs it) and one RK4 step of
the arm (eq. 25) with its own payload and disturbance. Measured for ``afnc_torch.evaluate_population``
at several B, beside the baseline in the same process: a Python loop over single plants, each run by
the single-plant ``AFNC`` (learning off, adaptation on) under ``afnc_torch.simulate``.

    python benchmarks/evaluate.py --threads 1 --compile     # B in 1024, 8192, 65536; float32; shipped model
    python benchmarks/evaluate.py --arms 65536 --group 65536     # all plants in one group

Prints a table and writes benchmarks/results/evaluate.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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
    p.add_argument("--group", type=int, default=8192,
                   help="plants simulated together (default 8192, evaluate_population's; cache-sized)")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--loop-plants", type=int, default=4, help="single plants in the baseline loop")
    p.add_argument("--loop-steps", type=int, default=500)
    p.add_argument("--compile", action="store_true", help="also time the law compiled (torch.compile)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default torch's)")
    p.add_argument("--out", default="benchmarks/results/evaluate.json")
    args = p.parse_args(argv)

    import torch

    from afnc_torch.checkpoints import load_model
    from afnc_torch.control import AFNC, pd_gain_matrix
    from afnc_torch.evaluate import PopulationConfig, evaluate_population, population_plant, sample_population
    from afnc_torch.experiment import ReproduceConfig, _input_range, build
    from afnc_torch.simulate import simulate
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
    rng = _input_range(ReproduceConfig())
    t0 = time.perf_counter()
    for b in range(args.loop_plants):
        plant = population_plant({k: v[b:b + 1] for k, v in params.items()})
        ctrl = AFNC(K, G_hat, cfg, input_range=rng, model=model)
        simulate(plant, ctrl, EllipseTrajectory(), args.loop_steps * dt, dt)
    loop_rate = args.loop_plants * args.loop_steps / (time.perf_counter() - t0)
    rows.append({"method": "loop over single plants (AFNC + simulate, float64)", "B": 1,
                 "arm_steps_per_s": loop_rate})

    variants = [("eager", False)] + ([("compiled law", True)] if args.compile else [])
    for B in args.arms:
        for label, compiled in variants:
            pop = PopulationConfig(arms=B, seed=0)
            kw = dict(config=cfg, G_hat=G_hat, duration=args.steps * dt, dt=dt, dtype=dtype,
                      group=args.group, compile=compiled)
            if compiled:  # compile once outside the timing
                evaluate_population(model, PopulationConfig(arms=B, seed=1), **{**kw, "duration": 20 * dt})
            res = evaluate_population(model, pop, **kw)
            rows.append({"method": f"evaluate_population ({label}, {args.dtype})", "B": B,
                         "arm_steps_per_s": res.arm_steps_per_s, "wall_s": res.wall_time})
            print(f"B={B} {label}: {res.arm_steps_per_s:.3g} arm-steps/s", file=sys.stderr)

    print(f"model {args.model}: {model.num_rules} rules; torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; load average {os.getloadavg()[0]:.1f}")
    print(f"{'method':<58}{'B':>8}{'arm-steps/s':>14}{'x loop':>9}")
    for r in rows:
        rate = r["arm_steps_per_s"]
        print(f"{r['method']:<58}{r['B']:>8}{rate:>14.3g}{rate / loop_rate:>9.1f}")
    target = [r for r in rows if r["B"] == 65536]
    if target:
        best = max(r["arm_steps_per_s"] for r in target)
        print(f"target >= 5e6 arm-steps/s at B = 65536: {'met' if best >= 5e6 else 'NOT met'} ({best:.3g})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "rules": model.num_rules, "torch": torch.__version__,
                               "load_average": os.getloadavg(),
                               "threads": torch.get_num_threads(), "machine": platform.machine(),
                               "steps": args.steps, "dtype": args.dtype}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
