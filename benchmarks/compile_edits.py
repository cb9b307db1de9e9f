"""``torch.compile(net)`` across rule edits (issue 24): recompiles and compile times over 20 edits.

    python benchmarks/compile_edits.py [--edits 20] [--dtype float32] [--dynamic] [--grad]
    python benchmarks/compile_edits.py --baseline /work/main   # + another checkout's GFNN, same process

A GFNN (r = 2, s = 2, 3 rules to start, inputs on [-2, 2]) is compiled once with the default backend
(inductor), then edited ``--edits`` times (two rules added for each one removed, never below 3 rules);
after each edit the compiled network is called on the same batch of 64 inputs (``--grad``: with autograd,
loss backward included). For each call: the wall time (a call that compiles shows its compile time),
the graphs compiled so far (a counting wrapper around inductor) and the largest difference from the
eager network. Writes benchmarks/results/compile_edits.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def measure(GFNN, edits: int, dtype, dynamic: bool, grad: bool) -> dict:
    from torch._inductor.compile_fx import compile_fx

    torch._dynamo.reset()
    graphs = [0]

    def backend(gm, example_inputs):
        graphs[0] += 1
        return compile_fx(gm, example_inputs)

    g = torch.Generator().manual_seed(0)
    net = GFNN(2, 2, dtype=dtype)
    net.set_input_range([-2.0, -2.0], [2.0, 2.0])
    net.add_rules(torch.rand(3, 2, generator=g).to(dtype) * 2 - 1, torch.full((3, 2), 0.5, dtype=dtype),
                  torch.randn(3, 3, 2, generator=g).to(dtype))
    x = (torch.rand(64, 2, generator=g) * 4 - 2).to(dtype)
    cnet = torch.compile(net, backend=backend, dynamic=True if dynamic else None)
    rows = []
    for i in range(edits + 1):
        if i:
            if i % 3 == 2 and net.num_rules > 3:
                net.remove_rules([int(torch.randint(net.num_rules, (1,), generator=g))])
            else:
                net.add_rules(torch.rand(2, generator=g).to(dtype) * 2 - 1,
                              torch.full((2,), 0.5, dtype=dtype),
                              torch.randn(3, 2, generator=g).to(dtype))
        with torch.set_grad_enabled(grad):
            t0 = time.perf_counter()
            y = cnet(x)
            if grad:
                y.square().sum().backward()
            wall = time.perf_counter() - t0
            ye = net(x)
        rows.append({"edit": i, "rules": net.num_rules, "graphs": graphs[0], "seconds": wall,
                     "max_abs_diff": float((y - ye).detach().abs().max())})
    return {"rows": rows, "recompiles": graphs[0] - rows[0]["graphs"],
            "max_abs_diff": max(r["max_abs_diff"] for r in rows),
            "compile_seconds": [r["seconds"] for k, r in enumerate(rows)
                                if k == 0 or r["graphs"] > rows[k - 1]["graphs"]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--edits", type=int, default=20)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--dynamic", action="store_true", help="torch.compile(net, dynamic=True)")
    ap.add_argument("--grad", action="store_true", help="with autograd (forward and backward compiled)")
    ap.add_argument("--baseline", type=Path, default=None, help="another checkout's root, measured first")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from afnc_torch import GFNN, jsonio

    versions = {}
    if args.baseline is not None:
        from closed_loop_ab import _load_package, layout_module

        _load_package("afnc_baseline", args.baseline.resolve())
        versions["baseline"] = layout_module("afnc_baseline", "gfnn").GFNN
    versions["this"] = GFNN
    dtype = getattr(torch, args.dtype)
    out = {"settings": vars(args) | {"baseline": str(args.baseline) if args.baseline else None}}
    for name, cls in versions.items():
        res = measure(cls, args.edits, dtype, args.dynamic, args.grad)
        out[name] = res
        secs = ", ".join(f"{s:.2f}" for s in res["compile_seconds"])
        rows = res["rows"]
        plain = sorted(r["seconds"] for k, r in enumerate(rows) if k and r["graphs"] == rows[k - 1]["graphs"])
        res["median_call_without_compile_seconds"] = plain[len(plain) // 2] if plain else None
        print(f"{name}: {res['recompiles']} recompiles over {args.edits} edits (first compile and "
              "recompiles: "
              f"{secs} s); calls without a compile: median "
              f"{(res['median_call_without_compile_seconds'] or float('nan')) * 1e3:.2f} ms; "
              f"max |compiled - eager| {res['max_abs_diff']:.3g}")
    out["load_average"] = os.getloadavg()
    path = ROOT / "benchmarks" / "results" / "compile_edits.json"
    path.parent.mkdir(exist_ok=True)
    jsonio.write_json(path, out)
    print(f"load average {out['load_average']}; wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
