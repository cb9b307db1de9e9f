"""Offline inverse-model training at scale: pairs/s of each stage and peak memory against arms x duration.

    python benchmarks/train_inverse_scale.py [--sizes 1024x1,1024x2,4096x1] [--threads 1] [--arm-chunk 1024]
        [--out FILE.json]

For each size (arms x seconds per arm), in a fresh process (so that peak RSS is that size's alone): the
simulation alone (``excitation_chunks``: B arms at once, RK4, dt = 1 ms, a pair every 10 ms), the least-
squares fold of the shipped 16-rule model's regressor over the stream (``fit_consequents``, which
re-simulates), and one refinement epoch (``refine``: a gradient pass over the stream and a least-squares
pass, both re-simulating). Rows: pairs/s of each and the process's peak RSS (``ru_maxrss``) after the
simulation and after all three. Streaming means no stage stores the data, and the arms are simulated in
groups of ``--arm-chunk`` (``ExcitationConfig.arm_chunk``): memory should grow neither with the duration
nor with the arms. One torch thread by default: on a shared machine, two threads make each small
transcendental op wait for a descheduled thread (ms per call instead of µs).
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
import sys, time, json, resource, torch
sys.path.insert(0, {root!r})
torch.set_num_threads({threads})
from afnc_torch.checkpoints import load_model
from afnc_torch.offline.training import ExcitationConfig, excitation_chunks, fit_consequents
from afnc_torch.offline.refinement import refine
exc = ExcitationConfig(arms={arms}, duration={duration}, arm_chunk={arm_chunk})
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter(); n = 0
for x, t in excitation_chunks(exc):
    n += x.shape[0]
sim = time.perf_counter() - t0
rss_sim = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
model, _ = load_model("two_link_inverse")
t0 = time.perf_counter()
fit_consequents(model, excitation_chunks(exc), ridge=1e-6)
ls = time.perf_counter() - t0
t0 = time.perf_counter()
res = refine(model, lambda: excitation_chunks(exc), None, epochs=1, lr=1e-4, batch_size=4096, patience=None)
ref = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"arms": {arms}, "duration": {duration}, "pairs": n, "sim_pairs_per_s": n / sim,
                  "ls_fold_pairs_per_s": n / ls, "refine_epoch_pairs_per_s": n / ref, "refine_epoch_s": ref,
                  "peak_rss_mb": rss / 1024, "peak_rss_after_simulation_mb": rss_sim / 1024,
                  "rss_after_import_mb": rss0 / 1024, "arm_chunk": {arm_chunk}}}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1024x1,1024x2,4096x1")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--arm-chunk", type=int, default=1024, help="arms simulated at once (default 1024)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_inverse_scale.json"))
    args = ap.parse_args()
    rows = []
    for size in args.sizes.split(","):
        arms, duration = size.split("x")
        code = CHILD.format(root=str(ROOT), threads=args.threads, arms=int(arms), duration=float(duration),
                           arm_chunk=args.arm_chunk)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"{r['arms']:6d} arms x {r['duration']:.0f} s: {r['pairs']:9d} pairs; simulation "
              f"{r['sim_pairs_per_s']:9.0f}/s, LS fold {r['ls_fold_pairs_per_s']:9.0f}/s, refine epoch "
              f"{r['refine_epoch_pairs_per_s']:9.0f}/s ({r['refine_epoch_s']:.1f} s); peak RSS "
              f"{r['peak_rss_after_simulation_mb']:.0f} MB after the simulation, {r['peak_rss_mb']:.0f} MB "
              "in all", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"rows": rows, "threads": args.threads, "arm_chunk": args.arm_chunk,
                                          "loadavg": os.getloadavg(),
                                          "time": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=2,
                                         allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
