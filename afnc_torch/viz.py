"""TensorBoard writing, matplotlib figures and progress bars (only the CLI and scripts import this module).

Figures use the Agg backend. ``write_reproduction`` writes what ``afnc reproduce`` promises: TensorBoard
scalars (rules, errors, torques, weight norms and bounds, case counts), figures (Figs. 4-7 of the paper)
and hparams, plus the same figures as PNG files.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from .adaptive import CASE_NAMES  # noqa: E402

__all__ = [
    "progress",
    "figure_rules",
    "figure_membership",
    "figure_weight_norms",
    "figure_tracking",
    "figure_task_bands",
    "plot_membership_functions",
    "write_fit_run",
    "write_reproduction",
    "write_scalars",
]

INPUT_NAMES = ("q1", "q2", "qd1", "qd2", "qdd1", "qdd2")


class _Bar:
    def __init__(self, bar):
        self.bar = bar
        self.done = 0

    def callback(self, k: int, total: int) -> None:
        self.bar.update(k - self.done)
        self.done = k


@contextlib.contextmanager
def progress(total: int, desc: str = ""):
    """A tqdm bar (``disable=None``: off when not a terminal) with a ``callback(k, total)`` for simulate."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="step", disable=None, leave=False)
    try:
        yield _Bar(bar)
    finally:
        bar.close()


def figure_rules(rec):
    """Fig. 4: number of fuzzy rules over time."""
    fig, ax = plt.subplots(figsize=(6, 3))
    if rec.rules.numel():
        ax.step(rec.block_times.numpy(), rec.rules.numpy(), where="post")
    ax.axhline(6, color="gray", ls=":", label="paper: 6 rules")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("rules")
    ax.legend(loc="lower right")
    ax.set_title("Fig. 4: number of fuzzy rules")
    fig.tight_layout()
    return fig


def figure_membership(network, names=INPUT_NAMES):
    """Fig. 5: the Gaussian membership functions of every rule along each input (scaled units)."""
    r = network.in_features
    cols = 3
    rows = math.ceil(r / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(10, 2.6 * rows), squeeze=False)
    x = torch.linspace(-1.5, 1.5, 301, dtype=torch.float64)
    c, w = network.centers.detach().cpu(), network.widths.detach().cpu()
    for i in range(r):
        ax = axes[i // cols][i % cols]
        for j in range(network.num_rules):
            ax.plot(x.numpy(), torch.exp(-(((x - c[j, i]) / w[j, i]) ** 2)).numpy(), lw=1)
        ax.set_title(names[i] if i < len(names) else f"x{i + 1}")
        ax.set_ylim(0, 1.05)
        ax.set_xlabel("scaled input")
    for k in range(r, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle(f"Fig. 5: membership functions ({network.num_rules} rules)")
    fig.tight_layout()
    return fig


def figure_weight_norms(rec):
    """Fig. 6: ||w_1||, ||w_2|| and their bounds over time."""
    fig, ax = plt.subplots(figsize=(6, 3))
    t = rec.block_times.numpy()
    for i in range(rec.w_norm.shape[1] if rec.w_norm.ndim == 2 else 0):
        line = ax.plot(t, rec.w_norm[:, i].numpy(), label=f"||w_{i + 1}||")[0]
        ax.plot(t, rec.bound[:, i].numpy(), ls="--", color=line.get_color(), label=f"bound {i + 1}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("norm")
    ax.legend(fontsize=7)
    ax.set_title("Fig. 6: weight norms and projection bounds")
    fig.tight_layout()
    return fig


def figure_tracking(rec, every: int = 5):
    """Fig. 7: desired and actual q1, q2 and the tracking errors."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    t = rec.times[::every].numpy()
    for i in range(2):
        axes[i].plot(t, rec.desired[::every, i].numpy(), "k--", lw=1, label=f"q_d{i + 1}")
        axes[i].plot(t, rec.state[::every, 0, i].numpy(), lw=1, label=f"q{i + 1}")
        axes[i].set_ylabel("rad")
        axes[i].legend(loc="upper right", fontsize=7)
        axes[2].plot(t, rec.error[::every, 0, i].numpy(), lw=1, label=f"e{i + 1}")
    axes[2].set_ylabel("error (rad)")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="upper right", fontsize=7)
    axes[0].set_title("Fig. 7: control responses")
    fig.tight_layout()
    return fig


def figure_task_bands(summary: dict, others: dict | None = None):
    """``afnc tasks``: per-trial RMSE of the worse joint over a family of tasks (the median and the
    q10-q90 band of :func:`~afnc_torch.tasks.summarize_tasks`' ``trial_rmse_worse_joint``, the max
    dotted), log scale, with the claims' 0.05 and 0.01 rad lines. ``others``: more summaries by label
    (e.g. the exact-model row) drawn alike."""
    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    rows = {"this run": summary, **(others or {})}
    for label, s in rows.items():
        q = s["trial_rmse_worse_joint"]
        t = list(range(1, len(q) + 1))

        def get(key, q=q):  # None (not finite: a diverged share) drawn at the top of the axis
            return [math.nan if r[key] is None else r[key] for r in q]

        line = ax.plot(t, get("q50"), marker="o", ms=3, label=f"{label}: median")[0]
        ax.fill_between(t, get("q10"), [1e3 if v != v else v for v in get("q90")], alpha=0.2,
                        color=line.get_color(), label=f"{label}: q10-q90")
        ax.plot(t, get("max"), ls=":", color=line.get_color(), lw=1, label=f"{label}: max")
    ax.axhline(0.05, color="gray", ls="--", lw=0.8)
    ax.axhline(0.01, color="gray", ls="-.", lw=0.8)
    ax.set_yscale("log")
    ax.set_ylim(1e-3, 10)
    ax.set_xlabel("trial")
    ax.set_ylabel("RMSE of the worse joint (rad)")
    n = summary["n"]
    ax.set_title(f"{n} tasks: {summary['meets_claims']['count']} meet both claims, "
                 f"{summary['diverged']['count']} diverged")
    ax.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    return fig


def write_scalars(writer, rec, prefix: str = "", every: int = 10) -> None:
    """Time series of one record as scalars (tags ``section/metric``), one point every ``every`` steps."""
    steps = range(0, rec.steps, every)
    for k in steps:
        ms = int(round(float(rec.times[k]) * 1000))
        for i in range(rec.error.shape[-1] // 2):
            writer.add_scalar(f"{prefix}error/e{i + 1}", float(rec.error[k, 0, i]), ms)
            writer.add_scalar(f"{prefix}torque/tau{i + 1}", float(rec.torque[k, 0, i]), ms)
    law_counts = [[0] * 4 for _ in range(rec.w_norm.shape[1])] if rec.w_norm.ndim == 2 else []
    learner_counts = dict.fromkeys("ABCD", 0)
    for b in range(rec.block_times.shape[0]):
        ms = int(round(float(rec.block_times[b]) * 1000))
        writer.add_scalar(f"{prefix}rules/count", int(rec.rules[b]), ms)
        if rec.law_case is not None and rec.law_case.shape[0] > b:  # cumulative case counts over time
            for i, c in enumerate(rec.law_case[b].tolist()):
                if c >= 0:
                    law_counts[i][c] += 1
                    writer.add_scalar(f"{prefix}cases/law_{CASE_NAMES[c]}_w{i + 1}", law_counts[i][c], ms)
        if len(rec.learner_case) > b and rec.learner_case[b] in learner_counts:
            c = rec.learner_case[b]
            learner_counts[c] += 1
            writer.add_scalar(f"{prefix}cases/learner_{c}", learner_counts[c], ms)
        for i in range(rec.w_norm.shape[1]):
            writer.add_scalar(f"{prefix}weights/norm_w{i + 1}", float(rec.w_norm[b, i]), ms)
            writer.add_scalar(f"{prefix}weights/bound_w{i + 1}", float(rec.bound[b, i]), ms)
    for n in range(rec.trial_rmse.shape[0]):
        for i in range(rec.trial_rmse.shape[-1]):
            writer.add_scalar(f"{prefix}trial/rmse_q{i + 1}", float(rec.trial_rmse[n, 0, i]), n + 1)
            writer.add_scalar(f"{prefix}trial/max_q{i + 1}", float(rec.trial_max[n, 0, i]), n + 1)


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, (int, float, str, bool)):
            out[f"{prefix}{k}"] = v
        elif v is None:
            out[f"{prefix}{k}"] = "None"
        else:
            out[f"{prefix}{k}"] = str(v)
    return out


def write_reproduction(out: Path, cfg, rec, ctrl, summary: dict) -> list[Path]:
    """TensorBoard events, figures and hparams of one ``afnc reproduce`` run into ``out``; the PNG paths."""
    from torch.utils.tensorboard import SummaryWriter

    out = Path(out)
    writer = SummaryWriter(log_dir=str(out))
    try:
        write_scalars(writer, rec)
        figs = {"fig4_rules": figure_rules(rec), "fig6_weight_norms": figure_weight_norms(rec),
                "fig7_tracking": figure_tracking(rec)}
        net = getattr(ctrl, "policy", None)
        if net is not None:
            figs["fig5_membership"] = figure_membership(net)
        paths = []
        for name, fig in figs.items():
            path = out / f"{name}.png"
            fig.savefig(path, dpi=110)
            paths.append(path)
            writer.add_figure(f"figures/{name}", fig, 0)  # closes the figure
        rmse = rec.trial_rmse[:, 0]
        metrics = {
            "hparam/final_rules": float(summary["final_rules"]),
            "hparam/rmse_q1_last": float(rmse[-1, 0]),
            "hparam/rmse_q2_last": float(rmse[-1, 1]),
        }
        if rmse.shape[0] >= 3:
            metrics["hparam/rmse_q1_trial3"] = float(rmse[2, 0])
            metrics["hparam/rmse_q2_trial3"] = float(rmse[2, 1])
        hp = {k: v for k, v in _flat(cfg.to_dict()).items()}
        writer.add_hparams(hp, metrics, run_name=".")
    finally:
        writer.close()
    return paths


def plot_membership_functions(model, input_min, input_max, names=None):
    """The membership functions of every rule along each input, in raw input units (``afnc fit``).

    Args:
        model: a GFNN. input_min, input_max: (r,) the inputs' ranges (the x axes, plus 10 % margins).
        names: optional input names.
    """
    r = model.in_features
    cols = min(r, 3)
    rows = math.ceil(r / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.6 * rows), squeeze=False)
    lo = torch.as_tensor(input_min, dtype=torch.float64).cpu()
    hi = torch.as_tensor(input_max, dtype=torch.float64).cpu()
    c = model.centers.detach().double().cpu()
    w = model.widths.detach().double().cpu()
    off = model.input_offset.detach().double().cpu()
    sc = model.input_scale.detach().double().cpu()
    for i in range(r):
        ax = axes[i // cols][i % cols]
        pad = 0.1 * float(hi[i] - lo[i])
        x = torch.linspace(float(lo[i]) - pad, float(hi[i]) + pad, 301, dtype=torch.float64)
        xn = (x - off[i]) / sc[i]
        for j in range(model.num_rules):
            ax.plot(x.numpy(), torch.exp(-(((xn - c[j, i]) / w[j, i]) ** 2)).numpy(), lw=1)
        for b in (lo[i], hi[i]):
            ax.axvline(float(b), color="gray", ls=":", lw=0.8)
        ax.set_title(names[i] if names and i < len(names) else f"x{i + 1}")
        ax.set_ylim(0, 1.05)
    for k in range(r, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle(f"membership functions ({model.num_rules} rules)")
    fig.tight_layout()
    return fig


def write_fit_run(logdir, tag: str, config: dict, history, model, input_min, input_max, summary: dict,
                  names=None) -> Path:
    """A TensorBoard run of ``afnc fit`` under ``logdir/<timestamp>_<tag>/`` with its config.json.

    Scalars per sample: rules/num_rules, errors/e_k, thresholds/k_e, thresholds/k_d, thresholds/md_min;
    the summary's numbers under metrics/; the membership-function figure under figures/membership.
    """
    import json
    import time

    from torch.utils.tensorboard import SummaryWriter

    run = Path(logdir) / f"{time.strftime('%Y%m%d-%H%M%S')}_{tag}"
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config, indent=2, default=str))
    writer = SummaryWriter(str(run))
    try:
        for rec in history:
            writer.add_scalar("rules/num_rules", rec.num_rules, rec.k)
            writer.add_scalar("errors/e_k", rec.error, rec.k)
            writer.add_scalar("thresholds/k_e", rec.k_e, rec.k)
            writer.add_scalar("thresholds/k_d", rec.k_d, rec.k)
            if math.isfinite(rec.md_min):
                writer.add_scalar("thresholds/md_min", rec.md_min, rec.k)
        for key, value in summary.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                writer.add_scalar(f"metrics/{key}", value, 0)
        writer.add_figure("figures/membership", plot_membership_functions(model, input_min, input_max, names))
    finally:
        writer.close()
    return run

