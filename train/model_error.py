"""The model's torque error on the desired path over one run (no command prints it; docs/reproduce.md).

Every ``--every`` seconds: the learner network's and the controller's W's RMS torque error over one period
of the desired path against the exact inverse dynamics (M q_d'' + Q + tau_d, N m per joint), the position
error's RMS over the last interval, the rule count and the learner's cases (A-D) since the last row.

    python train/model_error.py                          # the defaults
    python train/model_error.py afnc.gfnn.beta=0.99      # with --set style overrides
"""

from __future__ import annotations

import argparse
import sys

import torch

from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build
from afnc_torch.sim.simulate import simulate


def model_error(overrides, every_s=0.1):
    cfg = ReproduceConfig()
    for s in overrides:
        cfg = apply_override(cfg, s)
    torch.manual_seed(0)
    plant, traj, ctrl = build(cfg)
    t = torch.arange(200, dtype=torch.float64) / 200
    q, qd, qdd = traj(t)
    X = torch.cat([q, qd, qdd], -1)
    T = plant.inverse_dynamics(q, qd, qdd, plant.disturbance(t))
    rows = []

    def cb(k, n):
        with torch.no_grad():
            out = {"t": round(k * cfg.dt, 3), "rules": ctrl.model.num_rules}
            for name, net in (("model", ctrl.model), ("policy", ctrl.policy)):
                y = net(X) if net.num_rules else torch.zeros_like(T)
                out[name] = [round(v, 1) for v in (y - T).square().mean(0).sqrt().tolist()]
            out["cases"] = dict(ctrl.learner_cases)
            rows.append(out)

    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0, trial_length=cfg.trial_length,
                   callback=cb, callback_every=int(round(every_s / cfg.dt)))
    err = rec.error[:, 0, :2]
    step = int(round(every_s / cfg.dt))
    prev = None
    for i, r in enumerate(rows):
        rms = err[i * step:(i + 1) * step].square().mean(0).sqrt().tolist()
        c = r["cases"]
        dc = {k: c[k] - (prev or {}).get(k, 0) for k in c}
        prev = c
        print(f"t {r['t']:5.2f} |e| {rms[0]:.3f}/{rms[1]:.3f} rules {r['rules']:2d} model {r['model']} "
              f"policy {r['policy']} cases {''.join(k * v for k, v in dc.items() if k != 'first')}")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("overrides", nargs="*", help="key=value settings (as afnc reproduce --set)")
    p.add_argument("--every", type=float, default=0.1, help="seconds between rows")
    a = p.parse_args(argv)
    model_error(a.overrides, a.every)
    return 0


if __name__ == "__main__":
    sys.exit(main())
