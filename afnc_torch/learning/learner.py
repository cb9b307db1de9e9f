"""The G-FNN learning algorithm: online structure and parameter learning (spec section 2).

:class:`GFNNLearner` takes one sample (x_k, t_k) at a time (:meth:`GFNNLearner.observe`) and edits a
:class:`~afnc_torch.network.gfnn.GFNN` in place: it adds rules (case A, §2.3), removes duplicate centres and
insignificant rules (§2.5, by the error reduction ratio), shrinks widths (case C, §2.4) and updates the
consequents after every sample (§2.6) by least squares over all samples seen (``consequents="batch"``,
the reference semantics) or by recursive least squares with a forgetting factor and a sliding ERR
window (``consequents="recursive"``, bounded cost per sample for online control).

Everything is configured by :class:`GFNNConfig`; the threshold schedules (§2.2 step 3) and the width
rules of new rules (§2.3) are small registries, :data:`SCHEDULES` and :data:`WIDTH_RULES`.

Structure learning works in the network's scaled input space (identity unless ``scale_inputs``, which
maps ``input_range`` onto [-1, 1] inside the network, spec §2.0): centres, widths, ``k_mf`` and
``k_overlap`` are in those units. The defaults reproduce the reference results of spec §4.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ..linalg import ERR_METHODS, LSTSQ, RLSWork, err_cholesky_of, rls_grow, rls_shrink, rls_update_
from ..network import GFNN, MATMUL_PAIRS, ResizeEvent, regressor_cpu, regressor_terms

__all__ = [
    "CASES",
    "GFNNConfig",
    "GFNNLearner",
    "RuleChurnWarning",
    "SCHEDULES",
    "StepRecord",
    "WIDTH_RULES",
    "case_counts",
]

STATE_VERSION = 1
# rule churn (see GFNNLearner._note_churn): this many rules both added and removed within CHURN_SPAN samples
CHURN_SPAN, CHURN_EDITS = 200, 20


class RuleChurnWarning(UserWarning):
    """The learner keeps adding and pruning rules (see :meth:`GFNNLearner.observe`)."""
CASES = ("A", "B", "C", "D")
CONSEQUENTS = ("batch", "recursive")
REFIT_WEIGHTS = ("forgetting", "uniform")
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
        ):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in choices:
                raise ValueError(f"unknown {name} {value!r}; choose one of {sorted(choices)}")
        for name in ("n_samples", "max_rules", "window"):
            value = getattr(self, name)
            if value is None and name != "window":
                continue
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int{' or None' if name != 'window' else ''}, "
                                 f"got {value!r}")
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


# ---------------------------------------------------------------------------------------------- records
def _tensor_of(values: list[float]) -> Tensor:
    """A float64 CPU tensor of a list of Python floats (exact: the learner's list samples, see
    ``GFNNLearner._fast_lists``)."""
    return torch.tensor(values, dtype=torch.float64)


@dataclasses.dataclass
class StepRecord:
    """What one :meth:`GFNNLearner.observe` call saw and did (never NaN).

    Attributes:
        k: 1-based index of the sample (N, samples seen including this one).
        case: "A", "B", "C" or "D" (spec §2.2), or "first" for the sample that created the first rule.
        error: e_k, the a-priori RMS error over outputs of this sample.
        md_min: the distance to the nearest rule before any edit (inf with no rules).
        nearest: index J of that rule before any edit (-1 with no rules).
        k_e, k_d, k_w: the thresholds and width factor in force.
        num_rules: u after the step.
        added: rules added (0 or 1). removed: rules removed (duplicate centre and pruned).
        widths_changed: whether case C changed any width of rule J.
        budget_full: case A found the rule budget (``max_rules``) full and added no rule.
    """

    k: int
    case: str
    error: float
    md_min: float
    nearest: int
    k_e: float
    k_d: float
    k_w: float
    num_rules: int
    added: int = 0
    removed: int = 0
    widths_changed: bool = False
    budget_full: bool = False

    @property
    def structure_changed(self) -> bool:
        """A rule was added, removed or reshaped (the AFNC's cue to re-take W(0))."""
        return bool(self.added or self.removed or self.widths_changed)


def case_counts(history: Sequence[StepRecord]) -> dict[str, int]:
    """How many samples of a history fell in each case A-D (the first sample counts in none)."""
    counts = dict.fromkeys(CASES, 0)
    for rec in history:
        if rec.case in counts:
            counts[rec.case] += 1
    return counts


# ---------------------------------------------------------------------------------------------- learner
def _snapshot(tensors: Sequence[Tensor]) -> tuple:
    """The values of tensors, to tell later whether they changed without a version bump (an edit through
    ``.data``): for contiguous CPU floats a NumPy view of the tensor and its bytes now (cheap to compare),
    else a clone. Compare with :func:`_snapshot_same` only while the tensors are the same objects with the
    same storage (the caller's key)."""
    out = []
    for t in tensors:
        if t.is_cpu and t.dtype in (torch.float32, torch.float64) and t.is_contiguous():
            v = t.detach().numpy()
            out.append((v, v.tobytes()))
        else:
            out.append((None, t.detach().clone()))
    return tuple(out)


def _snapshot_same(snap: tuple, tensors: Sequence[Tensor]) -> bool:
    """Whether tensors hold the values of their :func:`_snapshot` (bit for bit for the viewed ones)."""
    for (view, value), t in zip(snap, tensors):
        if view is not None:
            if view.tobytes() != value:
                return False
        elif not torch.equal(value, t.detach()):
            return False
    return True


class _Arrays(NamedTuple):
    key: tuple
    xp: Any  # numpy (views of CPU tensors) or torch
    off: Any
    sc: Any
    C: Any
    S: Any
    W: Any  # (u*p, s) view of the weight
    P: Any
    Xw: Any
    Tw: Any
    terms: Any  # buffer [1, x_1..x_r]


_add_reduce, _divide, _exp, _multiply, _negative, _subtract = (
    np.add.reduce, np.divide, np.exp, np.multiply, np.negative, np.subtract)


class _Fast:
    """Buffers of the learner's common path (recursive mode, NumPy views on the CPU, first-order and
    unnormalised consequents) for one :class:`_Arrays` (one structure and one set of tensors): the
    temporaries of :meth:`GFNNLearner._evaluate` and of the RLS step written into them (``out=``), in the
    layout NumPy allocates (C-contiguous), so the same ufuncs and reductions give the same bits.

    Shapes: u rules, r inputs, p = r + 1 terms, s outputs; ``Phi`` (u*p,) is a flat view of ``Phi2``
    (u, p); ``xn`` (r,) is a view of ``terms`` (p,) = [1, xn]."""

    __slots__ = ("A", "terms", "xn", "D", "md2", "neg", "phi", "phicol", "Phi2", "Phi", "res", "rls")

    def __init__(self, A: _Arrays, u: int, r: int, s: int) -> None:
        dt = A.C.dtype
        self.A = A
        self.terms = np.ones(r + 1, dtype=dt)
        self.xn = self.terms[1:]
        self.D = np.empty((u, r), dtype=dt)
        self.md2 = np.empty(u, dtype=dt)
        self.neg = np.empty(u, dtype=dt)
        self.phi = np.empty(u, dtype=dt)
        self.phicol = self.phi[:, None]  # (u, 1) view: phi[:, None] * terms is np.multiply.outer(phi, terms)
        self.Phi2 = np.empty((u, r + 1), dtype=dt)
        self.Phi = self.Phi2.reshape(-1)
        self.res = np.empty(s, dtype=dt)
        self.rls = RLSWork(u * (r + 1), s, dt)

    def evaluate(self, x, A: _Arrays):
        """md_j^2 (u,) and Phi (u*p,) of one raw sample x (r,): :meth:`GFNNLearner._evaluate` (order 1,
        unnormalised, NumPy) in these buffers, the same operations in the same order."""
        xn, D, md2 = self.xn, self.D, self.md2
        # (out= passed by position: the same ufunc calls, without the keyword parsing)
        _divide(_subtract(x, A.off, xn), A.sc, xn)  # xn = (x - off) / sc, into terms[1:]
        _divide(_subtract(xn, A.C, D), A.S, D)  # d = (xn - C) / S
        _add_reduce(_multiply(D, D, D), 1, None, md2)  # (d * d).sum(1)
        _exp(_negative(md2, self.neg), self.phi)  # exp(-md2)
        _multiply(self.phicol, self.terms, self.Phi2)  # the outer product phi_j * terms
        return md2, self.Phi


class GFNNLearner:
    """Online structure and parameter learning of a :class:`GFNN` (spec section 2).

    Args:
        model: the network to edit in place (any rule count, typically zero).
        config: a :class:`GFNNConfig`.
        warn_churn: warn once (:class:`RuleChurnWarning`) when pruning keeps removing what the error
            criterion adds; False for a learner whose rules come and go by design (the AFNC's).

    The learner registers a resize hook on the network, so the RLS covariance follows every structure
    edit, its own and anyone else's. Its state (samples seen, data or window, covariance, the resolved
    input range and n_samples) is in :meth:`state_dict`; load the network's state first, then the
    learner's, to resume bit-identically.
    """

    def __init__(self, model: GFNN, config: GFNNConfig | None = None, *, warn_churn: bool = True) -> None:
        if not isinstance(model, GFNN):
            raise TypeError(f"model must be a GFNN, got {type(model).__name__}")
        config = GFNNConfig() if config is None else config
        if not isinstance(config, GFNNConfig):
            raise TypeError(f"config must be a GFNNConfig, got {type(config).__name__}")
        config.validate()
        self.model = model
        self.config = dataclasses.replace(config)
        r, s = model.in_features, model.out_features
        if config.input_range is not None and len(config.input_range[0]) != r:
            raise ValueError(f"input_range has {len(config.input_range[0])} inputs, the model {r}")
        self.num_seen = 0
        self.n_samples = config.n_samples
        self.input_min: Tensor | None = None
        self.input_max: Tensor | None = None
        self._range_from_data = False  # fit() took the range (n_samples) from its data: later chunks
        self._n_from_data = False  # extend it (accumulate it)
        kw = self._kw()
        self._x = torch.empty(0, r, **kw)  # batch: all samples (capacity grows); recursive: ring window
        self._t = torch.empty(0, s, **kw)
        self._count = 0  # rows of _x in use
        self._pos = 0  # recursive: next ring slot
        self.P: Tensor | None = None
        self._arrays_cache: _Arrays | None = None
        self._fast_cache: _Fast | None = None  # the common path's buffers, for the _Arrays they name
        self._d_cache: tuple | None = None  # (eps_min, eps_max, d_max, d_min): see _thresholds_now
        self._phi_window: tuple | None = None  # (key, seen, Phi, premises): see window_regressor
        self._use_numpy = True  # the CPU fast path; tests switch it off to compare with the torch path
        # the structure edits' NumPy steps (the ERR's [H T] buffer, the refit's and the width edit's
        # elementwise steps): the same bits as the torch steps; tests switch it off to compare
        self._fast_edits = True
        # the common path of observe() (recursive mode, CPU): validation from the samples' floats and the
        # step in preallocated NumPy buffers (the same bits); tests switch it off to compare
        self._fast_common = True
        if config.consequents == "recursive":
            self._x = torch.zeros(config.window, r, **kw)
            self._t = torch.zeros(config.window, s, **kw)
            self.P = self._fresh_cov(model.num_rules)
        if config.input_range is not None:
            lo, hi = config.input_range
            self._set_range(torch.tensor(lo, **kw), torch.tensor(hi, **kw))
        self._hook = model.register_resize_hook(self._on_resize)
        self._churn: list = []  # (k, added, removed) of the recent samples that edited rules: _note_churn
        self.churn_warned = False
        # False for a learner whose rules come and go by design (the AFNC's: it forgets within its
        # window and its record counts every edit): then no RuleChurnWarning
        self.warn_churn = bool(warn_churn)

    # ------------------------------------------------------------------ helpers
    def _kw(self) -> dict[str, Any]:
        return {"dtype": self.model.centers.dtype, "device": self.model.centers.device}

    def _fresh_cov(self, u: int) -> Tensor:
        M = u * self.model.num_terms
        P = torch.zeros(M, M, **self._kw())
        P.diagonal().fill_(self.config.rls_p0)
        return P

    def _on_resize(self, model: GFNN, event: ResizeEvent) -> None:
        if self.P is None:
            return
        p = model.num_terms
        if event.kind == "add":
            self.P = rls_grow(self.P, event.num_added * p, self.config.rls_p0)
        elif event.kind == "remove":
            self.P = rls_shrink(self.P, event.keep.repeat_interleave(p).to(self.P.device))
        else:  # "load": every rule replaced; a learner state loaded afterwards brings its own P
            self.P = self._fresh_cov(event.new_num_rules)

    def close(self) -> None:
        """Detach from the network (remove the resize hook)."""
        self._hook.remove()

    def _set_range(self, lo: Tensor, hi: Tensor) -> None:
        self.input_min, self.input_max = lo, hi
        if self.config.scale_inputs and self.model.num_rules == 0:
            self.model.set_input_range(lo, hi)

    def _boundaries(self) -> tuple[Tensor, Tensor, Tensor]:
        """Boundary MFs in the network's space: centres at the scaled mins and maxs, widths half the range."""
        lo = self.model.scale_input(self.input_min)
        hi = self.model.scale_input(self.input_max)
        return lo, hi, (hi - lo) / 2

    def _as_sample(self, value: Any, n: int, name: str) -> Tensor:
        """One validated sample as a tensor (n,) of the network's dtype and device (a copy or a view)."""
        c = self.model._parameters["centers"]  # direct access: Module.__getattr__ is slow in a 1 kHz loop
        dtype = c.dtype
        if isinstance(value, Tensor):
            v = value.detach() if value.requires_grad else value  # (read only here: no alias is written)
            # (two CPU tensors share the device: no device objects built and compared in the loop)
            if v.dtype != dtype or not (v.is_cpu and c.is_cpu or v.device == c.device):
                v = v.to(dtype=dtype, device=c.device)
        else:
            try:
                arr = np.asarray(value, dtype=torch.empty(0, dtype=dtype).numpy().dtype)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} is not numeric: {exc}") from None
            v = torch.from_numpy(arr.copy()).to(c.device)
        if v.dim() == 0 and n == 1:
            v = v.reshape(1)
        if v.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {tuple(v.shape)}")
        if v.is_cpu:  # a few values: Python's test on the list is cheaper than a NumPy view and reduction
            finite = all(map(math.isfinite, v.tolist())) if n <= 64 else np.isfinite(v.numpy()).all()
        else:
            finite = torch.isfinite(v).all()
        if not bool(finite):
            raise ValueError(f"{name} contains NaN or inf")
        return v

    def thresholds(self, k: int) -> tuple[float, float, float]:
        """(k_e, k_d, k_w) in force at sample k under the configured schedule (spec §2.2 step 3)."""
        return SCHEDULES[self.config.schedule](self.config, k, self.n_samples)

    # ------------------------------------------------------------------ data store
    def _store(self, x: Tensor, t: Tensor, A: _Arrays | None = None) -> None:
        if self.config.consequents == "recursive":
            if A is not None:  # numpy views of the window on the CPU (the fast path); x, t numpy too
                A.Xw[self._pos] = x
                A.Tw[self._pos] = t
            else:
                self._x[self._pos] = x
                self._t[self._pos] = t
            self._pos = (self._pos + 1) % self.config.window
            self._count = min(self._count + 1, self.config.window)
            return
        if self._count == self._x.shape[0]:
            cap = max(64, 2 * self._count)
            nx = self._x.new_empty(cap, self._x.shape[1])
            nt = self._t.new_empty(cap, self._t.shape[1])
            nx[: self._count] = self._x[: self._count]
            nt[: self._count] = self._t[: self._count]
            self._x, self._t = nx, nt
        self._x[self._count] = x
        self._t[self._count] = t
        self._count += 1

    def window_data(self) -> tuple[Tensor, Tensor]:
        """The stored samples (all seen, or the window), (n, r) and (n, s)."""
        return self._x[: self._count], self._t[: self._count]

    # ------------------------------------------------------------------ the algorithm
    def _arrays(self) -> _Arrays:
        """The per-sample state as arrays: numpy views of the tensors on the CPU (cheap small ops), else the
        tensors themselves. Cached until a tensor is replaced (structure edits, loads, ``.to()``)."""
        m = self.model
        P = self.P
        # direct dict access: nn.Module.__getattr__ is slow for a 1 kHz loop. Structure edits replace the
        # tensors (new pointers; the cached views keep the old storage alive, so no pointer is reused)
        key = (
            m._parameters["centers"].data_ptr(), m._buffers["widths"].data_ptr(),
            m._parameters["weight"].data_ptr(), self._x.data_ptr(), None if P is None else P.data_ptr(),
            self._use_numpy,
        )
        A = self._arrays_cache
        if A is not None and A.key == key:
            return A
        b, c = m._buffers, m._parameters["centers"]
        tensors = (b["input_offset"], b["input_scale"], c, m.sync_widths(),
                   m._parameters["weight"].detach().view(-1, m.out_features), P, self._x, self._t)
        if c.device.type == "cpu" and self._use_numpy:
            views = [None if v is None else v.detach().numpy() for v in tensors]
            A = _Arrays(key, np, *views, np.ones(m.num_terms, dtype=views[0].dtype))
        else:
            A = _Arrays(key, torch, *tensors, tensors[0].new_ones(m.num_terms))
        self._arrays_cache = A
        return A

    def _evaluate(self, x, A: _Arrays):
        """md_j^2 (u,) and the rule-major regressor Phi(x) (u*p,) of one raw sample x (r,), as
        GFNN.regressor computes them, in the arrays of A (numpy on the CPU)."""
        m = self.model
        xn = (x - A.off) / A.sc
        d = (xn - A.C) / A.S
        md2 = (d * d).sum(1)
        phi = A.xp.exp(-md2)
        if m.normalize:
            phi = phi / max(float(phi.sum()), torch.finfo(m.centers.dtype).tiny)
        if m.order == 1:
            A.terms[1:] = xn
            if A.xp is np:  # (the same products as the broadcast, by one ufunc call)
                return md2, np.multiply.outer(phi, A.terms).reshape(-1)
            return md2, (phi[:, None] * A.terms[None, :]).reshape(-1)
        return md2, phi

    def _first_rule(self, x: Tensor, t: Tensor) -> None:
        """Spec §2.1: the first rule from the boundaries, then its consequent by least squares."""
        cfg, m = self.config, self.model
        lo, hi, bw = self._boundaries()
        xn = m.scale_input(x)
        dl, dr = (xn - lo).abs(), (xn - hi).abs()
        snap = torch.minimum(dl, dr) <= cfg.k_mf
        left = dl <= dr
        c = torch.where(snap, torch.where(left, lo, hi), xn)
        w = torch.where(snap, bw, torch.maximum(dl, dr) / cfg.first_width_divisor).clamp_min(cfg.min_width)
        m.add_rules(c.unsqueeze(0), w.unsqueeze(0))
        if cfg.consequents == "recursive":  # RLS from W = 0, P = p0·I: LS over every sample seen, regularised
            self._fit_recursive(x, t, None, None)
            return
        phi = m.firing(x.unsqueeze(0))  # (1, 1)
        if cfg.first_rule_regressor == "reference" and m.order == 1:
            A = torch.cat([phi, xn.unsqueeze(0)], dim=1)
        else:
            A = m.regressor(x.unsqueeze(0))
        W = LSTSQ[cfg.lstsq](A, t.unsqueeze(0))
        m.weight.data.copy_(W.view(1, m.num_terms, m.out_features))

    def _new_rule(self, xn: Tensor) -> tuple[Tensor, Tensor]:
        """Spec §2.3: centre and widths of a new rule at scaled input xn (r,)."""
        cfg, m = self.config, self.model
        lo, hi, bw = self._boundaries()
        C = m.centers.tolist()
        S = m.widths.tolist()
        lo, hi, bw, xs = lo.tolist(), hi.tolist(), bw.tolist(), xn.tolist()
        width_rule = WIDTH_RULES[cfg.width_rule]
        c_new, w_new = [], []
        for i, xi in enumerate(xs):
            cand = [row[i] for row in C] + [lo[i], hi[i]]
            cw = [row[i] for row in S] + [bw[i], bw[i]]
            dist = [abs(xi - c) for c in cand]
            j = min(range(len(cand)), key=dist.__getitem__)  # first minimum: ties to the first
            if dist[j] <= cfg.k_mf:
                c_new.append(cand[j])
                w_new.append(cw[j])
            else:
                c_new.append(xi)
                w_new.append(max(width_rule(cfg, xi, cand, dist[j]), cfg.min_width))
        kw = self._kw()
        return torch.tensor(c_new, **kw), torch.tensor(w_new, **kw)

    # The window regressor Phi (n, u*p) of the stored samples is kept across samples: row i belongs to
    # stored slot i, so a new sample makes one row stale (recomputed when Phi is next read), and the
    # learner's own structure edits update the columns they touch (a width change: rule J's columns; an
    # added rule: its columns appended; removed rules: their columns dropped). Every row and column is
    # computed by the arithmetic of GFNN.regressor, row by row and column by column as a full
    # recomputation computes it, so the kept Phi equals a recomputation bit for bit; anything else (an
    # edit by someone else, a load, new scaling, normalised firing) replaces the premise tensors or is
    # caught by the key and recomputes all of it.
    def _window_key(self) -> tuple:
        """What the kept Phi depends on besides the stored samples: the premise tensors (object,
        version, storage) and the sample store."""
        m = self.model
        b = m._buffers
        c, w, o, sc, x = m._parameters["centers"], b["widths"], b["input_offset"], b["input_scale"], self._x
        return ((c, c._version, c.data_ptr()), (w, w._version, w.data_ptr()), (o, o._version, o.data_ptr()),
                (sc, sc._version, sc.data_ptr()), (x, x.data_ptr()))

    def _window_valid(self) -> bool:
        """Whether the kept Phi can be brought up to date (rules and scaling unchanged since, at most
        ``window - 1`` samples stored since in recursive mode; the stored slots intact)."""
        c = self._phi_window
        if c is None:
            return False
        key = self._window_key()
        if len(c[0]) != len(key) or not all(a[0] is b[0] and a[1:] == b[1:] for a, b in zip(c[0], key)):
            return False
        if not _snapshot_same(c[3], self._premises()):
            return False
        stale = self.num_seen - c[1]
        n = self._count
        if stale < 0 or stale >= n or c[2].shape[0] > n or self.model.normalize:
            return False
        if self.config.consequents != "recursive" and c[2].shape[0] + stale != n:
            return False
        return n * self.model.num_rules < MATMUL_PAIRS  # (the full computation's branch, row by row)

    def _part_regressor(self, rows: slice, rules: slice):
        """Phi of the stored samples ``rows`` (of the store ``_x``) for the rules ``rules``, as
        GFNN.regressor computes it: a NumPy array on CPU floats (the NumPy variant of the regressor: the
        same bits), else a tensor."""
        m = self.model
        b = m._buffers
        S = m.sync_widths()
        X = self._x
        if X.is_cpu and X.dtype in (torch.float32, torch.float64) and not m.normalize:
            A = self._arrays() if self._use_numpy else None  # (its NumPy views: no conversions per call)
            if A is None:
                A = _Arrays(None, np, b["input_offset"].numpy(), b["input_scale"].numpy(),
                            m._parameters["centers"].detach().numpy(), S.numpy(), None, None, X.numpy(), None,
                            None)
            xn = (A.Xw[rows] - A.off) / A.sc
            return regressor_cpu(xn, A.C[rules], A.S[rules], m.order, as_numpy=True)
        off, sc = b["input_offset"], b["input_scale"]
        return regressor_terms((X[rows] - off) / sc, m._parameters["centers"][rules].detach(), S[rules],
                               m.order, m.normalize)

    @staticmethod
    def _write(Phi: Tensor, index, value) -> None:
        """Phi[index] = value (value a NumPy array from :meth:`_part_regressor`, or a tensor)."""
        if isinstance(value, np.ndarray):
            Phi.numpy()[index] = value  # (a copy either way; NumPy's is cheaper on a few rows)
        else:
            Phi[index] = value

    def _premises(self) -> tuple:
        m = self.model
        b = m._buffers
        return (m._parameters["centers"], b["widths"], b["input_offset"], b["input_scale"])

    def _window_set(self, seen: int, Phi: Tensor) -> None:
        """Keep Phi, current as of sample ``seen``, with its key and a copy of the premises' values (an edit
        that bypasses the version counters, e.g. through ``.data``, is caught by the values)."""
        self._phi_window = (self._window_key(), seen, Phi, _snapshot(self._premises()))

    def _window_keep(self, Phi: Tensor) -> None:
        self._window_set(self.num_seen, Phi)

    def window_regressor(self) -> Tensor:
        """Phi (n, u*p) of the stored samples for the current rules, rule-major (see the comment above:
        kept across samples, bit-identical to a recomputation)."""
        m = self.model
        X = self.window_data()[0]
        if not self._window_valid():
            Phi = m.regressor(X)
            self._window_keep(Phi)
            return Phi
        _, seen, Phi, _ = self._phi_window
        stale = self.num_seen - seen
        if stale == 0:
            return Phi
        n = X.shape[0]
        if Phi.shape[0] < n:  # the store grew (appends only): new rows at the end, all stale
            grown = Phi.new_empty(n, Phi.shape[1])
            grown[: Phi.shape[0]] = Phi
            Phi = grown
        if self.config.consequents == "recursive":
            W = self.config.window
            last = (self._pos - 1) % W
        else:
            last = n - 1
        first = last - stale + 1
        everyone = slice(None)
        for a, b in ((first, last + 1),) if first >= 0 else ((0, last + 1), (n + first, n)):
            self._write(Phi, slice(a, b), self._part_regressor(slice(a, b), everyone))
        self._window_keep(Phi)
        return Phi

    def _update_window_rule(self, J: int) -> None:
        """After rule J's widths changed: its columns of the kept window regressor, recomputed (the same
        arithmetic as GFNN.regressor, so the result equals a full recomputation bit for bit)."""
        c = self._phi_window
        m = self.model
        if c is None or m.normalize:  # normalised: every column depends on every rule, recompute all
            self._phi_window = None
            return
        p = m.num_terms
        Phi = c[2]  # in place: no one else holds it (the ERR took a transposed copy)
        # (rows stored since Phi was last current, if any, are recomputed when it is read)
        self._write(Phi, (slice(None), slice(J * p, (J + 1) * p)),
                    self._part_regressor(slice(0, Phi.shape[0]), slice(J, J + 1)))
        self._window_set(c[1], Phi)

    def _window_added(self, valid: bool, num: int) -> None:
        """After the learner appended ``num`` rules: their columns of the kept Phi (``valid``: the kept Phi
        could be brought up to date before the edit)."""
        c = self._phi_window
        m = self.model
        if not valid or c is None or m.normalize or c[2].shape[0] * m.num_rules >= MATMUL_PAIRS:
            self._phi_window = None
            return
        Phi = c[2]
        new = self._part_regressor(slice(0, Phi.shape[0]), slice(m.num_rules - num, None))
        new = torch.from_numpy(new) if isinstance(new, np.ndarray) else new
        self._window_set(c[1], torch.cat([Phi, new], dim=1))

    def _window_removed(self, valid: bool, keep: Tensor) -> None:
        """After the learner removed the rules where ``keep`` (old u,) is False: their columns dropped."""
        c = self._phi_window
        m = self.model
        if not valid or c is None or m.normalize:
            self._phi_window = None
            return
        Phi = c[2]
        Phi = Phi.view(Phi.shape[0], keep.shape[0], -1)[:, keep].flatten(1)
        self._window_set(c[1], Phi)

    def _err(self, *, underdetermined: bool) -> Tensor:
        """ERR (u, p, s) of every rule, term and output over the stored samples (spec §2.5)."""
        m = self.model
        X, T = self.window_data()
        u, p = m.num_rules, m.num_terms
        Phi = self.window_regressor()
        tol = self.config.err_tol
        if underdetermined:
            tol = max(tol, math.sqrt(torch.finfo(Phi.dtype).eps))
        n, s = Phi.shape[0], T.shape[1]
        if (self._fast_edits and self.config.err_method == "cholesky" and Phi.is_cpu
                and Phi.dtype in (torch.float32, torch.float64)
                and T.dtype == Phi.dtype and not Phi.requires_grad and n >= p * u + s):
            # [H T] in one buffer (torch's allocation, filled through NumPy): the values and layout of
            # err_cholesky's concatenation of the term-major copy of H and T, without the two copies
            A = Phi.new_empty(n, p * u + s)
            An = A.numpy()
            Hv = An[:, : p * u].reshape(n, p, u)  # (a view: the column axis split into (term, rule))
            np.copyto(Hv, Phi.numpy().reshape(n, u, p).transpose(0, 2, 1))
            An[:, p * u:] = T.numpy()
            err = err_cholesky_of(A, p * u, T, tol)
        else:
            # term-major columns t*u + j (GFNN.term_major_permutation), as a transposed copy of the cache
            H = Phi.view(-1, u, p).transpose(1, 2).reshape(-1, p * u)
            err = ERR_METHODS[self.config.err_method](H, T, tol=tol)  # (p*u, s), row t*u + j
        err = err.view(p, u, -1).transpose(0, 1)
        if underdetermined:
            err = torch.nan_to_num(err, nan=0.0)
        return err

    def _prune(self) -> int:
        """Spec §2.5: remove every rule with η_j < k_err, gated by u(r+1) <= N; none if all would go."""
        cfg, m = self.config, self.model
        u, p, s = m.num_rules, m.num_terms, m.out_features
        under = u * p > self._count
        if u == 0 or (under and not cfg.prune_underdetermined):
            return 0
        err = self._err(underdetermined=under)
        eta = err.reshape(u, p * s).square().sum(1).div(s * p).sqrt()  # NaN stays NaN: never pruned
        remove = eta < cfg.k_err
        if bool(remove.all()) or not bool(remove.any()):
            return 0
        valid = self._window_valid()
        n = m.remove_rules(remove)
        self._window_removed(valid, ~remove)
        return n

    def _adjust_widths(self, J: int, k_w: float) -> bool:
        """Spec §2.4: shrink rule J's widths where the ERR share B_iJ <= 1/r (all of them when u(r+1) > N,
        or for zero-order consequents, which have no per-input terms)."""
        cfg, m = self.config, self.model
        u, p, r = m.num_rules, m.num_terms, m.in_features
        if u * p <= self._count and m.order == 1:
            E = self._err(underdetermined=False)[J].abs().sum(1)  # (p,) E_t, t = 0..r
            B = E[1:] / E[1:].sum()
            mask = B <= 1.0 / r  # NaN compares False: no change
        else:
            mask = torch.ones(r, dtype=torch.bool, device=m.centers.device)
        if not bool(mask.any()):
            return False
        S = m.widths
        valid = self._window_valid()
        if self._fast_edits and S.is_cpu and S.dtype in (torch.float32, torch.float64) and S.is_contiguous():
            # the row in NumPy (the same products, maximum and selection), written back through torch (so
            # that the buffer's version counter moves: log_widths and every cache keyed on it follow)
            w = S.numpy()[J].copy()
            new = np.where(mask.numpy(), np.maximum(w * k_w, cfg.min_width), w)
            S[J] = torch.from_numpy(new)
            m.sync_widths()  # (log_widths follows now, as the original's re-read of m.widths made it)
            changed = bool((new != w).any())
        else:
            w = S[J].clone()
            S[J] = torch.where(mask, (w * k_w).clamp_min(cfg.min_width), w)
            changed = bool((S[J] != w).any())
        if changed and valid:
            self._update_window_rule(J)
        return changed

    def _fit_batch(self) -> None:
        m = self.model
        X, T = self.window_data()
        W = LSTSQ[self.config.lstsq](m.regressor(X), T)
        m.weight.data.copy_(W.view(m.num_rules, m.num_terms, m.out_features))

    def window_weights(self) -> Tensor:
        """forgetting^age (n,) of the stored samples in slot order (recursive mode: age 0 for the newest, at
        slot ``pos - 1`` of the ring; n = the stored count): how the recursion weighs each of them now."""
        X, _ = self.window_data()
        n = X.shape[0]
        age = (self._pos - 1 - torch.arange(n, device=X.device)).remainder(self.config.window)
        lam = torch.full((n,), self.config.forgetting, dtype=X.dtype, device=X.device)
        return torch.pow(lam, age.to(X.dtype))

    def _refit_window(self) -> None:
        """After a structure edit (``rls_refit``): W and P from the regularised least squares over the window,
        W = (ΦᵀΛΦ + I/p0)⁻¹ ΦᵀΛT, P = (ΦᵀΛΦ + I/p0)⁻¹, Λ = diag(forgetting^age) (``refit_weights``
        "forgetting"; I for "uniform" or no forgetting): as RLS from W = 0, P = p0·I over the window gives
        (whose prior term would have decayed to forgetting^n / p0; kept at 1/p0, a fresh unknown's)."""
        m = self.model
        X, T = self.window_data()
        Phi = self.window_regressor()
        if self.config.forgetting < 1.0 and self.config.refit_weights == "forgetting":
            # the samples weighted as the RLS's forgetting weighs them, so a refit does not bring back what
            # the recursion had forgotten (issue 11)
            wts = self.window_weights()
            G = (Phi * wts[:, None]).T @ Phi
            T = wts[:, None] * T
        else:
            G = Phi.T @ Phi
        cpu = (self._fast_edits and G.is_cpu and G.dtype in (torch.float32, torch.float64)
               and not G.requires_grad)
        if cpu:  # the elementwise steps in NumPy (the same IEEE operations), on tensors of torch's allocation
            G.numpy().reshape(-1)[:: G.shape[0] + 1] += 1.0 / self.config.rls_p0
        else:
            G.diagonal().add_(1.0 / self.config.rls_p0)
        L, info = torch.linalg.cholesky_ex(G)
        if int(info) == 0:
            P = torch.cholesky_inverse(L)
        else:  # numerically indefinite (huge raw inputs): the pseudo-inverse
            P = torch.linalg.pinv(G, hermitian=True)
        if cpu and (P.is_contiguous() or P.t().is_contiguous()):
            # (in P's own layout: cholesky_inverse gives column-major, and torch's P + P.T follows its first
            # operand's layout, which the later products, torch's and NumPy's, see; tested)
            Q = torch.empty_like(P)
            Pn, Qn = P.numpy(), Q.numpy()
            np.add(Pn, Pn.T, out=Qn)
            np.divide(Qn, 2, out=Qn)
            P = Q
        else:
            P = (P + P.T) / 2
        W = P @ (Phi.T @ T)
        old = self.P
        if (cpu and old is not None and old.shape == P.shape and old.dtype == P.dtype and old.is_cpu
                and old.stride() == P.stride() and (old.is_contiguous() or old.t().is_contiguous())):
            old.copy_(P)  # (in place, in the same layout: the learner's NumPy views of P stay valid)
        else:
            self.P = P
        m.weight.data.copy_(W.view(m.num_rules, m.num_terms, m.out_features))

    def _rls_trace_max(self, M: int) -> float:
        """The RLS bound on trace(P) for M unknowns: ``rls_trace_max``, or p0 times M."""
        cfg = self.config
        return cfg.rls_trace_max if cfg.rls_trace_max is not None else cfg.rls_p0 * M

    def _fit_recursive(self, xa, ta, Phi, A: _Arrays | None, error=None) -> None:
        """One RLS step on sample (xa, ta); Phi its regressor (None: computed here), ``error`` the a-priori
        error ``ta - Phi @ W`` computed from that Phi and the current W (or None)."""
        if Phi is None:
            error = None
            A = self._arrays()
            if A.xp is np and isinstance(xa, Tensor):
                xa, ta = xa.numpy(), ta.numpy()
            _, Phi = self._evaluate(xa, A)
        rls_update_(A.W, A.P, Phi, ta, self.config.forgetting, self._rls_trace_max(Phi.shape[0]), error=error)

    def observe(self, x: Any, t: Any) -> StepRecord:
        """Learn from one sample (spec §2.1-2.6) and return what happened.

        Args:
            x: raw inputs (r,) (tensor, array or sequence). t: targets (s,) (a scalar when s = 1).

        Returns:
            A :class:`StepRecord`.

        Raises:
            ValueError: NaN, inf or a wrong shape in x or t; no input range known; "three_phase" without
                n_samples. Nothing is changed then.
        """
        fast = self._fast_sample(x, t) if self._fast_common else None
        if fast is None:
            x = self._as_sample(x, self.model.in_features, "x")
            t = self._as_sample(t, self.model.out_features, "t")
        if self.input_min is None:
            raise ValueError("the learner needs input_range (config) before observe(); fit() takes it "
                             "from its data (for a stream: GFNNConfig.stream(input_range))")
        if self.n_samples is None and self.config.schedule == "three_phase":
            raise ValueError('schedule "three_phase" needs n_samples (fit() takes it from the data; for a '
                             'stream: GFNNConfig.stream(input_range), the "exponential" schedule)')
        if torch.is_grad_enabled():  # the algorithm uses no autograd (the premises are Parameters)
            with torch.no_grad():
                return self._observe(x, t, fast)
        return self._observe(x, t, fast)

    def _fast_sample(self, x: Any, t: Any) -> tuple[list[float], list[float]] | None:
        """x and t as lists of floats where both are CPU tensors of the network's (float) dtype, without
        grad, of shapes (r,) and (s,), and finite (what :meth:`_as_sample` checks, in fewer calls; the
        sample is then x and t themselves, as :meth:`_as_sample` returns them); else None (the general
        path, which raises the errors: nothing is changed before)."""
        if type(x) is list and type(t) is list:  # (Python floats: a float64 network's own values)
            return self._fast_lists(x, t)
        if not (isinstance(x, Tensor) and isinstance(t, Tensor)):
            return None
        m = self.model
        c = m._parameters["centers"]
        dt = c.dtype
        if (x.dtype is not dt or t.dtype is not dt or not (x.is_cpu and t.is_cpu and c.is_cpu)
                or x.requires_grad or t.requires_grad or (dt is not torch.float64 and dt is not torch.float32)
                or x.shape != (m.in_features,) or t.shape != (m.out_features,)):
            return None
        xl, tl = x.tolist(), t.tolist()
        # all finite iff their sum is (a NaN or inf makes the sum NaN or inf); a sum that overflows from
        # finite values only sends the sample to the general path, whose check is exact
        s = sum(xl, sum(tl))
        if s - s != 0.0:
            return None
        return xl, tl

    def _fast_lists(self, x: list, t: list) -> tuple[list[float], list[float]] | None:
        """:meth:`_fast_sample` for x and t given as lists of Python floats (a caller that computed the
        sample in floats, as the AFNC's float path does), for a float64 network on the CPU: the same
        values as the tensors ``torch.tensor(x, dtype=float64)`` would hold (float64 is exact for them),
        checked for length and finiteness as :meth:`_as_sample` checks them; else None (the general path,
        which converts them and raises its errors). Only lists of ``float`` (no ints, bools or strings:
        those take the general path's conversion)."""
        m = self.model
        c = m._parameters["centers"]
        if (c.dtype is not torch.float64 or not c.is_cpu or len(x) != m.in_features
                or len(t) != m.out_features):
            return None
        for v in x:
            if type(v) is not float:
                return None
        for v in t:
            if type(v) is not float:
                return None
        s = sum(x, sum(t))  # (finite iff the sum is, as in _fast_sample; an overflow takes the general path)
        if s - s != 0.0:
            return None
        return x, t

    def _thresholds_now(self, k: int) -> tuple[float, float, float]:
        """:meth:`thresholds` (k), the "exponential" schedule inline with d_max and d_min kept while ε_min
        and ε_max stay (the same floats: the same expressions on the same values)."""
        cfg = self.config
        if cfg.schedule != "exponential" or SCHEDULES["exponential"] is not _exponential:
            return self.thresholds(k)
        e1, e2 = cfg.eps_min, cfg.eps_max
        d = self._d_cache
        if d is None or d[0] != e1 or d[1] != e2:
            d = self._d_cache = (e1, e2, cfg.d_max, cfg.d_min)
        return max(cfg.e_max * cfg.beta**k, cfg.e_min), max(d[2] * cfg.gamma**k, d[3]), cfg.k_w

    def _fast_buffers(self, A: _Arrays) -> _Fast | None:
        """The :class:`_Fast` buffers of A (made once per A: after each structure edit), or None where A
        holds tensors (not NumPy views) or the store's dtype is not the network's."""
        F = self._fast_cache
        if F is None or F.A is not A:
            if A.xp is not np or A.Xw.dtype != A.C.dtype or A.Tw.dtype != A.C.dtype:
                return None
            m = self.model
            F = self._fast_cache = _Fast(A, A.C.shape[0], m.in_features, m.out_features)
        return F

    def _observe(self, x: Tensor, t: Tensor, fast: tuple | None = None) -> StepRecord:
        """One sample (validated); ``fast`` the lists of :meth:`_fast_sample` (or None). x and t are tensors,
        or (with ``fast``) the lists themselves: then made tensors (of the same values) where a path
        needs them."""
        self._sync()
        cfg, m = self.config, self.model
        k = self.num_seen + 1
        k_e, k_d, k_w = self._thresholds_now(k)
        if type(x) is list and not (m._parameters["centers"].shape[0] and cfg.consequents == "recursive"
                                    and m.order == 1 and not m.normalize):
            x, t = _tensor_of(x), _tensor_of(t)  # (a path below that reads tensors)
        if m._parameters["centers"].shape[0] == 0:
            err = float(t.square().mean().sqrt())
            self.num_seen = k
            self._store(x, t)
            self._first_rule(x, t)
            return StepRecord(k, "first", err, math.inf, -1, k_e, k_d, k_w, m.num_rules, added=1)
        self.num_seen = k
        A = self._arrays()
        F = None
        if fast is not None and cfg.consequents == "recursive" and m.order == 1 and not m.normalize:
            F = self._fast_cache
            if F is None or F.A is not A:
                F = self._fast_buffers(A)
        if F is not None:
            # the common path: the sample written from its floats straight into its window row (the same
            # values as _store's copy), evaluated and fitted in the buffers of F (the same bits)
            pos = self._pos
            xa, ta = A.Xw[pos], A.Tw[pos]
            xa[:], ta[:] = fast
            self._pos = (pos + 1) % cfg.window
            self._count = min(self._count + 1, cfg.window)
            md2, Phi = F.evaluate(xa, A)
        else:
            if type(x) is list:  # (no buffers for this A: the tensors of the same values)
                x, t = _tensor_of(x), _tensor_of(t)
            npath = A.xp is np
            xa, ta = (x.numpy(), t.numpy()) if npath else (x, t)
            if npath and cfg.consequents == "recursive":
                self._store(xa, ta, A)
            else:
                self._store(x, t)
            md2, Phi = self._evaluate(xa, A)
        J = int(md2.argmin())
        md_min = math.sqrt(float(md2[J]))
        res = ta - Phi @ A.W if F is None else _subtract(ta, Phi @ A.W, F.res)
        e = math.sqrt(float(res @ res) / m.out_features)
        far, big = md_min > k_d, e > k_e
        added = removed = 0
        reshaped = budget_full = False
        if far and big:
            case = "A"
            if cfg.max_rules is not None and A.C.shape[0] >= cfg.max_rules:
                budget_full = True
            else:
                if type(x) is list:  # (the sample's floats: its tensor, the same values)
                    x = _tensor_of(x)
                c_new, w_new = self._new_rule((x - m.input_offset) / m.input_scale)
                dup = (m.centers == c_new).all(1)
                valid = self._window_valid()
                m.add_rules(c_new.unsqueeze(0), w_new.unsqueeze(0))
                self._window_added(valid, 1)
                added = 1
                if bool(dup.any()):  # the older rule with the same centre goes (spec §2.3)
                    valid = self._window_valid()
                    gone = torch.cat([dup, dup.new_zeros(1)])
                    removed += m.remove_rules(gone)
                    self._window_removed(valid, ~gone)
            removed += self._prune()
            Phi = None
            if added or removed:
                self._note_churn(k, added, removed)
        elif far:
            case = "B"
        elif big:
            case = "C"
            reshaped = self._adjust_widths(J, k_w)
            Phi = None if reshaped else Phi
        else:
            case = "D"
        if cfg.consequents == "batch":
            self._fit_batch()
        elif cfg.rls_refit and (added or removed or reshaped):
            self._refit_window()
        elif F is not None and Phi is not None:  # the common path: _fit_recursive's step in F's buffers
            F.rls.update_(A.W, A.P, Phi, ta, cfg.forgetting, self._rls_trace_max(Phi.shape[0]), res)
            # (no structure edit in this sample: the rules are A's)
            return StepRecord(k, case, e, md_min, J, k_e, k_d, k_w, A.C.shape[0], added, removed, reshaped,
                              budget_full)
        else:  # (Phi not None: no edit since res = ta - Phi @ W, the step's a-priori error)
            self._fit_recursive(xa, ta, Phi, A, res if Phi is not None else None)
        u = m._parameters["centers"].shape[0]  # (direct access: Module.__getattr__ is slow per sample)
        return StepRecord(k, case, e, md_min, J, k_e, k_d, k_w, u, added, removed, reshaped, budget_full)

    def _note_churn(self, k: int, added: int, removed: int) -> None:
        """After a sample that edited rules: warn once (:class:`RuleChurnWarning`) when at least
        CHURN_EDITS rules were added and CHURN_EDITS removed within the last CHURN_SPAN samples, after
        the first CHURN_SPAN samples (the structure of a fresh learner settles there), i.e.
        pruning removes what the error criterion adds (every such sample refits the window: slow, and
        the error does not fall). Costs nothing on samples without an edit."""
        ev = self.__dict__.setdefault("_churn", [])
        ev.append((k, added, removed))
        while ev and ev[0][0] <= k - CHURN_SPAN:
            del ev[0]
        n_add, n_rm = sum(e[1] for e in ev), sum(e[2] for e in ev)
        if (n_add >= CHURN_EDITS and n_rm >= CHURN_EDITS and k > CHURN_SPAN
                and not self.__dict__.get("churn_warned") and self.__dict__.get("warn_churn", True)):
            self.churn_warned = True
            import warnings

            cfg = self.config
            warnings.warn(
                f"GFNNLearner: rule churn: {n_add} rules added and {n_rm} removed in the last {CHURN_SPAN} "
                f"samples (sample {k}, {self.model.num_rules} rules): pruning (k_err={cfg.k_err}) removes "
                f"what the error criterion adds; lower k_err, raise k_overlap or e_min, or start from "
                f"GFNNConfig.stream(input_range)", RuleChurnWarning, stacklevel=3)

    def _sync(self) -> None:
        """Follow the network to a new dtype or device (after ``model.to(...)``), and its widths to its
        ``log_widths`` after a gradient step on them (a no-op otherwise)."""
        self.model.sync_widths()
        c = self.model._parameters["centers"]
        x = self._x
        if x.dtype is c.dtype and (x.is_cpu and c.is_cpu or x.device == c.device):
            return
        kw = self._kw()
        self._x, self._t = self._x.to(**kw), self._t.to(**kw)
        if self.P is not None:
            self.P = self.P.to(**kw)
        if self.input_min is not None:
            self.input_min, self.input_max = self.input_min.to(**kw), self.input_max.to(**kw)

    def _extend_range(self, X: Tensor) -> None:
        """A later chunk of fit(): grow the range taken from the first chunk to cover X, and warn."""
        self._sync()
        lo, hi = X.amin(0), X.amax(0)
        out = (lo < self.input_min) | (hi > self.input_max)
        if not bool(out.any()):
            return
        import warnings

        lo0, hi0 = self.input_min.tolist(), self.input_max.tolist()
        where = ", ".join(f"x{i + 1} in [{float(lo[i]):.4g}, {float(hi[i]):.4g}] (range [{lo0[i]:.4g}, "
                          f"{hi0[i]:.4g}])" for i in out.nonzero().flatten().tolist())
        head = f"GFNNLearner.fit: this chunk leaves the input range taken from the first chunk: {where}"
        if self.config.scale_inputs and self.model.num_rules:
            warnings.warn(f"{head}; with scale_inputs the network's scaling is fixed once it has rules, so "
                          "the range stays; give the whole data's input_range in the config", UserWarning,
                          stacklevel=4)
            return
        new_lo, new_hi = torch.minimum(self.input_min, lo), torch.maximum(self.input_max, hi)
        warnings.warn(f"{head}; the range grows to cover it (the boundary membership functions move, so the "
                      "result differs from one fit over all the data; give the whole data's input_range in "
                      "the config for that)", UserWarning, stacklevel=4)
        self._set_range(new_lo, new_hi)

    @torch.no_grad()
    def fit(
        self,
        X: Any,
        T: Any,
        *,
        progress: bool | Callable[[int, int, StepRecord], None] = False,
    ) -> list[StepRecord]:
        """Learn from a data set in order, one pass (spec §2), and return the per-sample records.

        Args:
            X: inputs (n, r). T: targets (n, s) (or (n,) when s = 1).
            progress: a callable ``progress(i, n, record)`` called after every sample, or True for a
                plain text line on stderr every 10 %.

        If ``input_range`` is unknown it is taken from X (per input min and max; a constant input gets
        a range of ±0.5 around its value); if "three_phase" has no n_samples, n = len(X).

        Successive calls continue the same pass (data in chunks). What the first call took from its
        data follows the later chunks: ``n_samples`` becomes the samples seen so far plus the chunk's
        (300 after 3 × 100), and the input range grows to cover each chunk, with a ``UserWarning``
        naming the inputs that left it (the boundary membership functions move; with ``scale_inputs``
        the network's scaling is fixed once it has rules, so the range cannot grow then, and the
        warning says so). The schedule and the boundaries then differ from one call over all the data;
        to make chunks give exactly the one-call result, put the whole data's ``input_range`` and
        ``n_samples`` in the config.
        """
        kw = self._kw()
        r, s = self.model.in_features, self.model.out_features
        X = torch.as_tensor(X.detach() if isinstance(X, Tensor) else X, **kw)
        T = torch.as_tensor(T.detach() if isinstance(T, Tensor) else T, **kw)
        if T.dim() == 1 and s == 1:
            T = T.unsqueeze(1)
        if X.dim() != 2 or X.shape[1] != r:
            raise ValueError(f"X must have shape (n, {r}), got {tuple(X.shape)}")
        if T.shape != (X.shape[0], s):
            raise ValueError(f"T must have shape ({X.shape[0]}, {s}), got {tuple(T.shape)}")
        if not (bool(torch.isfinite(X).all()) and bool(torch.isfinite(T).all())):
            raise ValueError("X or T contains NaN or inf")
        n = X.shape[0]
        if self.input_min is None:
            if n == 0:
                raise ValueError("fit() needs data or an input_range")
            lo, hi = X.amin(0), X.amax(0)
            flat = hi <= lo
            self._set_range(torch.where(flat, lo - 0.5, lo), torch.where(flat, hi + 0.5, hi))
            self._range_from_data = True
        elif self._range_from_data and n:
            self._extend_range(X)
        if self.config.schedule == "three_phase":
            if self.n_samples is None:
                self.n_samples = n
                self._n_from_data = True
            elif self._n_from_data and self.num_seen and n:
                self.n_samples = self.num_seen + n
        if progress is True:
            import sys

            step = max(1, n // 10)

            def progress(i, n, rec):
                if i % step == 0 or i == n:
                    print(f"fit: {i}/{n} samples, {rec.num_rules} rules", file=sys.stderr)

        history = []
        for i in range(n):
            rec = self._observe(X[i], T[i])
            history.append(rec)
            if progress:
                progress(i + 1, n, rec)
        return history

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The learner's state: config, samples seen, stored data or window, covariance (tensors cloned)."""
        X, T = (self._x, self._t) if self.config.consequents == "recursive" else self.window_data()
        return {
            "format_version": STATE_VERSION,
            "config": dataclasses.asdict(self.config),
            "num_seen": self.num_seen,
            "n_samples": self.n_samples,
            "num_rules": self.model.num_rules,
            "range_from_data": self._range_from_data,
            "n_from_data": self._n_from_data,
            "input_min": None if self.input_min is None else self.input_min.clone(),
            "input_max": None if self.input_max is None else self.input_max.clone(),
            "data_x": X.clone(),
            "data_t": T.clone(),
            "count": self._count,
            "pos": self._pos,
            "P": None if self.P is None else self.P.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output. Load the network's state first (its rule count is checked).

        Raises:
            ValueError: another config, a newer format, or tensors that do not fit the network.
        """
        if not isinstance(state, dict) or "format_version" not in state:
            raise ValueError("not a GFNNLearner state dict")
        if int(state["format_version"]) > STATE_VERSION:
            raise ValueError(f"learner state format {state['format_version']} is newer than {STATE_VERSION}")
        saved = GFNNConfig.from_dict(dict(state["config"]))
        if saved != self.config:
            raise ValueError("the state was saved with another GFNNConfig; build the learner with "
                             "GFNNConfig.from_dict(state['config'])")
        kw = self._kw()
        m = self.model
        r, s = m.in_features, m.out_features
        X = torch.as_tensor(state["data_x"]).to(**kw)
        T = torch.as_tensor(state["data_t"]).to(**kw)
        count, pos = int(state["count"]), int(state["pos"])
        if X.dim() != 2 or X.shape[1] != r or T.shape != (X.shape[0], s):
            raise ValueError(f"stored data have shapes {tuple(X.shape)}, {tuple(T.shape)}; the network has "
                             f"r={r}, s={s}")
        recursive = self.config.consequents == "recursive"
        if not 0 <= count <= X.shape[0] or (recursive and X.shape[0] != self.config.window):
            raise ValueError("stored data do not match the learner's window or count")
        saved_rules = state.get("num_rules")  # absent in states written before it was stored
        if saved_rules is not None and int(saved_rules) != m.num_rules:
            raise ValueError(f"the learner state was saved with a network of {int(saved_rules)} rules, this "
                             f"network has {m.num_rules}; load the network's state first")
        if saved_rules is None and int(state["num_seen"]) > 0 and m.num_rules == 0:
            raise ValueError("the learner state has seen samples but this network has no rules; load the "
                             "network's state first")
        P = state["P"]
        if self.config.consequents == "recursive":
            M = m.num_rules * m.num_terms
            if P is None or tuple(P.shape) != (M, M):
                raise ValueError(f"covariance has shape {None if P is None else tuple(P.shape)}, the network "
                                 f"needs ({M}, {M}); load the network's state first")
            P = P.to(**kw).clone()
        lo, hi = state["input_min"], state["input_max"]
        self.num_seen = int(state["num_seen"])
        self.n_samples = state["n_samples"]
        self._range_from_data = bool(state.get("range_from_data", False))
        self._n_from_data = bool(state.get("n_from_data", False))
        self.input_min = None if lo is None else lo.to(**kw).clone()
        self.input_max = None if hi is None else hi.to(**kw).clone()
        self._x, self._t = X.clone(), T.clone()
        self._count, self._pos = count, pos
        self.P = P if self.config.consequents == "recursive" else None
