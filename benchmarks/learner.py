"""G-FNN learner: time per sample in batch and recursive mode, a plain NumPy baseline, a long stream.

    python benchmarks/learner.py                 # the tables (a few minutes)
    python benchmarks/learner.py --stream 1000000  # + a 1M-sample recursive stream (memory, NaN)

1. Per-sample time with u = 10 rules, r = 6, s = 2 at N = 1k, 10k and 50k samples seen, recursive and
   batch mode (fixed structure: thresholds that give cases B/D only, i.e. the per-sample step that runs
   at every control tick; batch mode solves the least squares over all N samples each time).
2. A learning stream (structure learning on, recursive mode): rules, case mix, mean/median/p99 time,
   with the Gram-Schmidt and the Householder ERR.
3. Batch mode on the DSI reference data (spec §4.1) beside a plain NumPy implementation of the same steps,
   same run: rules, RMSE and time per sample, both least-squares modes.
4. ``--stream N``: N samples in recursive mode; RSS sampled along the way, peak RSS, NaN check.
5. ``--baseline DIR`` (another checkout, e.g. /work/base): the learner of the default AFNC closed loop
   (``afnc reproduce``'s task, 10 s) beside that checkout's, in this process. (a) In the loop: each
   version's ``observe`` timed inside its own closed-loop run, runs alternated; (b) replay: the loop's
   1000 ``observe`` inputs (and the weight the law left before each) recorded once and replayed on a
   fresh learner of each version, alternated; the records and final state must be identical. Times per
   case (B/D: the common path; C; A), median over samples, median over runs; ``--only closed_loop`` runs
   this part alone.

Writes benchmarks/results/learner.json. Torch and NumPy run single-threaded (the machine is shared).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib
import importlib.util
import math
import os
import resource
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from afnc_torch import GFNN, GFNNConfig, GFNNLearner, jsonio  # noqa: E402
from afnc_torch.learning import case_counts  # noqa: E402
from afnc_torch.offline.datasets import dsi_reference  # noqa: E402

torch.set_num_threads(1)
R, S, U = 6, 2, 10
F64 = torch.float64


def target(x: torch.Tensor) -> torch.Tensor:
    """A smooth 6-input, 2-output map on [-1, 1]^6."""
    return torch.stack(
        [
            torch.sin(math.pi * x[..., 0]) * x[..., 1] + 0.5 * x[..., 2] ** 2,
            torch.cos(x[..., 3] + x[..., 4]) - 0.3 * x[..., 5],
        ],
        -1,
    )


def stream(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, R, generator=g, dtype=F64) * 2 - 1
    return x, target(x)


def path_stream(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs along a periodic path (period 1000 samples, like the arm's [q, q', q''] at 1 kHz) plus noise."""
    g = torch.Generator().manual_seed(seed)
    th = 2 * math.pi * torch.arange(n, dtype=F64) / 1000
    a, b = torch.sin(th), torch.sin(2 * th + 0.5)
    x = torch.stack([a, 0.7 * b, torch.cos(th), 1.4 * torch.cos(2 * th + 0.5), -a, -2.8 * b], 1) / 3
    x = x + 0.01 * torch.randn(n, R, generator=g, dtype=F64)
    return x, target(3 * x)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def fixed_structure(mode: str, lstsq: str = "minnorm"):
    """A model with U rules and a learner whose thresholds never trigger structure learning."""
    g = torch.Generator().manual_seed(1)
    model = GFNN(R, S, dtype=F64)
    model.add_rules(torch.rand(U, R, generator=g, dtype=F64) * 2 - 1, torch.full((U, R), 0.9, dtype=F64))
    cfg = GFNNConfig(
        schedule="exponential",
        e_max=1e9,
        e_min=1e9,
        consequents=mode,
        lstsq=lstsq,
        forgetting=0.999,
        window=200,
        input_range=([-1.0] * R, [1.0] * R),
    )
    return model, GFNNLearner(model, cfg)


def time_observe(learner, x, t) -> list[float]:
    out = []
    for i in range(x.shape[0]):
        a = time.perf_counter()
        learner.observe(x[i], t[i])
        out.append(time.perf_counter() - a)
    return out


def bench_per_sample(marks=(1_000, 10_000, 50_000), block=300, reps=7, batch_reps=5):
    """Recursive: one stream is run to each mark and the learner saved there; the saved learners are then
    timed in interleaved blocks of `block` samples (round robin, `reps` rounds), so that load from other
    processes hits every N alike; the best block mean is reported beside the median sample. Batch: a
    learner state with N samples seen is loaded and a few samples are timed."""
    rows = []
    x, t = stream(max(marks), seed=2)
    model, lrn = fixed_structure("recursive")
    saved = []
    done = 0
    for n in marks:
        for i in range(done, n):
            lrn.observe(x[i], t[i])
        done = n
        saved.append((copy.deepcopy(model.state_dict()), copy.deepcopy(lrn.state_dict())))
    learners = []
    for msd, lsd in saved:
        m2, l2 = fixed_structure("recursive")
        m2.load_state_dict(msd)
        l2.load_state_dict(lsd)
        learners.append(l2)
    xs, ts = stream(reps * block, seed=7)
    blocks = [[] for _ in marks]
    samples = [[] for _ in marks]
    for rep in range(reps):
        sl = slice(rep * block, (rep + 1) * block)
        for j, l2 in enumerate(learners):
            w = time_observe(l2, xs[sl], ts[sl])
            blocks[j].append(statistics.fmean(w))
            samples[j].extend(w)
    for j, n in enumerate(marks):
        rows.append(
            {
                "mode": "recursive",
                "N": n,
                "rules": model.num_rules,
                "mean_ms": 1e3 * min(blocks[j]),
                "median_ms": 1e3 * statistics.median(samples[j]),
            }
        )
    for lstsq in ("minnorm", "basic"):
        for n in marks:
            model, lrn = fixed_structure("batch", lstsq)
            state = lrn.state_dict()
            ones = torch.ones(R, dtype=F64)
            state.update(
                data_x=x[:n].clone(),
                data_t=t[:n].clone(),
                count=n,
                num_seen=n,
                input_min=-ones,
                input_max=ones,
            )
            lrn.load_state_dict(state)
            xb, tb = stream(batch_reps, seed=3)
            w = time_observe(lrn, xb, tb)
            rows.append(
                {
                    "mode": f"batch ({lstsq})",
                    "N": n,
                    "rules": model.num_rules,
                    "mean_ms": 1e3 * min(w),
                    "median_ms": 1e3 * statistics.median(w),
                }
            )
    return rows


def bench_learning_stream(n=20_000):
    """Structure learning along the path: plain RLS (spec §2.6) and with ``rls_refit`` over a window that
    covers one period (the window-ERR prunes the rules of the phases outside a shorter window)."""
    rows = []
    x, t = path_stream(n, seed=4)
    xt, tt = path_stream(2000, seed=5)
    variants = [
        ("gram_schmidt", False, 200),
        ("householder", False, 200),
        ("gram_schmidt", True, 1200),
        ("householder", True, 1200),
    ]
    for err_method, refit, window in variants:
        model = GFNN(R, S, dtype=F64)
        lrn = GFNNLearner(model, learning_config(err_method, refit, window))
        hist, times = [], []
        for i in range(n):
            a = time.perf_counter()
            hist.append(lrn.observe(x[i], t[i]))
            times.append(time.perf_counter() - a)
        with torch.no_grad():
            rmse = float((model(xt) - tt).square().mean().sqrt())
        q = sorted(times)
        rows.append(
            {
                "err_method": err_method,
                "rls_refit": refit,
                "window": window,
                "samples": n,
                "rules": model.num_rules,
                "cases": case_counts(hist),
                "cases_last_half": case_counts(hist[n // 2 :]),
                "test_rmse": rmse,
                "mean_ms": 1e3 * statistics.fmean(times),
                "median_ms": 1e3 * q[len(q) // 2],
                "p99_ms": 1e3 * q[int(0.99 * len(q))],
                "max_ms": 1e3 * q[-1],
            }
        )
    return rows


def learning_config(err_method="householder", refit=True, window=1200) -> GFNNConfig:
    return GFNNConfig(
        schedule="exponential",
        e_max=0.5,
        e_min=0.05,
        beta=0.995,
        gamma=0.995,
        k_w=0.95,
        eps_min=0.5,
        eps_max=0.8,
        k_overlap=1.35,
        k_mf=0.3,
        k_err=0.005,
        consequents="recursive",
        forgetting=0.999,
        window=window,
        max_rules=16,
        err_method=err_method,
        rls_refit=refit,
        input_range=([-1.0] * R, [1.0] * R),
    )


# ------------------------------------------------------------------------------------------ NumPy baseline
def _np_pqr_basic(A, B):
    m, n = A.shape
    R_ = A.copy()
    piv = np.arange(n)
    Q = np.eye(m)
    for k in range(min(m, n)):
        norms = (R_[k:, k:] ** 2).sum(0)
        p = k + int(np.argmax(norms))
        if p != k:
            R_[:, [k, p]] = R_[:, [p, k]]
            piv[[k, p]] = piv[[p, k]]
        x = R_[k:, k].copy()
        nx = np.linalg.norm(x)
        if nx == 0:
            continue
        v = x.copy()
        v[0] += (1.0 if x[0] >= 0 else -1.0) * nx
        v /= np.linalg.norm(v)
        R_[k:, k:] -= 2 * np.outer(v, v @ R_[k:, k:])
        Q[:, k:] -= 2 * np.outer(Q[:, k:] @ v, v)
    d = np.abs(np.diag(R_))
    X = np.zeros((n, B.shape[1]))
    if d.size == 0 or d[0] == 0:
        return X
    rank = int((d > max(m, n) * np.finfo(float).eps * d[0]).sum())
    xp = np.linalg.solve(np.triu(R_[:rank, :rank]), (Q.T @ B)[:rank])
    X[piv[:rank]] = xp
    return X


def _np_err(H, T):
    N, M = H.shape
    Q = np.zeros_like(H)
    qq = np.zeros(M)
    for k in range(M):
        h = H[:, k]
        Q[:, k] = h - Q[:, :k] @ ((Q[:, :k].T @ h) / qq[:k]) if k else h
        qq[k] = Q[:, k] @ Q[:, k]
    with np.errstate(all="ignore"):
        return (Q.T @ T) ** 2 / (qq[:, None] * (T * T).sum(0)[None, :])


def _np_reg(X, C, S_):
    phi = np.exp(-(((X[:, None, :] - C[None]) / S_[None]) ** 2).sum(2))
    xe = np.concatenate([np.ones((X.shape[0], 1)), X], 1)
    return (phi[:, :, None] * xe[:, None, :]).reshape(X.shape[0], -1)


def numpy_gfnn(X, T, emax, emin, k, kmf, kerr, ls="basic", epsmin=0.5, epsmax=0.8):
    """The G-FNN of spec §2 (batch mode, reference semantics) in plain NumPy: the benchmark's baseline."""
    LS = _np_pqr_basic if ls == "basic" else (lambda A, B: np.linalg.lstsq(A, B, rcond=None)[0])
    n, r = X.shape
    s = T.shape[1]
    lo, hi = X.min(0), X.max(0)
    bw = (hi - lo) / 2
    dmax, dmin = math.sqrt(math.log(1 / epsmin)), math.sqrt(math.log(1 / epsmax))
    beta, gam = (emin / emax) ** (3 / n), (dmin / dmax) ** (3 / n)
    x = X[0]
    dl, dr = np.abs(x - lo), np.abs(x - hi)
    snap = np.minimum(dl, dr) <= kmf
    C = np.where(snap, np.where(dl <= dr, lo, hi), x)[None]
    S_ = np.where(snap, bw, np.maximum(dl, dr) / 0.8)[None]
    phi = np.exp(-(((x - C[0]) / S_[0]) ** 2).sum())
    W = LS(np.concatenate([[phi], x])[None], T[:1])
    tm = lambda u: np.array([j * (r + 1) + q for q in range(r + 1) for j in range(u)])  # noqa: E731
    for kk in range(2, n + 1):
        x, t = X[kk - 1], T[kk - 1]
        md = np.sqrt((((x - C) / S_) ** 2).sum(1))
        J = int(np.argmin(md))
        e = math.sqrt(((t - _np_reg(x[None], C, S_) @ W)[0] ** 2).sum() / s)
        if kk <= n / 3:
            ke, kd, kw = emax, dmax, 0.8
        elif kk < 2 * n / 3:
            ke, kd, kw = max(emax * beta ** (kk - n / 3), emin), max(dmax * gam ** (kk - n / 3), dmin), 0.9
        else:
            ke, kd, kw = emin, dmin, 0.95
        Xs, Ts = X[:kk], T[:kk]
        u = C.shape[0]
        if md[J] > kd and e > ke:
            cn, sn = np.zeros(r), np.zeros(r)
            for i in range(r):
                cand = np.concatenate([C[:, i], [lo[i], hi[i]]])
                cw = np.concatenate([S_[:, i], [bw[i], bw[i]]])
                d = np.abs(x[i] - cand)
                m = int(np.argmin(d))
                cn[i], sn[i] = (cand[m], cw[m]) if d[m] <= kmf else (x[i], k * d[m])
            dup = np.all(C == cn, 1)
            C, S_ = np.concatenate([C[~dup], cn[None]]), np.concatenate([S_[~dup], sn[None]])
            u = C.shape[0]
            if u * (r + 1) <= kk:
                err = _np_err(_np_reg(Xs, C, S_)[:, tm(u)], Ts)
                eta = np.array(
                    [
                        math.sqrt((err[[q * u + j for q in range(r + 1)]] ** 2).sum() / (s * (r + 1)))
                        for j in range(u)
                    ]
                )
                rm = eta < kerr
                if rm.any() and not rm.all():
                    C, S_ = C[~rm], S_[~rm]
        elif md[J] <= kd and e > ke:
            if u * (r + 1) <= kk:
                err = _np_err(_np_reg(Xs, C, S_)[:, tm(u)], Ts)
                E = np.array([np.abs(err[q * u + J]).sum() for q in range(r + 1)])
                with np.errstate(all="ignore"):
                    S_[J, E[1:] / E[1:].sum() <= 1 / r] *= kw
            else:
                S_[J] *= kw
        W = LS(_np_reg(Xs, C, S_), Ts)
    rmse = math.sqrt(((_np_reg(X, C, S_) @ W - T) ** 2).mean())
    return C.shape[0], rmse


def bench_dsi():
    d = dsi_reference()
    rows = []
    for ls in ("basic", "minnorm"):
        model = GFNN(3, 1, dtype=F64)
        a = time.perf_counter()
        GFNNLearner(model, GFNNConfig(lstsq=ls)).fit(d.x_train, d.t_train)
        dt = time.perf_counter() - a
        with torch.no_grad():
            rmse = float((model(d.x_train) - d.t_train).square().mean().sqrt())
        a = time.perf_counter()
        u_np, rmse_np = numpy_gfnn(d.x_train.numpy(), d.t_train.numpy(), 1.0, 0.03, 1.35, 0.8, 0.01, ls)
        dt_np = time.perf_counter() - a
        rows.append(
            {
                "lstsq": ls,
                "rules": model.num_rules,
                "rmse": rmse,
                "ms_per_sample": 1e3 * dt / 199,
                "numpy_rules": u_np,
                "numpy_rmse": rmse_np,
                "numpy_ms_per_sample": 1e3 * dt_np / 199,
            }
        )
    return rows


def bench_long_stream(n: int):
    model = GFNN(R, S, dtype=F64)
    # e_min = 0.1: the structure settles (9 rules) instead of churning; see the learning-stream table
    lrn = GFNNLearner(model, dataclasses.replace(learning_config("gram_schmidt", True, 1200), e_min=0.1))
    chunk = 10_000
    rss, rules = [], []
    nan = False
    a = time.perf_counter()
    for start in range(0, n, chunk):
        m = min(chunk, n - start)
        x, t = path_stream(m, seed=6 + start)
        for i in range(m):
            rec = lrn.observe(x[i], t[i])
            nan |= not math.isfinite(rec.error)
        rss.append(rss_mb())
        rules.append(model.num_rules)
        if (start // chunk) % 10 == 9:
            print(
                f"  stream: {start + m} samples, {model.num_rules} rules, RSS {rss[-1]:.1f} MB",
                file=sys.stderr,
            )
    elapsed = time.perf_counter() - a
    finite = all(bool(torch.isfinite(v).all()) for v in (model.centers, model.widths, model.weight, lrn.P))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "samples": n,
        "seconds": elapsed,
        "ms_per_sample": 1e3 * elapsed / n,
        "rules_final": model.num_rules,
        "rules_max": max(rules),
        "rss_mb_first_chunk": rss[0],
        "rss_mb_last": rss[-1],
        "rss_mb_max_sampled": max(rss),
        "peak_rss_mb": peak,
        "nan_in_records": nan,
        "state_finite": finite,
    }


# ------------------------------------------------------------------------------ closed loop vs a baseline
def _load_as(name: str, root: Path):
    """The afnc_torch package of another checkout, imported as ``name`` (closed_loop_ab's loader)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from closed_loop_ab import _load_package

    return _load_package(name, root)


def _loop_run(pkg: str, record: bool = False):
    """One closed-loop run of the paper's task (10 s) with the learner's ``observe`` timed (and its inputs
    recorded: x, t, the weight before the call, the record)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from closed_loop_ab import layout_module

    exp, sim = layout_module(pkg, "experiment"), layout_module(pkg, "simulate")
    cfg = exp.apply_override(exp.ReproduceConfig(), "duration=10")
    plant, traj, ctrl = exp.build(cfg, "afnc")
    lrn = ctrl.learner
    orig = lrn.observe
    times, recs, calls = [], [], []
    pc = time.perf_counter

    def observe(x, t):
        w = lrn.model.weight.detach().clone() if record else None
        a = pc()
        rec = orig(x, t)
        times.append(pc() - a)
        recs.append(rec)
        if record:
            calls.append((x.clone(), t.clone(), w))
        return rec

    lrn.observe = observe
    sim.simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    return lrn.config, times, recs, calls


def _replay(pkg: str, config, calls):
    """The recorded observe calls on a fresh network and learner of ``pkg``: times, records, learner."""
    mod = importlib.import_module(pkg)
    m = mod.GFNN(R, S, dtype=F64)
    lrn = mod.GFNNLearner(m, mod.GFNNConfig(**dataclasses.asdict(config)))
    times, recs = [], []
    pc = time.perf_counter
    with torch.no_grad():
        for x, t, w in calls:
            if m.num_rules and m.weight.shape == w.shape:
                m.weight.data.copy_(w)  # (what the adaptive law left before this sample in the loop)
            a = pc()
            recs.append(lrn.observe(x, t))
            times.append(pc() - a)
    return times, recs, lrn


def _case_stats(times_runs, cases) -> dict:
    out = {}
    for name, sel in (("B/D", "BD"), ("C", "C"), ("A", "A")):
        idx = [i for i, c in enumerate(cases) if c in sel]
        if not idx:
            continue
        med = [statistics.median([ts[i] for i in idx]) * 1e6 for ts in times_runs]
        mean = [statistics.fmean([ts[i] for i in idx]) * 1e6 for ts in times_runs]
        out[name] = {"samples": len(idx), "median_us": statistics.median(med), "min_median_us": min(med),
                     "mean_us": statistics.median(mean)}
    return out


def bench_closed_loop(baseline: Path, runs: int = 6):
    """Section 5: this checkout's learner beside the baseline's, in the loop and in replay (see the doc)."""
    _load_as("afnc_lbase", baseline.resolve())
    versions = {"baseline": "afnc_lbase", "this": "afnc_torch"}
    loop = {k: [] for k in versions}
    cases = {}
    for i in range(runs):
        for name in versions if i % 2 == 0 else reversed(versions):
            _, times, recs, _ = _loop_run(versions[name])
            loop[name].append(times)
            cases.setdefault(name, [r.case for r in recs])
    if cases["baseline"] != cases["this"]:
        raise SystemExit("the two versions' closed loops took different learner cases")
    config, _, loop_recs, calls = _loop_run("afnc_torch", record=True)
    rep = {k: [] for k in versions}
    ref = [dataclasses.astuple(r) for r in loop_recs]
    final = {}
    for i in range(runs):
        for name in versions if i % 2 == 0 else reversed(versions):
            times, recs, lrn = _replay(versions[name], config, calls)
            if [dataclasses.astuple(r) for r in recs] != ref:
                raise SystemExit(f"replay on {name}: records differ from the loop's")
            rep[name].append(times)
            final[name] = (lrn.P.clone(), lrn.model.weight.detach().clone(), lrn.model.widths.clone())
    same_final = all(torch.equal(a, b) for a, b in zip(final["baseline"], final["this"]))
    if not same_final:
        raise SystemExit("replay: final learner states differ")
    rc = [r.case for r in loop_recs]
    out = {"runs": runs, "cases": case_counts(loop_recs), "records_identical": True,
           "final_state_identical": same_final}
    for part, data, cs in (("loop", loop, cases["this"]), ("replay", rep, rc)):
        out[part] = {name: _case_stats(data[name], cs) for name in versions}
        out[part]["ratio_BD_median"] = (out[part]["baseline"]["B/D"]["median_us"]
                                        / out[part]["this"]["B/D"]["median_us"])
        out[part]["saved_BD_median_us"] = (out[part]["baseline"]["B/D"]["median_us"]
                                           - out[part]["this"]["B/D"]["median_us"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stream", type=int, default=0, help="also run a recursive stream of this many samples")
    ap.add_argument("--quick", action="store_true", help="smaller sizes (smoke run)")
    ap.add_argument("--only", choices=("per_sample", "all", "closed_loop"), default="all",
                    help="part 1 only (and --stream), or part 5 only (needs --baseline)")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout: part 5, its learner beside this one's in the closed loop")
    ap.add_argument("--runs", type=int, default=6, help="part 5: runs per version (alternated)")
    args = ap.parse_args(argv)
    out = {"torch": torch.__version__, "threads": torch.get_num_threads(), "loadavg_start": os.getloadavg()}
    if args.only == "closed_loop":
        if args.baseline is None:
            ap.error("--only closed_loop needs --baseline")
        return _closed_loop_main(args, out)
    marks = (1_000, 2_000, 5_000) if args.quick else (1_000, 10_000, 50_000)
    out["per_sample"] = bench_per_sample(marks)
    print(f"\n1. per-sample time, u = {U}, r = {R}, s = {S}, fixed structure (cases B/D)")
    print("(recursive: best mean of 7 interleaved blocks of 300 samples; batch: best of 5 samples)")
    print(f"{'mode':18s} {'N':>7s} {'rules':>5s} {'best ms':>9s} {'median ms':>10s}")
    for row in out["per_sample"]:
        print(
            f"{row['mode']:18s} {row['N']:7d} {row['rules']:5d} {row['mean_ms']:9.4f} "
            f"{row['median_ms']:10.4f}"
        )
    rec = [r["mean_ms"] for r in out["per_sample"] if r["mode"] == "recursive"]
    out["recursive_ratio_last_first"] = rec[-1] / rec[0]
    print(f"recursive: {marks[-1]}/{marks[0]} ratio of best block means {rec[-1] / rec[0]:.3f}")

    if args.only == "all":
        out["learning_stream"] = bench_learning_stream(5_000 if args.quick else 20_000)
        print("\n2. learning stream (recursive, structure learning on)")
        print(
            f"{'ERR':13s} {'refit':>5s} {'window':>6s} {'samples':>7s} {'rules':>5s} {'A/B/C/D':>18s} "
            f"{'test RMSE':>9s} {'mean ms':>8s} "
            f"{'median':>7s} {'p99':>7s} {'max':>7s}"
        )
        for row in out["learning_stream"]:
            c = "/".join(str(row["cases"][k]) for k in "ABCD")
            print(
                f"{row['err_method']:13s} {row['rls_refit']!s:>5s} {row['window']:6d} {row['samples']:7d} "
                f"{row['rules']:5d} {c:>18s} "
                f"{row['test_rmse']:9.4f} {row['mean_ms']:8.4f} {row['median_ms']:7.4f} {row['p99_ms']:7.3f} "
                f"{row['max_ms']:7.2f}"
            )

        out["dsi_batch"] = bench_dsi()
        print("\n3. DSI reference data (spec §4.1), batch mode, beside plain NumPy (same run)")
        print(
            f"{'lstsq':8s} {'rules':>5s} {'RMSE':>8s} {'ms/sample':>9s} | {'numpy rules':>11s} {'RMSE':>8s} "
            f"{'ms/sample':>9s}"
        )
        for row in out["dsi_batch"]:
            print(
                f"{row['lstsq']:8s} {row['rules']:5d} {row['rmse']:8.5f} {row['ms_per_sample']:9.3f} | "
                f"{row['numpy_rules']:11d} {row['numpy_rmse']:8.5f} {row['numpy_ms_per_sample']:9.3f}"
            )

    if args.stream:
        out["long_stream"] = s = bench_long_stream(args.stream)
        print(
            f"\n4. recursive stream of {s['samples']} samples: {s['ms_per_sample']:.4f} ms/sample, "
            f"rules final {s['rules_final']} (max {s['rules_max']}), "
            f"RSS {s['rss_mb_first_chunk']:.1f} MB after 10k -> "
            f"{s['rss_mb_last']:.1f} MB at the end, peak {s['peak_rss_mb']:.1f} MB, NaN in records: "
            f"{s['nan_in_records']}, state finite: {s['state_finite']}"
        )
    if args.baseline is not None:
        _closed_loop_section(args, out)
    return _write(out, "learner.json")


def _write(out: dict, name: str) -> int:
    """``out`` with the end's load average as results/NAME; prints where."""
    out["loadavg_end"] = os.getloadavg()
    path = Path(__file__).resolve().parent / "results" / name
    path.parent.mkdir(exist_ok=True)
    jsonio.write_json(path, out)
    print(f"\nwritten {path}; load average {out['loadavg_start']} -> {out['loadavg_end']}")
    return 0


def _closed_loop_section(args, out: dict) -> None:
    out["closed_loop_vs_baseline"] = c = bench_closed_loop(args.baseline, args.runs)
    c["baseline_dir"] = str(args.baseline)
    print(f"\n5. the default AFNC closed loop's learner, this checkout beside {args.baseline} "
          f"({c['runs']} runs each, alternated; cases {c['cases']})")
    print(f"{'':8s} {'version':9s} {'B/D med us':>10s} {'B/D mean':>9s} {'C med':>8s} {'A med':>8s}")
    for part in ("loop", "replay"):
        for name in ("baseline", "this"):
            st = c[part][name]
            print(f"{part:8s} {name:9s} {st['B/D']['median_us']:10.1f} {st['B/D']['mean_us']:9.1f} "
                  f"{st.get('C', {}).get('median_us', math.nan):8.1f} "
                  f"{st.get('A', {}).get('median_us', math.nan):8.1f}")
        print(f"{part:8s} B/D: {c[part]['saved_BD_median_us']:.1f} us per sample saved, ratio base / this "
              f"{c[part]['ratio_BD_median']:.3f}")
    print(f"replay: records identical to the loop's and final states identical: {c['records_identical']}, "
          f"{c['final_state_identical']}")


def _closed_loop_main(args, out: dict) -> int:
    _closed_loop_section(args, out)
    return _write(out, "learner_closed_loop.json")


if __name__ == "__main__":
    sys.exit(main())
