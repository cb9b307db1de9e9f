"""The learner's choices that a robot's dimension forces (issue 22 item 1), measured on the samples of the
closed loop: one network for all joints (the default) against one network per joint, and the error
thresholds in units of the torques' norm (the default) against units of each joint's torque.

    python benchmarks/learner_dimension.py [--robots panda,ur5,so101] [--n 8] [--seed 0] [--out FILE.json]

For each robot, ``--n`` tasks of its family (``afnc tasks --robot``'s draws) run once under the defaults
(``experiment.run``); every sample the AFNC's learner receives (input z_d(c), target: the filtered
reading of issue 20) is recorded. The recorded stream is then replayed into fresh learners of the AFNC's
learner configuration, one variant each:

- ``one network`` (the default): one G-FNN with m outputs, thresholds e_max, e_min on the norm of the
  m-vector error (the defaults times |tau_bar| / |tau_bar| of the two-link arm). Its replay must end in
  the closed loop's own model (checked: the benchmark fails otherwise; with one torch thread, as this
  script runs, since with more the loop's and the replay's reductions may split apart in the last bits),
  so the replay is the loop's learner.
- ``one network, per-joint units``: the same network learning tau_j / s_j, s_j = tau_bar_j sqrt(m) /
  |tau_bar| (each joint's peak path torque mapped to the same share of the norm), outputs scaled back.
- ``one network per joint``: m G-FNNs with one output each, joint j's thresholds e_max tau_bar_j / |tau_bar|
  (and e_min alike): each joint's share of the norm's thresholds;
- ``one network per joint, norm thresholds``: the same m networks, each with the norm's e_max, e_min.

The replays see the same samples, so what differs is the identification alone (no feedback: a better model
would also have changed the samples; the closed loop's tracking follows the model on the path). Measured
per variant at the run's end: the model's torque error on the last trial's desired path against the true
arm (the task's payload, its disturbance), per joint as % of that joint's RMS torque there (the worse
joint, and the median joint); the rule count (per joint: the sum over the m networks); the learner's wall
time per sample. ``tau_bar``: the nominal arm's peak torque on the path (the AFNC's ``torque_scale``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import platform
import statistics
import time

import torch

from afnc_torch import jsonio
from afnc_torch.learning import GFNNLearner
from afnc_torch.network import GFNN
from afnc_torch.sim.experiment import desired_trajectory, load_arm, robot_config, run
from afnc_torch.sim.simulate import desired_signals
from afnc_torch.studies.tasks import draw_tasks, robot_family, task_config
from afnc_torch.trajectories import Disturbance

VARIANTS = ("one network", "one network, per-joint units", "one network per joint",
            "one network per joint, norm thresholds")


def record_samples(cfg) -> tuple[list, list, object]:
    """Run ``cfg`` (the AFNC under its defaults) and return (inputs, targets, controller): every sample its
    learner received, as Python float lists."""
    xs, ts = [], []

    def hook(ctrl):
        lrn = ctrl.learner
        inner = lrn.observe

        def observe(x, t):
            xs.append([float(v) for v in x])
            ts.append([float(v) for v in t])
            return inner(x, t)

        lrn.observe = observe  # (an instance attribute: the AFNC then hands it tensors, see _filtered_sample)

    _, ctrl = run(cfg, "afnc", on_build=hook)
    return xs, ts, ctrl


def replay(config, r: int, xs: list, ts: list, scale: list[float] | None, outputs: list[int]) -> tuple:
    """A fresh learner of ``config`` with one output per entry of ``outputs`` (the target columns it
    learns), fed the stream (targets divided by ``scale``); returns (model, learner seconds, the scales
    of its outputs)."""
    net = GFNN(r, len(outputs), dtype=torch.float64)
    lrn = GFNNLearner(net, config, warn_churn=False)
    s = [1.0] * len(outputs) if scale is None else [scale[j] for j in outputs]
    t0 = time.perf_counter()
    for x, t in zip(xs, ts):
        lrn.observe(x, [t[j] / sj for j, sj in zip(outputs, s)])
    return net, time.perf_counter() - t0, s


def _predict(parts: list, z: torch.Tensor) -> torch.Tensor:
    """The (T, m) torques of the variant's networks [(net, scale, outputs)] on the inputs z (T, 3m)."""
    m = sum(len(o) for _, _, o in parts)
    out = torch.zeros(z.shape[0], m, dtype=z.dtype)
    with torch.no_grad():
        for net, s, outs in parts:
            if net.num_rules:
                y = net(z) * torch.tensor(s, dtype=z.dtype)
                out[:, outs] = y
    return out


def measure_task(cfg) -> dict:
    m = len(cfg.trajectory.amplitude)
    xs, ts, ctrl = record_samples(cfg)
    base = ctrl.gfnn_config
    r = 3 * m
    # the true torque on the last trial's desired path: the task's arm (payload) plus its disturbance
    period = float(cfg.trial_length)
    n = int(round(period / cfg.dt))
    times = cfg.duration - period + torch.arange(n, dtype=torch.float64) * cfg.dt
    d = desired_signals(desired_trajectory(cfg), times)
    true_arm = load_arm(cfg, payload=float(cfg.robot.payload))
    dist = task_disturbance(cfg, times)
    truth = true_arm.inverse_dynamics(d[:, :m], d[:, m:2 * m], d[:, 2 * m:], dist)
    rms = truth.square().mean(0).sqrt()
    # tau_bar: the nominal arm's peak path torque (the AFNC's torque_scale)
    nominal = load_arm(cfg)
    nd = desired_signals(desired_trajectory(cfg), torch.arange(n, dtype=torch.float64) * cfg.dt)
    tau_bar = nominal.inverse_dynamics(nd[:, :m], nd[:, m:2 * m], nd[:, 2 * m:]).abs().amax(0)
    norm = float(tau_bar.norm())
    unit = [float(t) * math.sqrt(m) / norm for t in tau_bar]
    out = {"samples": len(xs), "m": m}
    for name in VARIANTS:
        if name == "one network":
            net, sec, s = replay(base, r, xs, ts, None, list(range(m)))
            same = (net.num_rules == ctrl.model.num_rules
                    and torch.equal(net.weight.detach(), ctrl.model.weight.detach())
                    and torch.equal(net.centers.detach(), ctrl.model.centers.detach()))
            if not same:
                raise RuntimeError("the default learner's replay does not end in the closed loop's model")
            parts, rules = [(net, s, list(range(m)))], net.num_rules
        elif name == "one network, per-joint units":
            net, sec, s = replay(base, r, xs, ts, unit, list(range(m)))
            parts, rules = [(net, s, list(range(m)))], net.num_rules
        else:
            parts, rules, sec = [], 0, 0.0
            for j in range(m):
                share = float(tau_bar[j]) / norm if name == "one network per joint" else 1.0
                cj = dataclasses.replace(base, e_max=base.e_max * share, e_min=base.e_min * share)
                net, sj, s = replay(cj, r, xs, ts, None, [j])
                parts.append((net, s, [j]))
                rules += net.num_rules
                sec += sj
        err = _predict(parts, d) - truth
        pct = (err.square().mean(0).sqrt() / rms * 100.0).tolist()
        out[name] = {"worse_joint_pct": max(pct), "median_joint_pct": statistics.median(pct),
                     "joint_pct": pct, "rules": rules, "us_per_sample": sec / max(1, len(xs)) * 1e6}
    return out


def task_disturbance(cfg, times: torch.Tensor) -> torch.Tensor:
    """The task's tau_d(t) (T, m), as ``experiment.build`` gives it to the plant."""
    d = cfg.disturbance
    return Disturbance(d.amplitude, d.frequency, scale=d.scale)(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", default="panda,ur5,so101")
    p.add_argument("--n", type=int, default=8, help="family tasks per robot")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/learner_dimension.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for robot in args.robots.split(","):
        base = robot_config(robot)
        tasks = draw_tasks(robot_family(base), args.n, args.seed)
        per = [measure_task(task_config(base, t)) for t in tasks]
        for name in VARIANTS:
            vals = [t[name] for t in per]
            rows.append({"robot": robot, "dof": per[0]["m"], "variant": name,
                         "worse_joint_pct_median": statistics.median(v["worse_joint_pct"] for v in vals),
                         "worse_joint_pct_max": max(v["worse_joint_pct"] for v in vals),
                         "median_joint_pct_median": statistics.median(v["median_joint_pct"] for v in vals),
                         "rules_median": statistics.median(v["rules"] for v in vals),
                         "rules_max": max(v["rules"] for v in vals),
                         "us_per_sample_median": statistics.median(v["us_per_sample"] for v in vals),
                         "tasks": vals})
    head = (f"{'robot':6s} {'variant':38s} {'worse joint % (med / max)':>26s} {'median joint %':>15s} "
            f"{'rules (med / max)':>18s} {'us/sample':>10s}")
    print(head)
    for r in rows:
        print(f"{r['robot']:6s} {r['variant']:38s} {r['worse_joint_pct_median']:12.2f} / "
              f"{r['worse_joint_pct_max']:9.2f} {r['median_joint_pct_median']:15.2f} "
              f"{r['rules_median']:9g} / {r['rules_max']:6d} {r['us_per_sample_median']:10.1f}")
    jsonio.write_json(args.out, {"machine": platform.processor() or platform.machine(), "n": args.n,
                                 "seed": args.seed, "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
