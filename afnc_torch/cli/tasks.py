"""``afnc tasks``: one configuration of a controller on N tasks of a family (``afnc_torch.studies.tasks``).

Draws ``--n`` tasks from ``--seed`` (a :class:`~afnc_torch.studies.tasks.TaskFamily`, default the one near the
paper's task, or ``--family F.json``), runs them on a local process pool of ``--workers`` processes and
writes ``<logdir>/tasks/<timestamp>[_<tag>]/``: ``config.json`` (the controller's settings, reusable with
``--config``), ``family.json``, ``summary.json`` (the family's shares and quantiles and one row per task)
and a TensorBoard run (a histogram of the last trial's RMSE, the per-trial quantile bands as a figure, the
per-task table and the config as text, HParams: the settings against the family's shares). The run is
deterministic for a seed, whatever the number of workers.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

from .. import jsonio
from ..sim.experiment import CONTROLLERS
from ..studies.tasks import TaskFamily, draw_tasks, robot_family, run_tasks, summarize_tasks
from ._common import read_json, removing_on_failure, run_dir
from .reproduce import add_robot_arguments, add_sensing_arguments, load_config

__all__ = ["add_parser", "run_command", "format_table"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "tasks",
        help="one controller configuration on N tasks of a family (payload, ellipse, disturbance)",
        description="Run one controller configuration on N tasks drawn from a task family and write "
        "summary.json, family.json, config.json and a TensorBoard run under LOGDIR/tasks/<timestamp>/.",
    )
    p.add_argument("--n", type=int, default=64, help="tasks to draw (default 64)")
    p.add_argument("--seed", type=int, default=0, help="the tasks' seed (default 0)")
    p.add_argument("--family", default=None, metavar="F.json",
                   help="a task family (JSON file or inline JSON; see afnc_torch.studies.tasks.TaskFamily): "
                   "its keys replace those of the default family, the one near the paper's task or, with "
                   "--robot, the robot's (e.g. '{\"trials\": 40}')")
    p.add_argument("--controller", default=None, choices=sorted(CONTROLLERS),
                   help="the controller (default the config's: afnc); pd_exact_ff is the exact-model "
                   "row (PD + exact inverse dynamics, it knows the true plant: the limit)")
    p.add_argument("--config", default=None, help="a config.json written by an earlier run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, e.g. afnc.kappa=20 (repeatable; the task sets plant, "
                   "trajectory, disturbance, initial state and duration)")
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="warm start every task from MODEL (as afnc reproduce --init)")
    p.add_argument("--workers", type=int, default=None,
                   help=f"processes (default the cores: {os.cpu_count()})")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the tasks on an existing Dask cluster (dask.distributed.Client(ADDRESS), "
                   "e.g. tcp://host:8786; needs afnc-torch[dask]) instead of the local pool: the same "
                   "results, bit for bit")
    p.add_argument("--logdir", default="runs", help="root of the run directories (default runs)")
    p.add_argument("--tag", default="", help="suffix of the run directory name")
    add_robot_arguments(p)
    add_sensing_arguments(p)
    p.set_defaults(func=run_command)
    return p


def _f(v, fmt="{:.4f}") -> str:
    return "-" if v is None else fmt.format(v)


def format_table(summary: dict, label: str = "") -> str:
    """The printed table of one family run (markdown)."""
    n = summary["n"]

    def share(key):
        c = summary[key]["count"]
        return f"{c} / {n} ({100 * c / n:.0f} %)"

    lines = [f"## {label or 'tasks'}: {n} tasks", "",
             "| meets both claims | <= 0.05 rad from trial 5 | diverged | max rules (q50 / q90 / max) | "
             "max ||w_i||/bound |", "|---|---|---|---|---|"]
    rm = summary["rules_max"]
    rules = "-" if rm is None else " / ".join(_f(rm[k], "{:g}") for k in ("q50", "q90", "max"))
    lines.append(f"| {share('meets_claims')} | {share('track_from_trial5')} | {share('diverged')} | "
                 f"{rules} | {_f(summary['max_norm_over_bound'])} |")
    lines += ["", "per-trial RMSE of the worse joint over the tasks (rad; '-': not finite: a diverged share)",
              "", "| trial | q10 | q50 | q90 | max |", "|---|---|---|---|---|"]
    for t, q in enumerate(summary["trial_rmse_worse_joint"]):
        lines.append(f"| {t + 1} | {_f(q['q10'])} | {_f(q['q50'])} | {_f(q['q90'])} | {_f(q['max'])} |")
    lines += ["", "worst tasks (by the last trial's RMSE)", "",
              "| task | me (kg) | A1, A2 (rad) | dist. scale | f (Hz) | last trial q1 / q2 (rad) "
              "| diverged |",
              "|---|---|---|---|---|---|---|"]
    robot = any(w["task"].get("tip_payload") is not None for w in summary["worst"])
    if robot:  # a robot's family: payload and the amplitude factors per joint; the worse joint's last RMSE
        lines[-2:] = ["| task | payload (kg) | amplitude factors | dist. scale | f (Hz) | last trial, worst "
                      "joint (rad) | diverged |", "|---|---|---|---|---|---|---|"]
    for w in summary["worst"]:
        t = w["task"]
        last = w["last_trial_rmse"]
        if robot:
            worst = None if any(v is None for v in last) else max(last)
            lines.append(f"| {w['index']} | {t['tip_payload']:.3f} | "
                         f"{', '.join(f'{v:.2f}' for v in t['amplitude_scale'])} | "
                         f"{t['disturbance_scale']:.3f} | {t['frequency']:.3g} | {_f(worst)} | "
                         f"{'yes' if w['diverged'] else 'no'} |")
            continue
        a = t["amplitude"]
        extra = "".join(f", {k} {t[k]:.3g}" for k in ("delta_e", "Ie") if t.get(k) is not None)
        lines.append(f"| {w['index']}{extra} | {t['me']:.3f} | {a[0]:.3f}, {a[1]:.3f} | "
                     f"{t['disturbance_scale']:.3f} | {t['frequency']:.3g} | {_f(last[0])} / {_f(last[1])} | "
                     f"{'yes' if w['diverged'] else 'no'} |")
    return "\n".join(lines)


def _task_rows(results: list[dict]) -> str:
    """One markdown row per task (TensorBoard text)."""
    lines = ["| task | me | A1 | A2 | scale | f | trial 3 q1/q2 | last q1/q2 | rules max | meets "
             "| diverged |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        t, rm = r["task"], r["trial_rmse"]
        k = min(2, len(rm["q1"]) - 1)
        if t.get("tip_payload") is not None:  # a robot's task: payload, the worse joint
            def worst(i, rm=rm):
                v = [d[i] for d in rm.values()]
                return None if any(x is None for x in v) else max(v)
            rules = "-" if r["rules"] is None else str(r["rules"]["max"])
            lines.append(f"| {r['index']} | payload {t['tip_payload']:.3f} | - | - | "
                         f"{t['disturbance_scale']:.3f} | {t['frequency']:.3g} | "
                         f"{_f(worst(k))} (worst joint) | {_f(worst(-1))} | {rules} | "
                         f"{'yes' if r['meets_claims'] else 'no'} | {'yes' if r['diverged'] else 'no'} |")
            continue
        rules = "-" if r["rules"] is None else str(r["rules"]["max"])
        lines.append(
            f"| {r['index']} | {t['me']:.3f} | {t['amplitude'][0]:.3f} | {t['amplitude'][1]:.3f} | "
            f"{t['disturbance_scale']:.3f} | {t['frequency']:.3g} | {_f(rm['q1'][k])} / {_f(rm['q2'][k])} | "
            f"{_f(rm['q1'][-1])} / {_f(rm['q2'][-1])} | {rules} | {'yes' if r['meets_claims'] else 'no'} | "
            f"{'yes' if r['diverged'] else 'no'} |")
    return "\n".join(lines)


def tasks_hparams(cfg, controller: str, family: dict, n: int, seed: int, init) -> dict:
    """HParams of one ``afnc tasks`` run: the controller's settings that apply to it
    (:func:`~afnc_torch.viz.reproduce_hparams`) less those every task sets itself (plant, trajectory,
    disturbance, duration), the family (``family.*``) and ``tasks.n``, ``tasks.seed``, ``tasks.init``."""
    from .. import viz

    own = ("plant.", "trajectory.", "disturbance.")
    hp = {k: v for k, v in viz.reproduce_hparams(cfg, controller).items()
          if k != "duration" and not k.startswith(own)}
    hp.update({f"family.{k}": viz.hparam_value(v) for k, v in viz.flatten_dict(family).items()})
    hp.update({"tasks.n": int(n), "tasks.seed": int(seed), "tasks.init": str(init or "")})
    return hp


def tasks_metrics(summary: dict) -> dict:
    """The HParams metrics of a family run: the three shares, the worst bound ratio, the rule count's
    median of maxima and the last trial's median and q90 RMSE of the worse joint (finite ones only)."""
    m = {f"hparam/share_{k}": summary[k]["share"] for k in ("meets_claims", "track_from_trial5", "diverged")}
    last = summary["trial_rmse_worse_joint"][-1] if summary["trial_rmse_worse_joint"] else {}
    m.update({"hparam/last_trial_rmse_q50": last.get("q50"), "hparam/last_trial_rmse_q90": last.get("q90"),
              "hparam/max_norm_over_bound": summary.get("max_norm_over_bound"),
              "hparam/rules_max_q50": (summary.get("rules_max") or {}).get("q50")})
    return {k: float(v) for k, v in m.items() if v is not None and math.isfinite(v)}


def _write_tensorboard(out: Path, summary: dict, results: list[dict], cfg=None, hparams=None) -> None:
    """Histograms, shares, quantile bands and the per-task table; with ``cfg`` the config as text
    (``config``) and with ``hparams`` HParams against :func:`tasks_metrics` in this run itself."""
    import numpy as np
    from torch.utils.tensorboard import SummaryWriter

    from .. import viz

    writer = viz.DescribedWriter(SummaryWriter(log_dir=str(out)))
    try:
        if cfg is not None:
            writer.add_text("config", viz.config_text(cfg.to_dict()), 0)
        if hparams is not None:
            viz.add_hparams(writer, hparams, tasks_metrics(summary))
        for j in results[0]["trial_rmse"]:
            last = [r["trial_rmse"][j][-1] for r in results]
            finite = np.asarray([v for v in last if v is not None and math.isfinite(v)], dtype=float)
            if finite.size:
                writer.add_histogram(f"tasks/last_trial_rmse_{j}", finite, 0)
        for key in ("meets_claims", "track_from_trial5", "diverged"):
            writer.add_scalar(f"tasks/share_{key}", summary[key]["share"], 0)
        for t, q in enumerate(summary["trial_rmse_worse_joint"]):
            for k in ("q10", "q50", "q90", "max"):
                if q[k] is not None:
                    writer.add_scalar(f"tasks/trial_rmse_{k}", q[k], t + 1)
        writer.add_figure("figures/trial_rmse_bands", viz.figure_task_bands(summary), 0)
        writer.add_text("tasks/per_task", _task_rows(results), 0)
    finally:
        writer.close()


def run_command(args) -> int:
    from .. import viz

    if isinstance(args.n, bool) or args.n < 1:
        raise ValueError(f"--n must be a positive int, got {args.n}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be a positive int, got {args.workers}")
    ns = argparse.Namespace(config=args.config, set=args.set, init=args.init, duration=None, dt=None,
                            seed=None, sensing=args.sensing, preset=args.preset,
                            robot=getattr(args, "robot", None), base=getattr(args, "base", None),
                            tip=getattr(args, "tip", None), plant=getattr(args, "plant", None))
    cfg = load_config(ns)
    family = robot_family(cfg) if cfg.robot.name is not None else TaskFamily()
    if args.family is not None:  # its keys over the default family (the robot's, with --robot)
        given = read_json(args.family, "--family")
        if not isinstance(given, dict):
            raise ValueError(f"--family: a task family must be a JSON object, got {type(given).__name__}")
        family = TaskFamily.from_dict({**family.to_dict(), **given})  # (unknown keys of given named there)
    if args.init:  # a bad file fails here, before any work or any run directory
        from ..studies.tasks import load_init

        load_init(args.init)
    controller = args.controller or cfg.controller
    tasks = draw_tasks(family, args.n, args.seed)
    client = mapper = None
    if getattr(args, "scheduler", None):
        from ..studies.cluster import dask_client, dask_map

        client = dask_client(args.scheduler)
        mapper = dask_map(client)
    t0 = time.perf_counter()
    with viz.progress(total=len(tasks), desc=f"tasks ({controller})") as bar:
        bar.bar.unit = "task"
        done = [0]

        def tick(_res):
            done[0] += 1
            bar.callback(done[0], len(tasks))

        try:
            results = run_tasks(cfg, tasks, init=args.init, controller=controller, workers=args.workers,
                                callback=tick, map=mapper)
        finally:
            if client is not None:
                client.close()
    wall = time.perf_counter() - t0
    summary = summarize_tasks(results)
    summary.update({"controller": controller, "seed": args.seed, "family": family.to_dict(),
                    "workers": args.workers or os.cpu_count(), "scheduler": getattr(args, "scheduler", None),
                    "init": args.init, "wall_time_total_s": wall,
                    "tasks": results})
    out = run_dir(args.logdir, "tasks", args.tag)
    with removing_on_failure(out):  # no half-written run behind
        jsonio.write_json(out / "config.json", cfg.to_dict())
        jsonio.write_json(out / "family.json", family.to_dict())
        jsonio.write_json(out / "summary.json", summary)
        _write_tensorboard(out, summary, results, cfg,
                           tasks_hparams(cfg, controller, family.to_dict(), args.n, args.seed, args.init))
    print(format_table(summary, f"{controller}, seed {args.seed}"))
    print(f"\nwall {wall:.1f} s ({summary['wall_time_s']['sum']:.1f} s of task runs); wrote {out}")
    return 0
