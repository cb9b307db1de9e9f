"""Closed-loop wall time per 1 ms control step (learner + law + controller + plant), and ``afnc reproduce``.

    python benchmarks/closed_loop.py [--duration 3] [--threads 1] [--skip-reproduce] [--out FILE.json]

Rows, each the same ``simulate`` harness on the paper's task (dt = 1 ms, float64, one arm):
``plant only`` (the arm's RK4 step with a constant torque, the baseline measured in the same process),
``plant only, float step`` (the single-arm float kernel ``simulate`` uses), ``pd`` (PD-like term +
plant), ``pd_exact_ff``, ``rbf_grid`` (25 rules, the law every 10 steps),
``afnc, law only`` (warm network from the desired path, learning off), ``afnc`` (the default: learner
and law every 10 steps, controller and plant every step; since issue 20 the learner's target is the
"filtered" reading, no q'' from the plant), ``afnc, plant q''`` (the default before issue 20),
``afnc (default), --sensing realistic`` and ``afnc, plant q'', --sensing realistic`` (the measurement
model of issue 20 at every step; its target: >= 25x real time), ``afnc --init two_link_inverse`` (the shipped
offline model as W(0) with ``experiment.WARM_START``), the same through the tensor path
(``simulate(float_path=False)``, the baseline of the float path), ``afnc, learner every 50 steps`` and
the Panda rows of issue 22 (``experiment.robot_config("panda")``: pd_exact_ff, the AFNC, the AFNC on the
MuJoCo plant; ``--only panda`` runs these alone).
``cpu us`` is the process CPU time per step (steadier than wall time on a shared machine). The
target of issue 5 is >= 10x faster than real time, i.e. <= 100 us per control step; ``x real time`` is
1 ms / (time per step). The last row times ``afnc reproduce --duration 10`` end to end (simulation,
TensorBoard, figures; target <= 30 s).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from afnc_torch import jsonio
from afnc_torch.checkpoints import load_model
from afnc_torch.sensing import sensing_preset
from afnc_torch.sim.experiment import (
    WARM_START,
    ReproduceConfig,
    apply_override,
    build,
    robot_config,
    run_models,
)
from afnc_torch.sim.simulate import simulate


def _plant_only(duration: float, dt: float) -> float:
    cfg = ReproduceConfig()
    plant, _, _ = build(cfg, "pd")
    state = torch.zeros(1, 4, dtype=torch.float64)
    tau = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    n = int(round(duration / dt))
    t0 = time.perf_counter()
    for k in range(n):
        state = plant.step(state, tau, k * dt, dt)
    return (time.perf_counter() - t0) / n


def _plant_only_float(duration: float, dt: float) -> float:
    cfg = ReproduceConfig()
    plant, _, _ = build(cfg, "pd")
    step, _ = plant.float_functions()
    x, u = [0.0, 0.0, 0.0, 0.0], [1.0, 0.5]
    n = int(round(duration / dt))
    t0 = time.perf_counter()
    for k in range(n):
        x = step(x, u, k * dt, dt)
    return (time.perf_counter() - t0) / n


def _loop(name: str, sets: list[str], duration: float, model=None, float_path=None,
          sensing: str | None = None, robot: str | None = None) -> tuple[float, dict]:
    cfg = ReproduceConfig() if robot is None else robot_config(robot)
    for s in sets + [f"duration={duration}"]:
        cfg = apply_override(cfg, s)
    if sensing is not None:
        cfg.sensing = sensing_preset(sensing)
    plant, traj, ctrl = build(cfg, name, model=model)
    meas, act, events = run_models(cfg, plant)
    c0 = time.process_time()
    # the configured initial state, as experiment.run starts it (a robot starts at rest on its nominal pose;
    # without it simulate starts at q = 0, far from a robot's path, and the supervisor trips at t = 0)
    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, float_path=float_path, measurement=meas,
                   actuator=act, plant_events=events, initial_state=x0, trial_length=cfg.trial_length)
    cpu = time.process_time() - c0
    info = {"steps": rec.steps, "final_rules": int(rec.rules[-1]) if rec.rules.numel() else 0,
            "cpu_us_per_step": cpu / rec.steps * 1e6,
            "trial_rmse_last": rec.trial_rmse[-1, 0].tolist()}
    guard = getattr(ctrl, "guard", None)
    info["supervisor_trip_time"] = None if guard is None else guard.trip_time  # a tripped loop is PD alone
    if hasattr(ctrl, "learner"):
        info["learner_samples"] = ctrl.learner.num_seen
        info["learner_cases"] = dict(ctrl.learner_cases)
    return rec.wall_time / rec.steps, info


def _warm_model():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))
    from path_model import path_model

    return path_model(ReproduceConfig())[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds per row")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--skip-reproduce", action="store_true")
    p.add_argument("--out", default="benchmarks/results/closed_loop.json")
    p.add_argument("--only", default=None, metavar="TEXT",
                   help="only the controller rows whose name contains TEXT (several: A|B), and the plants")
    p.add_argument("--repeat", type=int, default=1, help="run the rows this many times, alternated")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    dt = 1e-3
    rows = []
    base = _plant_only(args.duration, dt)
    rows.append({"name": "plant only (baseline, tensor step)", "us_per_step": base * 1e6})
    rows.append({"name": "plant only, float step", "us_per_step": _plant_only_float(args.duration, dt) * 1e6})
    # each controller through simulate's default (the single-plant float path), and the AFNC once more
    # through the tensor path (float_path=False): the same arithmetic, the baseline of the float path
    table = (
        ("pd", "pd", [], None, None),
        ("pd_exact_ff", "pd_exact_ff", [], None, None),
        ("rbf_grid", "rbf_grid", [], None, None),
        ("afnc, law only (warm, learn off)", "afnc", ["afnc.learn=false"], "warm", None),
        ("afnc (default)", "afnc", [], None, None),
        ("afnc --init two_link_inverse", "afnc", list(WARM_START), "shipped", None),
        ("afnc (default), tensor path", "afnc", [], None, False),
        ("afnc, issue 11 first pass's learner", "afnc", ["afnc.sample_at=actual", "afnc.model_gate=false",
                                                         "afnc.gfnn.forgetting=0.99",
                                                         "afnc.gfnn.refit_weights=uniform"], None, None),
        ("afnc, learner every 50 steps", "afnc", ["afnc.learn_every=50"], None, None),
        # issue 20: the default learner target ("filtered") against the plant's q'' (the default before),
        # and both under --sensing realistic (the measurement model at every step)
        ("afnc, plant q'' (default before issue 20)", "afnc", ["afnc.acceleration=plant"], None, None),
        ("afnc (default), --sensing realistic", "afnc", ["sensing=realistic"], None, None),
        ("afnc, plant q'', --sensing realistic", "afnc", ["afnc.acceleration=plant", "sensing=realistic"],
         None, None),
        # issue 22: the Panda (m = 7) under robot_config's defaults; the plant RK4 with Pinocchio's ABA
        # (SerialArm's float path), or MuJoCo's RK4 (--plant mujoco)
        ("panda: pd_exact_ff", "pd_exact_ff", [], None, "panda"),
        ("panda: afnc (default)", "afnc", [], None, "panda"),
        ("panda: afnc (default), mujoco plant", "afnc", ["robot.engine=mujoco"], None, "panda"),
    )
    table = [r for r in table if args.only is None or any(o in r[0] for o in args.only.split("|"))]
    for _ in range(args.repeat):
        for name, ctrl, sets, model, fp in table:
            m = _warm_model() if model == "warm" else None
            if model == "shipped":  # the shipped offline model as W(0), with the warm-start settings
                m = load_model("two_link_inverse", dtype=torch.float64)[0]
            sensing = next((s.split("=", 1)[1] for s in sets if s.startswith("sensing=")), None)
            sets = [s for s in sets if not s.startswith("sensing=")]
            robot = fp if isinstance(fp, str) else None
            per, info = _loop(ctrl, sets, args.duration, model=m, float_path=None if robot else fp,
                              sensing=sensing, robot=robot)
            rows.append({"name": name, "us_per_step": per * 1e6, **info})
    if not args.skip_reproduce:
        from afnc_torch.cli import main as cli

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            cli(["reproduce", "--duration", "10", "--logdir", tmp])
            rows.append({"name": "afnc reproduce --duration 10 (s, end to end)",
                         "seconds": time.perf_counter() - t0})
    print(f"{'row':44s} {'us/step':>9s} {'cpu us':>7s} {'x real time':>11s} {'x plant':>8s}")
    for r in rows:
        if "us_per_step" in r:
            us = r["us_per_step"]
            cpu = f"{r['cpu_us_per_step']:7.1f}" if "cpu_us_per_step" in r else f"{'-':>7s}"
            print(f"{r['name']:44s} {us:9.1f} {cpu} {1000.0 / us:11.1f} {us / rows[0]['us_per_step']:8.2f}")
        else:
            print(f"{r['name']:44s} {r['seconds']:9.2f} s")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"torch": torch.__version__, "threads": args.threads, "machine": platform.machine(),
            "cpus": os.cpu_count(), "load": os.getloadavg(), "duration": args.duration}
    jsonio.write_json(out, {"meta": meta, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
