"""Hybrid refinement of a G-FNN's parameters (the ANFIS idea on top of the G-FNN's structure).

The G-FNN algorithm (spec §2) finds the rules online, in one pass. :func:`refine` then trains the whole
network offline, epoch by epoch, as ANFIS's hybrid rule does (Jang 1993): each epoch

1. takes gradient steps on the premises (``centers`` and ``log_widths``, so the widths stay positive)
   with a torch optimiser, over shuffled minibatches, the consequents held fixed;
2. solves the consequents W of eq. (3) by least squares over all the training data for the new premises
   (the regressor of each chunk folded into a running QR factor,
   :class:`~afnc_torch.linalg.ChunkedLeastSquares`), so W is optimal for the premises at the end of
   every epoch;
3. measures the validation RMSE; the parameters of the best epoch so far are kept, and the run stops
   after ``patience`` epochs without an improvement of at least ``min_delta``.

Optional, in step 1: a cosine decay of the learning rate (``lr_end``) and a penalty that keeps the
premises near those found by the G-FNN algorithm (``premise_decay``). Epoch 0 is step 2 alone (least
squares for the structure as found). The data may be tensors (cut into batches) or a function returning
a fresh iterable of (x, t) chunks (streamed: nothing is stored, every pass re-reads the source).
The rule count never changes.

Library code: returns a record, logs nothing; ``callback(epoch, info)`` reports progress.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import Tensor

from ..linalg import ChunkedLeastSquares
from ..network import GFNN, gfnn_forward

__all__ = ["RefineConfig", "RefineResult", "refine"]

OPTIMIZERS = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW, "sgd": torch.optim.SGD,
              "rmsprop": torch.optim.RMSprop}


@dataclasses.dataclass
class RefineConfig:
    """Settings of :func:`refine` (JSON-able: ``dataclasses.asdict``).

    Attributes:
        epochs: most epochs (GD pass + least squares); 0 gives least squares alone.
        lr: learning rate of the premise optimiser.
        optimizer: "adam" (default), "adamw", "sgd" or "rmsprop" (torch.optim).
        batch_size: samples per gradient step (tensors; chunks are cut to it too).
        ridge: Tikhonov term of the consequents' least squares (relative to nothing: absolute, >= 0).
        patience: epochs without a validation improvement before stopping (None: never stop early).
        min_delta: the relative improvement of the validation RMSE that counts (0.0: any).
        val_fraction: with tensors and no ``validation`` given, the *last* fraction of the samples is the
            validation split (time series stay in order); 0 means no validation (no early stopping,
            the last epoch is kept).
        seed: shuffling of the minibatches.
        lstsq: "minnorm" or "basic" (``linalg.lstsq``).
        tie_premises: refine the network's distinct membership functions (rules that share a centre and
            width on an input, as the G-FNN algorithm makes them, keep sharing it) instead of every
            rule's own; default False (every centre and width free).
        lr_end: the learning rate of the last epoch as a fraction of ``lr``, reached by a cosine decay
            over ``epochs`` (the cap: early stopping does not shorten the schedule, and another cap
            changes it) (lr_e = lr (lr_end + (1 - lr_end) (1 + cos(pi (e - 1) / epochs)) / 2) for
            epoch e = 1..epochs); 1.0 (default): constant.
        premise_decay: weight lambda >= 0 of a penalty lambda * (||c - c0||^2 + ||log sigma - log sigma0||^2)
            added to the gradient steps' loss (the mean squared error), c0, sigma0 the premises at the call
            (the structure as found): it keeps the refined rules near the G-FNN's; 0.0 (default): none.
    """

    epochs: int = 100
    lr: float = 0.01
    optimizer: str = "adam"
    batch_size: int = 64
    ridge: float = 1e-10
    patience: int | None = 20
    min_delta: float = 0.0
    val_fraction: float = 0.0
    seed: int = 0
    lstsq: str = "minnorm"
    tie_premises: bool = False
    lr_end: float = 1.0
    premise_decay: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 0:
            raise ValueError(f"epochs must be an int >= 0, got {self.epochs!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {sorted(OPTIMIZERS)}, got {self.optimizer!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {self.batch_size!r}")
        if not (isinstance(self.ridge, (int, float)) and math.isfinite(self.ridge) and self.ridge >= 0):
            raise ValueError(f"ridge must be >= 0, got {self.ridge!r}")
        if self.patience is not None and (not isinstance(self.patience, int) or self.patience < 1):
            raise ValueError(f"patience must be a positive int or None, got {self.patience!r}")
        if not (0.0 <= self.min_delta < 1.0):
            raise ValueError(f"min_delta must be in [0, 1), got {self.min_delta!r}")
        if not (0.0 <= self.val_fraction < 1.0):
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if self.lstsq not in ("minnorm", "basic"):
            raise ValueError(f"lstsq must be 'minnorm' or 'basic', got {self.lstsq!r}")
        if not (isinstance(self.lr_end, (int, float)) and not isinstance(self.lr_end, bool)
                and 0.0 < self.lr_end <= 1.0):
            raise ValueError(f"lr_end must be in (0, 1], got {self.lr_end!r}")
        if not (isinstance(self.premise_decay, (int, float)) and not isinstance(self.premise_decay, bool)
                and math.isfinite(self.premise_decay) and self.premise_decay >= 0):
            raise ValueError(f"premise_decay must be a finite number >= 0, got {self.premise_decay!r}")


@dataclasses.dataclass
class RefineResult:
    """What :func:`refine` did.

    Attributes:
        epochs: epochs run (not counting epoch 0, the least squares alone).
        best_epoch: the epoch whose parameters the network holds at the end (0: the least squares of
            the structure as found).
        train_rmse, val_rmse: per epoch 0..epochs (RMS over outputs and samples; val None without a
            validation split). The training RMSE is the least-squares residual of that epoch.
        stopped_early: whether patience ran out.
        seconds: wall time; pairs_per_second: training pairs (GD pass + LS fold) per second.
    """

    epochs: int
    best_epoch: int
    train_rmse: list[float]
    val_rmse: list[float] | None
    stopped_early: bool
    seconds: float
    pairs_per_second: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


Chunks = Callable[[], Iterable[tuple[Tensor, Tensor]]]


def _as_chunks(X, T, batch: int, name: str, net: GFNN) -> tuple[Chunks, int]:
    """(chunks_fn, n) for tensors (cut into batches) or a chunks function (n counted on the first pass)."""
    if callable(X):
        if T is not None:
            raise ValueError(f"{name}: with a chunks function, pass T=None")
        return X, -1
    if not isinstance(X, Tensor) or not isinstance(T, Tensor):
        raise TypeError(f"{name}: X and T must be tensors (or X a function returning (x, t) chunks)")
    if T.ndim == 1 and net.out_features == 1:
        T = T.unsqueeze(1)
    if X.ndim != 2 or X.shape[1] != net.in_features:
        raise ValueError(f"{name}: X must have shape (n, {net.in_features}), got {tuple(X.shape)}")
    if T.shape != (X.shape[0], net.out_features):
        raise ValueError(f"{name}: T must have shape ({X.shape[0]}, {net.out_features}), "
                         f"got {tuple(T.shape)}")
    if X.shape[0] == 0:
        raise ValueError(f"{name}: no samples")
    if not (bool(torch.isfinite(X).all()) and bool(torch.isfinite(T).all())):
        raise ValueError(f"{name}: data contain NaN or inf")
    dtype, device = net.centers.dtype, net.centers.device
    X, T = X.detach().to(dtype=dtype, device=device), T.detach().to(dtype=dtype, device=device)
    step = max(batch, 4096)

    def chunks():
        for i in range(0, X.shape[0], step):
            yield X[i:i + step], T[i:i + step]

    return chunks, X.shape[0]


@torch.no_grad()
def _least_squares(net: GFNN, chunks: Chunks, cfg: RefineConfig) -> tuple[float, int]:
    """Set W by least squares over every chunk; return (training RMSE, rows)."""
    u, p, s = net.weight.shape
    ls = ChunkedLeastSquares(u * p, s, ridge=cfg.ridge, dtype=torch.float64, device=net.centers.device)
    for x, t in chunks():
        ls.add(net.regressor(x.to(net.centers.dtype)).double(), t.double())
    W = ls.solve(cfg.lstsq)
    net.weight.copy_(W.view(u, p, s).to(net.weight.dtype))
    res = ls.residual_rms(W)
    return float(res.square().mean().sqrt()), ls.num_rows


@torch.no_grad()
def _rmse(net: GFNN, chunks: Chunks) -> float:
    sq, n = 0.0, 0
    for x, t in chunks():
        e = net(x.to(net.centers.dtype)) - t.to(net.centers.dtype)
        sq += float(e.double().square().sum())
        n += e.numel()
    return math.sqrt(sq / max(n, 1))


def _membership_functions(net: GFNN) -> tuple[Tensor, Tensor, Tensor]:
    """The network's distinct membership functions: (index (u, r) into the flat list, centres (M,),
    log-widths (M,)), M = the number of distinct (input, centre, width) triples. The G-FNN algorithm
    reuses membership functions between rules (spec §2.3, k_mf); refining them as one keeps that sharing
    (as ANFIS's grid shares its MFs), with far fewer premise parameters than per-rule ones."""
    C, LW = net.centers.detach(), net.log_widths.detach()
    u, r = C.shape
    index = torch.empty(u, r, dtype=torch.long, device=C.device)
    cs, lws, seen = [], [], {}
    for i in range(r):
        for j, (c, lw) in enumerate(zip(C[:, i].tolist(), LW[:, i].tolist())):
            key = (i, c, lw)
            if key not in seen:
                seen[key] = len(cs)
                cs.append(c)
                lws.append(lw)
            index[j, i] = seen[key]
    kw = {"dtype": C.dtype, "device": C.device}
    return index, torch.tensor(cs, **kw).requires_grad_(True), torch.tensor(lws, **kw).requires_grad_(True)


def refine(
    net: GFNN,
    X,
    T=None,
    *,
    epochs: int,
    validation: tuple | Chunks | None = None,
    config: RefineConfig | None = None,
    callback: Callable[[int, dict], None] | None = None,
    **overrides,
) -> RefineResult:
    """Hybrid training of all the network's parameters for its current rules (see the module docstring).

    Args:
        net: the G-FNN (its structure is kept; the parameters are changed in place).
        X, T: training inputs (n, r) and targets (n, s) (raw, as ``net`` takes them), or ``X`` a function
            returning a fresh iterable of (x, t) chunks and ``T=None`` (streamed).
        epochs: most epochs (``RefineConfig.epochs``).
        validation: (X_val, T_val) tensors or a chunks function; default: the last ``val_fraction`` of
            tensor data, else none.
        config: a :class:`RefineConfig`; keyword ``overrides`` replace its fields (``lr=...``).
        callback: ``callback(epoch, info)`` after every epoch, info = {"train_rmse", "val_rmse", "best"}.

    Returns:
        a :class:`RefineResult`. The network holds the best epoch's parameters (by validation RMSE; the
        last epoch's without validation).

    Raises:
        ValueError / TypeError: bad data or settings (the network is then unchanged); a network without
            rules, or a training set with fewer pairs than the network has parameters.
    """
    if not isinstance(net, GFNN):
        raise TypeError(f"refine needs a GFNN, got {type(net).__name__}")
    cfg = dataclasses.replace(config or RefineConfig(), epochs=epochs, **overrides)
    if net.num_rules == 0:
        raise ValueError("refine needs a network with rules (run the G-FNN learner first)")
    if validation is None and isinstance(X, Tensor) and cfg.val_fraction > 0:
        n_val = int(round(X.shape[0] * cfg.val_fraction))
        if not 1 <= n_val < X.shape[0]:
            raise ValueError(f"val_fraction {cfg.val_fraction} leaves no training or no validation samples")
        validation = (X[-n_val:], T[-n_val:])
        X, T = X[:-n_val], T[:-n_val]
    train, n = _as_chunks(X, T, cfg.batch_size, "training data", net)
    val = None
    if validation is not None:
        val = validation if callable(validation) else _as_chunks(*validation, cfg.batch_size, "validation",
                                                               net)[0]
    n_params = sum(p.numel() for p in (net.centers, net.log_widths, net.weight))
    if 0 <= n < n_params:
        raise ValueError(f"{n} training pairs are fewer than the model's {n_params} parameters: refining "
                         "would memorise them; use more data or fewer rules")

    flags = [p.requires_grad for p in (net.centers, net.log_widths)]
    start = copy.deepcopy(net.state_dict())
    t0 = time.perf_counter()
    rows_total = 0
    train_rmse, val_rmse = [], [] if val is not None else None
    try:
        if cfg.tie_premises:
            idx_mf, mf_c, mf_lw = _membership_functions(net)
            premises = [mf_c, mf_lw]

            def current():
                return mf_c[idx_mf], mf_lw[idx_mf].exp()
        else:
            premises = [net.centers, net.log_widths]
            for p in premises:
                p.requires_grad_(True)

            def current():
                return net.centers, net.premise_widths()
        opt = OPTIMIZERS[cfg.optimizer](premises, lr=cfg.lr)
        anchors = [p.detach().clone() for p in premises] if cfg.premise_decay > 0 else None
        g = torch.Generator().manual_seed(cfg.seed)
        tr, rows = _least_squares(net, train, cfg)
        if rows < n_params:
            raise ValueError(f"{rows} training pairs are fewer than the model's {n_params} parameters: "
                             "refining would memorise them; use more data or fewer rules")
        rows_total += rows
        train_rmse.append(tr)
        best = (val_rmse is None, math.inf, 0, copy.deepcopy(net.state_dict()))
        if val is not None:
            v = _rmse(net, val)
            val_rmse.append(v)
            best = (False, v, 0, copy.deepcopy(net.state_dict()))
        if callback:
            callback(0, {"train_rmse": tr, "val_rmse": val_rmse[-1] if val_rmse else None, "best": 0})
        since, stopped, epoch = 0, False, 0
        for epoch in range(1, cfg.epochs + 1):
            W = net.weight.detach()
            if cfg.lr_end < 1.0:
                cos = math.cos(math.pi * (epoch - 1) / cfg.epochs)
                frac = cfg.lr_end + (1 - cfg.lr_end) * 0.5 * (1 + cos)
                for group in opt.param_groups:
                    group["lr"] = cfg.lr * frac
            for x, t in train():
                x = net.scale_input(x.to(net.centers.dtype))
                t = t.to(net.centers.dtype)
                perm = torch.randperm(x.shape[0], generator=g).to(x.device)
                for b in range(0, x.shape[0], cfg.batch_size):
                    idx = perm[b:b + cfg.batch_size]
                    opt.zero_grad(set_to_none=True)
                    c, w = current()
                    y = gfnn_forward(x[idx], c, w, W, order=net.order, normalize=net.normalize)
                    loss = (y - t[idx]).square().mean()
                    if anchors is not None:
                        loss = loss + cfg.premise_decay * sum((p - a).square().sum()
                                                              for p, a in zip(premises, anchors))
                    loss.backward()
                    opt.step()
                rows_total += x.shape[0]
            if not all(bool(torch.isfinite(p).all()) for p in premises):
                raise FloatingPointError(f"refine diverged at epoch {epoch} (lower lr)")
            if cfg.tie_premises:
                with torch.no_grad():  # the network's rules take their (shared) membership functions
                    net.centers.copy_(mf_c[idx_mf])
                    net.log_widths.copy_(mf_lw[idx_mf])
            tr, rows = _least_squares(net, train, cfg)
            rows_total += rows
            train_rmse.append(tr)
            improved = False
            if val is not None:
                v = _rmse(net, val)
                val_rmse.append(v)
                if v < best[1] * (1 - cfg.min_delta):
                    best, improved = (False, v, epoch, copy.deepcopy(net.state_dict())), True
            else:
                best, improved = (True, math.inf, epoch, None), True
            since = 0 if improved else since + 1
            if callback:
                callback(epoch, {"train_rmse": tr, "val_rmse": val_rmse[-1] if val_rmse else None,
                                 "best": best[2]})
            if cfg.patience is not None and val is not None and since >= cfg.patience:
                stopped = True
                break
        if best[3] is not None:
            net.load_state_dict(best[3])
    except BaseException:
        net.load_state_dict(start)  # a failed call leaves the network as it was
        raise
    finally:
        for p, f in zip((net.centers, net.log_widths), flags):
            p.requires_grad_(f)
            p.grad = None
    seconds = time.perf_counter() - t0
    return RefineResult(epochs=epoch, best_epoch=best[2], train_rmse=train_rmse, val_rmse=val_rmse,
                        stopped_early=stopped, seconds=seconds,
                        pairs_per_second=rows_total / max(seconds, 1e-9))
