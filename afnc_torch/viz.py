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
INPUT_UNITS = ("rad", "rad", "rad/s", "rad/s", "rad/s²", "rad/s²")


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


def save_figure(fig, path, writer=None, tag: str | None = None, dpi: int = 110) -> None:
    """Render ``fig`` once: the PNG file at ``path`` and (with a writer) the same image under ``tag``
    (``add_figure`` would draw it a second time); closes the figure."""
    import io

    import numpy as np
    from PIL import Image

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    data = buf.getvalue()
    Path(path).write_bytes(data)
    if writer is not None:
        img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        writer.add_image(tag, img, 0, dataformats="HWC")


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


def input_names(m: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(names, units) of the 3m inputs [q, q', q''] of an m-joint arm's G-FNN."""
    names = tuple(f"{p}{i + 1}" for p in ("q", "qd", "qdd") for i in range(m))
    units = tuple(u for u in ("rad", "rad/s", "rad/s²") for _ in range(m))
    return names, units


def figure_membership(network, input_min=None, input_max=None, names=INPUT_NAMES, units=INPUT_UNITS):
    """Fig. 5: the Gaussian membership functions of every rule along each input, in the inputs' units.

    Args:
        network: a GFNN. input_min, input_max: (r,) the range to draw per input, raw units (default the
            network's scaling range ``input_offset -+ input_scale``). names, units: per input.
    """
    if len(names) != network.in_features and network.in_features % 3 == 0:
        names, units = input_names(network.in_features // 3)
    if input_min is None or input_max is None:
        off = network.input_offset.detach().double().cpu()
        sc = network.input_scale.detach().double().cpu()
        input_min, input_max = off - sc, off + sc
    return plot_membership_functions(network, input_min, input_max, names=names, units=units,
                                     title=f"Fig. 5: membership functions ({network.num_rules} rules)")


def figure_weight_norms(rec):
    """Fig. 6: ||w_i|| / bound_i over time (top; 1.0 = on the projection bound of eq. 17) and ||w_i||
    with the bounds (bottom; a bound that equals the norm is drawn as a wide pale band under it)."""
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.2), sharex=True)
    t = rec.block_times.numpy()
    for i in range(rec.w_norm.shape[1] if rec.w_norm.ndim == 2 else 0):
        norm, bound = rec.w_norm[:, i].double(), rec.bound[:, i].double()
        ratio = torch.where(bound > 0, norm / bound.clamp_min(1e-300), torch.full_like(norm, float("nan")))
        line = ax.plot(t, ratio.numpy(), lw=1.2, label=f"||w_{i + 1}|| / bound {i + 1}")[0]
        col = line.get_color()
        ax2.plot(t, bound.numpy(), color=col, lw=6, alpha=0.25, solid_capstyle="butt", label=f"bound {i + 1}")
        ax2.plot(t, norm.numpy(), color=col, lw=1, label=f"||w_{i + 1}||")
    ax.axhline(1.0, color="gray", ls="--", lw=0.8)
    lo = float(ax.get_ylim()[0]) if rec.w_norm.numel() else 0.0
    ax.set_ylim(min(0.9, lo), 1.05)  # no offset notation: a ratio within 1e-6 of 1 reads as 1.0
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_ylabel("||w_i|| / bound")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("Fig. 6: weight norms relative to the projection bounds")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("norm")
    ax2.legend(fontsize=7, ncol=2, loc="best")
    fig.text(0.01, 0.005, "1.0 = ||w_i|| on its bound, margin x ||w_i(0)|| (eq. 16), where the law (17) "
             "projects; below 1 = inside the ball", fontsize=7, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def figure_tracking(rec, every: int = 5):
    """Fig. 7: desired and actual q1, q2 (each joint of an m-joint arm) and the tracking errors."""
    m = rec.torque.shape[-1]
    fig, axes = plt.subplots(m + 1, 1, figsize=(7, 7 if m == 2 else 1.6 * (m + 1)), sharex=True)
    t = rec.times[::every].numpy()
    for i in range(m):
        axes[i].plot(t, rec.desired[::every, i].numpy(), "k--", lw=1, label=f"q_d{i + 1}")
        axes[i].plot(t, rec.state[::every, 0, i].numpy(), lw=1, label=f"q{i + 1}")
        axes[i].set_ylabel("rad")
        axes[i].legend(loc="upper right", fontsize=7)
        axes[m].plot(t, rec.error[::every, 0, i].numpy(), lw=1, label=f"e{i + 1}")
    axes[m].set_ylabel("error (rad)")
    axes[m].set_xlabel("time (s)")
    axes[m].legend(loc="upper right", fontsize=7, ncol=1 if m == 2 else 4)
    axes[0].set_title("Fig. 7: control responses")
    fig.tight_layout()
    return fig


def figure_task_bands(summary: dict, others: dict | None = None):
    """``afnc tasks``: per-trial RMSE of the worse joint over a family of tasks (the median and the
    q10-q90 band of :func:`~afnc_torch.studies.tasks.summarize_tasks`' ``trial_rmse_worse_joint``, the max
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


_MS = "x axis: the step is the simulated time in ms (step 1000 = 1 s)."
_NORM_WHY = (" Under the `afnc reproduce` defaults (w0_policy \"every_sample\", margin 1) the radius is "
             "re-recorded as margin x ||w_i|| at every learner sample, so norm_w{i} = bound_w{i} and "
             "norm_over_bound_w{i} = 1 at every point: the law (17) has no room inside the ball (see "
             "docs/reproduce.md); other settings separate them.")
#: (regular expression on the tag without its prefix, description; ``{i}``/``{c}`` from the match)
TAG_DESCRIPTIONS = [
    (r"tracking/q(?P<i>\d+)", "joint angle q{i} (rad), every 10 control steps (Fig. 7). " + _MS),
    (r"tracking/q_d(?P<i>\d+)", "desired joint angle q_d{i} (rad), every 10 control steps (Fig. 7). " + _MS),
    (r"error/e(?P<i>\d+)", "tracking error e{i} = q_d{i} - q{i} (rad), every 10 control steps. " + _MS),
    (r"torque/tau(?P<i>\d+)", "applied joint torque tau{i} (N m), every 10 control steps. " + _MS),
    (r"rules/count", "fuzzy rules of the network at the end of each learner/law block (Fig. 4). " + _MS),
    (r"weights/norm_w(?P<i>\d+)", "||w_{i}||, the norm of output {i}'s weights, at the end of each block "
     "(Fig. 6; N m: the output W^T Phi is a torque and Phi is unitless)." + _NORM_WHY + " " + _MS),
    (r"weights/bound_w(?P<i>\d+)", "the projection bound of eq. (16) on ||w_{i}||: margin x ||w_{i}(0)|| "
     "at the last re-recording of W(0) (Fig. 6)." + _NORM_WHY + " " + _MS),
    (r"weights/norm_over_bound_w(?P<i>\d+)", "||w_{i}|| / bound (1.0 = on the projection bound, where the "
     "law (17) projects; below 1 = inside the ball; Fig. 6)." + _NORM_WHY + " " + _MS),
    (r"cases/law_(?P<c>\w+)_w(?P<i>\d+)", "cumulative count of the blocks in which output {i}'s adaptive "
     "law (17) took case '{c}'. " + _MS),
    (r"cases/learner_(?P<c>[A-D])", "cumulative count of the learner samples of case {c} (spec §2: A adds "
     "a rule; the same blocks as the rises of network/rules and rules/count). " + _MS),
    (r"trial/rmse_q(?P<i>\d+)", "RMSE of q{i} over each trial (rad). x axis: the trial number (1-based)."),
    (r"trial/max_q(?P<i>\d+)", "largest |e{i}| in each trial (rad). x axis: the trial number (1-based)."),
    (r"network/rules", "rules at each structure change of the network (the histograms network/* are "
     "taken at the same steps). x axis: {unit}."),
    (r"rules/num_rules", "rules after each sample. x axis: the sample number k (1-based)."),
    (r"errors/e_k", "the learner's a-priori error e_k of sample k (RMS over the outputs, before learning "
     "it; the target's units). x axis: the sample number k."),
    (r"thresholds/k_e", "the error threshold k_e of sample k (spec §2; the target's units). x axis: the "
     "sample number k."),
    (r"thresholds/k_d", "the distance threshold k_d of sample k (spec §2; scaled input units). x axis: the "
     "sample number k."),
    (r"thresholds/md_min", "the smallest Mahalanobis distance of sample k to a rule (scaled input units). "
     "x axis: the sample number k."),
    (r"tasks/share_(?P<c>\w+)", "share of the tasks (0-1) in '{c}'. Single point at step 0."),
    (r"tasks/trial_rmse_(?P<c>\w+)", "the {c} over the tasks of the per-trial RMSE of the worse joint "
     "(rad). x axis: the trial number (1-based)."),
]


class DescribedWriter:
    """A SummaryWriter whose ``add_scalar`` puts each tag's description (:data:`TAG_DESCRIPTIONS`, units
    and what the x axis is) in the tag's first event, where TensorBoard shows it; everything else is the
    wrapped writer's. ``unit``: the text of ``{unit}`` (network/rules' x axis)."""

    def __init__(self, writer, prefix: str = "", unit: str = "the simulated time in ms") -> None:
        self._writer, self._prefix, self._unit = writer, prefix, unit

    def __getattr__(self, name):
        return getattr(self._writer, name)

    def description(self, tag: str) -> str | None:
        import re

        name = tag[len(self._prefix):] if self._prefix and tag.startswith(self._prefix) else tag
        for pattern, text in TAG_DESCRIPTIONS:
            m = re.fullmatch(pattern, name)
            if m:
                return text.format(unit=self._unit, **m.groupdict())
        return None

    def add_scalar(self, tag, scalar_value, global_step=None, walltime=None, **kwargs):
        described = self._writer.__dict__.setdefault("_afnc_described", set())
        text = None if tag in described else self.description(tag)
        if text is None:
            return self._writer.add_scalar(tag, scalar_value, global_step, walltime, **kwargs)
        from torch.utils.tensorboard.summary import scalar

        described.add(tag)
        summary = scalar(tag, scalar_value)
        meta = summary.value[0].metadata
        meta.plugin_data.plugin_name = "scalars"
        meta.summary_description = text
        self._writer._get_file_writer().add_summary(summary, global_step, walltime)


def write_scalars(writer, rec, prefix: str = "", every: int = 10) -> None:
    """Time series of one record as scalars (tags ``section/metric``; step = time in ms).

    Every tag's description (:class:`DescribedWriter`) gives its units and its x axis. Every ``every``
    control steps: ``tracking/q{i}``, ``tracking/q_d{i}`` (rad; Fig. 7),
    ``error/e{i}`` = q_d{i} - q{i} (rad), ``torque/tau{i}`` (N m). Per learner/law block:
    ``rules/count`` (Fig. 4), ``weights/norm_w{i}``, ``weights/bound_w{i}`` and
    ``weights/norm_over_bound_w{i}`` (Fig. 6; 1.0 = on the projection bound), cumulative
    ``cases/law_*`` and ``cases/learner_*``. Per trial: ``trial/rmse_q{i}``, ``trial/max_q{i}``.
    """
    writer = writer if isinstance(writer, DescribedWriter) else DescribedWriter(writer, prefix)
    steps = range(0, rec.steps, every)
    for k in steps:
        ms = int(round(float(rec.times[k]) * 1000))
        for i in range(rec.error.shape[-1] // 2):
            writer.add_scalar(f"{prefix}tracking/q{i + 1}", float(rec.state[k, 0, i]), ms)
            writer.add_scalar(f"{prefix}tracking/q_d{i + 1}", float(rec.desired[k, i]), ms)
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
            if float(rec.bound[b, i]) > 0:
                writer.add_scalar(f"{prefix}weights/norm_over_bound_w{i + 1}",
                                  float(rec.w_norm[b, i]) / float(rec.bound[b, i]), ms)
    for n in range(rec.trial_rmse.shape[0]):
        for i in range(rec.trial_rmse.shape[-1]):
            writer.add_scalar(f"{prefix}trial/rmse_q{i + 1}", float(rec.trial_rmse[n, 0, i]), n + 1)
            writer.add_scalar(f"{prefix}trial/max_q{i + 1}", float(rec.trial_max[n, 0, i]), n + 1)


class StructureSnapshots:
    """The network's parameters (W, centres, widths) at its structure changes, for TensorBoard histograms.

    ``watch(net)`` (or ``watch_controller(ctrl)``: its ``policy`` network, if any) takes a first
    snapshot; ``take(k)`` takes one when the rule count, the centres or the widths differ from the last
    snapshot; ``chain(callback)`` wraps a progress callback ``callback(k, total)`` (simulate calls it
    every ``callback_every`` steps: the CLI passes ``afnc.update_every``, so the snapshots fall on the
    record's block ends, the steps of rules/count and cases/*) so that every call checks; ``final(k)``
    always takes one (W at the end).
    ``step_scale`` turns k into the TensorBoard step (``dt * 1000`` for the ms of the scalars).
    """

    def __init__(self, dt: float | None = None, step_scale: float | None = None) -> None:
        self.step_scale = step_scale if step_scale is not None else (1.0 if dt is None else 1000.0 * dt)
        self.unit = "the sample number k" if dt is None else "the simulated time in ms"  # (descriptions)
        self.net = None
        self.items: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def watch(self, net) -> None:
        self.net = net
        self.take(0)

    def watch_controller(self, ctrl) -> None:
        net = getattr(ctrl, "policy", None)
        if net is not None:
            self.watch(net)

    def take(self, k: int, force: bool = False) -> None:
        net = self.net
        if net is None:
            return
        c, w = net.centers.detach(), net.widths.detach()
        if not force and self.items:
            _, _, c0, w0 = self.items[-1]
            if c0.shape == c.shape and torch.equal(c0, c.cpu()) and torch.equal(w0, w.cpu()):
                return
        self.items.append((int(k), net.weight.detach().cpu().clone(), c.cpu().clone(), w.cpu().clone()))

    def chain(self, callback=None):
        def cb(k, total):
            self.take(k)
            if callback is not None:
                callback(k, total)
        return cb

    def final(self, k: int) -> None:
        self.take(k, force=True)

    def write(self, writer, prefix: str = "") -> int:
        """Histograms ``network/weight``, ``network/centers``, ``network/widths`` (centres and widths in
        the network's scaled units) and scalar ``network/rules`` at each snapshot; returns how many."""
        writer = DescribedWriter(getattr(writer, "_writer", writer), prefix, self.unit)
        n = 0
        for k, W, c, w in self.items:
            step = int(round(k * self.step_scale))
            writer.add_scalar(f"{prefix}network/rules", c.shape[0], step)
            if c.numel() == 0:
                continue
            writer.add_histogram(f"{prefix}network/weight", W.double(), step)
            writer.add_histogram(f"{prefix}network/centers", c.double(), step)
            writer.add_histogram(f"{prefix}network/widths", w.double(), step)
            n += 1
        return n


def config_text(config) -> str:
    """The whole config as Markdown (a JSON code block) for TensorBoard's text tab."""
    from . import jsonio

    return "\n".join("    " + line for line in jsonio.dumps(config).splitlines())


def flatten_dict(d, prefix=""):
    """Nested dicts as dotted keys; lists as key[i]; None entries dropped (HParams take no None)."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten_dict(v, f"{key}."))
        elif isinstance(v, (list, tuple)):
            for i, item in enumerate(v):
                if isinstance(item, (dict, list, tuple)):
                    out.update(flatten_dict({f"{k}[{i}]": item}, prefix))
                elif item is not None:
                    out[f"{key}[{i}]"] = item
        elif v is not None:
            out[key] = v
    return out


def hparam_value(v):
    """bool, int, str and finite floats as they are; a non-finite float as float (HParams hold it)."""
    if isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


def add_hparams(writer, hparams: dict, metrics: dict) -> None:
    """HParams into ``writer``'s own run (one event file), bools as bools.

    ``SummaryWriter.add_hparams`` stores a bool as the number 1/0 (it tests ``int`` first) and writes
    into a second event file; this writes the same three summaries with each bool's value and type
    made boolean, then the metrics as scalars (the HParams tab reads them from the run's scalars).
    """
    from tensorboard.plugins.hparams import plugin_data_pb2
    from tensorboard.plugins.hparams.api_pb2 import DataType
    from torch.utils.tensorboard.summary import hparams as hparams_summaries

    exp, ssi, sei = hparams_summaries(hparams, metrics)
    bools = {k: v for k, v in hparams.items() if isinstance(v, bool)}
    if bools:
        data = plugin_data_pb2.HParamsPluginData.FromString(ssi.value[0].metadata.plugin_data.content)
        for k, v in bools.items():
            data.session_start_info.hparams[k].bool_value = v
        ssi.value[0].metadata.plugin_data.content = data.SerializeToString()
        data = plugin_data_pb2.HParamsPluginData.FromString(exp.value[0].metadata.plugin_data.content)
        for info in data.experiment.hparam_infos:
            if info.name in bools:
                info.type = DataType.Value("DATA_TYPE_BOOL")
        exp.value[0].metadata.plugin_data.content = data.SerializeToString()
    fw = writer._get_file_writer()
    for summary in (exp, ssi, sei):
        fw.add_summary(summary)
    for k, v in metrics.items():
        writer.add_scalar(k, v)


def _applies(key: str, prefix: str) -> bool:
    return key == prefix or (prefix.endswith(".") and key.startswith(prefix)) or key.startswith(prefix + "[")


#: per controller, the config sections (dotted prefixes) that apply to it
_APPLIES = {
    "afnc": ("duration", "dt", "trial_length", "seed", "input_range_factor", "input_range_weights",
             "controller", "plant.", "trajectory.", "disturbance.", "gains.", "afnc."),
    "rbf_grid": ("duration", "dt", "trial_length", "seed", "input_range_factor", "controller", "plant.",
                 "trajectory.", "disturbance.", "gains.", "rbf.", "afnc.pd", "afnc.Q_scale",
                 "afnc.update_every"),
    "pd": ("duration", "dt", "trial_length", "seed", "controller", "plant.", "trajectory.", "disturbance.",
           "gains.", "afnc.pd"),
}
_APPLIES["pd_exact_ff"] = _APPLIES["pd"]


def gfnn_applicable(d: dict) -> dict:
    """The entries of a GFNNConfig dict that apply to its mode and schedule (for HParams).

    Recursive mode uses no ``lstsq`` or ``first_rule_regressor``; batch mode no ``forgetting``,
    ``window`` or ``rls_*``; "three_phase" no ``beta``, ``gamma``, ``k_w``; "exponential" no ``n_samples``.
    """
    skip = set()
    if d.get("consequents", "batch") == "recursive":
        skip |= {"lstsq", "first_rule_regressor"}
    else:
        skip |= {"forgetting", "window", "rls_p0", "rls_trace_max", "rls_refit"}
    if d.get("schedule", "three_phase") == "three_phase":
        skip |= {"beta", "gamma", "k_w"}
    else:
        skip |= {"n_samples"}
    return {k: v for k, v in d.items() if k not in skip}


def reproduce_hparams(cfg, controller: str | None = None) -> dict:
    """HParams of one ``afnc reproduce``/``compare`` run: the settings that apply to ``controller``
    (default ``cfg.controller``), with their real types; the plant parameters left to the URDF get
    the URDF's values, settings that are None (unused) are left out."""
    from .plants import TwoLinkArm

    d = cfg.to_dict()
    d["afnc"]["gfnn"] = gfnn_applicable(d["afnc"]["gfnn"])
    urdf = TwoLinkArm()
    for name, v in list(d["plant"].items()):
        if v is None and hasattr(urdf, name):
            d["plant"][name] = float(getattr(urdf, name))
    keep = _APPLIES[controller or cfg.controller]
    flat = flatten_dict(d)
    return {k: hparam_value(v) for k, v in flat.items() if any(_applies(k, p) for p in keep)}


def write_reproduction(out: Path, cfg, rec, ctrl, summary: dict, snapshots=None) -> list[Path]:
    """TensorBoard events, figures and hparams of one ``afnc reproduce`` run into ``out``; the PNG paths.

    Writes :func:`write_scalars`' scalars, the network's parameters at its structure changes
    (``snapshots``, a :class:`StructureSnapshots`; histograms ``network/*``), the whole config as text
    (``config``), Figs. 4-7 (``figures/*`` and PNG files) and HParams (:func:`reproduce_hparams`).
    """
    from torch.utils.tensorboard import SummaryWriter

    from .sim.experiment import input_range

    out = Path(out)
    writer = SummaryWriter(log_dir=str(out))
    try:
        write_scalars(writer, rec)
        write_sensing_scalars(writer, rec)
        if snapshots is not None:
            snapshots.write(writer)
        writer.add_text("config", config_text(cfg.to_dict()), 0)
        figs = {"fig4_rules": figure_rules(rec), "fig6_weight_norms": figure_weight_norms(rec),
                "fig7_tracking": figure_tracking(rec)}
        net = getattr(ctrl, "policy", None)
        if net is not None:
            lo, hi = input_range(cfg)
            figs["fig5_membership"] = figure_membership(net, lo, hi)
        paths = []
        for name, fig in figs.items():
            path = out / f"{name}.png"
            save_figure(fig, path, writer, f"figures/{name}")
            paths.append(path)
        rmse = rec.trial_rmse[:, 0]
        metrics = {
            "hparam/final_rules": float(summary["final_rules"]),
            "hparam/rmse_q1_last": float(rmse[-1, 0]),
            "hparam/rmse_q2_last": float(rmse[-1, 1]),
        }
        if rmse.shape[0] >= 3:
            metrics["hparam/rmse_q1_trial3"] = float(rmse[2, 0])
            metrics["hparam/rmse_q2_trial3"] = float(rmse[2, 1])
        add_hparams(writer, reproduce_hparams(cfg), metrics)
    finally:
        writer.close()
    return paths


def plot_membership_functions(model, input_min, input_max, names=None, units=None, title=None):
    """The membership functions of every rule along each input, in raw input units (Fig. 5, ``afnc fit``).

    Args:
        model: a GFNN. input_min, input_max: (r,) the inputs' ranges (the x axes, plus 10 % margins;
            dotted lines mark them). names, units: optional per-input names and units (x-axis labels).
        title: the figure's title (default "membership functions (u rules)").

    One colour per rule in every panel, named in the figure's legend; y axis: the membership grade
    exp(-((x - c_ij) / sigma_ij)^2) in [0, 1].
    """
    r = model.in_features
    cols = min(r, 3)
    rows = math.ceil(r / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols + 1.4, 2.6 * rows), squeeze=False)
    lo = torch.as_tensor(input_min, dtype=torch.float64).cpu()
    hi = torch.as_tensor(input_max, dtype=torch.float64).cpu()
    c = model.centers.detach().double().cpu()
    w = model.widths.detach().double().cpu()
    off = model.input_offset.detach().double().cpu()
    sc = model.input_scale.detach().double().cpu()
    u = model.num_rules
    cmap = plt.get_cmap("tab10" if u <= 10 else "tab20")
    colours = [cmap(j % cmap.N) for j in range(u)]
    handles = []
    for i in range(r):
        ax = axes[i // cols][i % cols]
        pad = 0.1 * float(hi[i] - lo[i])
        x = torch.linspace(float(lo[i]) - pad, float(hi[i]) + pad, 301, dtype=torch.float64)
        xn = (x - off[i]) / sc[i]
        for j in range(u):
            line = ax.plot(x.numpy(), torch.exp(-(((xn - c[j, i]) / w[j, i]) ** 2)).numpy(), lw=1,
                           color=colours[j], label=f"rule {j + 1}")[0]
            if i == 0:
                handles.append(line)
        for b in (lo[i], hi[i]):
            ax.axvline(float(b), color="gray", ls=":", lw=0.8)
        name = names[i] if names and i < len(names) else f"x{i + 1}"
        unit = units[i] if units and i < len(units) else None
        ax.set_title(name)
        ax.set_xlabel(f"{name} ({unit})" if unit else name)
        if i % cols == 0:
            ax.set_ylabel("membership grade")
        ax.set_ylim(0, 1.05)
    for k in range(r, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.suptitle(title or f"membership functions ({u} rules)")
    fig.tight_layout(rect=(0, 0, (3.6 * cols) / (3.6 * cols + 1.4), 1))
    if handles:
        fig.legend(handles=handles, loc="center right", fontsize=7, ncol=1 if u <= 16 else 2,
                   title="rule", title_fontsize=7)
    return fig


def write_fit_run(run, config: dict, history, model, input_min, input_max, summary: dict,
                  names=None, snapshots=None, hparams: dict | None = None,
                  series: dict | None = None) -> Path:
    """TensorBoard events of ``afnc fit`` (and ``afnc demo``) into the run directory ``run``.

    Scalars per sample: rules/num_rules, errors/e_k, thresholds/k_e, thresholds/k_d, thresholds/md_min;
    the summary's numbers under metrics/; the network's parameters at its structure changes
    (``snapshots``, histograms network/*); the config as text; the membership-function figure under
    figures/membership; HParams (``hparams``, default the flattened ``config["gfnn"]``) against the
    summary's numbers; ``series`` (tag -> list of numbers) as scalars over their index. The caller
    writes config.json and creates ``run`` (``cli._common.run_dir``).
    """
    from torch.utils.tensorboard import SummaryWriter

    run = Path(run)
    writer = DescribedWriter(SummaryWriter(str(run)), unit="the sample number k")
    try:
        for rec in history:
            writer.add_scalar("rules/num_rules", rec.num_rules, rec.k)
            writer.add_scalar("errors/e_k", rec.error, rec.k)
            writer.add_scalar("thresholds/k_e", rec.k_e, rec.k)
            writer.add_scalar("thresholds/k_d", rec.k_d, rec.k)
            if math.isfinite(rec.md_min):
                writer.add_scalar("thresholds/md_min", rec.md_min, rec.k)
        for tag, values in (series or {}).items():
            for i, v in enumerate(values):
                writer.add_scalar(tag, float(v), i)
        metrics = {}
        for key, value in summary.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                writer.add_scalar(f"metrics/{key}", value, 0)
                metrics[f"hparam/{key}"] = float(value)
        if snapshots is not None:
            snapshots.write(writer)
        writer.add_text("config", config_text(config), 0)
        writer.add_figure("figures/membership", plot_membership_functions(model, input_min, input_max, names))
        hp = flatten_dict(gfnn_applicable(config.get("gfnn", {}))) if hparams is None else hparams
        add_hparams(writer, {k: hparam_value(v) for k, v in hp.items()}, metrics)
    finally:
        writer.close()
    return run


def write_sensing_scalars(writer, rec, prefix: str = "", every: int = 10) -> None:
    """What the controller measured beside the true state (issue 20), every ``every`` control steps (x:
    ms), only for a run with a measurement model (``rec.measured``): ``sensing/q<i>_true`` and
    ``sensing/q<i>_measured`` (rad), ``sensing/qd<i>_true`` and ``sensing/qd<i>_measured`` (rad/s),
    ``sensing/q<i>_measurement_error`` (measured - true, rad); and the counts ``sensing/rejected_readings``
    and ``actuation/saturated_steps`` where the record has them."""
    meas = getattr(rec, "measured", None)
    if meas is None:
        return
    m = rec.torque.shape[-1]
    for k in range(0, rec.steps, every):
        ms = int(round(float(rec.times[k]) * 1000))
        for i in range(m):
            q, qm = float(rec.state[k, 0, i]), float(meas[k, 0, i])
            writer.add_scalar(f"{prefix}sensing/q{i + 1}_true", q, ms)
            writer.add_scalar(f"{prefix}sensing/q{i + 1}_measured", qm, ms)
            writer.add_scalar(f"{prefix}sensing/q{i + 1}_measurement_error", qm - q, ms)
            writer.add_scalar(f"{prefix}sensing/qd{i + 1}_true", float(rec.state[k, 0, m + i]), ms)
            writer.add_scalar(f"{prefix}sensing/qd{i + 1}_measured", float(meas[k, 0, m + i]), ms)
    if "sensing" in rec.info:
        writer.add_scalar(f"{prefix}sensing/rejected_readings", rec.info["sensing"]["rejected"], 0)
    if "actuation" in rec.info:
        writer.add_scalar(f"{prefix}actuation/saturated_steps", rec.info["actuation"]["saturated_steps"], 0)
