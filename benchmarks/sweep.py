"""A sweep's throughput on a LocalCluster of 1 and of 2 worker processes, in one run.

    .venv/bin/python benchmarks/sweep.py                 # prints a markdown section
    .venv/bin/python benchmarks/sweep.py --duration 0.5 --repeats 1

The sweep: exp1 cut to ``--duration`` s, rho = 0.25, 0.3, 0.35 x voxel_size = 0.02, 0.03 (six
runs, each simulated, filtered and evaluated: ``mjca.batch.run_task``). Each repeat runs the
sweep on 1 worker, then on 2 (the order alternating between repeats). The wall time is what
``mjca sweep`` spends: the cluster's start and close included; the start and close alone are
timed apart (an empty cluster, made and closed). The rows of both are checked to be equal.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

FIGURES = ("min_clearance_m", "min_distance_m", "perception_error_p95_m", "frames")


def _tasks(duration: float, folder: str):
    from mjca.batch import parse_setting, sweep_tasks

    tasks = sweep_tasks(["exp1"], [parse_setting("rho=0.25,0.3,0.35"), parse_setting("voxel_size=0.02,0.03")],
                        out_dir=folder)
    return [dataclasses.replace(t, scenario=dataclasses.replace(t.scenario, duration=duration)) for t in tasks]


def main() -> None:
    from mjca.batch import Cluster, run_sweep

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1.0, help="s of exp1 per run")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    load_before = os.getloadavg()
    walls = {1: [], 2: []}
    starts = {1: [], 2: []}
    rows = {}
    with tempfile.TemporaryDirectory() as folder:
        tasks = _tasks(args.duration, folder)
        for repeat in range(args.repeats):
            for n in ((1, 2) if repeat % 2 == 0 else (2, 1)):
                t0 = time.perf_counter()
                Cluster(n).close()
                starts[n].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                result = run_sweep(tasks, workers=n)
                walls[n].append(time.perf_counter() - t0)
                assert result.failed == 0, [r["error"] for r in result.rows]
                rows[n] = [{k: r[k] for k in FIGURES} for r in result.rows]
    assert rows[1] == rows[2], "1 and 2 workers gave different figures"
    load_after = os.getloadavg()
    runs = len(tasks)
    print(f"## mjca sweep: throughput on 1 and 2 workers\n")
    print(f"Made by `.venv/bin/python benchmarks/sweep.py --duration {args.duration:g} --repeats {args.repeats}` "
          f"on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {os.cpu_count()} cores. Load average "
          f"(1, 5, 15 min) before: {', '.join(f'{v:.2f}' for v in load_before)}; after: "
          f"{', '.join(f'{v:.2f}' for v in load_after)} -- a shared machine, other jobs ran beside this one.\n")
    print(f"{runs} runs (exp1 cut to {args.duration:g} s; rho x voxel_size, 3 x 2), each simulated, filtered "
          f"and evaluated; wall time of `run_sweep` (the LocalCluster's start and close included), median of "
          f"{args.repeats}; the figures of both equal.\n")
    print("| workers | wall, s | runs/s | cluster start + close, s | runs/s without it | speed-up |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    base = None
    for n in (1, 2):
        wall, start = statistics.median(walls[n]), statistics.median(starts[n])
        net = runs / max(wall - start, 1e-9)
        base = base or net
        print(f"| {n} | {wall:.1f} | {runs / wall:.3f} | {start:.1f} | {net:.3f} | {net / base:.2f}x |")


if __name__ == "__main__":
    main()
