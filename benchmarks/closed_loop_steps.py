"""Every control step's wall time in closed-loop simulations: where a step runs over its period.

    .venv/bin/python benchmarks/closed_loop_steps.py [SCENARIO ...] [--duration 6] [--baseline DIR]

``mjca simulate``'s loop (``mjca.sim.loop.simulate``, its frames in their own process where a
core is free) with ``Controller.step`` timed (``time.perf_counter``) at every one of its 500 Hz
steps: the median, the 95th and 99th percentiles, the largest, and how many steps took longer
than the 2 ms period, with the time spent in the pincer look-ahead (``lookahead_escape``) and in
the frame's normal cones (``normal_cones``) per call. A step's time includes whatever the frame
thread or the machine's neighbours take from it: the large percentiles are the ones a live
controller would see on this machine.

``--baseline DIR`` runs an older mjca (``git archive COMMIT | tar -x -C DIR``: the whole tree,
its bundled scenarios included) on the same scenarios, each scenario in a child process per
code, one code after the other.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_SCENARIOS = ("squeeze", "pincer")


def child(name: str, duration: float) -> dict:
    """One scenario's step times, in this process (the mjca on sys.path)."""
    import mjca
    from mjca.control import controller as controller_module
    from mjca.control import qp_escape
    from mjca.sim.loop import simulate
    from mjca.sim.scenario import load_scenario

    times, lookahead, cones = [], [], []

    def timed(function, into):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                into.append(time.perf_counter() - start)
        return wrapper

    controller_module.Controller.step = timed(controller_module.Controller.step, times)
    qp_escape.lookahead_escape = timed(qp_escape.lookahead_escape, lookahead)
    qp_escape.normal_cones = timed(qp_escape.normal_cones, cones)
    scenario = load_scenario(name)
    scenario = dataclasses.replace(scenario, duration=min(duration, scenario.duration))
    out = Path(os.environ.get("TMPDIR", "/tmp")) / f"mjca-steps-{os.getpid()}-{name}.mcap"
    try:
        simulate(scenario, out)
    finally:
        out.unlink(missing_ok=True)
    t = np.array(times) * 1e3
    return {"where": mjca.__file__, "steps": len(t), "median": float(np.median(t)),
            "p95": float(np.percentile(t, 95)), "p99": float(np.percentile(t, 99)), "max": float(t.max()),
            "over": int((t > 2.0).sum()), "lookahead": [float(np.median(lookahead) * 1e3) if lookahead else None,
                                                        float(max(lookahead) * 1e3) if lookahead else None,
                                                        len(lookahead)],
            "cones": [float(np.median(cones) * 1e3) if cones else None, float(max(cones) * 1e3) if cones else None,
                      len(cones)]}


def run_child(path: Path, name: str, duration: float) -> dict:
    env = dict(os.environ, PYTHONPATH=str(path))
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", name, "--duration", str(duration)],
                          capture_output=True, text=True, env=env, cwd=str(path))
    if done.returncode != 0:
        raise SystemExit(f"{name} under {path} failed:\n{done.stderr[-2000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not Path(result["where"]).resolve().is_relative_to(path.resolve()):
        raise SystemExit(f"the child imported mjca from {result['where']}, not from {path}")
    return result


def _ms(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=list(DEFAULT_SCENARIOS), help="bundled scenario names")
    ap.add_argument("--duration", type=float, default=6.0, help="simulated seconds of each scenario")
    ap.add_argument("--baseline", metavar="DIR", default=None, help="also run the mjca tree in DIR")
    ap.add_argument("--child", metavar="SCENARIO", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.duration)), flush=True)
        return 0
    here = Path(__file__).resolve().parent.parent
    codes = [("this code", here)] + ([("baseline", Path(args.baseline).resolve())] if args.baseline else [])
    print("| scenario | code | steps | median ms | p95 | p99 | max | steps over 2 ms | look-ahead ms (median, max, calls) "
          "| cones ms (median, max, calls) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---|---|")
    for name in args.scenarios:
        for label, path in codes:
            r = run_child(path, name, args.duration)
            la, co = r["lookahead"], r["cones"]
            print(f"| {name} | {label} | {r['steps']} | {r['median']:.3f} | {r['p95']:.2f} | {r['p99']:.2f} | "
                  f"{r['max']:.1f} | {r['over']} | {_ms(la[0])}, {_ms(la[1])}, {la[2]} | {_ms(co[0])}, {_ms(co[1])}, "
                  f"{co[2]} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
