"""The G-FNN learner's configuration (spec sections 2 and 3): :class:`GFNNConfig`, its presets and range
checks, and the registries it names: the threshold schedules of §2.2 step 3 (:data:`SCHEDULES`) and the
width rules of new rules of §2.3 (:data:`WIDTH_RULES`), with the choices of its string fields
(:data:`CASES` of §2.2 step 4, :data:`CONSEQUENTS`, :data:`REFIT_WEIGHTS`, :data:`FIRST_RULE_REGRESSORS`).

No equation of the network lives here; the learner (:mod:`afnc_torch.learning.learner`) reads the config.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from torch import Tensor

from ..linalg import ERR_METHODS, LSTSQ

__all__ = [
    "CASES",
    "CONSEQUENTS",
    "FIRST_RULE_REGRESSORS",
    "GFNNConfig",
    "REFIT_WEIGHTS",
    "SCHEDULES",
    "WIDTH_EVIDENCE",
    "WIDTH_RULES",
]

CASES = ("A", "B", "C", "D")
CONSEQUENTS = ("batch", "recursive")
REFIT_WEIGHTS = ("forgetting", "uniform")
WIDTH_EVIDENCE = ("sample", "memory")
FIRST_RULE_REGRESSORS = ("reference", "standard")


# ---------------------------------------------------------------------------------------------- schedules
def _three_phase(cfg: GFNNConfig, k: int, n: int | None) -> tuple[float, float, float]:
    """GD-FNN thresholds (spec §2.2 step 3): coarse, decaying, fine over thirds of n samples."""
    if n is None:
        raise ValueError('schedule "three_phase" needs n_samples (fit() takes it from the data)')
    d_max, d_min = cfg.d_max, cfg.d_min
    if k <= n / 3:
        return cfg.e_max, d_max, 0.8
    if k < 2 * n / 3:
        beta = (cfg.e_min / cfg.e_max) ** (3 / n)
        gamma = (d_min / d_max) ** (3 / n)
        return max(cfg.e_max * beta ** (k - n / 3), cfg.e_min), max(d_max * gamma ** (k - n / 3), d_min), 0.9
    return cfg.e_min, d_min, 0.95


def _exponential(cfg: GFNNConfig, k: int, n: int | None) -> tuple[float, float, float]:
    """G-FNN thresholds for open-ended streams: k_e = max(e_max β^k, e_min), k_d = max(d_max γ^k, d_min)."""
    return (
        max(cfg.e_max * cfg.beta**k, cfg.e_min),
        max(cfg.d_max * cfg.gamma**k, cfg.d_min),
        cfg.k_w,
    )


SCHEDULES: dict[str, Callable[[GFNNConfig, int, int | None], tuple[float, float, float]]] = {
    "three_phase": _three_phase,
    "exponential": _exponential,
}


# ---------------------------------------------------------------------------------------------- width rules
def _overlap_width(cfg: GFNNConfig, x: float, cand: list[float], d: float) -> float:
    """σ = k·d_i, d_i the distance to the nearest candidate centre, boundaries included (spec §2.3)."""
    return cfg.k_overlap * d


def _neighbour_width(cfg: GFNNConfig, x: float, cand: list[float], d: float) -> float:
    """σ = max(distance to the left and right neighbouring centres) / sqrt(ln(1/ε_min)) (spec §2.3)."""
    left = [x - c for c in cand if c < x]
    right = [c - x for c in cand if c > x]
    dist = max(min(left) if left else 0.0, min(right) if right else 0.0)
    return (dist if dist > 0 else d) / cfg.d_max


WIDTH_RULES: dict[str, Callable[[GFNNConfig, float, list[float], float], float]] = {
    "overlap": _overlap_width,
    "neighbour": _neighbour_width,
}


# ---------------------------------------------------------------------------------------------- config
def _pos(name: str, v: Any, *, allow_zero: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    if v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return float(v)


@dataclasses.dataclass
class GFNNConfig:
    """Parameters of the G-FNN learning algorithm (spec sections 2 and 3); save with ``asdict``.

    The defaults are the nonlinear-system-identification set of spec §3 in the reference semantics.

    Attributes:
        e_max, e_min: error thresholds, e_max >= e_min > 0 (§2.2).
        eps_min, eps_max: ε-completeness levels, 0 < ε_min < ε_max < 1; d_max = sqrt(ln(1/ε_min)),
            d_min = sqrt(ln(1/ε_max)).
        k_overlap: the overlap factor k of new widths (§2.3). k_mf: reuse distance of membership
            functions (§2.1, §2.3). k_err: significance threshold of pruning (§2.5).
        schedule: "three_phase" (needs ``n_samples``; ``fit`` takes len(data)) or "exponential" (uses
            ``beta``, ``gamma``, ``k_w``).
        width_rule: "overlap" (σ = k·d) or "neighbour" (§2.3).
        consequents: "batch" (least squares over all samples after every sample) or "recursive" (RLS
            with ``forgetting`` and an ERR window of ``window`` samples).
        lstsq: "minnorm" or "basic" (§2.6); used by the batch mode and the first rule's fit.
        input_range: (mins, maxs), r floats each, or None (``fit`` takes them from its data; ``observe``
            needs them).
        scale_inputs: map input_range onto [-1, 1] inside the network (§2.0); k_mf, k_overlap are then
            in scaled units. Off by default (the reference works in raw units).
        rls_p0: covariance of a new unknown in recursive mode (P block p0·I).
        rls_trace_max: bound on trace(P) under forgetting (None: p0 times the number of unknowns).
        rls_refit: recursive mode: after a structure edit, re-solve W and P by regularised least squares
            over the window (True, the default). False is plain RLS (spec §2.6), which keeps the old W
            and P of the old regressor: on a 300-sample two-input function it ends 10x less accurate
            than batch mode (RMSE 0.138 against 0.014; 0.014 with the refit). Batch mode ignores it.
        refit_weights: how the refit weighs the window's samples under ``forgetting`` < 1: "forgetting"
            (the default: sample of age a, in samples, by forgetting^a, as the recursion weighs it, so a
            structure edit does not bring back data the recursion had forgotten) or "uniform" (all 1, the
            behaviour before issue 11). The regulariser stays I/p0 either way (a new unknown's prior).
        max_rules: budget; when full, case A adds no rule (the record says ``budget_full``) but pruning
            still runs. None: no budget.
        prune_underdetermined: also prune when u(r+1) exceeds the samples (or the window); the ERR of
            dependent columns then counts as zero. Off by default (the reference never does).
        first_rule_regressor: "reference" fits the first rule on [φ_1, x_1..x_r] (the reference's
            quirk, §2.1); "standard" on its own regressor φ_1·[1, x]. Batch mode only: the recursive
            mode starts RLS from W = 0, P = p0·I at the first sample.
        first_width_divisor: the first rule's width is max(|x - min|, |x - max|) / this (0.8, the
            reference's rounding of sqrt(ln(1/ε_min)) = 0.8326).
        err_tol: relative tolerance under which a Gram-Schmidt column counts as dependent (0: exactly zero).
        err_method: "gram_schmidt" (classical GS, the reference), "householder" (LAPACK QR; the same
            ratios up to rounding, faster for wide windows) or "cholesky" (from the Gram matrix of
            [H T]; about half the QR's cost, Householder where the Gram matrix is ill-conditioned).
        min_width: floor on every width (safety for long streams; never reached in the references).
        width_every: a rule's widths shrink (case C, §2.4) at most once in this many samples: 1 (the
            spec's, the default) at any sample. More where successive samples are not independent
            evidence: the AFNC's "filtered" reading makes each target from 2N + 1 control steps, so
            consecutive samples share most of theirs, and one error seen through the same window would
            otherwise narrow the same rule several times (docs/sensing.md, "After a change").
        width_evidence: what case C's error test reads before a width shrink: "sample" (the spec's, the
            default): the sample's a-priori error e_k > k_e; "memory": also the mean square of the
            a-priori errors over the learner's memory (weights (1 - forgetting) on the newest, the
            forgetting of each sample; a running mean without forgetting) above k_e², so that a sustained
            error narrows a rule and a noise excursion of one sample does not (the AFNC's "filtered"
            reading: docs/sensing.md, "A stationary learner under noise").
    """

    e_max: float = 1.0
    e_min: float = 0.03
    eps_min: float = 0.5
    eps_max: float = 0.8
    k_overlap: float = 1.35
    k_mf: float = 0.8
    k_err: float = 0.01
    schedule: str = "three_phase"
    n_samples: int | None = None
    beta: float = 0.99
    gamma: float = 0.99
    k_w: float = 0.9
    width_rule: str = "overlap"
    consequents: str = "batch"
    forgetting: float = 1.0
    window: int = 200
    lstsq: str = "minnorm"
    input_range: tuple[tuple[float, ...], tuple[float, ...]] | None = None
    scale_inputs: bool = False
    rls_p0: float = 1e4
    rls_trace_max: float | None = None
    rls_refit: bool = True
    refit_weights: str = "forgetting"
    max_rules: int | None = None
    prune_underdetermined: bool = False
    first_rule_regressor: str = "reference"
    first_width_divisor: float = 0.8
    err_tol: float = 0.0
    err_method: str = "gram_schmidt"
    min_width: float = 1e-12
    width_every: int = 1
    width_evidence: str = "sample"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError (TypeError for wrong types) naming the first invalid field."""
        for name in ("e_max", "e_min", "k_overlap", "first_width_divisor", "rls_p0", "min_width"):
            setattr(self, name, _pos(name, getattr(self, name)))
        for name in ("k_mf", "k_err", "err_tol"):
            setattr(self, name, _pos(name, getattr(self, name), allow_zero=True))
        if self.e_min > self.e_max:
            raise ValueError(f"need e_min <= e_max, got e_min={self.e_min}, e_max={self.e_max}")
        for name in ("eps_min", "eps_max"):
            v = _pos(name, getattr(self, name))
            if not v < 1:
                raise ValueError(f"{name} must be in (0, 1), got {v}")
            setattr(self, name, v)
        if not self.eps_min < self.eps_max:
            raise ValueError(f"need eps_min < eps_max, got {self.eps_min}, {self.eps_max}")
        for name in ("beta", "gamma", "k_w"):
            v = _pos(name, getattr(self, name))
            if not (v < 1 or (name == "k_w" and v == 1)):
                raise ValueError(f"{name} must be in (0, 1){' or 1' if name == 'k_w' else ''}, got {v}")
            setattr(self, name, v)
        v = _pos("forgetting", self.forgetting)
        if v > 1:
            raise ValueError(f"forgetting must be in (0, 1], got {v}")
        self.forgetting = v
        for name, choices in (
            ("schedule", SCHEDULES),
            ("width_rule", WIDTH_RULES),
            ("consequents", CONSEQUENTS),
            ("lstsq", LSTSQ),
            ("first_rule_regressor", FIRST_RULE_REGRESSORS),
            ("err_method", ERR_METHODS),
            ("refit_weights", REFIT_WEIGHTS),
            ("width_evidence", WIDTH_EVIDENCE),
        ):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in choices:
                raise ValueError(f"unknown {name} {value!r}; choose one of {sorted(choices)}")
        for name in ("n_samples", "max_rules", "window", "width_every"):
            value = getattr(self, name)
            if value is None and name not in ("window", "width_every"):
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                none = " or None" if name not in ("window", "width_every") else ""
                raise ValueError(f"{name} must be a positive int{none}, got {value!r}")
        if self.rls_trace_max is not None:
            self.rls_trace_max = _pos("rls_trace_max", self.rls_trace_max)
        for name in ("scale_inputs", "prune_underdetermined", "rls_refit"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.input_range is not None:
            self.input_range = _check_range(self.input_range)

    @property
    def d_max(self) -> float:
        """sqrt(ln(1/ε_min)), the coarse distance threshold."""
        return math.sqrt(math.log(1 / self.eps_min))

    @property
    def d_min(self) -> float:
        """sqrt(ln(1/ε_max)), the fine distance threshold."""
        return math.sqrt(math.log(1 / self.eps_max))

    @classmethod
    def stream(cls, input_range: Any, **overrides: Any) -> GFNNConfig:
        """A preset for online learning on an open-ended stream: only the data's input range is needed.

        The "exponential" schedule (no ``n_samples``), recursive consequents (RLS over a window, with the
        refit after each edit), inputs scaled onto [-1, 1] (``scale_inputs``, so the distances and widths
        mean the same whatever the data's units), new widths at k = 2 times the distance (``k_overlap``)
        and pruning at ``k_err = 0.002``: with the defaults' k = 1.35 and k_err = 0.01 in scaled units,
        pruning removes what the error criterion adds, sample after sample (rule churn, which
        :class:`GFNNLearner` warns about). On 3,000 random samples of sin(x1) cos(x2) on [-2, 2]^2 it
        ends with 7 rules and a test RMSE of 0.005 at about 0.15 ms per sample
        (``benchmarks/learner_stream.py``).

        Args:
            input_range: (mins, maxs), r floats each: the range the stream's inputs cover.
            overrides: any other field, e.g. ``e_min`` or ``max_rules``.
        """
        settings = {"schedule": "exponential", "consequents": "recursive", "scale_inputs": True,
                    "k_overlap": 2.0, "k_err": 0.002}
        settings.update(overrides)
        return cls(input_range=input_range, **settings)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GFNNConfig:
        """The config saved by ``dataclasses.asdict``; unknown keys are rejected with ValueError.

        The strings "Infinity", "-Infinity" and "NaN" (how :mod:`afnc_torch.jsonio` writes non-finite
        floats in standard JSON) are taken as those floats."""
        if not isinstance(d, dict):
            raise TypeError(f"a config must be a dict, got {type(d).__name__}")
        from ..jsonio import decode

        d = decode(d)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown GFNNConfig field(s) {unknown}; known: {sorted(names)}")
        return cls(**d)


def _check_range(rng: Any) -> tuple[tuple[float, ...], tuple[float, ...]]:
    if isinstance(rng, Tensor):
        rng = rng.tolist()
    try:
        mins, maxs = rng
        mins = tuple(float(v) for v in (mins.tolist() if isinstance(mins, Tensor) else mins))
        maxs = tuple(float(v) for v in (maxs.tolist() if isinstance(maxs, Tensor) else maxs))
    except (TypeError, ValueError):
        raise ValueError(f"input_range must be a pair (mins, maxs) of float sequences, got {rng!r}") from None
    if len(mins) != len(maxs) or not mins:
        raise ValueError(f"input_range mins and maxs must have the same positive length, got {len(mins)}, "
                         f"{len(maxs)}")
    if not all(math.isfinite(v) for v in mins + maxs):
        raise ValueError("input_range contains NaN or inf")
    if not all(hi > lo for lo, hi in zip(mins, maxs)):
        raise ValueError(f"input_range needs max > min for every input, got {mins}, {maxs}")
    return mins, maxs

