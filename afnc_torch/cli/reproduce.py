"""``afnc reproduce``: the paper's section 5 (two-link arm, ellipse, disturbances) in one command.

Writes ``<logdir>/reproduce/<timestamp>[_<tag>]/``: TensorBoard events (q, q_d, errors, torques, rules,
weight norms, bounds and their ratio, case counts, the network's parameters as histograms at structure
changes, the config as text, figures, HParams), the PNG figures of Figs. 4-7, ``config.json`` (standard
JSON, reusable with ``--config``) and ``summary.json``. The settings are checked (and the plant and the
controller built once) before the directory is created; a run that fails midway is removed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from .. import jsonio
from ..sensing import sensing_preset
from ..sim.experiment import PRESETS, WARM_START, ReproduceConfig, apply_override, build, robot_config, run
from ._common import read_json, removing_on_failure, run_dir

__all__ = ["add_parser", "run_command", "load_config", "load_init", "summarize"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "reproduce",
        help="the paper's simulation (sec. 5): AFNC on the two-link arm",
        description="Run the AFNC on the paper's two-link arm task and write TensorBoard logs, Figs. 4-7, "
        "config.json and summary.json under LOGDIR/reproduce/<timestamp>/. Under the defaults the adaptive "
        "law (17) is inert: W(0) is re-taken from the learner at every learner sample, which would overwrite "
        "each law step, so a block with a sample skips it (afnc.adapt=false gives the same run); what "
        "holds then is the projection bound (trivially) and the PD envelope of the model gate and the "
        "supervisor. --preset paper is the reading in which the law acts (docs/sensing.md). The learner "
        "reads no acceleration from the plant (afnc.acceleration=filtered; 'plant' is the paper's "
        "idealisation).",
    )
    add_common_arguments(p)
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="warm start: an exported G-FNN (models/NAME, from afnc train-inverse) as W(0) "
                   "and its rules, or a resume file (.pt, the learner's state too); adds the warm-start "
                   "settings (experiment.WARM_START, overridable with --set) unless --config is given")
    p.set_defaults(func=run_command)
    return p


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=None, help="seconds to simulate (default 10)")
    p.add_argument("--dt", type=float, default=None, help="control and integration step (default 0.001)")
    p.add_argument("--logdir", default="runs", help="root of the run directories (default runs)")
    p.add_argument("--seed", type=int, default=None, help="torch seed (default 0)")
    p.add_argument("--config", default=None, help="a config.json written by an earlier run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config field, e.g. plant.me=3 or afnc.kappa=300 (repeatable)")
    p.add_argument("--tag", default="", help="suffix of the run directory name")
    add_robot_arguments(p)
    add_sensing_arguments(p)


def add_robot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default=None, metavar="NAME|PATH.urdf",
                   help="run the paper's experiment on another arm: a shipped robot (afnc robots: panda, "
                   "ur5, so101) or a URDF file; the path, disturbance, payload, gains and learner scales "
                   "follow from the arm by the rules of docs/robots.md (default: the paper's two-link arm)")
    p.add_argument("--base", default=None, help="with --robot: the chain's base link")
    p.add_argument("--tip", default=None, help="with --robot: the chain's tip link")
    p.add_argument("--plant", default=None, choices=("torch", "mujoco"),
                   help="with --robot: what steps the arm: torch (SerialArm, default) or mujoco (MuJoCo's "
                   "RK4 on the same URDF; needs afnc-torch[mujoco]); the controller's model stays the torch "
                   "one")


def add_sensing_arguments(p: argparse.ArgumentParser) -> None:
    """--sensing and --preset (reproduce, tasks, compare, tune share them)."""
    from ..sensing import SENSING_PRESETS
    from ..sim.experiment import PRESETS

    p.add_argument("--sensing", default=None, choices=sorted(SENSING_PRESETS),
                   help="what the controller measures (afnc_torch.sensing): ideal (the true state, the "
                   "default), realistic (17-bit encoders, sigma_q 1e-4 rad, a velocity sensor with 0.01 "
                   "rad/s white noise, glitch rejection) or noisy10 (x10 the noise); the plant and the "
                   "metrics use the true state. Applied before --set (sensing.*)")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="named controller settings applied before --set: paper (the paper's reading: "
                   "samples at the measured state, W(0) on structure change, the adaptive law (17) "
                   "acting between them; under the defaults the law is inert, see docs/sensing.md)")


def load_config(args) -> ReproduceConfig:
    """The config from --config (or --robot: :func:`~afnc_torch.sim.experiment.robot_config`), then
    --plant, --duration/--dt/--seed, then (with --init and no --config) the warm-start settings
    ``experiment.WARM_START``, then --preset, then --sensing (the measurement model, its seed kept),
    then every --set (in order)."""
    robot = getattr(args, "robot", None)
    if robot is None and (getattr(args, "base", None) or getattr(args, "tip", None)):
        raise ValueError("--base and --tip need --robot")
    if args.config:
        cfg = ReproduceConfig.from_dict(read_json(args.config))
        if robot is not None:
            raise ValueError("--robot and --config exclude each other (a config.json holds its robot)")
    elif robot is not None:
        cfg = robot_config(robot, getattr(args, "base", None), getattr(args, "tip", None))
    else:
        cfg = ReproduceConfig()
    if getattr(args, "plant", None) is not None:
        cfg = apply_override(cfg, f"robot.engine={args.plant}")
    for name in ("duration", "dt", "seed"):
        v = getattr(args, name)
        if v is not None:
            cfg = apply_override(cfg, f"{name}={json.dumps(v)}")
    if getattr(args, "init", None) and not args.config:  # a config.json of a warm run already holds them
        for s in WARM_START:
            cfg = apply_override(cfg, s)
        if cfg.robot.name is not None:  # WARM_START's e_min is in the two-link arm's N m: the robot's units
            from ..sim.experiment import DEFAULT_GFNN

            ratio = float(cfg.afnc.gfnn["e_max"]) / DEFAULT_GFNN["e_max"]
            cfg = apply_override(cfg, f"afnc.gfnn.e_min={float(cfg.afnc.gfnn['e_min']) * ratio!r}")
    preset = getattr(args, "preset", None)
    if preset is not None:
        for s in PRESETS[preset]:
            cfg = apply_override(cfg, s)
    sensing = getattr(args, "sensing", None)
    if sensing is not None:
        cfg = dataclasses.replace(cfg, sensing=sensing_preset(sensing, seed=cfg.sensing.seed))
    for s in args.set:
        cfg = apply_override(cfg, s)
    return cfg


def load_init(path) -> tuple:
    """(model, learner_state) for ``--init`` (:func:`afnc_torch.checkpoints.load_init`)."""
    from ..checkpoints import load_init as load_init

    return load_init(path)


def summarize(rec, ctrl, wall: float) -> dict:
    """summary.json content: per-trial RMSE per joint, final rule count, max ||w_i||/bound, wall time; for
    the AFNC also the filtered reading's window, the learner's error floor and the e_min it ran with."""
    rmse = rec.trial_rmse[:, 0]
    # q2 starts 100 % off (e2(0) = q_d2(0) = 0.7 rad): overshoot = how far q2 passes q_d2 in trial 1,
    # i.e. the largest error of the opposite sign to e2(0) before the end of the first trial
    step = float(rec.times[1] - rec.times[0]) if rec.steps > 1 else 1.0
    per = max(1, int(round(rec.trial_length / step)))
    e2 = rec.error[:per, 0, 1]
    sign = 1.0 if float(e2[0]) >= 0 else -1.0
    overshoot = float((-sign * e2).clamp_min(0).max()) if e2.numel() else 0.0
    out = {
        "controller": getattr(ctrl, "name", type(ctrl).__name__),
        "trial_rmse": {f"q{j + 1}": rmse[:, j].tolist() for j in range(rmse.shape[1])},
        "trial_max_error": {f"q{j + 1}": rec.trial_max[:, 0, j].tolist() for j in range(rmse.shape[1])},
        "final_rules": int(rec.rules[-1]) if rec.rules.numel() else 0,
        "max_rules": int(rec.rules.max()) if rec.rules.numel() else 0,
        "max_norm_over_bound": rec.max_norm_ratio() if rec.w_norm.numel() else None,
        "q2_overshoot_trial1_rad": overshoot,
        "parameters": ctrl.num_parameters(),
        "control_effort_rms": rec.torque[:, 0].square().mean(0).sqrt().tolist(),
        "diverged_at": rec.diverged_at,
        "steps": rec.steps,
        "loop_wall_time_s": rec.wall_time,
        "wall_time_s": wall,
    }
    if "law_cases" in rec.info:
        from ..adaptive import CASE_NAMES

        lc = rec.info["law_cases"]
        out["law_cases"] = {name: lc[i].tolist() for i, name in enumerate(CASE_NAMES)}
    if "learner_cases" in rec.info:
        out["learner_cases"] = rec.info["learner_cases"]
        out["w0_syncs"] = rec.info["syncs"]
    if hasattr(ctrl, "noise_floor"):  # what the AFNC took from its sensor (control/sensor_rules.py)
        out["filter_steps"] = ctrl.filter_steps
        out["noise_floor"] = ctrl.noise_floor
        out["learner_e_min"] = ctrl.learner.config.e_min
    if "memory_shortened" in rec.info:  # samples with the learner's memory shortened (learning_rules.py)
        out["memory_shortened_samples"] = rec.info["memory_shortened"]
    return out


def run_command(args) -> int:
    from .. import viz

    cfg = load_config(args)
    t0 = time.perf_counter()
    model = learner_state = None
    if getattr(args, "init", None):
        model, learner_state = load_init(args.init)
    # everything that can be refused is refused before the run directory exists: the config (validated
    # by load_config), the files, and what building the plant and the controller checks (plant
    # parameters, the law's settings, a warm start that does not fit)
    build(cfg, model=model, learner_state=learner_state)
    out = run_dir(args.logdir, "reproduce", args.tag)
    with removing_on_failure(out):
        jsonio.write_json(out / "config.json", cfg.to_dict())
        snaps = viz.StructureSnapshots(dt=cfg.dt)
        with viz.progress(total=int(round(cfg.duration / cfg.dt)), desc="reproduce") as bar:
            rec, ctrl = run(cfg, callback=snaps.chain(bar.callback), model=model, learner_state=learner_state,
                            on_build=snaps.watch_controller, callback_every=cfg.afnc.update_every)
        snaps.final(rec.steps)
        wall = time.perf_counter() - t0
        summary = summarize(rec, ctrl, wall)
        summary["init"] = getattr(args, "init", None)
        viz.write_reproduction(out, cfg, rec, ctrl, summary, snapshots=snaps)
        summary["wall_time_s"] = time.perf_counter() - t0
        jsonio.write_json(out / "summary.json", summary)
    r = summary["trial_rmse"]
    print(f"wrote {out}")
    print("trial  " + " ".join(f"{i + 1:>7d}" for i in range(len(r["q1"]))))
    for j, rows in r.items():
        print(f"{j:<2} rms " + " ".join(f"{v:7.4f}" for v in rows))
    ratio = summary["max_norm_over_bound"]
    ratio_text = "n/a" if ratio is None else f"{ratio:.4f}"
    print(f"rules: final {summary['final_rules']}, max {summary['max_rules']}; "
          f"max ||w_i||/bound {ratio_text}; wall {summary['wall_time_s']:.1f} s")
    if rec.diverged_at is not None:
        print(f"warning: the state became non-finite or exceeded 1e6 at t = {rec.diverged_at:.3f} s")
    return 0
