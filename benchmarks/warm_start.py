"""The warm start of issue 22 (item 5) on a robot: cold, warm and the exact model from the path.

    python benchmarks/warm_start.py --robot panda --init MODEL [--set KEY=VALUE ...] [--out FILE.json]

Three runs of the robot's default task (``experiment.robot_config(ROBOT)``, 10 trials), each started on
the desired path (q_d(0), q_d'(0), as ``afnc reproduce --robot ROBOT --set plant.initial_state=[...]``):
the default AFNC from no model (cold), the AFNC from ``MODEL`` with the warm-start settings that
``afnc reproduce --init MODEL`` adds (``experiment.WARM_START``, its e_min in the robot's units), and PD
plus the exact inverse dynamics (``pd_exact_ff``, the limit). ``--set`` applies to all three. Prints the
worse joint's RMSE per trial and the issue's two checks (trial-1 warm / cold <= 1/3; every warm trial
within the exact model's + 0.005 rad); writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from afnc_torch.checkpoints import load_init
from afnc_torch.jsonio import write_json
from afnc_torch.sensing import SENSING_PRESETS, sensing_preset
from afnc_torch.sim.experiment import (
    DEFAULT_GFNN,
    WARM_START,
    apply_override,
    desired_trajectory,
    robot_config,
    run,
)


def config_for(robot: str, mode: str, sets: list[str], sensing: str | None = None):
    """The config of one run: ``mode`` "cold", "warm" or "exact" (the controller is chosen by the caller);
    ``sensing`` a preset of :func:`~afnc_torch.sensing.sensing_preset` (None: the config's, ideal)."""
    cfg = robot_config(robot)
    if sensing is not None:
        cfg.sensing = sensing_preset(sensing)
    q, qd, _ = desired_trajectory(cfg)(torch.zeros(1, dtype=torch.float64))
    cfg = apply_override(cfg, "plant.initial_state=" + json.dumps(q[0].tolist() + qd[0].tolist()))
    if mode == "warm":  # as afnc reproduce --init on a robot (cli/reproduce.py)
        for s in WARM_START:
            cfg = apply_override(cfg, s)
        ratio = float(cfg.afnc.gfnn["e_max"]) / DEFAULT_GFNN["e_max"]
        cfg = apply_override(cfg, f"afnc.gfnn.e_min={float(cfg.afnc.gfnn['e_min']) * ratio!r}")
    for s in sets:
        cfg = apply_override(cfg, s)
    return cfg


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robot", required=True)
    p.add_argument("--init", required=True, metavar="MODEL", help="an export of afnc train-inverse")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--sensing", default=None, choices=sorted(SENSING_PRESETS),
                   help="the measurement model of all three runs (default: ideal, the true state)")
    p.add_argument("--out", default=None, help="JSON file (default benchmarks/results/warm_start_ROBOT.json)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = {}
    for mode in ("cold", "warm", "exact"):
        cfg = config_for(args.robot, mode, args.set, args.sensing)
        model = state = None
        if mode == "warm":
            model, state = load_init(args.init)
        rec, _ = run(cfg, "pd_exact_ff" if mode == "exact" else None, model=model, learner_state=state)
        worse = rec.trial_rmse[:, 0].amax(-1).tolist()  # (trials,) the worse joint's RMSE
        rows[mode] = {"trial_rmse": worse, "rules": int(rec.rules[-1]) if rec.rules.numel() else 0}
        print(f"{mode:<6}", " ".join(f"{v:.4f}" for v in worse), f"rules {rows[mode]['rules']}", flush=True)
    cold, warm, exact = (rows[k]["trial_rmse"] for k in ("cold", "warm", "exact"))
    ratio = warm[0] / cold[0]
    within = [w <= e + 0.005 for w, e in zip(warm, exact)]
    print(f"trial-1 warm / cold = {ratio:.3f} (target <= 1/3: {'met' if ratio <= 1 / 3 else 'not met'}); "
          f"warm within exact + 0.005 rad in trials {[i + 1 for i, ok in enumerate(within) if ok]}")
    out = Path(args.out or f"benchmarks/results/warm_start_{Path(args.robot).stem}.json")
    write_json(out, {"robot": args.robot, "init": args.init, "set": args.set, "sensing": args.sensing,
                     "runs": rows,
                            "trial1_ratio": ratio, "within_exact_plus_0.005": within})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
