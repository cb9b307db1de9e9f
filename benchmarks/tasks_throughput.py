"""Tasks per second of ``afnc tasks``: a plain loop, the local process pool and a Dask LocalCluster, in
one run on the same tasks (and a check that all three give the same results, bit for bit).

The LocalCluster listens on 127.0.0.1 only and is shut down at the end; its workers are processes with
one thread each, as many as the pool's. Start-up (spawning the pool's processes, the cluster's scheduler
and workers, and one short closed loop in each worker: a process's first run is seconds slower) is timed
apart from the work. Writes benchmarks/results/tasks_throughput.json and a table.

    python benchmarks/tasks_throughput.py --n 8 --workers 2
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing as mp
import os
import sys
import time

from afnc_torch.jsonio import write_json
from afnc_torch.sim.experiment import ReproduceConfig
from afnc_torch.studies.tasks import TaskFamily, draw_tasks, run_tasks, worker_init


def _strip(results):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in results]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/tasks_throughput.json")
    a = p.parse_args(argv)
    cfg = ReproduceConfig()
    tasks = draw_tasks(TaskFamily(), a.n, a.seed)
    rows = {}

    t0 = time.perf_counter()
    _worker_init_and_return(0)
    t1 = time.perf_counter()
    loop = run_tasks(cfg, tasks, workers=1)
    rows["plain loop (1 process)"] = {"start_s": t1 - t0, "work_s": time.perf_counter() - t1}

    t0 = time.perf_counter()
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, cf.ProcessPoolExecutor(a.workers, mp_context=ctx,
                                                          initializer=worker_init) as pool:
        # one warm-up per process: each waits at a barrier until all W are warm, so no process takes two
        barrier = manager.Barrier(a.workers)
        list(pool.map(_warm_at_barrier, [barrier] * a.workers))
        t1 = time.perf_counter()
        local = run_tasks(cfg, tasks, map=pool.map)
        t2 = time.perf_counter()
    rows[f"local pool ({a.workers} processes)"] = {"start_s": t1 - t0, "work_s": t2 - t1}

    from distributed import Client, LocalCluster

    from afnc_torch.studies.cluster import dask_map

    t0 = time.perf_counter()
    with LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.run(_worker_init_and_return, 0)
        t1 = time.perf_counter()
        dask = run_tasks(cfg, tasks, map=dask_map(client))
        t2 = time.perf_counter()
    rows[f"Dask LocalCluster ({a.workers} workers x 1 thread)"] = {"start_s": t1 - t0, "work_s": t2 - t1}

    same = _strip(loop) == _strip(local) == _strip(dask)
    sim_s = sum(t.trials / t.frequency for t in tasks)
    print(f"{a.n} tasks of the default family (seed {a.seed}), {sim_s:.0f} s simulated in all; "
          f"{os.cpu_count()} cores; results identical: {same}")
    print("| way | start (s) | work (s) | tasks/s | x real time |\n|---|---|---|---|---|")
    for name, r in rows.items():
        r["tasks_per_s"] = a.n / r["work_s"]
        r["real_time_factor"] = sim_s / r["work_s"]
        print(f"| {name} | {r['start_s']:.1f} | {r['work_s']:.1f} | {r['tasks_per_s']:.2f} | "
              f"{r['real_time_factor']:.1f} |")
    write_json(a.out, {"n": a.n, "workers": a.workers, "seed": a.seed, "cores": os.cpu_count(),
                       "simulated_s": sim_s, "identical": same, "rows": rows})
    return 0 if same else 1


def _worker_init_and_return(x):
    """Start-up of one worker: one torch thread, and a short closed loop, whose first run in a process
    costs seconds more than the next (measured: about 7 s then 2.5-2.9 s for the same 10-s task)."""
    worker_init()
    from afnc_torch.sim.experiment import run

    cfg = ReproduceConfig()
    cfg.duration = 0.5
    run(cfg)
    return x


def _warm_at_barrier(barrier):
    _worker_init_and_return(0)
    barrier.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
