"""``afnc compare``: PD alone, PD + exact inverse-dynamics feed-forward, a fixed RBF grid with the same
adaptive law, and the AFNC, on the same task and harness. Prints and writes a table (per-trial RMSE,
control effort, parameters, wall time) and overlays all four in one TensorBoard run (tags prefixed by
the controller's name; the networks' parameters as histograms; the config as text) under
``<logdir>/compare/<timestamp>[_<tag>]/``."""

from __future__ import annotations

import argparse
import time

from .. import jsonio
from ..sim.experiment import build, run
from ._common import removing_on_failure, run_dir
from .reproduce import add_common_arguments, load_config, summarize

__all__ = ["add_parser", "run_command", "BASELINES"]

BASELINES = ("pd", "pd_exact_ff", "rbf_grid", "afnc")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "compare",
        help="AFNC beside PD, PD + exact feed-forward and a fixed RBF grid",
        description="Run the baselines and the AFNC on the paper's task; write table.md, table.json and "
        "one TensorBoard run under LOGDIR/compare/<timestamp>/.",
    )
    add_common_arguments(p)
    p.add_argument("--controllers", default=",".join(BASELINES),
                   help=f"comma-separated subset of {','.join(BASELINES)}")
    p.set_defaults(func=run_command)
    return p


def _joints(rows: list[dict]) -> list[str]:
    """The joint keys of ``trial_rmse`` (q1 ... qm), in joint order."""
    keys = [k for k in rows[0]["trial_rmse"] if k[:1] == "q" and k[1:].isdigit()]
    return sorted(keys, key=lambda k: int(k[1:]))


def _table(rows: list[dict]) -> str:
    """The markdown table: per-trial RMSE at trials 1, 2, 3, 5 and the last. Up to two joints, each
    joint's column at those trials (the paper's two-link table); more joints (a robot), the worse joint's
    RMSE at those trials and every joint's in the last trial, so that no joint is left out."""
    joints = _joints(rows)
    n = max(len(r["trial_rmse"][joints[0]]) for r in rows)
    show = sorted({0, 1, 2, 4, n - 1} & set(range(n)))

    def cell(v: list, i: int) -> str:
        return f"{v[i]:.4f}" if i < len(v) else "-"

    if len(joints) <= 2:
        head = ["controller"] + [f"{j} t{i + 1}" for j in joints for i in show]
    else:
        head = (["controller"] + [f"worst t{i + 1}" for i in show] + [f"{j} t{n}" for j in joints])
    head += ["effort rms (Nm)", "params", "wall (s)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        rm = [r["trial_rmse"][j] for j in joints]
        if len(joints) <= 2:
            cells = [r["controller"]] + [cell(v, i) for v in rm for i in show]
        else:
            worst = [max(v[i] for v in rm) if all(i < len(v) for v in rm) else None
                     for i in range(max(len(v) for v in rm))]
            cells = ([r["controller"]] + ["-" if i >= len(worst) or worst[i] is None else f"{worst[i]:.4f}"
                                          for i in show] + [cell(v, n - 1) for v in rm])
        eff = r["control_effort_rms"]
        cells += [" / ".join(f"{e:.1f}" for e in eff), str(r["parameters"]), f"{r['loop_wall_time_s']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run_command(args) -> int:
    from torch.utils.tensorboard import SummaryWriter

    from .. import viz

    cfg = load_config(args)
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in names if c not in BASELINES]
    if bad or not names:
        raise ValueError(f"unknown controller(s) {bad}; choose from {list(BASELINES)}")
    for name in names:  # refused before the run directory exists
        build(cfg, name)
    out = run_dir(args.logdir, "compare", args.tag)
    with removing_on_failure(out):
        jsonio.write_json(out / "config.json", cfg.to_dict())
        rows = []
        writer = SummaryWriter(log_dir=str(out))
        try:
            writer.add_text("config", viz.config_text(cfg.to_dict()), 0)
            for name in names:
                t0 = time.perf_counter()
                snaps = viz.StructureSnapshots(dt=cfg.dt)
                with viz.progress(total=int(round(cfg.duration / cfg.dt)), desc=name) as bar:
                    rec, ctrl = run(cfg, name, callback=snaps.chain(bar.callback),
                                    on_build=snaps.watch_controller, callback_every=cfg.afnc.update_every)
                snaps.final(rec.steps)
                row = summarize(rec, ctrl, time.perf_counter() - t0)
                row["controller"] = name
                rows.append(row)
                viz.write_scalars(writer, rec, prefix=f"{name}/")
                snaps.write(writer, prefix=f"{name}/")  # the network's parameters (afnc, rbf_grid)
        finally:
            writer.close()
        table = _table(rows)
        (out / "table.md").write_text(table + "\n")
        jsonio.write_json(out / "table.json", rows)
    print(table)
    print(f"wrote {out}")
    return 0
