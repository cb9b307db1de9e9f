"""The online learner on a stream (issue 24): GFNNConfig.stream beside the configurations a user tries.

    python benchmarks/learner_stream.py [--repeat 3] [--samples 3000]

The stream: ``--samples`` inputs drawn uniformly from [-2, 2]^2 (seed 0), target y = sin(x1) cos(x2);
the test set 2,000 further draws from the same distribution. Each configuration learns the stream one
``observe`` per sample (a Python list of floats, as a loop would hand it over) and is scored on the test
set. Configurations, run alternated ``--repeat`` times (the time is the median over runs of the mean time
per sample; rules and RMSE are deterministic):

- ``GFNNConfig()``: the defaults (refused: no input range, then "three_phase" without n_samples);
- ``exponential+recursive (raw units)``: the issue's second try with the range given;
- ``exponential+recursive, scale_inputs``: the same in scaled units, where the defaults churn;
- ``GFNNConfig.stream(range)``: the preset.

Target (issue 24): <= 20 rules, test RMSE <= 0.03, <= 1 ms per sample. Writes
benchmarks/results/learner_stream.json. Torch runs single-threaded.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from afnc_torch import GFNN, GFNNConfig, GFNNLearner, jsonio  # noqa: E402
from afnc_torch.learning import RuleChurnWarning  # noqa: E402

torch.set_num_threads(1)
F64 = torch.float64
RANGE = ((-2.0, -2.0), (2.0, 2.0))


def stream(n: int, n_test: int = 2000):
    """(X, T, X_test, T_test): uniform draws on [-2, 2]^2, y = sin(x1) cos(x2)."""
    g = torch.Generator().manual_seed(0)
    X = torch.rand(n + n_test, 2, generator=g, dtype=F64) * 4 - 2
    T = (torch.sin(X[:, 0]) * torch.cos(X[:, 1])).unsqueeze(1)
    return X[:n], T[:n], X[n:], T[n:]


CONFIGS = {
    "GFNNConfig()": lambda: GFNNConfig(),
    "exponential+recursive (raw units)": lambda: GFNNConfig(schedule="exponential", consequents="recursive",
                                                            input_range=RANGE),
    "exponential+recursive, scale_inputs": lambda: GFNNConfig(schedule="exponential", consequents="recursive",
                                                              input_range=RANGE, scale_inputs=True),
    "GFNNConfig.stream(range)": lambda: GFNNConfig.stream(RANGE),
}


def run(name: str, data) -> dict:
    X, T, Xt, Tt = data
    net = GFNN(2, 1, dtype=F64)
    learner = GFNNLearner(net, CONFIGS[name]())
    xs, ts = X.tolist(), T.tolist()
    added = removed = 0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuleChurnWarning)
        t0 = time.perf_counter()
        try:
            for x, t in zip(xs, ts):
                rec = learner.observe(x, t)
                added += rec.added
                removed += rec.removed
        except ValueError as e:
            return {"refused": str(e)}
        dt = time.perf_counter() - t0
    with torch.no_grad():
        rmse = float((net(Xt) - Tt).square().mean().sqrt())
    churn = [str(w.message) for w in caught if issubclass(w.category, RuleChurnWarning)]
    return {"rules": net.num_rules, "added": added, "removed": removed, "test_rmse": rmse,
            "ms_per_sample": 1e3 * dt / len(xs), "churn_warning": churn[0] if churn else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--samples", type=int, default=3000)
    args = ap.parse_args(argv)
    data = stream(args.samples)
    results: dict[str, list] = {name: [] for name in CONFIGS}
    for _ in range(args.repeat):
        for name in CONFIGS:
            results[name].append(run(name, data))
    out = {}
    print(f"{'configuration':40s} {'rules':>5s} {'added':>6s} {'removed':>7s} {'test RMSE':>9s} "
          f"{'ms/sample':>9s}")
    for name, runs in results.items():
        if "refused" in runs[0]:
            out[name] = runs[0]
            print(f"{name:40s} refused: {runs[0]['refused']}")
            continue
        res = dict(runs[0])
        res["ms_per_sample"] = statistics.median(r["ms_per_sample"] for r in runs)
        res["ms_per_sample_runs"] = [r["ms_per_sample"] for r in runs]
        out[name] = res
        print(f"{name:40s} {res['rules']:5d} {res['added']:6d} {res['removed']:7d} {res['test_rmse']:9.4f} "
              f"{res['ms_per_sample']:9.3f}" + ("  (churn warning)" if res["churn_warning"] else ""))
    out["load_average"] = os.getloadavg()
    out["stream"] = (f"{args.samples} samples uniform on [-2, 2]^2, y = sin(x1) cos(x2); test 2000 more "
                     f"draws; {args.repeat} runs alternated")
    path = Path(__file__).resolve().parent / "results" / "learner_stream.json"
    path.parent.mkdir(exist_ok=True)
    jsonio.write_json(path, out)
    print(f"load average {out['load_average']}; wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
