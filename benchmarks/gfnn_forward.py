"""GFNN forward and regressor throughput (samples/s) beside a plain per-rule Python loop, same run.

    python benchmarks/gfnn_forward.py [--quick] [--threads N] [--out benchmarks/results/gfnn_forward.json]

u in {6, 50, 200}, r = 6, s = 2, batch 1 and 65,536, float32. The baseline evaluates each rule in a
Python loop over torch ops (the "one module per rule" pattern of weaker fuzzy repositories).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from afnc_torch import GFNN, jsonio


def loop_forward(x, centers, widths, weight):
    """Per-rule loop: y = sum_j phi_j(x) (a_j0 + a_j . x)."""
    y = x.new_zeros(x.shape[:-1] + (weight.shape[-1],))
    for j in range(centers.shape[0]):
        phi = torch.exp(-(((x - centers[j]) / widths[j]) ** 2).sum(-1, keepdim=True))
        y = y + phi * (weight[j, 0] + x @ weight[j, 1:])
    return y


def loop_regressor(x, centers, widths):
    cols = []
    ones = x.new_ones(x.shape[:-1] + (1,))
    for j in range(centers.shape[0]):
        phi = torch.exp(-(((x - centers[j]) / widths[j]) ** 2).sum(-1, keepdim=True))
        cols.append(phi * torch.cat([ones, x], -1))
    return torch.cat(cols, -1)


def rate(fn, batch, min_time):
    fn()  # warm up
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= min_time:
            return n * batch / dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter timings")
    ap.add_argument("--out", default="benchmarks/results/gfnn_forward.json")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    min_time = 0.2 if args.quick else 1.0
    torch.manual_seed(0)
    r, s = 6, 2
    rows = []
    with torch.no_grad():
        for u in (6, 50, 200):
            net = GFNN(r, s, dtype=torch.float32)
            net.add_rules(torch.randn(u, r), 0.5 + torch.rand(u, r), torch.randn(u, r + 1, s))
            c, w, a = net.centers, net.widths, net.weight.detach()
            for batch in (1, 65536):
                x = torch.randn(batch, r)
                assert torch.allclose(net(x), loop_forward(x, c, w, a), rtol=1e-4, atol=1e-4)
                row = {
                    "u": u, "batch": batch,
                    "forward": rate(lambda n=net, x=x: n(x), batch, min_time),
                    "forward_loop": rate(lambda x=x, c=c, w=w, a=a: loop_forward(x, c, w, a), batch,
                                         min_time),
                    "regressor": rate(lambda n=net, x=x: n.regressor(x), batch, min_time),
                    "regressor_loop": rate(lambda x=x, c=c, w=w: loop_regressor(x, c, w), batch, min_time),
                }
                row["forward_speedup"] = row["forward"] / row["forward_loop"]
                row["regressor_speedup"] = row["regressor"] / row["regressor_loop"]
                rows.append(row)
    hdr = (f"{'u':>4} {'batch':>6} {'forward/s':>11} {'loop/s':>11} {'x':>6} {'regressor/s':>12} "
           f"{'loop/s':>11} {'x':>6}")
    print(f"GFNN throughput, r={r}, s={s}, float32, torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}")
    print(hdr)
    for q in rows:
        print(f"{q['u']:4d} {q['batch']:6d} {q['forward']:11.3g} {q['forward_loop']:11.3g} "
              f"{q['forward_speedup']:6.1f} {q['regressor']:12.3g} {q['regressor_loop']:11.3g} "
              f"{q['regressor_speedup']:6.1f}")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    jsonio.write_json(args.out, {"benchmark": "gfnn_forward", "torch": torch.__version__,
                                 "machine": platform.machine(), "threads": torch.get_num_threads(),
                                 "dtype": "float32", "r": r, "s": s, "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
