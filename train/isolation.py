"""Why online learning from zero fails: the learner fed by another controller's closed loop.

    python train/isolation.py --teacher pd_exact_ff      # the arm tracks: the learner finds 6 rules
    python train/isolation.py --teacher pd               # the arm does not track: the model is useless
    python train/isolation.py --teacher pd_exact_ff --then "" "afnc.adapt=false" "afnc.learn_gate=0.05"

A GFNNLearner with the AFNC's default settings observes, every ``--every`` control steps, the actual
(z, z', z'') and the torque of the paper's task run by the ``--teacher`` controller (it only watches). Every
second it prints the rule count and the RMSE (N m) of its model on the desired path against the exact
inverse dynamics (M q_d'' + Q + tau_d). With ``--then``, the AFNC is then started from the zero state with
this learner (network, covariance and window) for each listed set of overrides (space-separated; ""
for the defaults), and its per-trial RMSE is printed (docs/reproduce.md, "Why").
"""

from __future__ import annotations

import argparse
import json

import torch

from afnc_torch.learning import GFNNConfig, GFNNLearner
from afnc_torch.network.gfnn import GFNN
from afnc_torch.sim.experiment import DEFAULT_GFNN, ReproduceConfig, apply_override, build, input_range_of
from afnc_torch.sim.simulate import simulate


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", default="pd_exact_ff", choices=["pd", "pd_exact_ff", "rbf_grid"])
    p.add_argument("--every", type=int, default=10)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--gfnn", default="{}", help="JSON overrides of the learner settings")
    p.add_argument("--then", nargs="*", default=None, help="AFNC runs from this learner (override sets)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = ReproduceConfig()
    plant, traj, teacher = build(cfg, args.teacher)
    g = dict(DEFAULT_GFNN)
    g.update(json.loads(args.gfnn))
    lo, hi = input_range_of(cfg)
    g["input_range"] = (tuple(lo), tuple(hi))
    net = GFNN(6, 2, dtype=torch.float64)
    learner = GFNNLearner(net, GFNNConfig.from_dict(g))
    dt = cfg.dt
    T = int(round(args.duration / dt))
    times = torch.arange(T, dtype=torch.float64) * dt
    q, qd, qdd = traj(times)
    zd = torch.cat([q, qd, qdd], -1)
    exact = plant.inverse_dynamics(q, qd, qdd, plant.disturbance(times))
    teacher.start(times, zd, dt)
    state = torch.zeros(1, 4, dtype=torch.float64)
    cases: dict[str, int] = {}
    per = int(round(1.0 / dt))
    for k in range(T):
        t = k * dt
        tau = teacher.act(k, state)
        teacher.update(k, state, tau, None)
        if k % args.every == 0:
            acc = plant.acceleration(state[:, :2], state[:, 2:], tau, plant.disturbance_input(t, state))
            rec = learner.observe(torch.cat([state[0], acc[0]]), tau[0])
            cases[rec.case] = cases.get(rec.case, 0) + 1
        if (k + 1) % per == 0:
            sl = slice(k + 1 - per, k + 1)
            with torch.no_grad():
                err = (net(zd[sl]) - exact[sl]).square().mean(0).sqrt()
            print(f"t = {t + dt:4.1f} s  rules {net.num_rules:2d}  model RMSE on the desired path "
                  f"{err[0]:8.2f} / {err[1]:7.2f} N m")
        state = plant.step(state, tau, t, dt)
    print("learner cases:", cases)
    for sets in args.then or []:
        c2 = ReproduceConfig()
        for s in sets.split():
            c2 = apply_override(c2, s)
        p2, t2, afnc = build(c2, "afnc", model=net)
        afnc.learner.load_state_dict(learner.state_dict())
        afnc._sync_policy()
        r = simulate(p2, afnc, t2, c2.duration, c2.dt)
        rm = r.trial_rmse[:, 0]
        print(f"AFNC from this learner [{sets or 'defaults'}]:")
        print("  q1 " + " ".join(f"{v:.4f}" for v in rm[:, 0].tolist()))
        print("  q2 " + " ".join(f"{v:.4f}" for v in rm[:, 1].tolist()))
        print(f"  rules per s {r.rules[99::100].tolist()}  learner cases {r.info['learner_cases']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
