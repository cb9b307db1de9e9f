"""What a small call costs with the caches warm and after other work: torch against NumPy, in one process.

    python benchmarks/call_cost.py [--calls 2000] [--out FILE.json]

Each row times one small call (one-element ``cos_``, indexing a row, ``torch.from_numpy``, ``tolist``,
attribute reads such as ``data_ptr()``; NumPy's ``tolist``, ``copyto`` and ``einsum`` on the closed
loop's shapes) with ``time.perf_counter_ns`` around the call alone, ``--calls`` times: "warm" the same
call back to back, "after work" with a block of NumPy and Python work (products, outer products, einsum,
tolist on the loop's shapes) before every call, as a control block runs between the loop's torch calls.
The ratio is the price of a call inside the loop that a warm micro-benchmark hides (issue 13, fifth
pass: benchmarks/README.md). Medians in µs per call.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from afnc_torch import jsonio


def _calls() -> dict:
    buf = torch.empty(2, dtype=torch.float64)
    one = buf[0:1]
    W = torch.zeros(8, 7, 2, dtype=torch.float64)
    zd = torch.zeros(1000, 6, dtype=torch.float64)
    a = np.random.default_rng(0).random((56, 2))
    phi = np.random.default_rng(1).random(56)
    return {
        "torch: cos_ (one element)": lambda: one.cos_(),
        "torch: index a row, zd[k]": lambda: zd[5],
        "torch: slice rows, zd[k:k+10]": lambda: zd[5:15],
        "torch: from_numpy": lambda: torch.from_numpy(phi),
        "torch: clone (2 elements)": lambda: buf.clone(),
        "torch: detach": lambda: W.detach(),
        "torch: Tensor.tolist (2)": lambda: buf.tolist(),
        "torch: data_ptr()": lambda: W.data_ptr(),
        "torch: _version": lambda: W._version,
        "torch: shape": lambda: W.shape,
        "numpy: ndarray.tolist (2)": lambda: phi[:2].tolist(),
        "numpy: copyto (56, 2)": lambda: np.copyto(a, a),
        "numpy: einsum ns,ns->s (56, 2)": lambda: np.einsum("ns,ns->s", a, a),
    }


def _work(P, phi, a):
    for _ in range(20):
        P @ phi
        np.multiply.outer(phi, phi)
        np.einsum("ns,ns->s", a, a)
        a.tolist()
        sorted([3, 1, 2])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=2000)
    p.add_argument("--out", default="benchmarks/results/call_cost.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(2)
    P, phi, a = rng.random((56, 56)), rng.random(56), rng.random((56, 2))
    calls = _calls()
    pc = time.perf_counter_ns
    times = {mode: {name: [] for name in calls} for mode in ("warm", "after work")}
    for name, f in calls.items():  # warm: the same call back to back
        for _ in range(args.calls):
            t0 = pc()
            f()
            times["warm"][name].append(pc() - t0)
    for _ in range(args.calls):  # after work: each call after a block of other work
        for name, f in calls.items():
            _work(P, phi, a)
            t0 = pc()
            f()
            times["after work"][name].append(pc() - t0)
    rows = []
    print(f"{'call':36s} {'warm us':>8s} {'after work us':>14s} {'ratio':>6s}")
    for name in calls:
        w = statistics.median(times["warm"][name]) / 1e3
        c = statistics.median(times["after work"][name]) / 1e3
        rows.append({"call": name, "warm_us": w, "after_work_us": c})
        print(f"{name:36s} {w:8.2f} {c:14.2f} {c / w:6.1f}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"load average {load}")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    jsonio.write_json(args.out, {"calls": args.calls, "rows": rows, "load_average": load,
                                 "torch": torch.__version__, "numpy": np.__version__})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
