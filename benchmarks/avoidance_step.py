"""One controller step in each avoidance mode, in one run (issue 16).

    .venv/bin/python benchmarks/avoidance_step.py [--steps 3000] [--baseline DIR]

``Controller.step`` at 500 Hz with a hold task at the Panda's home posture, two obstacle blobs
(40 points each) beside the forearm and in front of the hand, a new frame every 1/30 s, in
three cases:

- ``inside``: the blobs held 0.28 m and 0.25 m from the forearm and hand axes, the arm held at
  home (its commands not integrated): dampers inside their stop distance ask more than the
  acceleration allows in one step, so every QP step calls proxsuite, some twice (the escape,
  then the still world's check).
- ``near``: the blobs 0.40 m and 0.37 m away (inside the dampers' reach, outside their stop
  distance), the arm held at home: the dampers are active and met by the nominal command.
- ``wave``: closed loop (q integrates the commands), the blobs swinging 0.18-0.42 m from the
  axes once every 1.2 s (up to 0.6 m/s): the dampers come and go, bind and are met.

In each case the modes are stepped in alternating blocks of 100 so that both see the same
machine load; medians and 95th percentiles of the per-step wall time (``time.perf_counter``),
the ratio of the medians, the minima (the least loaded steps), and how many QP steps called proxsuite (the rest: no damper, or the
box projection meets every damper, or a recent active set is certified, ``EscapeQP.solve``),
and the median and largest time of the steps just after a frame, where a frame's own work lands
(its damper points, the cones of its normals, the look-ahead's escape): at 500 Hz a step has 2 ms.
The table ends with the processor and the load average before and after: on this project's
shared 2-core machines a whole run's pace, the forces step's too, moved by up to 2x with the
load (benchmarks/RESULTS.md, "On a quiet machine (session 12)").

``--baseline DIR`` times an older mjca beside this one in the same run (``git archive COMMIT
mjca | tar -x -C DIR``): a child process imports it, another child this code, and their blocks
alternate (this code's forces and qp blocks, then the baseline's), one process stepping at a
time. Both codes step in children alike: a parent stepping its own blocks beside a child ran
2-6 % slower than the child with the same code on both sides (an A/A run, session 9).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
CASES = ("inside", "near", "wave")


def frame(robot, q, stamp, offset: float = 0.0):
    """A frame at q: blobs beside the forearm's middle and in front of the hand, ``offset`` m
    further out than 0.28 m and 0.25 m."""
    from mjca.distance import skeleton_distance
    from mjca.forces import joint_forces

    skeleton = robot.skeleton_points(q)
    home = robot.skeleton_points(HOME)  # the blobs stay where they are when the arm moves
    rng = np.random.default_rng(0)
    mid = 0.5 * (home[1] + home[2])
    blobs = [mid + [0.0, 0.28 + offset, 0.0], home[3] + [0.25 + offset, 0.0, 0.0]]
    points = np.vstack([c + 0.02 * rng.normal(size=(40, 3)) for c in blobs])
    return SimpleNamespace(stamp=stamp, q=q, skeleton=skeleton, obstacles=points,
                           distance=skeleton_distance(points, skeleton, robot.radii),
                           forces=joint_forces(points, skeleton, robot.radii))


def offset_at(case: str, t: float) -> float:
    if case == "inside":
        return 0.0
    if case == "near":
        return 0.12
    return 0.02 + 0.12 * math.cos(2.0 * math.pi * t / 1.2)  # 0.18-0.42 m from the axes


class CaseRun:
    """One case's two controllers (forces, qp), stepped a block of each mode at a time."""

    def __init__(self, robot, case: str, block: int = 100, settings: dict | None = None):
        from mjca.control import ControlParams, Controller, HoldTask

        self.robot, self.case, self.block = robot, case, block
        self.controllers = {m: Controller(robot, HoldTask(robot.end_effector(HOME)),
                                          ControlParams(avoidance=m, **(settings or {})))
                            for m in ("forces", "qp")}
        self.solves = [0]
        qp = self.controllers["qp"]._qp
        build = qp._qp

        def counted(m):  # proxsuite's QP object is fetched once per proxsuite solve
            self.solves[0] += 1
            return build(m)

        qp._qp = counted
        self.times = {m: [] for m in self.controllers}
        self.arrived = {m: [] for m in self.controllers}  # whether a frame came just before the step
        self.states = {m: {} for m in self.controllers}
        self.dampers, self.proxsuite_steps = [], 0
        self.q = {m: HOME.copy() for m in self.controllers}
        self.t = {m: 0.0 for m in self.controllers}
        for ctl in self.controllers.values():
            ctl.update(frame(robot, HOME, 0.0, offset_at(case, 0.0)), 0.0)

    def run_block(self, mode: str, timed: bool) -> None:
        ctl, dt = self.controllers[mode], 0.002
        for _ in range(self.block):
            now = self.t[mode]
            arrived = now - ctl._frame_stamp >= 1.0 / 30.0 - 1e-9
            if arrived:
                ctl.update(frame(self.robot, self.q[mode], now, offset_at(self.case, now)), now)
            before = self.solves[0]
            start = time.perf_counter()
            cmd = ctl.step(now, self.q[mode])
            elapsed = time.perf_counter() - start
            if self.case == "wave":
                self.q[mode] = self.q[mode] + cmd.qd * dt
            if timed:
                self.times[mode].append(elapsed)
                self.arrived[mode].append(arrived)
                self.states[mode][cmd.state] = self.states[mode].get(cmd.state, 0) + 1
                if mode == "qp":
                    self.dampers.append(int(cmd.dampers))
                    self.proxsuite_steps += self.solves[0] > before
            self.t[mode] += dt

    def result(self) -> dict:
        return {"times": self.times, "arrived": self.arrived, "states": self.states, "dampers": self.dampers,
                "proxsuite_steps": int(self.proxsuite_steps), "solves": self.solves[0]}


def run_case(robot, case: str, steps: int, block: int = 100, baseline=None,
             settings: dict | None = None, current=None) -> tuple[dict, dict | None]:
    """The case's result and, with a ``baseline`` worker (``Worker``), the baseline code's,
    the two stepped in alternating blocks (this code's forces, qp, then the baseline's; the
    ``settings``, ControlParams fields, are this code's only: the baseline runs its defaults).
    With a ``current`` worker, this code steps there (else in this process)."""
    run = None
    if current is None:
        run = CaseRun(robot, case, block, settings)
    else:
        current.send(f"case {case} {block} {json.dumps(settings or {})}")
    if baseline is not None:
        baseline.send(f"case {case} {block}")
    for b in range(steps // block + 1):  # the first block of each is the warm-up
        if run is not None:
            for mode in run.controllers:
                run.run_block(mode, timed=b > 0)
        else:
            current.send(f"block {int(b > 0)}")
        if baseline is not None:
            baseline.send(f"block {int(b > 0)}")
    result = run.result() if run is not None else json.loads(current.send("result"))
    return result, (json.loads(baseline.send("result")) if baseline is not None else None)


class Worker:
    """The same benchmark in a child process that imports mjca from ``path`` (a folder holding
    an older ``mjca`` package: ``git archive COMMIT mjca | tar -x -C path``): waits while this
    process steps, steps when told, so that both see the same machine load in turn."""

    def __init__(self, path: str):
        env = dict(os.environ, PYTHONPATH=str(Path(path).resolve()))
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env, cwd=str(Path(path).resolve()))
        where = self.send("where")
        if not Path(where).resolve().is_relative_to(Path(path).resolve()):
            raise SystemExit(f"the baseline imported mjca from {where}, not from {path}")

    def send(self, line: str) -> str:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        return self.proc.stdout.readline().strip()

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def worker() -> int:
    """``Worker``'s child: one command a line on stdin, one answer a line on stdout."""
    import mjca

    robot = mjca.Robot.load("panda")
    run = None
    for line in sys.stdin:
        words = line.split(maxsplit=3)
        if words[0] == "where":
            answer = mjca.__file__
        elif words[0] == "case":  # case NAME BLOCK [SETTINGS as JSON]
            settings = json.loads(words[3]) if len(words) > 3 else None
            run, answer = CaseRun(robot, words[1], int(words[2]), settings), "ok"
        elif words[0] == "block":
            for mode in run.controllers:
                run.run_block(mode, timed=words[1] == "1")
            answer = "ok"
        else:
            answer = json.dumps(run.result())
        print(answer, flush=True)
    return 0


def row(label: str, r: dict) -> str:
    f, p = np.array(r["times"]["forces"]) * 1e6, np.array(r["times"]["qp"]) * 1e6
    d = r["dampers"]
    seen = ", ".join(f"{k} {v}" for k, v in sorted(r["states"]["qp"].items()))
    return (f"| {label} | {np.median(f):.1f} | {np.percentile(f, 95):.1f} | {np.median(p):.1f} | "
            f"{np.percentile(p, 95):.1f} | {np.median(p) / np.median(f):.2f} | "
            f"{r['proxsuite_steps']} of {len(p)} ({r['solves']} solves) | {np.median(d):.0f}, {max(d)} | {seen} | "
            f"{f.min():.1f} | {p.min():.1f} | {frame_steps(r, 'forces')} | {frame_steps(r, 'qp')} |")


def frame_steps(r: dict, mode: str) -> str:
    """The median and the largest time of the steps just after a frame (where a frame's own
    work lands: its damper points, cones, look-ahead), us."""
    t = np.array(r["times"][mode])[np.array(r["arrived"][mode], dtype=bool)] * 1e6
    return f"{np.median(t):.0f}, {t.max():.0f}" if len(t) else "-"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per mode and case")
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated, of " + ", ".join(CASES))
    ap.add_argument("--baseline", metavar="DIR", default=None,
                    help="also time the mjca package in DIR (e.g. git archive COMMIT mjca | tar -x -C DIR), "
                         "its blocks alternating with this code's")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                    help="a ControlParams field for this code's controllers (true/false, a number or a "
                         "word; repeatable), e.g. --set ssm_speed_cap=false, --set ssm_points=step")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    settings = {}
    for item in args.settings:
        name, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--set {item!r}: expected NAME=VALUE")
        settings[name] = {"true": True, "false": False}.get(value.lower(), None)
        if settings[name] is None:
            try:
                settings[name] = float(value)
            except ValueError:  # a word: ssm_points=step
                settings[name] = value
    if args.worker:
        return worker()
    import mjca

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run import machine  # benchmarks/run.py's: the processor and its cores

    info = machine()
    load_before = os.getloadavg()
    robot = mjca.Robot.load("panda")
    baseline = Worker(args.baseline) if args.baseline else None
    # beside a baseline, this code steps in a child too (the module docstring)
    current = Worker(str(Path(mjca.__file__).resolve().parent.parent)) if baseline is not None else None
    print("| case | forces median us | forces p95 | qp median us | qp p95 | qp / forces | qp steps with proxsuite | "
          "active dampers (median, max) | qp states | forces min | qp min | forces after a frame (median, max) | "
          "qp after a frame (median, max) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|")
    try:
        for case in args.cases.split(","):
            r, before = run_case(robot, case, args.steps, baseline=baseline, settings=settings, current=current)
            if before is not None:
                print(row(f"{case} (baseline)", before), flush=True)
            print(row(case, r), flush=True)
            if before is not None:
                ratio = np.median(before["times"]["qp"]) / np.median(r["times"]["qp"])
                print(f"| {case}: qp median, baseline / this code | | | {ratio:.2f}x | | | | | | | | | |", flush=True)
    finally:
        for child in (baseline, current):
            if child is not None:
                child.close()
    # the whole run's pace moves with the machine's load (by up to 2x here, the forces step too)
    load_after = os.getloadavg()
    print(f"\n{info['cpu']}, {info['cores']} cores; load average (1, 5, 15 min) before "
          f"{load_before[0]:.2f}, {load_before[1]:.2f}, {load_before[2]:.2f}, after "
          f"{load_after[0]:.2f}, {load_after[1]:.2f}, {load_after[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
