"""Plant single-edit mutants one at a time in a temporary copy of the checkout and see which a test kills.

Usage (from the repository root, with the project's Python):

    python tests/mutate.py                  # every mutant of MUTANTS
    python tests/mutate.py --only prune-boundary draw-order
    python tests/mutate.py --list           # the mutants, without running anything

The working tree is never edited: the checkout's files (tracked and untracked, not ignored: ``git ls-files
-co --exclude-standard``) are copied once into a temporary folder; each mutant replaces one exact string
(which must occur exactly once) in one file of that copy, runs ``pytest -x -q`` on its named tests there,
and puts the file back. A mutant is *killed* when pytest fails (exit status 1), *survived* when it passes;
any other status (a collection error, a timeout) is reported as such. The unmutated copy is run first on
the union of the tests: a red baseline makes the table meaningless, so it stops there.

A mutant is a realistic bug in a mechanism (a comparison inverted, a line dropped, a bound off by one, two
draws swapped), not a syntax error. See tests/MUTATION.md for the habit.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # relative to the repository root
    old: str  # an exact string that occurs once in the file
    new: str
    tests: tuple[str, ...]  # pytest arguments: files or node ids, relative to the root
    why: str = ""


#: issue 24, section 1: the 14 survivors of the second round, each with the tests that now kill it
MUTANTS = [
    Mutant("start-keeps-trip", "afnc_torch/control/network.py",
           "        if self.guard is not None:\n            self.guard.reset()",
           "        if self.guard is not None:\n            pass",
           ("tests/test_guard.py::test_start_of_a_new_run_resets_a_tripped_supervisor",),
           "AFNC.start() does not reset the supervisor"),
    Mutant("gate-weights-unnormalised", "afnc_torch/control/afnc.py",
           "                w = lrn.window_weights()\n                w = w / w.sum()\n",
           "                w = lrn.window_weights()\n",
           ("tests/test_control.py::test_model_gate_follows_its_definition_at_every_sample",),
           "the model gate's window weights not normalised after an edit"),
    Mutant("adopted-ring-pos", "afnc_torch/control/float_plan.py",
           'out["count"], out["pos"] = n, n % window',
           'out["count"], out["pos"] = n, n',
           ("tests/test_control.py::test_an_adopted_full_window_takes_the_next_sample_in_place_of_the_oldest",),
           "an adopted learner state's ring position not wrapped"),
    Mutant("learn-gate-inverted", "afnc_torch/control/afnc.py",
           ".abs().max()) < gate:",
           ".abs().max()) > gate:",
           ("tests/test_control.py::test_learn_gate_learns_only_below_the_gate",),  # (its plant case)
           "the learn gate's comparison inverted"),
    Mutant("prune-boundary", "afnc_torch/learning/learner.py",
           "under = u * p > self._count",
           "under = u * p >= self._count",
           ("tests/test_learning.py::test_pruning_gate_allows_n_equal_to_u_r_plus_1",),
           "pruning's u p > count as >="),
    Mutant("draw-order", "afnc_torch/studies/tasks.py",
           "u(family.amplitude2)\n        scale, freq = u(family.disturbance_scale), u(family.frequency)",
           "u(family.amplitude2)\n        freq, scale = u(family.frequency), u(family.disturbance_scale)",
           ("tests/test_tasks.py::test_draws_follow_the_documented_stream_order",),
           "draw_tasks drawing the frequency before the disturbance scale"),
    Mutant("summary-min-ratio", "afnc_torch/studies/tasks.py",
           "else max(ratios)) if ratios",
           "else min(ratios)) if ratios",
           ("tests/test_tasks.py::test_summary_takes_the_largest_norm_ratio",),
           "summarize_tasks taking min of the bound ratios"),
    Mutant("divergence-cut-frequency", "afnc_torch/studies/tasks.py",
           "int(rec.diverged_at * task.frequency + 1e-9)",
           "int(rec.diverged_at + 1e-9)",
           ("tests/test_tasks.py::test_a_divergence_keeps_the_whole_trials_before_it_at_any_frequency",),
           "the divergence cut dropping x task.frequency"),
    Mutant("meets-claims-track-only", "afnc_torch/studies/tasks.py",
           '"meets_claims": bool(track and final)',
           '"meets_claims": bool(track)',
           ("tests/test_tasks.py::test_meets_claims_needs_the_final_claim_too",),
           "meets_claims = claim_track"),
    Mutant("min-delta-sign", "afnc_torch/offline/refinement.py",
           "best[1] * (1 - cfg.min_delta)",
           "best[1] * (1 + cfg.min_delta)",
           ("tests/test_refine.py::test_min_delta_counts_only_relative_improvements_of_at_least_it",),
           "refinement's (1 - min_delta) as (1 + min_delta)"),
    Mutant("rprop-step-key", "afnc_torch/network/tracking.py",
           'isinstance(opt, torch.optim.Rprop) and key == "step_size"',
           'isinstance(opt, torch.optim.Rprop) and key == "step"',
           ("tests/test_optim_tracking.py",),
           "Rprop's new rows of step_size not started at lr"),
    Mutant("copy-from-no-remap", "afnc_torch/network/gfnn.py",
           "        self._remap_optimizers(ev)\n        ow = other.sync_widths()",
           "        ow = other.sync_widths()",
           ("tests/test_optim_tracking.py::test_copy_from_remaps_a_tracked_optimizer",),
           "copy_from not remapping tracked optimisers"),
    Mutant("atomic-writer-leaves-tmp", "afnc_torch/jsonio.py",
           "        if os.path.exists(tmp):\n            os.unlink(tmp)\n",
           "        pass\n",
           ("tests/test_runs.py::test_jsonio_writes_standard_json_and_reads_it_back",
            "tests/test_checkpoints.py::test_a_failed_write_leaves_nothing"),
           "the atomic writer leaving its temporary file when the write fails"),
    Mutant("csv-most-negative-index", "afnc_torch/offline/datasets.py",
           "-len(header) <= int(item) < len(header)",
           "-len(header) < int(item) < len(header)",
           ("tests/test_cli_fit.py::test_fit_csv_column_selection",),
           "a CSV column chosen by the most negative index refused"),
    # the seventh session's learning rules (docs/sensing.md, "After a change")
    Mutant("memory-never-shortens", "afnc_torch/control/learning_rules.py",
           "        return self.base ** min(p, SHORTEST)",
           "        return self.base",
           ("tests/test_learning_rules.py",),
           "the tracking memory never shortening the learner's memory"),
    Mutant("memory-not-armed", "afnc_torch/control/learning_rules.py",
           "        if not self.armed:\n            return self.base\n",
           "",
           ("tests/test_learning_rules.py",),
           "the tracking memory acting from the cold start (not armed)"),
    Mutant("memory-no-average", "afnc_torch/control/learning_rules.py",
           "ms + a * (e2 - ms)",
           "e2",
           ("tests/test_learning_rules.py",),
           "the tracking memory on the instantaneous error instead of its mean square"),
    Mutant("memory-shortening-unbounded", "afnc_torch/control/learning_rules.py",
           "        if self.max_run is not None and self.run >= self.max_run:",
           "        if self.max_run is not None and self.run >= 10 * self.max_run:",
           ("tests/test_learning_rules.py",),
           "one shortening of the tracking memory lasting past flush_samples"),
    Mutant("memory-stays-armed-after-flush", "afnc_torch/control/learning_rules.py",
           "            self.armed = False\n            self.run = 0\n            return self.base\n"
           "        self.run += 1",
           "            self.run = 0\n            return self.base\n        self.run += 1",
           ("tests/test_learning_rules.py",),
           "the tracking memory re-shortening at once after a flush (not disarmed)"),
    Mutant("flush-samples-off-by-log", "afnc_torch/control/learning_rules.py",
           "math.ceil(math.log(p0) / -math.log(base))",
           "math.ceil(math.log(p0) / -math.log(base) / 2)",
           ("tests/test_learning_rules.py",),
           "the flush bound not where the memory weighs old samples below the prior"),
    Mutant("afnc-memory-without-bound", "afnc_torch/control/afnc.py",
           "            self.gfnn_config.rls_p0)",
           "            None)",
           ("tests/test_learning_rules.py",),
           "the AFNC's tracking memory built without its flush bound"),
    Mutant("width-evidence-ignored", "afnc_torch/learning/learner.py",
           'if cfg.width_evidence == "sample" or self.error_ms > k_e * k_e:',
           'if True or self.error_ms > k_e * k_e:',
           ("tests/test_learning_rules.py",),
           "case C shrinking widths on a one-sample error under width_evidence='memory'"),
    Mutant("width-evidence-no-average", "afnc_torch/learning/learner.py",
           "self.error_ms = e * e if ms is None else ms + ((1.0 - lam) if lam < 1.0 else 1.0 / k) * "
           "(e * e - ms)",
           "self.error_ms = e * e",
           ("tests/test_learning_rules.py",),
           "the width evidence on the sample's error instead of its mean square over the memory"),
    Mutant("width-evidence-not-saved", "afnc_torch/learning/learner.py",
           "        self.error_ms = None if ems is None else float(ems)\n",
           "",
           ("tests/test_learning_rules.py",),
           "the learner's error mean square not restored from its state dict"),
    Mutant("afnc-width-evidence-unset", "afnc_torch/control/afnc.py",
           '            gcfg.setdefault("width_evidence", "memory")',
           '            gcfg.setdefault("width_evidence", "sample")',
           ("tests/test_learning_rules.py",),
           "the AFNC's filtered reading not asking for a sustained error before a width shrink"),
    Mutant("width-every-ignored", "afnc_torch/learning/learner.py",
           "        if cfg.width_every > 1 and self.num_seen",
           "        if False and self.num_seen",
           ("tests/test_learning_rules.py",),
           "width_every not holding a rule's next shrink"),
    Mutant("width-record-not-remapped", "afnc_torch/learning/learner.py",
           "            self._shrunk_at = [s for s, keep in zip(self._shrunk_at, event.keep.tolist())"
           " if keep]",
           "            self._shrunk_at = self._shrunk_at[: int(event.keep.sum())]",
           ("tests/test_learning_rules.py",),
           "the width record not following a rule removal"),
    Mutant("afnc-width-every-unset", "afnc_torch/control/afnc.py",
           '            gcfg.setdefault("width_every"',
           '            gcfg.setdefault("width_every_x"',
           ("tests/test_learning_rules.py",),
           "the AFNC not spacing width shrinks by its filter window"),
    Mutant("filtered-sample-memory-skipped", "afnc_torch/control/afnc.py",
           "        if self.memory is not None:\n            self._sample_memory(k, state)\n"
           "        lrn = self.learner",
           "        lrn = self.learner",
           ("tests/test_learning_rules.py",),
           "the filtered reading's sample not taking its forgetting from the tracking memory"),
]


#: issue 24, section 1: bugs the weak tests (named for more than they checked) let through before they were
#: made to check what their names say (run with --extra)
EXTRA = [
    Mutant("numpy-saturation-no-lower-clamp", "afnc_torch/control/network.py",
           "np.minimum(a, lims[2], out=a)\n                    np.maximum(a, lims[3], out=a)",
           "np.minimum(a, lims[2], out=a)",
           ("tests/test_guard.py::test_saturation_and_trip_per_step",),
           "the NumPy branch of the saturation (simulate's) without its lower clamp"),
    Mutant("csv-columns-ignored", "afnc_torch/offline/datasets.py",
           "x, t = data[:, xi], data[:, ti]",
           "x, t = data[:, :len(xi)], data[:, ti]",
           ("tests/test_cli_fit.py::test_fit_csv_column_selection",),
           "the CSV inputs taken as the first columns whatever --inputs says"),
]


def _copy_checkout(dst: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)


def _pytest(root: Path, tests, timeout: float) -> tuple[int | str, float, str]:
    """(pytest's exit status or "timeout", seconds, the first failure's test and error lines)."""
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
               PYTHONDONTWRITEBYTECODE="1")
    t0 = time.perf_counter()
    try:
        out = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-rf",
                              *tests], cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
        rc, lines = out.returncode, (out.stdout + out.stderr).splitlines()
    except subprocess.TimeoutExpired:
        rc, lines = "timeout", []
    failed = [ln for ln in lines if ln.startswith("FAILED ")][:1]
    error = [ln.strip() for ln in lines if ln.startswith("E ")][:1]
    return rc, time.perf_counter() - t0, " / ".join(failed + error)


def _verdict(rc) -> str:
    return {0: "survived", 1: "killed"}.get(rc, f"error ({rc})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run these mutants only")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--extra", action="store_true", help="also the weak-test mutants (EXTRA)")
    ap.add_argument("-v", "--verbose", action="store_true", help="print each kill's failing test and error")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run (default 600)")
    args = ap.parse_args(argv)
    known = MUTANTS + EXTRA
    mutants = MUTANTS + (EXTRA if args.extra else [])
    if args.only:
        unknown = sorted(set(args.only) - {m.name for m in known})
        if unknown:
            ap.error(f"unknown mutants {unknown}; known: {[m.name for m in known]}")
        mutants = [m for m in known if m.name in args.only]
    if args.list:
        for m in mutants:
            print(f"{m.name:28s} {m.file:28s} {m.why}")
        return 0
    with tempfile.TemporaryDirectory(prefix="afnc-mutate-") as tmp:
        root = Path(tmp)
        _copy_checkout(root)
        for m in mutants:  # every mutant applies (exactly once) before anything runs
            n = (root / m.file).read_text().count(m.old)
            if n != 1:
                print(f"{m.name}: the string to replace occurs {n} times in {m.file}", file=sys.stderr)
                return 2
        union = list(dict.fromkeys(t for m in mutants for t in m.tests))
        rc, sec, why = _pytest(root, union, args.timeout)
        print(f"baseline (no mutant): {'green' if rc == 0 else f'RED ({rc}): {why}'} in {sec:.1f} s")
        if rc != 0:
            return 2
        rows = []
        for m in mutants:
            path = root / m.file
            original = path.read_text()
            path.write_text(original.replace(m.old, m.new, 1))
            try:
                rc, sec, why = _pytest(root, m.tests, args.timeout)
            finally:
                path.write_text(original)
            rows.append((m, _verdict(rc), sec))
            detail = f"\n      {why}" if args.verbose and why else ""
            print(f"  {m.name}: {_verdict(rc)} ({sec:.1f} s){detail}", flush=True)
    print()
    print(f"| {'mutant':28s} | {'file':26s} | {'verdict':9s} | {'s':>5s} | tests")
    print(f"|{'-' * 30}|{'-' * 28}|{'-' * 11}|{'-' * 7}|------")
    for m, verdict, sec in rows:
        tests = ", ".join(t.split("::")[-1] for t in m.tests)
        print(f"| {m.name:28s} | {m.file:26s} | {verdict:9s} | {sec:5.1f} | {tests}")
    killed = sum(v == "killed" for _, v, _ in rows)
    print(f"\n{killed} of {len(rows)} killed")
    return 0 if killed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
