"""A killed ``afnc tune`` worker: how long until its trial is retried, and Optuna's cost per trial.

Worker A (a separate process running ``afnc_torch.studies.tune.optimize_worker`` on an SQLite study) is killed
with SIGKILL in the middle of a trial; worker B is then started on the same study. With the heartbeat
(``--heartbeat`` s, grace period 4x), B marks A's trial FAIL once its last heartbeat is older than the
grace period (checked when B starts a trial) and Optuna's retry callback queues the same settings, which B
runs. Measured: the time from the kill to the FAIL mark and to the retried trial's end; whether the retry
has the killed trial's settings; and the overhead per trial (trial duration in the storage minus the
simulation's own wall time). Writes benchmarks/results/tune_retry.json and prints a table.

    python benchmarks/tune_retry.py --heartbeat 2 --trials 6
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from afnc_torch.jsonio import write_json
from afnc_torch.sim.experiment import ReproduceConfig
from afnc_torch.studies.tune import TuneSettings, load_or_create_study, require_optuna

SPACE = {"afnc.kappa": {"scale": "log", "low": 5, "high": 60},
         "afnc.gfnn.k_err": {"scale": "log", "low": 0.001, "high": 0.006}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--heartbeat", type=int, default=2)
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds per trial")
    p.add_argument("--out", default="benchmarks/results/tune_retry.json")
    a = p.parse_args(argv)
    optuna = require_optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    base = ReproduceConfig()
    base.duration = a.duration
    with tempfile.TemporaryDirectory() as tmp:
        s = TuneSettings(storage=f"sqlite:///{Path(tmp) / 'study.db'}", study="retry", space=SPACE,
                         base=base.to_dict(), trials=a.trials, pruner="none",
                         heartbeat_interval=a.heartbeat, grace_period=4 * a.heartbeat)
        study = load_or_create_study(s)
        code = ("import sys, json; from afnc_torch.studies.tune import optimize_worker; "
                "optimize_worker(json.loads(sys.argv[1]), int(sys.argv[2]))")
        env = dict(os.environ, PYTHONWARNINGS="ignore")
        worker_a = subprocess.Popen([sys.executable, "-c", code, json.dumps(s.to_dict()), "0"], env=env)
        running = None
        while running is None:  # wait for A's second trial to be under way, then kill A
            time.sleep(0.1)
            trials = study.get_trials(deepcopy=False)
            run_now = [t for t in trials if t.state.name == "RUNNING"]
            if run_now and any(t.state.name == "COMPLETE" for t in trials):
                time.sleep(0.5)
                running = run_now[0]
        worker_a.send_signal(signal.SIGKILL)
        worker_a.wait()
        t_kill = time.time()
        worker_b = subprocess.Popen([sys.executable, "-c", code, json.dumps(s.to_dict()), "1"], env=env)
        t_fail = t_retry_done = None
        while worker_b.poll() is None or t_retry_done is None:
            time.sleep(0.1)
            trials = {t.number: t for t in study.get_trials(deepcopy=False)}
            if t_fail is None and trials[running.number].state.name == "FAIL":
                t_fail = time.time()
            retry = [t for t in trials.values() if t.system_attrs.get("failed_trial") == running.number]
            if retry and retry[0].state.name == "COMPLETE" and t_retry_done is None:
                t_retry_done = time.time()
            if worker_b.poll() is not None and t_retry_done is None:
                break
        trials = study.get_trials(deepcopy=False)
        retry = [t for t in trials if t.system_attrs.get("failed_trial") == running.number]
        overhead = [(t.datetime_complete - t.datetime_start).total_seconds() - t.user_attrs["wall_s"]
                    for t in trials if t.state.name == "COMPLETE"]
        sim = [t.user_attrs["wall_s"] for t in trials if t.state.name == "COMPLETE"]
        out = {
            "heartbeat_s": a.heartbeat, "grace_period_s": 4 * a.heartbeat, "duration_s": a.duration,
            "killed_trial": running.number,
            "killed_state": [t.state.name for t in trials if t.number == running.number][0],
            "retry_trial": retry[0].number if retry else None,
            "retry_same_params": bool(retry) and retry[0].params == running.params,
            "kill_to_fail_s": None if t_fail is None else t_fail - t_kill,
            "kill_to_retry_done_s": None if t_retry_done is None else t_retry_done - t_kill,
            "complete": sum(t.state.name == "COMPLETE" for t in trials),
            "overhead_per_trial_s": {"mean": sum(overhead) / len(overhead), "max": max(overhead)},
            "simulation_per_trial_s": sum(sim) / len(sim),
        }
    write_json(a.out, out)
    for k, v in out.items():
        print(f"{k:24s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
