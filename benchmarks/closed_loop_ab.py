"""The default AFNC closed loop of this checkout beside another checkout's, alternated in one process.

    python benchmarks/closed_loop_ab.py --baseline DIR [--pairs 10] [--duration 10] [--sensing NAME]
        [--robot NAME] [--set KEY=VALUE ...] [--out FILE.json]

``DIR`` is the root of another checkout of the project (e.g. ``git worktree add /tmp/main main``); its
``afnc_torch`` is imported under another name, so both versions run in the same process, pair by pair
in alternating order (baseline first in even pairs, this checkout first in odd ones), each run the
paper's task of ``afnc reproduce`` (``ReproduceConfig()``, ``--duration`` seconds) from a fresh
``build`` (``--sensing``: under that preset of ``afnc reproduce --sensing``, the measurement model of
``run_models`` at every step; ``--robot``: that robot's config, ``robot_config(NAME)``, started at rest
on its pose as ``afnc reproduce --robot`` starts it; ``--set``: config overrides, e.g.
``afnc.acceleration=plant``). Per run:
the thread's CPU time per control step (steadier than wall time on a shared machine) and the last
trial's RMSE of q1 (which must agree: the two are meant to compute the same loop). Prints min / median
per version and the median of the per-pair ratios baseline / this.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import statistics
import sys
import time
from pathlib import Path

import torch


def _load_package(name: str, root: Path):
    """The afnc_torch package of another checkout, imported as ``name`` (both versions in one process)."""
    init = root / "afnc_torch" / "__init__.py"
    if not init.is_file():
        raise SystemExit(f"{root} holds no afnc_torch package")
    spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


#: where a module of the flat layout (before issue 23) lives in the subpackage layout
_NEW_HOME = {"experiment": "sim.experiment", "simulate": "sim.simulate", "evaluate": "sim.evaluate",
             "gfnn": "network.gfnn", "learning": "learning", "control": "control", "adaptive": "adaptive",
             "tasks": "studies.tasks", "offline": "offline"}


def layout_module(pkg: str, name: str):
    """Module ``name`` (a flat-layout name such as "experiment") of package ``pkg`` in either layout."""
    try:
        return importlib.import_module(f"{pkg}.{_NEW_HOME.get(name, name)}")
    except ModuleNotFoundError:
        return importlib.import_module(f"{pkg}.{name}")


def _load_as(name: str, root: Path):
    """:func:`_load_package`'s experiment and simulate modules (``sim/`` in the subpackage layout of issue
    23, top-level modules before it: a checkout of either layout can be the baseline)."""
    _load_package(name, root)
    return layout_module(name, "experiment"), layout_module(name, "simulate")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, type=Path, help="root of the other checkout")
    p.add_argument("--pairs", type=int, default=10)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--sensing", default=None, help="a sensing preset (afnc_torch.sensing.SENSING_PRESETS)")
    p.add_argument("--robot", default=None,
                   help="a robot name (experiment.robot_config) instead of the paper's arm")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    p.add_argument("--out", default="benchmarks/results/closed_loop_ab.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from afnc_torch import jsonio

    this = (importlib.import_module("afnc_torch.sim.experiment"),
            importlib.import_module("afnc_torch.sim.simulate"))
    versions = {"baseline": _load_as("afnc_baseline", args.baseline.resolve()), "this": this}
    runs: dict[str, list[dict]] = {"baseline": [], "this": []}
    for i in range(args.pairs):
        for name in ("baseline", "this") if i % 2 == 0 else ("this", "baseline"):
            exp, sim = versions[name]
            cfg = exp.ReproduceConfig() if args.robot is None else exp.robot_config(args.robot)
            for s in args.set + [f"duration={args.duration}"]:
                cfg = exp.apply_override(cfg, s)
            if args.sensing is not None:
                pkg = exp.__name__.split(".")[0]  # (this version's own package: its sensing module)
                cfg.sensing = importlib.import_module(f"{pkg}.sensing").sensing_preset(args.sensing)
            plant, traj, ctrl = exp.build(cfg, "afnc")
            meas, act, events = exp.run_models(cfg, plant)
            kw = {} if args.robot is None else {  # (a robot at rest on its pose, as experiment.run starts it)
                "initial_state": torch.tensor([cfg.plant.initial_state], dtype=torch.float64),
                "trial_length": cfg.trial_length}
            c0 = time.thread_time()
            rec = sim.simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas, actuator=act,
                               plant_events=events, **kw)
            cpu = (time.thread_time() - c0) / rec.steps * 1e6
            runs[name].append({"cpu_us_per_step": cpu, "wall_us_per_step": rec.wall_time / rec.steps * 1e6,
                               "rmse_q1_last": float(rec.trial_rmse[-1, 0, 0])})
    summary = {}
    for name, rs in runs.items():
        cpu = [r["cpu_us_per_step"] for r in rs]
        summary[name] = {"min": min(cpu), "median": statistics.median(cpu)}
        print(f"{name:9s} CPU us/step min {min(cpu):6.1f} median {statistics.median(cpu):6.1f}  "
              f"({1000 / statistics.median(cpu):.1f}x real time)  runs {[round(c, 1) for c in cpu]}")
    ratio = [a["cpu_us_per_step"] / b["cpu_us_per_step"] for a, b in zip(runs["baseline"], runs["this"])]
    summary["ratio_median"] = statistics.median(ratio)
    same = {round(r["rmse_q1_last"], 12) for rs in runs.values() for r in rs}
    print(f"per-pair ratio baseline / this: median {statistics.median(ratio):.2f}; last-trial RMSE of q1: "
          f"{sorted(same)}; load average {os.getloadavg()}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jsonio.write_json(out, {"meta": {"baseline": str(args.baseline), "pairs": args.pairs,
                                     "duration": args.duration, "load": os.getloadavg(),
                                     "sensing": args.sensing, "robot": args.robot, "set": args.set,
                                     "torch": torch.__version__},
                            "runs": runs, "summary": summary})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
