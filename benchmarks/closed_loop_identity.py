"""Whether this checkout's default AFNC run equals another checkout's bit for bit (``torch.equal``).

    python benchmarks/closed_loop_identity.py --baseline DIR [--duration 10] [--sensing NAME] [--tensor-path]
        [--out FILE.json]

``DIR`` is the root of another checkout's ``afnc_torch`` (with ``models/``), imported under another name
as in ``closed_loop_ab.py``. Both versions run the paper's task (``ReproduceConfig()``, ``--duration``
seconds) in this process; compared: the states, torques, per-block weight norms, radii, rule counts and
law cases, the learner's case per block and its case counts, the law's case counts, the final W of the
controller and of the learner, the learner's covariance, centres, widths and the per-trial RMSE. Prints
one line per quantity and writes JSON; the exit status is 1 if any differs (a speed change that keeps
the arithmetic must keep all of them: acceptance (a) of issue 13). ``--sensing``: both under that
preset of ``afnc reproduce --sensing`` (the measurement model of ``run_models`` at every step, as
``closed_loop_ab.py --sensing``; the measured states compared too).
``--tensor-path``: both runs through
``simulate(float_path=False)`` (the reference path) instead of the float path.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from closed_loop_ab import _load_as  # noqa: E402


def _run(exp, sim, duration: float, tensor_path: bool = False,
         sensing: str | None = None) -> tuple[dict, float]:
    cfg = exp.apply_override(exp.ReproduceConfig(), f"duration={duration}")
    if sensing is not None:
        pkg = exp.__name__.split(".")[0]  # (this version's own package: its sensing module)
        cfg.sensing = importlib.import_module(f"{pkg}.sensing").sensing_preset(sensing)
    plant, traj, ctrl = exp.build(cfg, "afnc")
    meas, act, events = exp.run_models(cfg, plant) if sensing is not None else (None, None, ())
    c0 = time.thread_time()
    rec = sim.simulate(plant, ctrl, traj, cfg.duration, cfg.dt, float_path=False if tensor_path else None,
                       measurement=meas, actuator=act, plant_events=events)
    cpu = (time.thread_time() - c0) / rec.steps * 1e6
    lrn = ctrl.learner
    out = {"state": rec.state, "torque": rec.torque, "w_norm": rec.w_norm, "bound": rec.bound,
           "rules": rec.rules, "law_case": rec.law_case, "trial_rmse": rec.trial_rmse,
           "learner_case per block": rec.learner_case, "learner case counts": dict(ctrl.learner_cases),
           "law case counts": ctrl.law_cases.clone(), "controller W": ctrl.policy.weight.detach().clone(),
           "learner W": ctrl.model.weight.detach().clone(), "learner covariance": lrn.P.clone(),
           "centres": ctrl.model.centers.detach().clone(), "widths": ctrl.model.widths.clone()}
    if sensing is not None:
        out["measured state"] = rec.measured
    return out, cpu


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return (a.shape == b.shape and a.dtype == b.dtype and bool(torch.equal(a, b))
                and (not a.is_floating_point() or bool(torch.equal(torch.signbit(a), torch.signbit(b)))))
    return a == b


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, type=Path, help="root of the other checkout")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--sensing", default=None, help="a sensing preset (afnc_torch.sensing.SENSING_PRESETS)")
    p.add_argument("--tensor-path", action="store_true", help="both runs through simulate(float_path=False)")
    p.add_argument("--out", default="benchmarks/results/closed_loop_identity.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from afnc_torch import jsonio

    this = (importlib.import_module("afnc_torch.sim.experiment"),
            importlib.import_module("afnc_torch.sim.simulate"))
    base = _load_as("afnc_baseline", args.baseline.resolve())
    ref, cpu_base = _run(*base, args.duration, args.tensor_path, args.sensing)
    got, cpu_this = _run(*this, args.duration, args.tensor_path, args.sensing)
    result = {}
    for key, value in ref.items():
        result[key] = _same(value, got[key])
        print(f"{key:28s} {'identical' if result[key] else 'DIFFERS'}")
    ok = all(result.values())
    print(f"{'all identical' if ok else 'NOT identical'}; CPU us/step (one run each, not a speed "
          f"measurement): baseline {cpu_base:.1f}, this {cpu_this:.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jsonio.write_json(out, {"meta": {"baseline": str(args.baseline), "duration": args.duration,
                                     "tensor_path": args.tensor_path, "sensing": args.sensing,
                                     "torch": torch.__version__},
                            "identical": result, "all_identical": ok})
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
