"""``afnc tune``: an Optuna study over any settings of the reproduce config (``afnc_torch.studies.tune``).

    afnc tune --space space.json [--objective task] [--trials 40] [--config C] [--set k=v]
              [--storage URL] [--study NAME] [--workers W] [--scheduler ADDRESS] [--logdir DIR]

Writes ``<logdir>/tune/<timestamp>[_<tag>]/``: ``study.db`` (the default SQLite storage; an interrupted
study resumes with ``--study NAME`` under the same ``--logdir``, or ``--storage sqlite:///.../study.db``),
``config.json`` (the best trial's full config, for ``afnc reproduce --config``), ``summary.json``
(settings, counts, best, top trials, parameter importances), ``space.json`` and TensorBoard events
(scalars per trial, the optimisation history and the importances as figures, one HParams session per
trial under ``trials/``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

from ..jsonio import write_json
from ..sim.experiment import ReproduceConfig
from ._common import read_json, removing_on_failure, run_dir
from .reproduce import add_robot_arguments

__all__ = ["add_parser", "run_command"]

#: pruning starts at this trial (1-based) of a run: over 16 random configurations of
#: train/spaces/coldstart_2.json, Spearman's rank correlation of trial-k with trial-10 RMSE was 0.14, 0.57,
#: 0.70, 0.79, 0.81, 0.89, 0.96, 0.99, 0.98 for k = 1..9, first >= 0.9 at k = 7 (benchmarks/tune_grace.py;
#: benchmarks/README.md, "Pruning grace")
DEFAULT_GRACE = 7


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "tune",
        help="an Optuna study over reproduce-config settings (pruned on per-trial RMSE)",
        description="Search the settings named in a space file (key paths of the reproduce config with "
        "a range and a scale) with an Optuna study; writes the best config.json, a table of the top "
        "trials, parameter importances and a TensorBoard run under LOGDIR/tune/<timestamp>/.",
    )
    p.add_argument("--space", default=None, metavar="SPACE.json",
                   help='key paths with ranges, e.g. {"afnc.kappa": {"scale": "log", "low": 5, "high": 60}}'
                   "; scales log, linear, int, categorical (choices); needed unless resuming --study")
    p.add_argument("--objective", default="task", choices=["task", "family"],
                   help="task: the base config's task, max-joint RMSE of the last trial (pruned per "
                   "trial); family: --n tasks of --family drawn from --seed, the share meeting both "
                   "claims with a tie-break on RMSE (afnc_torch.studies.tune.family_value)")
    p.add_argument("--family", default=None, metavar="F.json",
                   help="the family objective's task family (default: afnc tasks' default family; with "
                   "--robot, the robot's family, tasks.robot_family)")
    p.add_argument("--n", type=int, default=16, help="tasks per trial of the family objective (default 16)")
    p.add_argument("--trials", type=int, default=None,
                   help="finished trials (complete or pruned) the study should hold; a resumed study "
                   "runs only the rest (default 40; with --sampler grid, the grid's size)")
    p.add_argument("--config", default=None, help="base config.json (default: the reproduce defaults; "
                   "--robot: experiment.robot_config)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a base-config field, e.g. duration=4 (repeatable)")
    p.add_argument("--init", default=None, metavar="MODEL",
                   help="warm start every run from MODEL (as afnc reproduce --init: adds the warm-start "
                   "settings experiment.WARM_START to the base config unless --config is given)")
    p.add_argument("--seed", type=int, default=0,
                   help="the sampler's seed (worker w: seed + w) and the family's task draw")
    p.add_argument("--storage", default=None, metavar="URL",
                   help="SQLAlchemy URL of the study database (default sqlite:///RUN/study.db); a shared "
                   "database lets processes on several machines join one study")
    p.add_argument("--study", default=None, metavar="NAME",
                   help="study name (default tune-<timestamp>); an existing one in --storage resumes; "
                   "without --storage, a study of that name in LOGDIR/tune/*/study.db (the newest run "
                   "holding one) resumes there")
    p.add_argument("--workers", type=int, default=None,
                   help="task objective: parallel study workers, local processes (default 1) or tasks on "
                   "the Dask cluster of --scheduler (default: its worker threads); family objective: "
                   "local processes running each trial's tasks (default the cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the workers on an existing Dask cluster (dask.distributed.Client(ADDRESS)); "
                   "the storage must then be reachable from its workers (a shared file system or a "
                   "database server)")
    p.add_argument("--grace", type=int, default=DEFAULT_GRACE,
                   help=f"prune only from this trial of a run on (default {DEFAULT_GRACE}, measured)")
    p.add_argument("--startup", type=int, default=5, help="complete trials before any pruning (default 5)")
    p.add_argument("--pruner", default="median", choices=["median", "none"])
    p.add_argument("--sampler", default="tpe", choices=["tpe", "random", "grid"],
                   help="tpe (default), random, or grid: every combination of a space of categorical "
                   "and int entries once (a sweep; --trials then defaults to the grid's size)")
    p.add_argument("--heartbeat", type=int, default=5, metavar="S",
                   help="seconds between a running trial's heartbeats; a trial silent for 4x this is "
                   "failed and retried with the same settings (a killed worker)")
    add_robot_arguments(p)
    p.add_argument("--top", type=int, default=10, help="rows of the top-trials table (default 10)")
    p.add_argument("--logdir", default="runs", help="root of the run directories (default runs)")
    p.add_argument("--tag", default="", help="suffix of the run directory name")
    p.set_defaults(func=run_command)
    return p


def _base_config(args) -> ReproduceConfig:
    """--config (or the defaults), then with --init and no --config the warm-start settings, then --set:
    ``afnc reproduce``'s reading (:func:`.reproduce.load_config`; tune's --seed is the task draw's)."""
    from .reproduce import load_config

    return load_config(argparse.Namespace(config=args.config, init=args.init, set=args.set, duration=None,
                                          dt=None, seed=None, robot=getattr(args, "robot", None),
                                          base=getattr(args, "base", None), tip=getattr(args, "tip", None),
                                          plant=getattr(args, "plant", None)))


def _check_args(args) -> None:
    for name in ("grace", "top", "heartbeat") + (("trials",) if args.trials is not None else ()):
        v = getattr(args, name)
        if v < 1:
            raise ValueError(f"--{name} must be >= 1, got {v}")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.startup < 0:
        raise ValueError(f"--startup must be >= 0, got {args.startup}")
    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    if args.space is None and not (args.study and args.storage):
        if args.study:
            raise ValueError(f"study {args.study!r} is in no {Path(args.logdir) / 'tune'}/*/study.db: give "
                             "--space to create it, or --storage URL (and --logdir) where it is")
        raise ValueError("--space is needed (unless resuming an existing study with --study, and --storage "
                         "or the --logdir it was run under)")


def _family(family, base: ReproduceConfig) -> dict:
    """The family objective's task family as a dict: ``--family`` (file or inline JSON), else the base
    config's robot family (:func:`~afnc_torch.studies.tasks.robot_family`, with ``--robot`` or a robot's
    ``--config``), else ``afnc tasks``' default family."""
    from ..studies.tasks import TaskFamily, robot_family

    if family is not None:
        return TaskFamily.from_dict(read_json(family, "--family")).to_dict()
    if base.robot.name is not None:
        return robot_family(base).to_dict()
    return TaskFamily().to_dict()


def _find_study(logdir, name: str) -> str | None:
    """The storage URL of the newest run under ``logdir/tune/`` whose study.db holds study ``name``."""
    for db in sorted((Path(logdir) / "tune").glob("*/study.db"), reverse=True):  # timestamped: newest first
        url = f"sqlite:///{db.resolve()}"
        try:
            found = _stored_study_attrs(url, name) is not None
        except ValueError:  # not a study database (a half-written one): look further
            continue
        if found:
            return url
    return None


def _stored_study_attrs(storage: str, name: str) -> dict | None:
    """The user attributes of an existing study (None if it does not exist)."""
    from ..studies.tune import require_optuna

    optuna = require_optuna()
    try:
        summaries = optuna.study.get_all_study_summaries(storage)
    except Exception as exc:  # noqa: BLE001 - any database error: say which URL
        raise ValueError(f"--storage {storage}: cannot open the study database ({exc})") from None
    for s in summaries:
        if s.study_name == name:
            return dict(s.user_attrs)
    return None


def run_command(args) -> int:
    from ..studies import tune as T

    try:
        optuna = T.require_optuna()
    except ModuleNotFoundError as exc:
        print(f"afnc tune: error: {exc}", file=sys.stderr)
        return 2
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if args.study and not args.storage:  # resume by name under the same --logdir
        args.storage = _find_study(args.logdir, args.study)
        if args.storage:
            print(f"resuming study {args.study!r} found in {args.storage}")
    _check_args(args)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = args.study or f"tune-{stamp}" + (f"_{args.tag}" if args.tag else "")
    stored = _stored_study_attrs(args.storage, name) if args.storage else None
    if args.space is None:
        if stored is None:
            raise ValueError(f"study {name!r} not found in {args.storage}; give --space to create it")
        # resuming without --space: the study's own settings (a --config/--set must match them)
        space = T.SearchSpace.from_dict(stored["space"])
        base = ReproduceConfig.from_dict(stored["base"])
        if args.config or args.set:
            base = _base_config(args)
        args.objective = stored.get("objective", args.objective)
        args.init = args.init or stored.get("init")
        if args.objective == "family":
            args.family = args.family or json.dumps(stored.get("family") or {})
            args.n = stored.get("n", args.n)
            args.seed = stored.get("family_seed", args.seed)
    else:
        space = T.SearchSpace.from_dict(read_json(args.space, "--space"))
        base = _base_config(args)
    space.check(base)  # every key path, range and value, before anything is written
    if args.init:  # a bad file fails here, before any run directory
        from ..studies.tasks import load_init

        load_init(args.init)
    if args.sampler == "grid":
        grid_size = space.size()  # ValueError for a continuous entry
        args.trials = grid_size if args.trials is None else min(args.trials, grid_size)
    elif args.trials is None:
        args.trials = 40
    family = _family(args.family, base) if args.objective == "family" else None
    client = None
    if args.scheduler:
        from ..studies.cluster import dask_client

        client = dask_client(args.scheduler)
    out = run_dir(args.logdir, "tune", args.tag)
    storage = args.storage or f"sqlite:///{(out / 'study.db').resolve()}"
    settings = T.TuneSettings(
        storage=storage, study=name, space=space.to_dict(), base=base.to_dict(), objective=args.objective,
        trials=args.trials, seed=args.seed, grace=args.grace, startup=args.startup,
        heartbeat_interval=args.heartbeat, grace_period=4 * args.heartbeat, pruner=args.pruner,
        sampler=args.sampler, family=family, n=args.n, family_seed=args.seed,
        init=None if args.init is None else str(Path(args.init).resolve()),
    )
    t0 = time.perf_counter()
    try:
        with removing_on_failure(out):  # a mismatching resumed study fails here, before any trial
            study = T.load_or_create_study(settings)
            write_json(out / "space.json", space.to_dict())
    except BaseException:
        if client is not None:
            client.close()
        raise
    print(f"study {name!r} in {storage}")
    print(f"resume: afnc tune --study {name} --storage {storage} --trials {args.trials}")
    interrupted, failure = False, None
    try:
        _optimize(settings, study, args.workers, client)
    except KeyboardInterrupt:
        interrupted = True
        print("interrupted: the finished trials are in the study; resume with the command above",
              file=sys.stderr)
    except Exception as exc:  # noqa: BLE001 - a worker's error: the study so far is still summarised
        failure = f"{type(exc).__name__}: {exc}"
        print(f"afnc tune: error in a worker: {failure}", file=sys.stderr)
    finally:
        if client is not None:
            client.close()
    study = T.load_or_create_study(settings)
    summary = _summarize(T, study, settings, args, time.perf_counter() - t0)
    summary["error"] = failure
    if summary["counts"].get("COMPLETE", 0):
        write_json(out / "config.json", T.best_config(study, base).to_dict())
    _write_tensorboard(T, out, study, summary)
    write_json(out / "summary.json", summary)
    _print_table(summary, args.top)
    print(f"wrote {out}")
    return 130 if interrupted else (2 if failure else 0)


def _in_thread(target, errors: list):
    """Start ``target()`` in a daemon thread (an exception goes to ``errors``, for the main thread to
    report); returns the thread's ``is_alive``."""

    def work():
        try:
            target()
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            errors.append(exc)

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    return thread.is_alive


def _optimize(settings, study, workers, client) -> None:
    """Run the study's workers (a thread here, local processes, or Dask tasks) with a progress bar that
    follows the study's finished trials in the storage."""
    from tqdm import tqdm

    from ..studies import tune as T

    target = settings.trials
    done0 = T.finished_trials(study)
    futures, errors = [], []
    pool = None
    if settings.objective == "family":
        # one study worker here; each trial's tasks go to a local pool (kept for the whole study) or to
        # the Dask cluster
        mapper = None
        if client is not None:
            from ..studies.cluster import dask_map

            mapper = dask_map(client)
        elif (workers or os.cpu_count() or 1) > 1:
            import concurrent.futures as cf
            import multiprocessing as mp

            from ..studies.tasks import worker_init

            pool = cf.ProcessPoolExecutor(workers or os.cpu_count(), mp_context=mp.get_context("spawn"),
                                          initializer=worker_init)
            mapper = pool.map

        alive = _in_thread(lambda: T.optimize_worker(settings.to_dict(), 0, map=mapper), errors)

        def collect():
            if pool is not None:
                pool.shutdown()
    elif client is not None:
        W = workers or max(1, sum(client.nthreads().values()))
        futures = [client.submit(T.optimize_worker, settings.to_dict(), w, pure=False,
                                 key=f"afnc-tune-{settings.study}-{w}") for w in range(W)]

        def alive():
            return any(not f.done() for f in futures)

        def collect():
            for f in futures:
                if f.status == "error":
                    errors.append(f.exception())
    elif (workers or 1) == 1:
        alive = _in_thread(lambda: T.optimize_worker(settings.to_dict(), 0), errors)

        def collect():
            pass
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        pool = cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))
        futures = [pool.submit(T.optimize_worker, settings.to_dict(), w) for w in range(workers)]

        def alive():
            return any(not f.done() for f in futures)

        def collect():
            for f in futures:
                if f.exception() is not None:
                    errors.append(f.exception())
            pool.shutdown()

    bar = tqdm(total=target, initial=min(done0, target), desc="tune", unit="trial", disable=None)
    try:
        seen = done0
        while alive():
            time.sleep(0.5)
            n = T.finished_trials(study)
            if n > seen:
                bar.update(min(n, target) - min(seen, target))
                seen = n
                best = _best_value(study)
                if best is not None:
                    bar.set_postfix(best=f"{best:.4g}")
        n = T.finished_trials(study)
        bar.update(max(0, min(n, target) - min(seen, target)))
    except KeyboardInterrupt:
        for f in futures:
            f.cancel()
        if pool is not None:  # stop the local workers now: their running trials go stale, and are
            # retried (same settings) when the study resumes (the heartbeat's grace period)
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        bar.close()
    collect()
    if errors:
        raise errors[0]


def _best_value(study):
    try:
        return study.best_value
    except ValueError:
        return None


def _summarize(T, study, settings, args, wall: float) -> dict:
    optuna = T.require_optuna()
    trials = study.get_trials(deepcopy=False)
    counts: dict[str, int] = {}
    for t in trials:
        counts[t.state.name] = counts.get(t.state.name, 0) + 1
    retried = [t.number for t in trials if "failed_trial" in t.system_attrs]
    complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    best = None
    if complete:
        b = study.best_trial
        best = {"number": b.number, "value": b.value, "params": dict(b.params)}
    return {
        "study": settings.study,
        "storage": settings.storage,
        "objective": settings.objective,
        "target_trials": settings.trials,
        "counts": counts,
        "retried_trials": retried,
        "best": best,
        "top_trials": T.top_trials(study, args.top),
        "importances": T.importances(study),
        "pruner": {"name": settings.pruner, "grace": settings.grace, "startup": settings.startup},
        "sampler": {"name": settings.sampler, "seed": settings.seed},
        "heartbeat": {"interval_s": settings.heartbeat_interval, "grace_period_s": settings.grace_period},
        "space": settings.space,
        "wall_time_s": wall,
        "scheduler": args.scheduler,
        "workers": args.workers,
    }


def _print_table(summary: dict, top: int) -> None:
    c = summary["counts"]
    print(f"trials: {c.get('COMPLETE', 0)} complete, {c.get('PRUNED', 0)} pruned, "
          f"{c.get('FAIL', 0)} failed; {summary['wall_time_s']:.1f} s")
    rows = summary["top_trials"][:top]
    if not rows:
        print("no complete trial")
        return
    keys = list(summary["space"])
    extra = [k for k in ("meets_claims", "diverged") if k in rows[0]]  # the family objective's shares
    head = ["#", "value"] + extra + keys
    cells = [[str(r["number"]), f"{r['value']:.5g}"] + [f"{r[k]:.2f}" for k in extra]
             + [_cell(r["params"].get(k)) for k in keys] for r in rows]
    widths = [max(len(h), *(len(row[i]) for row in cells)) for i, h in enumerate(head)]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))
    imp = summary["importances"]
    if imp:
        print("importance: " + ", ".join(f"{k} {v:.2f}" for k, v in imp.items()))


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _write_tensorboard(T, out: Path, study, summary: dict) -> None:
    """Scalars per trial, the optimisation history and importances as figures, and one HParams session
    per trial (``trials/<number>``: its settings and metrics)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from torch.utils.tensorboard import SummaryWriter

    optuna = T.require_optuna()
    trials = sorted(study.get_trials(deepcopy=False), key=lambda t: t.number)
    writer = SummaryWriter(log_dir=str(out))
    try:
        best = math.inf
        xs, ys, bx, by, px, py = [], [], [], [], [], []
        for t in trials:
            if t.state == optuna.trial.TrialState.COMPLETE and t.value is not None:
                best = min(best, t.value)
                writer.add_scalar("tune/value", t.value, t.number)
                writer.add_scalar("tune/best_value", best, t.number)
                xs.append(t.number)
                ys.append(t.value)
                bx.append(t.number)
                by.append(best)
            elif t.state == optuna.trial.TrialState.PRUNED and t.intermediate_values:
                px.append(t.number)
                py.append(t.intermediate_values[max(t.intermediate_values)])
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(xs, ys, "o", ms=4, label="complete")
        if px:
            ax.plot(px, py, "x", color="gray", ms=4, label="pruned (last reported)")
        if bx:
            ax.step(bx, by, where="post", color="C3", label="best so far")
        ax.set_yscale("log")
        ax.set_xlabel("trial")
        ax.set_ylabel("objective")
        ax.set_title("optimisation history")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "optimization_history.png", dpi=110)
        writer.add_figure("figures/optimization_history", fig, 0)
        imp = summary.get("importances")
        if imp:
            fig, ax = plt.subplots(figsize=(6, 0.5 + 0.35 * len(imp)))
            names = list(imp)[::-1]
            ax.barh(names, [imp[k] for k in names])
            ax.set_xlabel("importance (PED-ANOVA)")
            fig.tight_layout()
            fig.savefig(out / "importances.png", dpi=110)
            writer.add_figure("figures/importances", fig, 0)
            writer.add_text("tune/importances", "\n".join(f"- {k}: {v:.3f}" for k, v in imp.items()), 0)
    finally:
        writer.close()
    for t in trials:
        if t.state not in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED):
            continue
        hp = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in t.params.items()}
        last = t.intermediate_values[max(t.intermediate_values)] if t.intermediate_values else math.nan
        metrics = {
            "hparam/value": float(t.value) if t.value is not None else float(last),
            "hparam/pruned": float(t.state == optuna.trial.TrialState.PRUNED),
            "hparam/trials_run": float(len(t.intermediate_values)),
        }
        w = SummaryWriter(log_dir=str(out / "trials" / f"{t.number:04d}"))
        try:
            for step, v in sorted(t.intermediate_values.items()):
                w.add_scalar("trial/score", v, step)
            w.add_hparams(hp, metrics, run_name=".")
        finally:
            w.close()
