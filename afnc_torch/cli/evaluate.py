"""`afnc evaluate`: a frozen-structure AFNC over B plants at once, per-plant per-trial RMSE summarised.

Each plant draws its payload mass m_e in 1-4 kg, delta_e in 0-60 degrees and a disturbance amplitude of
0-150% of the paper's; all follow the paper's ellipse from rest under the AFNC of eq. (11) with the
trained model's rules (frozen) and W(0), one W per plant adapted by the law (17). The controller's
settings (gains, nominal G_hat, kappa, margin, PD reading, update_every) are those of ``afnc reproduce``
(its default config, ``--config`` and ``--set``), with structure learning off. Prints a quantile
table, the share of plants that meet 0.05 rad in every trial from trial 3 on, and writes summary.json and
a TensorBoard run (histograms of the per-plant RMSE, the config as text) under
``<logdir>/evaluate/<timestamp>[_<tag>]/``. With fewer trials than ``--from-trial`` the share does not
exist: the command says so (summary.json: ``"share_meeting": null``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from .. import jsonio
from ._common import removing_on_failure, run_dir
from .reproduce import add_robot_arguments


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="frozen-structure AFNC over B plants with random payloads and disturbances",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--arms", type=int, default=1024, help="plants evaluated at once (default 1024)")
    p.add_argument("--model", default=None,
                   help="exported model stem (default models/two_link_inverse; with --robot it must be "
                   "given: a model of that robot from afnc train-inverse --robot); 'none' for no rules (PD)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds (default 10: ten trials)")
    p.add_argument("--dt", type=float, default=1e-3, help="control and integration step (default 1e-3)")
    p.add_argument("--seed", type=int, default=0, help="population draw (default 0)")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--group", type=int, default=16384,
                   help="plants simulated together (memory and cache; default 16384)")
    p.add_argument("--config", default=None,
                   help="a reproduce config.json: its gains, nominal G_hat and afnc settings are used")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a reproduce config field, e.g. afnc.kappa=300 (repeatable)")
    p.add_argument("--no-adapt", action="store_true", help="adaptive law off (the trained model alone)")
    p.add_argument("--threshold", type=float, default=0.05, help="RMSE target in rad (default 0.05)")
    p.add_argument("--from-trial", type=int, default=3, help="first trial that must meet it (default 3)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: on a busy 2-core machine two threads stall each small "
                   "matrix product for a scheduler slice)")
    p.add_argument("--compile", action="store_true",
                   help="compile the law kernel's per-column arithmetic (torch.compile)")
    add_robot_arguments(p)
    p.add_argument("--payload", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="with --robot: the tip payload range, kg (default 0 to the robot's rated payload, "
                   "the task families' range; the two-link arm's m_e and delta_e do not apply)")
    p.add_argument("--disturbance", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="with --robot: the factor range on the robot's tau_d (default 0 to 1.5)")
    p.add_argument("--logdir", default="runs", help="TensorBoard root (default runs)")
    p.add_argument("--tag", default="", help="suffix of the run directory name")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from ..checkpoints import load_model
    from ..network.gfnn import GFNN
    from ..sim.evaluate import PopulationConfig, evaluate_population, summarize

    if args.arms < 1 or args.duration <= 0 or args.dt <= 0 or args.from_trial < 1:
        raise ValueError("--arms, --duration, --dt and --from-trial must be positive")
    if args.threads < 1:
        raise ValueError("--threads must be >= 1")
    robot = getattr(args, "robot", None)
    if robot is None and (args.payload is not None or args.disturbance is not None):
        raise ValueError("--payload and --disturbance need --robot (the two-link population is fixed)")
    if robot is not None and args.model is None:
        raise ValueError("--robot needs --model: a model of that robot (afnc train-inverse --robot) or "
                         "'none'")
    if args.model is None:
        args.model = "models/two_link_inverse"
    torch.set_num_threads(args.threads)
    rcfg, G_hat = _controller_settings(args)  # a bad robot name fails here, before any file is read
    if rcfg.robot.engine != "torch":
        raise ValueError("afnc evaluate --robot steps the arms with SerialArm (batched): --plant mujoco is "
                         "not supported here")
    m = len(rcfg.trajectory.amplitude) if rcfg.robot.name is not None else 2
    if str(args.model).lower() == "none":
        model, card = GFNN(3 * m, m, dtype=torch.float64), None
    else:
        model, card = load_model(args.model)
    if (model.in_features, model.out_features) != (3 * m, m):
        raise ValueError(f"--model {args.model}: a G-FNN with {model.in_features} inputs and "
                         f"{model.out_features} outputs, the arm needs {3 * m} and {m}")
    ctrl_cfg = dataclasses.replace(rcfg.afnc, learn=False, adapt=rcfg.afnc.adapt and not args.no_adapt)
    if rcfg.robot.name is None:
        pop = PopulationConfig(arms=args.arms, seed=args.seed)
    else:
        from ..sim.evaluate import RobotPopulationConfig
        from ..sim.experiment import rated_payload_of

        pop = RobotPopulationConfig(
            arms=args.arms, seed=args.seed,
            payload_range=tuple(args.payload or (0.0, rated_payload_of(rcfg))),
            disturbance_range=tuple(args.disturbance or (0.0, 1.5)))
    config = {"model": str(args.model), "population": dataclasses.asdict(pop),
              "controller": dataclasses.asdict(ctrl_cfg), "gains": dataclasses.asdict(rcfg.gains),
              "duration": args.duration, "dt": args.dt, "dtype": args.dtype, "group": args.group,
              "threads": torch.get_num_threads(), "compile": args.compile, "G_hat": G_hat.tolist(),
              "threshold": args.threshold, "from_trial": args.from_trial, "adapt": not args.no_adapt}
    if rcfg.robot.name is not None:  # (the two-link run's config.json stays as it was)
        config["robot"] = dataclasses.asdict(rcfg.robot)
    run_path = run_dir(args.logdir, "evaluate", args.tag)
    with removing_on_failure(run_path):
        jsonio.write_json(run_path / "config.json", config)
        bar = tqdm(total=args.arms * int(round(args.duration / args.dt)), desc="arm-steps", unit_scale=True,
                   disable=None, file=sys.stderr, leave=False)
        result = evaluate_population(
            model, pop, config=ctrl_cfg, K2=rcfg.gains.K2, K1=rcfg.gains.K1, G_hat=G_hat,
            duration=args.duration, dt=args.dt,
            dtype=getattr(torch, args.dtype), group=args.group, compile=args.compile,
            callback=lambda d, t: bar.update(d - bar.n),
            robot=None if rcfg.robot.name is None else rcfg,
        )
        bar.close()
        summary = summarize(result, threshold=args.threshold, from_trial=args.from_trial)
        summary.update({"arm_steps_per_s": result.arm_steps_per_s, "wall_time_s": result.wall_time,
                        "rules": model.num_rules, "max_norm_ratio": float(result.max_norm_ratio.max())})
        jsonio.write_json(run_path / "summary.json", summary)
        _log(run_path, result, summary, config)
    _print_table(summary)
    what = f"share of plants with RMSE <= {args.threshold} rad in every trial from trial {args.from_trial}"
    if summary["share_meeting"] is None:
        print(f"{what}: does not exist (the run has {summary['trials']} trial(s); --duration "
              f"{args.duration:g} s, trials of 1 s); {summary['diverged']} of {summary['plants']} diverged")
    else:
        print(f"{what}: {100 * summary['share_meeting']:.1f}% of {summary['plants']} "
              f"({summary['diverged']} diverged)")
    print(f"{result.arm_steps_per_s:.3g} controlled arm-steps/s ({result.wall_time:.1f} s); "
          f"max ||w_i||/bound {summary['max_norm_ratio']:.4f}; run: {run_path}")
    return 0


def _controller_settings(args):
    """The reproduce config (default, ``--config``, ``--set``) and the nominal G_hat it builds."""
    from ..sim.experiment import build
    from .reproduce import load_config

    ns = argparse.Namespace(config=args.config, set=args.set, duration=None, dt=None, seed=None,
                            robot=getattr(args, "robot", None), base=getattr(args, "base", None),
                            tip=getattr(args, "tip", None), plant=getattr(args, "plant", None))
    rcfg = load_config(ns)
    _, _, ctrl = build(rcfg, "pd")  # the same G_hat as afnc reproduce's controller
    return rcfg, ctrl.G_hat


def _print_table(summary) -> None:
    qs = summary["quantiles"]
    head = "".join(f"{f'q{round(100 * q)}':>8}" for q in qs)
    print(f"per-trial RMSE (rad) over plants, quantiles\n{'trial':>5} {'joint':>5}{head}")
    for i, per_joint in enumerate(summary["trial_quantiles"]):
        for j, row in enumerate(per_joint):
            print(f"{i + 1:>5} {j + 1:>5}" + "".join(f"{v:8.4f}" for v in row))


def _log(run_dir, result, summary, config) -> None:
    import torch
    from torch.utils.tensorboard import SummaryWriter

    from ..viz import config_text

    writer = SummaryWriter(str(run_dir))
    writer.add_text("config", config_text(config), 0)
    rmse = result.trial_rmse
    for i in range(rmse.shape[1]):
        for j in range(rmse.shape[2]):
            v = rmse[:, i, j]
            v = v[torch.isfinite(v)]
            if v.numel():
                writer.add_histogram(f"trial_rmse/joint{j + 1}", v, i + 1)
            for q, val in zip(summary["quantiles"], summary["trial_quantiles"][i][j]):
                writer.add_scalar(f"quantiles_joint{j + 1}/q{round(100 * q)}", val, i + 1)
    if summary["share_meeting"] is not None:
        writer.add_scalar("summary/share_meeting", summary["share_meeting"], 0)
    writer.add_scalar("summary/arm_steps_per_s", summary["arm_steps_per_s"], 0)
    writer.close()
