"""`afnc train-inverse`: learn a G-FNN inverse model offline from many simulated arms, export it.

Simulates B arms at once (PD-stabilised; by default each on an ellipse of the task family plus small
random sines, the nominal arm without disturbance: ``offline.default_train_config``), learns the G-FNN
structure over a stream of the data, fits the consequents by least squares over all of it (in chunks),
refines centres, widths and consequents (``afnc_torch.refine``, early stopping on validation arms),
evaluates on held-out arms and the paper's ellipse (RMSE and % of the RMS torque), and writes
``NAME.safetensors`` + ``NAME.json`` (the card) and a resume file
(``checkpoint.pt`` in the run directory). TensorBoard run under ``--logdir/train_inverse/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from .. import jsonio
from ._common import read_json, removing_on_failure, run_dir
from .reproduce import add_robot_arguments


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-inverse",
        help="train a G-FNN inverse model offline from B simulated arms and export it",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--arms", type=int, default=None, help="arms simulated at once (default 512)")
    p.add_argument("--duration", type=float, default=None, help="seconds simulated per arm (default 4)")
    p.add_argument("--logdir", default="runs", help="TensorBoard root (default runs)")
    p.add_argument("--out", default=None,
                   help="export stem: writes OUT.safetensors and OUT.json (default models/two_link_inverse; "
                   "with --robot, models/ROBOT_inverse)")
    p.add_argument("--checkpoint", default=None,
                   help="resume file to write (default RUN_DIR/checkpoint.pt)")
    p.add_argument("--config", default=None,
                   help="a TrainConfig as JSON, or a model card (its 'config' is used); flags override it")
    p.add_argument("--seed", type=int, default=None, help="excitation seed (default 0)")
    p.add_argument("--arm-chunk", type=int, default=None,
                   help="arms simulated at once (a group; bounds the memory, not the data; default 1024)")
    p.add_argument("--structure-samples", type=int, default=None,
                   help="pairs streamed through structure learning (default 2000)")
    p.add_argument("--max-rules", type=int, default=None, help="rule budget of the learner")
    p.add_argument("--disturbance", type=float, default=None,
                   help="paper's tau_d in the training data, as a fraction (default 0: none)")
    p.add_argument("--task-arms", type=float, default=None,
                   help="fraction of arms on an ellipse of the task family plus small random sines "
                        "(default 1; 0: "
                        "random sums of sines over the whole box)")
    p.add_argument("--task-perturbation", type=float, default=None,
                   help="those arms' perturbation, relative to the bounds (default 0.1)")
    p.add_argument("--task-amplitude", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                   help="the task arms' ellipse amplitudes: the paper's times U[LO, HI] per arm and joint "
                        "(default 0.6 1.2, the task family's; 1 1: the paper's ellipse)")
    p.add_argument("--disturbance-arms", choices=["all", "task"], default=None,
                   help="arms that feel the disturbance: all (default) or the task arms only")
    p.add_argument("--finetune", choices=["none", "weights", "all"], default=None,
                   help="gradient fine-tune of the consequents or of everything, for comparison "
                        "(default none)")
    p.add_argument("--finetune-epochs", type=int, default=None, help="fine-tune passes over the data")
    p.add_argument("--export-finetuned", action="store_true",
                   help="also export the fine-tuned model as OUT_gd.safetensors/.json")
    p.add_argument("--refine", type=int, metavar="EPOCHS", default=None,
                   help="after the least squares, refine the exported model for up to EPOCHS epochs "
                        "(afnc_torch.refine, streamed; early stopping on the config's validation data; "
                        "default 60, 0: least squares alone)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing export at OUT (default: refuse, before any work)")
    p.add_argument("--tag", default="", help="suffix of the run directory name")
    add_robot_arguments(p)  # (--plant is refused: the data are the nominal arm's inverse dynamics)
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace):
    from ..checkpoints import MODEL_KIND
    from ..offline.training import ExcitationConfig, FineTuneConfig, TrainConfig, default_train_config

    base: dict = {}
    if args.config:
        base = read_json(args.config)
        if isinstance(base, dict) and base.get("format") == MODEL_KIND:  # a model card: its config
            base = base.get("config") or {}
        if not isinstance(base, dict):
            raise ValueError(f"{args.config}: a TrainConfig must be a JSON object")
    cfg = TrainConfig(**base) if args.config else default_train_config()
    exc = dataclasses.asdict(cfg.excitation)
    shared = {"disturbance": args.disturbance, "task_arms": args.task_arms,
              "task_perturbation": args.task_perturbation, "disturbance_arms": args.disturbance_arms,
              "task_amplitude": None if args.task_amplitude is None else tuple(args.task_amplitude),
              "arm_chunk": args.arm_chunk}
    shared = {k: v for k, v in shared.items() if v is not None}
    for key, value in (("arms", args.arms), ("duration", args.duration), ("seed", args.seed)):
        if value is not None:
            exc[key] = value
    cfg.excitation = ExcitationConfig(**{**exc, **shared})
    cfg.heldout = ExcitationConfig(**{**dataclasses.asdict(cfg.heldout), **shared})
    cfg.validation = ExcitationConfig(**{**dataclasses.asdict(cfg.validation), **shared})
    if args.refine is not None:
        cfg.refine = {**(cfg.refine or {}), "epochs": args.refine}
    if args.structure_samples is not None:
        cfg.structure_samples = args.structure_samples
    if args.max_rules is not None:
        cfg.gfnn = {**(cfg.gfnn or {}), "max_rules": args.max_rules}
    if args.finetune == "none":
        cfg.finetune = None
    elif args.finetune is not None or args.finetune_epochs is not None:
        ft = dataclasses.asdict(cfg.finetune) if cfg.finetune is not None else {}
        if args.finetune is not None:
            ft["params"] = args.finetune
        if args.finetune_epochs is not None:
            ft["epochs"] = args.finetune_epochs
        cfg.finetune = FineTuneConfig(**ft)
    cfg.__post_init__()  # validate the edited config
    return cfg


def _data_description(cfg) -> dict:
    exc = cfg.excitation
    return {
        "plant": "TwoLinkArm, paper's parameters (models/two_link.urdf)",
        "inputs": ["q1", "q2", "qd1", "qd2", "qdd1", "qdd2"],
        "outputs": ["tau1", "tau2"],
        "units": {"inputs": ["rad", "rad", "rad/s", "rad/s", "rad/s^2", "rad/s^2"], "outputs": "N m"},
        "excitation": "random sums of sines within the position, velocity and acceleration bounds, "
                      + ("PD + computed-torque feedforward" if exc.feedforward else "PD alone"),
        "disturbance": exc.disturbance,
        "task_arms": exc.task_arms,
        "task_perturbation": exc.task_perturbation,
        "disturbance_arms": exc.disturbance_arms,
        "arms": exc.arms,
        "seconds_per_arm": exc.duration,
        "samples": exc.num_samples,
        "heldout": {"arms": cfg.heldout.arms, "seconds_per_arm": cfg.heldout.duration,
                    "seed": cfg.heldout.seed},
    }


def _refuse_overwrite(args: argparse.Namespace) -> None:
    """Refuse, before any work, to replace an existing export (OUT and, with --export-finetuned, OUT_gd)
    unless --force."""
    from ..checkpoints import model_paths

    if args.force:
        return
    stems = [str(args.out)] + ([str(args.out) + "_gd"] if args.export_finetuned else [])
    existing = [str(p) for stem in stems for p in model_paths(stem) if p.exists()]
    if existing:
        raise ValueError(f"{', '.join(existing)} exist(s): pass --force to replace the export, or choose "
                         "another --out")


def _fixed_mmap_threshold(threshold: int = 128 * 1024) -> bool:
    """On glibc, fix malloc's mmap threshold (as MALLOC_MMAP_THRESHOLD_ does), so that the streamed
    chunks' large, short-lived buffers go back to the system when freed. glibc otherwise raises the
    threshold after the first frees and serves them from the heap, whose fragments made the peak RSS creep
    with the number of chunks (1.15 GB at 65536 arms x 1 s instead of ~0.5 GB; measured, see
    benchmarks/README.md). Returns whether it was set (False off glibc: nothing changes)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, threshold))  # M_MMAP_THRESHOLD = -3 (malloc.h)
    except (OSError, AttributeError):
        return False


def rmse_table(rows) -> list[str]:
    """The printed table of the stages' RMSE: ``rows`` of (label, metrics with ``train_rmse``,
    ``heldout_rmse``, ``ellipse_rmse``, m floats each); every column as wide as its widest entry and two
    spaces from the next, so that m joints' values never run together."""
    f = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
    cells = [[label] + [f(d[k]) for k in ("train_rmse", "heldout_rmse", "ellipse_rmse")] for label, d in rows]
    head = ["model", "train RMSE (Nm)", "held-out RMSE", "ellipse RMSE"]
    width = [max(len(r[i]) for r in cells + [head]) for i in range(4)]
    return [f"{r[0]:<{width[0]}}" + "".join(f"  {c:>{w}}" for c, w in zip(r[1:], width[1:]))
            for r in [head] + cells]


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..checkpoints import export_model, save_checkpoint
    from ..offline.training import train_inverse

    robot = _robot(args)
    if args.out is None:
        args.out = "models/two_link_inverse" if robot is None else f"models/{_robot_stem(robot)}_inverse"
    cfg = build_config(args)
    _refuse_overwrite(args)
    _fixed_mmap_threshold()
    run_path = run_dir(args.logdir, "train_inverse", args.tag)
    with removing_on_failure(run_path):
        st, card_path, ckpt, m = _train(args, cfg, run_path, train_inverse, save_checkpoint, export_model,
                                        tqdm, robot)
    ls = m["least_squares"]
    print(f"rules {m['rules']}, {m['train_samples']} training pairs")
    rows = [("least squares", ls)]
    if "refine" in m:
        rows.append((f"refined ({m['refine']['best_epoch']} ep)", m["refine"]))
    if "finetune" in m:
        rows.append((f"GD ({m['finetune']['params']})", m["finetune"]))
    for line in rmse_table(rows):
        print(line)
    ex = m["exported"]
    pct = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
    print(f"exported ({ex['stage']}): held-out {pct(ex['heldout_percent'])} %, ellipse "
          f"{pct(ex['ellipse_percent'])} % of the RMS torque per joint")
    print(f"wrote {st} ({st.stat().st_size} bytes), {card_path}, {ckpt}; TensorBoard: {run_path}")
    return 0


def _robot(args):
    """The robot config of --robot (``experiment.robot_config``), or None (the two-link arm)."""
    if getattr(args, "robot", None) is None:
        if args.base or args.tip or args.plant:
            raise ValueError("--base, --tip and --plant need --robot")
        return None
    if args.plant not in (None, "torch"):
        raise ValueError("train-inverse --robot takes no --plant: the data are the nominal (URDF) arm's "
                         "inverse dynamics")
    from ..sim.experiment import robot_config

    return robot_config(args.robot, args.base, args.tip)


def _robot_stem(robot) -> str:
    return Path(robot.robot.name).stem if robot.robot.name.endswith(".urdf") else robot.robot.name


def _robot_data_description(cfg, robot) -> dict:
    from ..sim.experiment import nominal_payload_of

    exc = cfg.excitation
    m = len(robot.trajectory.amplitude)
    names = [f"{k}{j + 1}" for k in ("q", "qd", "qdd") for j in range(m)]
    return {
        "plant": f"SerialArm {robot.robot.name} (base {robot.robot.base}, tip {robot.robot.tip}), the "
                 f"AFNC's nominal arm: the URDF's with {nominal_payload_of(robot)!r} kg at the tip (its "
                 "nominal payload), no disturbance",
        "payload": nominal_payload_of(robot),
        "robot": dataclasses.asdict(robot.robot),
        "inputs": names,
        "outputs": [f"tau{j + 1}" for j in range(m)],
        "units": {"inputs": ["rad"] * m + ["rad/s"] * m + ["rad/s^2"] * m, "outputs": "N m"},
        "excitation": "the robot's family paths (amplitudes x U[task_amplitude] per joint, 0.5-1.5 Hz) plus "
                      "random sines within task_perturbation of the path's peaks; the torque is the "
                      "nominal arm's inverse dynamics there (offline.robot_excitation_chunks)",
        "path": {"pose": robot.robot.nominal_pose, "amplitude": robot.trajectory.amplitude,
                 "frequency": robot.trajectory.frequency},
        "task_amplitude": list(exc.task_amplitude),
        "task_perturbation": exc.task_perturbation,
        "arms": exc.arms,
        "seconds_per_arm": exc.duration,
        "samples": exc.num_samples,
        "heldout": {"arms": cfg.heldout.arms, "seconds_per_arm": cfg.heldout.duration,
                    "seed": cfg.heldout.seed},
    }


def _train(args, cfg, run_path, train_inverse, save_checkpoint, export_model, tqdm, robot=None):
    """Train, log, save and export into ``run_path``; (weights path, card path, checkpoint, metrics)."""
    jsonio.write_json(run_path / "config.json", dataclasses.asdict(cfg))
    from torch.utils.tensorboard import SummaryWriter

    from ..viz import StructureSnapshots, config_text

    writer = SummaryWriter(str(run_path))
    writer.add_text("config", config_text(dataclasses.asdict(cfg)), 0)
    bars: dict = {}

    def callback(stage, done, total, info):
        if stage == "data":  # a pass over the simulated arms (pairs): one bar, reset at each pass
            bar = bars.get("data")
            if bar is None:
                bar = bars["data"] = tqdm(total=total, desc=info["pass"], unit="pair", unit_scale=True,
                                          disable=None, file=sys.stderr, leave=False)
            if done == 0:
                bar.reset(total=total)
                bar.set_description(info["pass"])
            bar.update(done - bar.n)
            return
        bar = bars.get(stage)
        if bar is None:
            for name in [k for k in bars if k != "data"]:
                bars.pop(name).close()
            bar = bars[stage] = tqdm(total=total if total > 0 else None, desc=stage, disable=None,
                                     file=sys.stderr, leave=False)
        bar.update(done - bar.n)
        if stage == "structure":
            bar.set_postfix(rules=info["rules"])
            writer.add_scalar("structure/rules", info["rules"], done)
            writer.add_scalar("structure/a_priori_error", info["error"], done)
        elif stage == "refine":
            if info.get("val_rmse") is not None:
                bar.set_postfix(val=f"{info['val_rmse']:.4g}")
                writer.add_scalar("refine/val_rmse", info["val_rmse"], done)
        elif stage == "finetune":
            bar.set_postfix(loss=f"{info['loss']:.4g}")
            writer.add_scalar("finetune/loss", info["loss"], done)

    try:
        result = (train_inverse(cfg, callback=callback) if robot is None
                  else train_inverse(cfg, callback=callback, robot=robot))
    except BaseException:  # refused (too few pairs) or interrupted: leave no half-written run behind
        for b in bars.values():
            b.close()
        writer.close()
        import shutil

        shutil.rmtree(run_path, ignore_errors=True)
        raise
    for b in bars.values():
        b.close()
    m = result.metrics
    for model_name in ("least_squares", "refine", "finetune"):
        if model_name not in m:
            continue
        for split in ("train_rmse", "heldout_rmse", "ellipse_rmse"):
            for j, v in enumerate(m[model_name][split]):
                writer.add_scalar(f"{model_name}/{split}_joint{j + 1}", v, 0)
    for i, n in enumerate(result.structure["rules_over_samples"]):
        if i % 10 == 0:
            writer.add_scalar("structure/rules_over_samples", n, i)
    snaps = StructureSnapshots(step_scale=1.0)
    snaps.watch(result.model)  # the trained network's W, centres and widths (histograms network/*)
    snaps.write(writer)
    if robot is None:
        _figures(writer, result)
    writer.close()
    ckpt = Path(args.checkpoint) if args.checkpoint else run_path / "checkpoint.pt"
    save_checkpoint(ckpt, result.model, result.learner, meta={"train_config": dataclasses.asdict(cfg),
                                                             "metrics": m})
    if robot is None:
        card = {"config": dataclasses.asdict(cfg), "data": _data_description(cfg), "metrics": m}
        extra = {"gfnn_config": dataclasses.asdict(cfg.gfnn_config()),
                 "reproduce": f"afnc train-inverse --config {args.out}.json --out {args.out}"}
    else:
        links = "".join(f" --{k} {v}" for k, v in (("base", args.base), ("tip", args.tip)) if v)
        card = {"config": dataclasses.asdict(cfg), "data": _robot_data_description(cfg, robot), "metrics": m}
        from ..offline.training import robot_gfnn_config

        extra = {"gfnn_config": dataclasses.asdict(robot_gfnn_config(cfg, robot)),
                 "reproduce": f"afnc train-inverse --robot {args.robot}{links} --config {args.out}.json "
                              f"--out {args.out}"}
    st, card_path = export_model(args.out, result.model, **card, extra=extra)
    if args.export_finetuned and result.finetuned is not None:
        export_model(str(args.out) + "_gd", result.finetuned, **card, extra=extra)
    return st, card_path, ckpt, m


def _figures(writer, result) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from ..offline.training import ellipse_data

    x, t = ellipse_data(disturbance=result.metrics.get("ellipse_disturbance", 0.0),
                        dtype=result.model.centers.dtype)
    with torch.no_grad():
        y = result.model(x)
        y_gd = result.finetuned(x) if result.finetuned is not None else None
    time = torch.arange(x.shape[0]) * 1e-3
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(time, t[:, j], "k", label="arm (eq. 25)")
        ax.plot(time, y[:, j], label=f"G-FNN ({result.metrics['exported']['stage']})")
        if y_gd is not None:
            ax.plot(time, y_gd[:, j], "--", label="G-FNN (GD fine-tune)")
        ax.set_ylabel(f"tau{j + 1} (N m)")
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("t (s), one period of the ellipse")
    fig.tight_layout()
    writer.add_figure("ellipse/torque", fig, 0)
    plt.close(fig)
