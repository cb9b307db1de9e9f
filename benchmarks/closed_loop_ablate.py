"""Where the default AFNC loop's time goes: the same run with one block piece skipped, in one process.

    python benchmarks/closed_loop_ablate.py [--repeats 3] [--duration 10] [--out FILE.json]

Each row runs the paper's task (``ReproduceConfig()``, ``--duration`` seconds, float path) from a fresh
``build``, with one piece of the per-block work replaced by a stub after its first 20 calls (so the
network has its rules): the block record (``stats``, the last record returned again), the W(0) sync
(``_sync_policy``) and the adaptive law's block step (``_adapt_block``). The difference to the full run
estimates that piece's cost inside the loop (an ablation changes what the later blocks compute: without
the sync the policy keeps the law's W, so the difference is an estimate, not a measurement of the piece).
Thread CPU time per control step, the minimum over ``--repeats`` runs, the full run first and last. A
profile, not a result of the controller.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from afnc_torch import jsonio
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build
from afnc_torch.sim.simulate import simulate


def _skip_after(ctrl, name: str, calls: int = 20) -> None:
    orig = getattr(ctrl, name)
    count = [0]

    def stub(*args):
        count[0] += 1
        if count[0] <= calls:
            return orig(*args)
        return None

    setattr(ctrl, name, stub)


def _stats_frozen(ctrl) -> None:
    orig = ctrl.stats
    last = [None]
    count = [0]

    def stub():
        count[0] += 1
        if count[0] <= 20:
            last[0] = orig()
        return last[0]

    ctrl.stats = stub


ROWS = {
    "full": None,
    "without the block record (stats)": _stats_frozen,
    "without the W(0) sync (_sync_policy)": lambda c: _skip_after(c, "_sync_policy"),
    "without the law's block step (_adapt_block)": lambda c: _skip_after(c, "_adapt_block"),
    "full (again)": None,
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--out", default="benchmarks/results/closed_loop_ablate.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = apply_override(ReproduceConfig(), f"duration={args.duration}")

    def run(patch) -> float:
        plant, traj, ctrl = build(cfg, "afnc")
        if patch is not None:
            patch(ctrl)
        c0 = time.thread_time()
        rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
        return (time.thread_time() - c0) / rec.steps * 1e6

    run(None)  # (warm-up: the first loop in a process pays the lazy imports)
    results = {}
    print(f"{'run':46s} CPU us/step (min of {args.repeats})")
    for name, patch in ROWS.items():
        results[name] = min(run(patch) for _ in range(args.repeats))
        print(f"{name:46s} {results[name]:8.1f}")
    load = os.getloadavg()
    print(f"load average {load}")
    jsonio.write_json(args.out, {"meta": {"duration": args.duration, "repeats": args.repeats,
                                          "torch": torch.__version__, "load": list(load)},
                                 "cpu_us_per_step": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
