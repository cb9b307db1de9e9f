"""`afnc demo`: a G-FNN learns a one-dimensional function, printed as a small table.

``--logdir DIR`` also writes a run ``DIR/demo/<timestamp>[_<tag>]/``: config.json, summary.json and
TensorBoard events (the target and the G-FNN's output over the samples, the membership functions, the
network's parameters as histograms, the config as text, HParams).
"""

from __future__ import annotations

import argparse
import math

import torch

from .. import jsonio
from ._common import removing_on_failure, run_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="a G-FNN learning y = sin(2x) + 0.3x on [-3, 3] (seconds)")
    p.add_argument("--rules", type=int, default=7, help="number of evenly spread rules (default 7)")
    p.add_argument("--samples", type=int, default=400, help="training samples (default 400)")
    p.add_argument("--logdir", metavar="DIR", default=None,
                   help="write a run under DIR/demo/<timestamp>[_<tag>]/ (default: no run)")
    p.add_argument("--tag", default="", help="suffix of the run directory name (with --logdir)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from .. import GFNN

    if args.rules < 1 or args.samples < 2:
        raise ValueError("--rules must be >= 1 and --samples >= 2")
    x = torch.linspace(-3, 3, args.samples, dtype=torch.float64).unsqueeze(-1)
    t = torch.sin(2 * x) + 0.3 * x
    net = GFNN(1, 1, dtype=torch.float64)
    centres = torch.linspace(-3, 3, args.rules, dtype=torch.float64).unsqueeze(-1)
    width = 6.0 / max(args.rules - 1, 1) / math.sqrt(math.log(2.0))  # neighbours cross at phi = 0.5
    net.add_rules(centres, torch.full_like(centres, width))
    with torch.no_grad():
        W = torch.linalg.lstsq(net.regressor(x), t).solution  # consequents by least squares, eq. (3)
        net.weight.copy_(W.reshape(net.weight.shape))
        y = net(x)
        rmse = float(((y - t) ** 2).mean().sqrt())
    print(f"G-FNN with {net.num_rules} rules, training RMSE {rmse:.4g}")
    print(f"{'x':>6} {'target':>9} {'G-FNN':>9}")
    for xv in (-3.0, -1.5, 0.0, 1.5, 3.0):
        xt = torch.tensor([xv], dtype=torch.float64)
        print(f"{xv:6.2f} {math.sin(2 * xv) + 0.3 * xv:9.4f} {float(net(xt).detach()):9.4f}")
    if args.logdir:
        from ..viz import StructureSnapshots, write_fit_run

        config = {"function": "sin(2x) + 0.3x", "x_range": [-3.0, 3.0], "rules": args.rules,
                  "samples": args.samples, "width": width, "consequents": "least squares"}
        summary = {"rules": net.num_rules, "samples": args.samples, "train_rmse": rmse}
        snaps = StructureSnapshots(step_scale=1.0)
        snaps.watch(net)
        out = run_dir(args.logdir, "demo", args.tag)
        with removing_on_failure(out):
            jsonio.write_json(out / "config.json", config)
            jsonio.write_json(out / "summary.json", summary)
            write_fit_run(out, config, [], net, x.amin(0), x.amax(0), summary, names=["x"], snapshots=snaps,
                          hparams={"rules": args.rules, "samples": args.samples},
                          series={"demo/target": t[:, 0].tolist(), "demo/gfnn": y[:, 0].tolist()})
        print(f"run written to {out}")
    return 0
