"""The default AFNC's per-block pieces in this checkout and another checkout's, alternated in one process.

    python benchmarks/closed_loop_parts_ab.py --baseline DIR [--rounds 5] [--out FILE.json]

``DIR`` is the root of another checkout's ``afnc_torch`` (e.g. a ``git archive`` of the base commit, with
``models/``), imported under another name as in ``closed_loop_ab.py``. For each version: the paper's task
(``ReproduceConfig()``) is built and run for 3 s (the network has its rules), then each piece of one
10-step control block is called repeatedly on that state: the adaptive law's block step
(``_adapt_block``), the W(0) sync after a learner sample (``_sync_policy``: copy of the learner's network,
the law's bounds), the block record (``stats``), the block's feed-forward with the regressor cached and
recomputed (``_block``), one control step's torque (``act_float``) and the arm's RK4 step; and the G-FNN
learner alone replays the 1,000 samples it saw in a 10 s run of this checkout (the same stream for both
versions; its records must agree, checked). Thread CPU time, the minimum over the rounds (the two
versions alternate in order). Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from closed_loop_ab import _load_as  # noqa: E402


def _stream(exp, sim) -> list:
    """The (x, t) samples the learner sees in a 10 s run of the default task."""
    cfg = exp.ReproduceConfig()
    plant, traj, ctrl = exp.build(cfg, "afnc")
    samples = []
    observe = ctrl.learner._observe  # (every entry, observe or the controller's checked one, calls it once)

    def record(x, t, *arrays):
        # (tensors, or the Python floats the float path hands the learner: tensors of the same values)
        samples.append(tuple(v.clone() if isinstance(v, torch.Tensor)
                             else torch.tensor(v, dtype=torch.float64) for v in (x, t)))
        return observe(x, t, *arrays)

    ctrl.learner._observe = record
    sim.simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    return samples


def _pieces(pkg, exp, sim, samples, cfgd) -> dict:
    cfg = exp.apply_override(exp.ReproduceConfig(), "duration=3")
    plant, traj, ctrl = exp.build(cfg, "afnc")
    sim.simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    ctrl.start(ctrl._times, ctrl._zd, cfg.dt)
    k, x = 1000, [0.1, 0.2, 0.3, 0.4]

    def block_end():  # a block's rows, then the law over it
        ctrl._block(k)
        for i in range(10):
            ctrl.act_float(k + i, x)
        ctrl._adapt_block(k + 9)

    def new_phi():
        ctrl._phi_cache = None
        ctrl._block(k)

    step, _ = plant.float_functions()
    out = {}

    def learner():
        net = pkg.GFNN(len(cfgd["input_range"][0]), 2, dtype=torch.float64)
        lrn = pkg.GFNNLearner(net, pkg.GFNNConfig(**cfgd))
        out["records"] = [dataclasses.astuple(lrn.observe(xx, tt)) for xx, tt in samples]

    return {
        "block: 10 x act_float + _adapt_block (us)": (block_end, 100),
        "_sync_policy (us)": (ctrl._sync_policy, 300),
        "stats (us)": (ctrl.stats, 300),
        "_block, regressor cached (us)": (lambda: ctrl._block(k), 300),
        "_block, regressor recomputed (us)": (new_phi, 200),
        "act_float, one step (us)": (lambda: ctrl.act_float(k + 1, x), 3000),
        "arm RK4 float step (us)": (lambda: step(x, [1.0, 2.0], 0.5, 0.001), 3000),
        "learner, 1000 samples (ms)": (learner, 1),
    }, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, type=Path, help="root of the other checkout")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", default="benchmarks/results/closed_loop_parts_ab.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_grad_enabled(False)  # (as inside simulate)
    from afnc_torch import jsonio

    this_pkg = importlib.import_module("afnc_torch")
    this = (this_pkg, importlib.import_module("afnc_torch.sim.experiment"),
            importlib.import_module("afnc_torch.sim.simulate"))
    base_exp, base_sim = _load_as("afnc_baseline", args.baseline.resolve())
    base = (sys.modules["afnc_baseline"], base_exp, base_sim)
    samples = _stream(this[1], this[2])
    gcfg = this[1].build(this[1].ReproduceConfig(), "afnc")[2].gfnn_config
    cfgd = dataclasses.asdict(gcfg)
    versions = {"baseline": base, "this": this}
    pieces = {name: _pieces(*v, samples, cfgd) for name, v in versions.items()}
    best: dict[str, dict[str, float]] = {name: {} for name in versions}
    for rnd in range(args.rounds):
        for name in ("baseline", "this") if rnd % 2 == 0 else ("this", "baseline"):
            for piece, (f, reps) in pieces[name][0].items():
                f()
                t0 = time.thread_time()
                for _ in range(reps):
                    f()
                v = (time.thread_time() - t0) / reps * (1e3 if "(ms)" in piece else 1e6)
                best[name][piece] = min(best[name].get(piece, float("inf")), v)
    same = pieces["baseline"][1]["records"] == pieces["this"][1]["records"]
    print(f"{'piece (min over rounds, thread CPU time)':44s} {'baseline':>9s} {'this':>9s} {'ratio':>6s}")
    for piece in best["baseline"]:
        b, t = best["baseline"][piece], best["this"][piece]
        print(f"{piece:44s} {b:9.1f} {t:9.1f} {b / t:6.2f}")
    print(f"learner records identical: {same}; load average {os.getloadavg()}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    jsonio.write_json(out, {"meta": {"baseline": str(args.baseline), "rounds": args.rounds,
                                     "load": os.getloadavg(), "torch": torch.__version__},
                            "best": best, "learner_records_identical": same})
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
