"""Cost of GFNN's optimiser bookkeeping (issue 12): the untracked-optimiser check and track_optimizer.

    python benchmarks/optim_tracking.py [--out FILE.json]

Rows (one torch thread, float64, a 16-rule G-FNN with r = 6, s = 2), microseconds per call, median of
5 repeats of 2000 calls each:
* ``Adam.step``, no G-FNN edited in this process (the global step pre-hook is not even installed);
* ``Adam.step`` after rule edits of the network it trains (the hook runs: one look-up per edited G-FNN
  parameter);
* ``Adam.step`` on an unrelated 16-parameter model while 3 edited G-FNNs exist;
* ``add_rules`` + ``remove_rules`` of one rule with a tracked Adam (state remapped) and without;
* the adaptive law's per-block step as the closed loop calls it (``AdaptiveLaw.step_block``: no hook wrapper,
  so the check never runs there).
Run in a fresh process per row group, since the hook, once installed, stays.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import sys, time, statistics, json, torch
sys.path.insert(0, {root!r})
from afnc_torch import GFNN
torch.set_num_threads(1)
F = torch.float64
mode = {mode!r}

def net():
    g = torch.Generator().manual_seed(0)
    n = GFNN(6, 2, dtype=F)
    n.add_rules(torch.rand(16, 6, generator=g, dtype=F), 0.5 + torch.rand(16, 6, generator=g, dtype=F))
    return n

def timeit(fn, n=2000, reps=5):
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(out)

res = {{}}
if mode == "step":
    a = net()
    opt = torch.optim.Adam(a.parameters(), lr=1e-3)
    for p in a.parameters():
        p.grad = torch.zeros_like(p)
    res["Adam.step, no G-FNN edited (no hook)"] = timeit(opt.step)
    a.track_optimizer(opt)
    a.add_rules(torch.zeros(6, dtype=F), torch.ones(6, dtype=F))
    a.remove_rules([16])
    for p in a.parameters():
        p.grad = torch.zeros_like(p)
    res["Adam.step after rule edits (hook runs)"] = timeit(opt.step)
    others = [net() for _ in range(2)]
    for o in others:
        o.add_rules(torch.zeros(6, dtype=F), torch.ones(6, dtype=F))
    lin = torch.nn.Linear(3, 4).double()
    lo = torch.optim.Adam(lin.parameters(), lr=1e-3)
    for p in lin.parameters():
        p.grad = torch.zeros_like(p)
    res["Adam.step, unrelated model, 3 edited G-FNNs"] = timeit(lo.step)
elif mode == "edit":
    for tracked in (False, True):
        a = net()
        opt = torch.optim.Adam(a.parameters(), lr=1e-3)
        for p in a.parameters():
            p.grad = torch.zeros_like(p)
        opt.step()
        if tracked:
            a.track_optimizer(opt)
        c, w = torch.zeros(6, dtype=F), torch.ones(6, dtype=F)
        def edit():
            a.add_rules(c, w)
            a.remove_rules([16])
        label = "add + remove one rule, " + (
            "tracked Adam (state remapped)" if tracked else "no optimiser tracked")
        res[label] = timeit(edit, n=500)
elif mode == "law":
    from afnc_torch.adaptive.law import AdaptiveLaw
    a = net()
    law = AdaptiveLaw(a, kappa=100.0, PB=torch.ones(4, 2, dtype=F), margin=2.0)
    law.reset_bounds()
    phi = a.regressor(torch.rand(1, 6, dtype=F))[0]
    e = torch.rand(4, dtype=F) * 1e-3
    res["AdaptiveLaw.step_block (closed loop), no edits"] = timeit(lambda: law.step_block(phi, e, 1e-3, None))
    b = net()
    b.add_rules(torch.zeros(6, dtype=F), torch.ones(6, dtype=F))  # the hook is installed now
    res["AdaptiveLaw.step_block (closed loop), hook installed"] = timeit(
        lambda: law.step_block(phi, e, 1e-3, None))
print(json.dumps(res))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "optim_tracking.json"))
    args = ap.parse_args()
    rows = {}
    for mode in ("step", "edit", "law"):
        code = CHILD.format(root=str(ROOT), mode=mode)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        rows.update(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"{'row':58s} {'us/call':>9s}")
    for k, v in rows.items():
        print(f"{k:58s} {v:9.2f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows_us": rows, "loadavg": os.getloadavg(),
                                          "time": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=2,
                                         allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
