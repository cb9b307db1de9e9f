"""Export the 'perfect W(0)': a G-FNN fitted offline on one period of the desired path with the exact
inverse-dynamics targets (M q_d'' + Q + tau_d), what the faithful online design lacks (docs/reproduce.md).

Its export is a model every command takes with ``--init``: ``afnc reproduce --init``, ``afnc tasks
--init`` and ``afnc tune --init`` (the old ``train/sensitivity.py --warm``). Fitted on the nominal task, it
is the old ``--warm-nominal`` when the run's task differs (e.g. ``--set plant.me=3``).

    python train/path_model.py --out runs/models/path_model
    afnc tune --space train/spaces/ablation.json --sampler grid --pruner none \
        --init runs/models/path_model --set afnc.learn=false
"""

from __future__ import annotations

import argparse
import sys

import torch

from afnc_torch.checkpoints import export_model
from afnc_torch.learning import GFNNConfig, GFNNLearner
from afnc_torch.network.gfnn import GFNN
from afnc_torch.sim.experiment import DEFAULT_GFNN, ReproduceConfig, apply_override, build, input_range_of


def path_model(cfg, samples: int = 200):
    plant, traj, _ = build(cfg, "pd")
    t = torch.arange(samples, dtype=torch.float64) / samples / float(cfg.trajectory.frequency)
    q, qd, qdd = traj(t)
    X = torch.cat([q, qd, qdd], -1)
    T = plant.inverse_dynamics(q, qd, qdd, plant.disturbance(t))
    lo, hi = input_range_of(cfg)
    g = dict(DEFAULT_GFNN)
    g.update(consequents="batch", schedule="three_phase", n_samples=samples,
             input_range=(tuple(lo), tuple(hi)), e_max=50.0, e_min=2.0, max_rules=None,
             prune_underdetermined=False, forgetting=1.0)
    net = GFNN(6, 2, dtype=torch.float64)
    GFNNLearner(net, GFNNConfig.from_dict(g)).fit(X, T)
    return net, g


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/models/path_model", help="export stem (NAME.safetensors + .json)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="the task to fit on (default the paper's nominal task)")
    p.add_argument("--samples", type=int, default=200)
    a = p.parse_args(argv)
    cfg = ReproduceConfig()
    for s in a.set:
        cfg = apply_override(cfg, s)
    net, g = path_model(cfg, a.samples)
    export_model(a.out, net, config=g, data={"what": "one period of the desired path, exact inverse dynamics",
                                             "samples": a.samples, "task": a.set})
    print(f"{net.num_rules} rules; wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
