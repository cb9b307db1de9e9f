"""Searches over the settings of ``afnc reproduce``: an Optuna study whose trials are closed-loop runs.

A *space* names key paths of :class:`~afnc_torch.sim.experiment.ReproduceConfig` (the ``--set a.b=v`` paths)
with a range and a scale; each Optuna trial draws a value for each, applies them to a base config and
scores the result with an *objective*:

- ``task``: one task (the base config): the largest per-joint RMSE of the last trial (rad, minimised).
  Every trial's RMSE is reported to Optuna's pruner through :func:`~afnc_torch.simulate`'s
  ``trial_callback``; a run the pruner stops ends there (``optuna.TrialPruned``). A diverged run scores
  :data:`DIVERGED_VALUE`.
- ``family``: N tasks of an ``afnc tasks`` family (``tasks.TaskFamily``), drawn from a seed, scored by the
  share that meets both claims with a tie-break on RMSE (:func:`family_value`, :func:`family_objective`).
  Not pruned (a trial is one pass over the tasks, which a local pool or a Dask cluster runs in parallel).

Storage is any SQLAlchemy URL (SQLite by default, a file under the run directory). Several processes,
machines or Dask tasks that name the same storage and study run trials of one study: that is how
``--workers`` and ``--scheduler`` spread the work (:func:`optimize_worker`). A worker that is killed leaves
its trial RUNNING; with the heartbeat (``heartbeat_interval``) another worker marks it FAIL after
``grace_period`` seconds and Optuna's retry callback queues it again with the same settings.

Optuna is optional (``pip install 'afnc-torch[tune]'``): it is imported when a function needs it.
Nothing here logs or writes files (the CLI, ``afnc_torch/cli/tune.py``, does).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from typing import Any

from ..sim.experiment import ReproduceConfig, apply_override

__all__ = [
    "DIVERGED_VALUE",
    "SCALES",
    "SearchSpace",
    "TuneSettings",
    "apply_params",
    "best_config",
    "family_objective",
    "family_value",
    "importances",
    "load_or_create_study",
    "make_storage",
    "optimize_worker",
    "rank_correlation",
    "require_optuna",
    "task_objective",
    "top_trials",
]

#: the score of a run that diverged (non-finite state or |x| > 1e6) or whose RMSE exceeds it, in rad:
#: above any run that stayed bounded and finite, so that samplers and importances need no infinities
DIVERGED_VALUE = 1e3

#: the scales a space entry may name
SCALES = ("log", "linear", "int", "categorical")

OBJECTIVES = ("task", "family")


def require_optuna():
    """The optuna module, or ModuleNotFoundError saying how to install it."""
    try:
        import optuna
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "afnc tune needs Optuna, an optional dependency: pip install 'afnc-torch[tune]'"
        ) from None
    return optuna


def _assignment(key: str, value) -> str:
    """``key=text`` for apply_override: strings go raw (so "inf", "nominal" parse as they do on --set)."""
    return f"{key}={value}" if isinstance(value, str) else f"{key}={json.dumps(value)}"


def apply_params(base: ReproduceConfig, params: dict[str, Any]) -> ReproduceConfig:
    """``base`` with each ``key.path: value`` of ``params`` applied (as ``--set``); ValueError if unknown."""
    cfg = base
    for key, value in params.items():
        cfg = apply_override(cfg, _assignment(key, value))
    return cfg


@dataclasses.dataclass
class SearchSpace:
    """Key paths of the reproduce config and how to draw each (a space file is this dict as JSON).

    ``params`` maps a key path (``"afnc.kappa"``, ``"afnc.gfnn.k_err"``) to a dict:

    - ``{"scale": "log", "low": a, "high": b}``: float, log-uniform on [a, b] (0 < a < b);
    - ``{"scale": "linear", "low": a, "high": b[, "step": s]}``: float, uniform;
    - ``{"scale": "int", "low": a, "high": b[, "step": s][, "log": true]}``: integer;
    - ``{"scale": "categorical", "choices": [v1, v2, ...]}``: one of the values (numbers, strings such as
      "inf", booleans, null).

    :meth:`check` rejects an unknown key path, scale or field, and values the config refuses, with the
    key path in the message.
    """

    params: dict[str, dict]

    @classmethod
    def from_dict(cls, d: dict) -> SearchSpace:
        if not isinstance(d, dict) or not d:
            raise ValueError("a search space is a non-empty JSON object {key.path: {scale, low, high} | "
                             "{scale: categorical, choices}}")
        params = {}
        for key, spec in d.items():
            if not isinstance(spec, dict):
                raise ValueError(f"space entry {key!r} must be an object, got {spec!r}")
            params[str(key)] = dict(spec)
        return cls(params)

    def to_dict(self) -> dict:
        return {k: dict(v) for k, v in self.params.items()}

    def check(self, base: ReproduceConfig) -> None:
        """ValueError naming the entry if any key path, scale, range or value is not acceptable."""
        for key, spec in self.params.items():
            scale = spec.get("scale")
            if scale not in SCALES:
                raise ValueError(f"space entry {key!r}: scale must be one of {list(SCALES)}, got {scale!r}")
            allowed = {"scale", "choices"} if scale == "categorical" else {"scale", "low", "high", "step"}
            if scale == "int":
                allowed.add("log")
            extra = sorted(set(spec) - allowed)
            if extra:
                raise ValueError(f"space entry {key!r}: unknown field(s) {extra} for scale {scale!r}")
            if scale == "categorical":
                choices = spec.get("choices")
                if not isinstance(choices, list) or not choices:
                    raise ValueError(f"space entry {key!r}: categorical needs a non-empty list 'choices'")
                values = choices
            else:
                lo, hi = spec.get("low"), spec.get("high")
                for name, v in (("low", lo), ("high", hi)):
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                        raise ValueError(f"space entry {key!r}: {name} must be a finite number, got {v!r}")
                if not lo < hi:
                    raise ValueError(f"space entry {key!r}: needs low < high, got {lo} and {hi}")
                if scale == "int" and not (float(lo).is_integer() and float(hi).is_integer()):
                    raise ValueError(f"space entry {key!r}: int bounds must be integers, got {lo}, {hi}")
                if (scale == "log" or (scale == "int" and spec.get("log"))) and lo <= 0:
                    raise ValueError(f"space entry {key!r}: a log scale needs low > 0, got {lo}")
                if "step" in spec and scale == "log":
                    raise ValueError(f"space entry {key!r}: a log scale takes no step")
                values = [int(lo), int(hi)] if scale == "int" else [float(lo), float(hi)]
            for v in values:
                try:
                    apply_params(base, {key: v})
                except (ValueError, TypeError) as exc:
                    raise ValueError(f"space entry {key!r} = {v!r}: {exc}") from None

    def grid(self) -> dict[str, list]:
        """Every value of each entry, for a grid search: categorical choices and int ranges (with their
        step); ValueError for a continuous (log / linear) entry, which has no grid."""
        out = {}
        for key, spec in self.params.items():
            if spec["scale"] == "categorical":
                out[key] = list(spec["choices"])
            elif spec["scale"] == "int" and not spec.get("log"):
                out[key] = list(range(int(spec["low"]), int(spec["high"]) + 1, int(spec.get("step", 1))))
            else:
                raise ValueError(f"space entry {key!r}: a grid needs categorical or int entries, got scale "
                                 f"{spec['scale']!r}")
        return out

    def size(self) -> int:
        """The number of points of :meth:`grid`."""
        return math.prod(len(v) for v in self.grid().values())

    def suggest(self, trial) -> dict[str, Any]:
        """One value per key path from an Optuna trial (``trial.suggest_*``)."""
        out = {}
        for key, spec in self.params.items():
            scale = spec["scale"]
            if scale == "log":
                out[key] = trial.suggest_float(key, float(spec["low"]), float(spec["high"]), log=True)
            elif scale == "linear":
                out[key] = trial.suggest_float(key, float(spec["low"]), float(spec["high"]),
                                               step=spec.get("step"))
            elif scale == "int":
                out[key] = trial.suggest_int(key, int(spec["low"]), int(spec["high"]),
                                             step=int(spec.get("step", 1)), log=bool(spec.get("log", False)))
            else:
                out[key] = trial.suggest_categorical(key, spec["choices"])
        return out


def trial_score(rmse) -> float:
    """The pruner's intermediate value of one trial: max over joints of its RMSE (rad), capped."""
    v = float(rmse.max())
    return v if math.isfinite(v) and v < DIVERGED_VALUE else DIVERGED_VALUE


def task_objective(cfg: ReproduceConfig, trial=None, init: str | None = None) -> tuple[float, dict]:
    """Score one task: (value, attrs). value: max over joints of the last trial's RMSE (rad);
    :data:`DIVERGED_VALUE` if the run diverged. With an Optuna ``trial``, each trial's score
    (:func:`trial_score`) is reported at step i + 1 and the run stops when ``trial.should_prune()``
    (then ``optuna.TrialPruned`` is raised, after the attrs are set on the trial).

    attrs: per-trial RMSE per joint (lists), rules (final, max), diverged_at, wall time. ``init``: the
    warm start's model (loaded afresh for each run: the run refines it in place)."""
    from ..sim.experiment import run

    state = {"pruned": False}

    def hook(i, rmse):
        if trial is None:
            return False
        trial.report(trial_score(rmse), i + 1)
        if trial.should_prune():
            state["pruned"] = True
            return True
        return False

    model = learner_state = None
    if init is not None:
        from .tasks import load_init

        model, learner_state = load_init(init)
    t0 = time.perf_counter()
    rec, _ = run(cfg, trial_callback=hook, model=model, learner_state=learner_state)
    r = rec.trial_rmse[:, 0]
    attrs = {
        "rmse_q1": [float(v) for v in r[:, 0].tolist()],
        "rmse_q2": [float(v) for v in r[:, 1].tolist()],
        "final_rules": int(rec.rules[-1]) if rec.rules.numel() else 0,
        "max_rules": int(rec.rules.max()) if rec.rules.numel() else 0,
        "diverged_at": rec.diverged_at,
        "wall_s": time.perf_counter() - t0,
    }
    # standard JSON only: non-finite RMSE (a diverged run's last partial trial) stored as null
    attrs["rmse_q1"] = [v if math.isfinite(v) else None for v in attrs["rmse_q1"]]
    attrs["rmse_q2"] = [v if math.isfinite(v) else None for v in attrs["rmse_q2"]]
    if rec.diverged_at is not None or r.shape[0] == 0:
        value = DIVERGED_VALUE
    else:
        value = trial_score(r[-1])
    if trial is not None:
        for k, v in attrs.items():
            trial.set_user_attr(k, v)
        if state["pruned"]:
            optuna = require_optuna()
            raise optuna.TrialPruned(f"pruned after trial {r.shape[0]}")
    return value, attrs


def family_value(n_met: int, n: int, rmse_stat: float) -> float:
    """The family objective (minimised): ``(n - n_met + q) / n`` with ``q = s / (s + 0.01)`` of the
    tie-break statistic s (rad; the median over the tasks of the max-joint trial-10 RMSE; a non-finite s
    counts as q = 1 - 1e-9). q lies in [0, 1), so one more task meeting the claims always wins over any
    RMSE, and among equal shares the lower RMSE wins; the share is ``1 - floor(value * n) / n``."""
    if n < 1 or not 0 <= n_met <= n:
        raise ValueError(f"need 0 <= n_met <= n and n >= 1, got {n_met}, {n}")
    s = float(rmse_stat)
    q = s / (s + 0.01) if math.isfinite(s) and s >= 0 else 1.0 - 1e-9
    return (n - n_met + min(q, 1.0 - 1e-9)) / n


@dataclasses.dataclass
class TuneSettings:
    """What every worker of one study needs (plain data: it travels to processes and Dask workers).

    Attributes:
        storage: SQLAlchemy URL of the study's database. study: its name.
        space: the SearchSpace as a dict. base: the base ReproduceConfig as a dict.
        objective: "task" or "family". trials: the study's target count of finished trials (complete or
            pruned): a worker stops when the study holds that many.
        seed: the sampler's seed (worker w uses seed + w; a resumed study offsets it by its trial
            count). grace: pruning starts at trial ``grace``
            (MedianPruner's n_warmup_steps). startup: complete trials before any pruning.
        heartbeat_interval, grace_period: seconds (Optuna's RDBStorage heartbeat; a RUNNING trial whose
            heartbeat is older than grace_period is failed and retried, up to ``max_retry`` times).
        family, n, family_seed: the ``family`` objective's TaskFamily dict, task count and draw seed.
        init: a model (export stem or ``.pt`` resume file) every run starts from (``--init``).
        pruner: "median" or "none". sampler: "tpe", "random" or "grid" (every combination of a space
            of categorical and int entries, each once: a sweep; the study ends when the grid is done).
    """

    storage: str
    study: str
    space: dict
    base: dict
    objective: str = "task"
    trials: int = 20
    seed: int = 0
    grace: int = 4
    startup: int = 5
    heartbeat_interval: int = 5
    grace_period: int = 20
    max_retry: int = 2
    family: dict | None = None
    n: int = 16
    family_seed: int = 0
    pruner: str = "median"
    sampler: str = "tpe"
    init: str | None = None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_storage(settings: TuneSettings):
    """Optuna's RDBStorage for the URL, with the heartbeat and the retry of a failed (stale) trial."""
    import inspect
    import warnings

    optuna = require_optuna()
    storages = optuna.storages
    # Optuna >= 4.9 names it RetryHeartbeatStaleTrialCallback (RetryFailedTrialCallback: the old alias)
    retry_cls = getattr(storages, "RetryHeartbeatStaleTrialCallback", None)
    retry_cls = retry_cls or storages.RetryFailedTrialCallback
    kwargs = {"heartbeat_interval": int(settings.heartbeat_interval),
              "grace_period": int(settings.grace_period)}
    params = inspect.signature(storages.RDBStorage.__init__).parameters
    key = "heartbeat_stale_trial_callback"
    key = key if key in params else "failed_trial_callback"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Optuna marks the retry callback experimental
        kwargs[key] = retry_cls(max_retry=int(settings.max_retry))
    # SQLite: wait for a writer's lock rather than failing at once when several workers write
    engine = {"connect_args": {"timeout": 60}} if settings.storage.startswith("sqlite") else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the heartbeat is marked experimental
        return storages.RDBStorage(settings.storage, engine_kwargs=engine, **kwargs)


def _sampler(settings: TuneSettings, worker: int, offset: int = 0):
    """The sampler of worker ``worker``, seeded ``seed + worker`` (+ 7919 x the trials already in the
    study, when resuming, so that a resumed study draws new points)."""
    optuna = require_optuna()
    seed = int(settings.seed) + int(worker) + 7919 * int(offset)
    if settings.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if settings.sampler == "grid":
        return optuna.samplers.GridSampler(SearchSpace.from_dict(settings.space).grid(), seed=seed)
    if settings.sampler == "tpe":
        # constant_liar: running trials count as bad guesses, so parallel workers do not draw the same point
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True)
    raise ValueError(f"unknown sampler {settings.sampler!r}; choose tpe, random or grid")


def _pruner(settings: TuneSettings):
    optuna = require_optuna()
    if settings.pruner == "none" or settings.objective == "family":
        return optuna.pruners.NopPruner()
    if settings.pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=int(settings.startup),
                                           n_warmup_steps=int(settings.grace), interval_steps=1)
    raise ValueError(f"unknown pruner {settings.pruner!r}; choose median or none")


def load_or_create_study(settings: TuneSettings, worker: int = 0, storage=None):
    """The study (created when absent; resumed when present). A resumed study must have been created with
    the same space, base config and objective (stored as user attributes): ValueError otherwise."""
    optuna = require_optuna()
    storage = make_storage(settings) if storage is None else storage
    study = optuna.create_study(storage=storage, study_name=settings.study, direction="minimize",
                                sampler=_sampler(settings, worker), pruner=_pruner(settings),
                                load_if_exists=True)
    offset = len(study.get_trials(deepcopy=False))
    if offset:  # a resumed study: a sampler seeded as before would draw its first points again
        study.sampler = _sampler(settings, worker, offset)
    attrs = study.user_attrs
    mine = {"space": settings.space, "base": settings.base, "objective": settings.objective,
            "family": settings.family, "n": settings.n, "family_seed": settings.family_seed,
            "init": settings.init}
    if "space" not in attrs:
        for k, v in mine.items():
            study.set_user_attr(k, v)
        if settings.sampler == "grid":
            # every point of the grid queued once, here: workers take queued trials atomically, so
            # parallel workers never run a point twice (GridSampler alone can, when they race)
            grid = SearchSpace.from_dict(settings.space).grid()
            for values in itertools.product(*grid.values()):
                study.enqueue_trial(dict(zip(grid, values)))
    else:
        differs = [k for k, v in mine.items() if attrs.get(k) != json.loads(json.dumps(v))]
        if differs:
            raise ValueError(f"study {settings.study!r} in {settings.storage} was created with other "
                             f"settings ({', '.join(differs)} differ); resume it with the same space, config "
                             "and objective, or name a new --study")
    return study


def finished_trials(study) -> int:
    optuna = require_optuna()
    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return len(study.get_trials(deepcopy=False, states=states))


def optimize_worker(settings: TuneSettings | dict, worker: int = 0, map=None) -> int:
    """Run trials of the study until it holds ``settings.trials`` finished ones; returns how many this
    worker ran. A top-level function of plain data, so a process pool or a Dask worker can run it.

    ``map`` (``map(fn, items)``, as :func:`~afnc_torch.studies.tasks.run_tasks` takes it: a local pool's or
    :func:`~afnc_torch.studies.dask_map`'s) spreads a ``family`` trial's tasks; None: in this process."""
    import torch

    optuna = require_optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if isinstance(settings, dict):
        settings = TuneSettings(**settings)
    if settings.objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {settings.objective!r}; choose one of {list(OBJECTIVES)}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the closed loop's tensors are tiny (see simulate's num_threads)
    try:
        return _optimize(settings, worker, map)
    finally:
        torch.set_num_threads(threads)


def _optimize(settings: TuneSettings, worker: int, map) -> int:
    optuna = require_optuna()
    study = load_or_create_study(settings, worker)
    space = SearchSpace.from_dict(settings.space)
    base = ReproduceConfig.from_dict(settings.base)
    family = None
    if settings.objective == "family":
        from .tasks import TaskFamily

        family = TaskFamily.from_dict(settings.family or {})

    grid = settings.sampler == "grid"

    def objective(trial):
        if grid and not _queued(trial):
            # the queue of grid points is empty (another worker took the last one): nothing left to run
            trial.study.stop()
            raise _GridDone("every grid point is taken")
        cfg = apply_params(base, space.suggest(trial))
        if family is None:
            value, _ = task_objective(cfg, trial, init=settings.init)
            return value
        value, attrs = family_objective(cfg, family, settings.n, settings.family_seed, map=map,
                                        init=settings.init)
        for k, v in attrs.items():
            trial.set_user_attr(k, v)
        return value

    done = 0
    stop = optuna.study.MaxTrialsCallback(settings.trials, states=(optuna.trial.TrialState.COMPLETE,
                                                                   optuna.trial.TrialState.PRUNED))

    def count(study, trial):
        nonlocal done
        done += trial.state != optuna.trial.TrialState.FAIL or "fixed_params" in trial.system_attrs
        if grid and not study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.WAITING,)):
            study.stop()  # no queued grid point left for this worker

    for _ in range(settings.trials + 1):
        if finished_trials(study) >= settings.trials or (grid and not study.get_trials(
                deepcopy=False, states=(optuna.trial.TrialState.WAITING,))):
            break
        try:
            # a combination of values the config refuses (e.g. learn_every not a multiple of
            # update_every) fails its trial, with the message in the storage, and the study goes on
            study.optimize(objective, n_trials=settings.trials, callbacks=[stop, count],
                           gc_after_trial=False, catch=(ValueError, TypeError, _GridDone))
            break
        except (ValueError, optuna.exceptions.UpdateFinishedTrialError) as exc:
            # "Cannot tell a COMPLETE/FAIL trial" (optuna's check before it writes) or "Trial#N has already
            # finished" (the storage's, when the other write lands between the check and this one):
            # another worker finished or failed this trial first (two workers popped one queued trial:
            # SQLite has no row locks; or the heartbeat marked a starved worker's trial stale and queued
            # its retry). The study holds one result per trial; this worker goes on with the next.
            if isinstance(exc, ValueError) and not str(exc).startswith("Cannot tell a"):
                raise
    return done


def _queued(trial) -> bool:
    """Whether a running trial came from the queue (enqueued grid point or a retry: fixed settings)."""
    frozen = trial.study.get_trials(deepcopy=False, states=(require_optuna().trial.TrialState.RUNNING,))
    return any(t.number == trial.number and "fixed_params" in t.system_attrs for t in frozen)


class _GridDone(Exception):  # noqa: N818
    """A grid worker found no queued point left (the trial it was given is failed, and it stops)."""


def family_objective(cfg: ReproduceConfig, family, n: int, seed: int, map=None,
                     workers: int | None = 1, init: str | None = None) -> tuple[float, dict]:
    """Score one config on ``n`` tasks of ``family`` drawn from ``seed`` (``afnc tasks``): (value, attrs).

    value: :func:`family_value` of the count meeting both claims and the median over the tasks of the
    worse joint's last-trial RMSE (a diverged task counts as infinite there). attrs: the shares (meets
    both claims, within 0.05 rad from trial 5, diverged), the last trial's RMSE quantiles and the peak
    rule count's q90. ``map``/``workers``/``init``: as :func:`~afnc_torch.studies.tasks.run_tasks`."""
    from .tasks import draw_tasks, run_tasks, summarize_tasks

    tasks = draw_tasks(family, int(n), int(seed))
    results = run_tasks(cfg, tasks, map=map, workers=workers, init=init)
    s = summarize_tasks(results)
    last = s["trial_rmse_worse_joint"][-1]
    stat = last["q50"] if last["q50"] is not None else math.inf
    attrs = {
        "meets_claims": s["meets_claims"]["share"],
        "track_from_trial5": s["track_from_trial5"]["share"],
        "diverged": s["diverged"]["share"],
        "last_trial_rmse_q50": last["q50"],
        "last_trial_rmse_q90": last["q90"],
        "rules_max_q90": None if s["rules_max"] is None else s["rules_max"]["q90"],
    }
    return family_value(s["meets_claims"]["count"], s["n"], stat), attrs


def top_trials(study, k: int = 10) -> list[dict]:
    """The k best complete trials (lowest value first): number, value, params, the trial's user attrs."""
    optuna = require_optuna()
    done = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            if t.value is not None]
    done.sort(key=lambda t: (t.value, t.number))
    return [{"number": t.number, "value": t.value, "params": dict(t.params), **dict(t.user_attrs)}
            for t in done[:k]]


def best_config(study, base: ReproduceConfig | None = None) -> ReproduceConfig:
    """The base config (the study's own, if None) with the best trial's settings applied."""
    if base is None:
        base = ReproduceConfig.from_dict(study.user_attrs["base"])
    return apply_params(base, study.best_trial.params)


def importances(study) -> dict[str, float] | None:
    """Optuna's parameter importances over the complete trials, normalised to sum 1 (PED-ANOVA, Optuna's
    default evaluator, which needs no scikit-learn; fANOVA would); None when fewer than two complete
    trials leave nothing to compare."""
    import warnings

    optuna = require_optuna()
    done = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if len(done) < 2:
        return None
    ev_cls = getattr(optuna.importance, "PedAnovaImportanceEvaluator", None)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # experimental-feature warnings
            ev = ev_cls() if ev_cls is not None else None
            out = optuna.importance.get_param_importances(study, evaluator=ev)
    except (RuntimeError, ValueError, ImportError):
        return None
    return {k: float(v) for k, v in out.items()}


def rank_correlation(x, y) -> float:
    """Spearman's rank correlation of two equal-length sequences (average ranks for ties)."""
    import torch

    def ranks(v):
        v = torch.as_tensor(v, dtype=torch.float64)
        order = torch.argsort(v, stable=True)
        r = torch.empty_like(v)
        r[order] = torch.arange(len(v), dtype=torch.float64)
        for u in torch.unique(v):  # ties: the mean of their ranks
            m = v == u
            if int(m.sum()) > 1:
                r[m] = r[m].mean()
        return r

    if len(x) != len(y) or len(x) < 2:
        raise ValueError("rank_correlation needs two sequences of the same length >= 2")
    rx, ry = ranks(x), ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = float((rx.square().sum() * ry.square().sum()).sqrt())
    return float((rx * ry).sum()) / den if den > 0 else float("nan")
