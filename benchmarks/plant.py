"""Two-link arm RK4 throughput (arm-steps/s) beside the obvious batched torch implementation, same run.

    python benchmarks/plant.py [--quick] [--threads N] [--sizes 1 1024 65536 262144] [--out FILE.json]

For each batch size B and dtype (float32, float64), one RK4 step of eq. (25) for B arms with torques and a
disturbance torque held over the step. ``TwoLinkArm.step`` (fused kernels: a scalar path for B = 1,
in-place ops on preallocated buffers otherwise) against the baseline written here: per stage, M(q) and
Q built with torch.stack, q'' from torch.linalg.solve, the derivative joined with torch.cat.
Timings interleave baseline and ours in many short samples (about 20 ms each) and report the best
sample, the least disturbed by other load on the machine;
the JSON also keeps the medians and the load average. Under load from other processes two-thread timings
suffer most (each parallel op waits for both threads); ``--threads 1`` gives steadier figures.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import torch

from afnc_torch import TwoLinkArm, jsonio


def baseline_factory(arm: TwoLinkArm, closed_form: bool = False):
    """The obvious batched implementation of one RK4 step of eq. (25) (stack/cat per stage).

    ``closed_form``: a second reference, the same code with the 2x2 solve written out (Cramer's rule)
    instead of torch.linalg.solve, to show how much of the gap the solve alone explains.
    """
    a1, a2, a3, a4 = (float(v) for v in arm.coefficients)

    def derivative(x, tau, tau_d):
        q, qd = x[:, :2], x[:, 2:]
        c, s = torch.cos(q[:, 1]), torch.sin(q[:, 1])
        m11 = a1 + 2 * a3 * c + 2 * a4 * s
        m12 = a2 + a3 * c + a4 * s
        m22 = torch.full_like(c, a2)
        mass = torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)
        h = a3 * s - a4 * c
        bias = torch.stack(
            [-h * qd[:, 0] * qd[:, 1] - h * (qd[:, 0] + qd[:, 1]) * qd[:, 1], h * qd[:, 0] ** 2], -1
        )
        rhs = tau - bias - tau_d
        if closed_form:
            det = m11 * m22 - m12 * m12
            qdd = torch.stack(
                [(m22 * rhs[:, 0] - m12 * rhs[:, 1]) / det, (m11 * rhs[:, 1] - m12 * rhs[:, 0]) / det], -1
            )
        else:
            qdd = torch.linalg.solve(mass, rhs.unsqueeze(-1)).squeeze(-1)
        return torch.cat([qd, qdd], -1)

    def step(x, tau, tau_d, dt):
        k1 = derivative(x, tau, tau_d)
        k2 = derivative(x + dt / 2 * k1, tau, tau_d)
        k3 = derivative(x + dt / 2 * k2, tau, tau_d)
        k4 = derivative(x + dt * k3, tau, tau_d)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return step


def time_per_call(fn, min_time: float) -> float:
    fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time:
            return elapsed / n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter timings")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 1024, 65536, 262144])
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats per case (best is reported)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--out", default="benchmarks/results/plant.json")
    args = ap.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    min_time = 0.01 if args.quick else 0.02
    repeats = args.repeats or (5 if args.quick else 40)
    arm = TwoLinkArm()
    dt = 1e-3
    rows = []
    with torch.no_grad():
        for dtype in (torch.float32, torch.float64):
            for batch in args.sizes:
                g = torch.Generator().manual_seed(batch)
                x = (torch.rand(batch, 4, generator=g, dtype=torch.float64) * 2 - 1).mul(3).to(dtype)
                tau = (torch.randn(batch, 2, generator=g, dtype=torch.float64) * 20).to(dtype)
                tau_d = (torch.randn(batch, 2, generator=g, dtype=torch.float64) * 10).to(dtype)
                base = baseline_factory(arm)
                closed = baseline_factory(arm, closed_form=True)
                err = (
                    (arm.step(x, tau, 0.0, dt, tau_d).double() - base(x, tau, tau_d, dt).double()).abs().max()
                )
                ours_t, base_t, closed_t = [], [], []

                def run_base(x=x, tau=tau, tau_d=tau_d, base=base):
                    return base(x, tau, tau_d, dt)

                def run_closed(x=x, tau=tau, tau_d=tau_d, closed=closed):
                    return closed(x, tau, tau_d, dt)

                def run_ours(x=x, tau=tau, tau_d=tau_d):
                    return arm.step(x, tau, 0.0, dt, tau_d)

                for _ in range(repeats):
                    base_t.append(time_per_call(run_base, min_time))
                    ours_t.append(time_per_call(run_ours, min_time))
                    closed_t.append(time_per_call(run_closed, min_time))
                row = dict(
                    dtype=str(dtype).removeprefix("torch."),
                    batch=batch,
                    ours_us=min(ours_t) * 1e6,
                    baseline_us=min(base_t) * 1e6,
                    ours_median_us=statistics.median(ours_t) * 1e6,
                    baseline_median_us=statistics.median(base_t) * 1e6,
                    ours_steps_per_s=batch / min(ours_t),
                    baseline_steps_per_s=batch / min(base_t),
                    speedup=min(base_t) / min(ours_t),
                    closed_form_baseline_us=min(closed_t) * 1e6,
                    speedup_vs_closed_form=min(closed_t) / min(ours_t),
                    max_abs_diff=float(err),
                )
                rows.append(row)
                print(
                    f"{row['dtype']:>8} B={batch:>7}  ours {row['ours_us']:10.1f} us"
                    f" ({row['ours_steps_per_s']:9.3g}/s)"
                    f"  baseline {row['baseline_us']:10.1f} us ({row['baseline_steps_per_s']:9.3g}/s)"
                    f"  x{row['speedup']:5.2f}  closed-form {row['closed_form_baseline_us']:10.1f} us"
                    f" x{row['speedup_vs_closed_form']:5.2f}  |diff| {row['max_abs_diff']:.1e}",
                    flush=True,
                )
    print()
    print(
        "| dtype | B | ours: µs/step | ours: arm-steps/s | baseline: µs/step | baseline: arm-steps/s"
        " | speed-up | closed-form baseline: µs/step | speed-up |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['dtype']} | {r['batch']:,} | {r['ours_us']:.1f} | {r['ours_steps_per_s']:.3g} | "
            f"{r['baseline_us']:.1f} | {r['baseline_steps_per_s']:.3g} | {r['speedup']:.2f}× | "
            f"{r['closed_form_baseline_us']:.1f} | {r['speedup_vs_closed_form']:.2f}× |"
        )
    meta = dict(
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        machine=platform.machine(),
        processor=platform.processor(),
        cpu_count=os.cpu_count(),
        loadavg=os.getloadavg() if hasattr(os, "getloadavg") else None,
        min_time=min_time,
        repeats=repeats,
        dt=dt,
    )
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    jsonio.write_json(args.out, dict(meta=meta, rows=rows))
    print(f"\nwrote {args.out}; load average {meta['loadavg']}")
    return 0 if all(math.isfinite(r["max_abs_diff"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
