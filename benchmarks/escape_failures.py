"""Braking against a zero command where the QP escape has no answer, under injected failures.

    .venv/bin/python benchmarks/escape_failures.py [SCENARIO ...] [--every 20]

Each scenario is simulated twice with the defaults, the escape's solver failing at every
``--every``-th call of ``Controller._escape`` (it answers "the escape QP found no solution"):

- ``brake``: this code's stop (``Controller._brake``: the protective stop's ramp from the last
  command, within each joint's deceleration limit, bent so as to close on no damper point);
- ``zero``: the stop before it (``Controller._stop``: a zero command at once, the next step
  starting from rest).

It prints, per scenario and policy, the closest true clearance, the time below S_p closing,
collision, the failures injected and the commands beyond the Panda's acceleration limits
(``/mjca/joint_command`` differenced). The default scenarios are those whose escape works hard:
squeeze (its noise seeds 0-6), pincer, pincer_board, intruder, elbow_behind and exp1. Each run
is a child process of its own, two at a time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = ("squeeze", "pincer", "pincer_board", "intruder", "elbow_behind", "exp1")
SQUEEZE_SEEDS = range(7)

_CHILD = r"""
import sys
from mjca.control.controller import Controller
from mjca.sim.loop import simulate
from mjca.sim.scenario import load_scenario

policy, every, source, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
escape, calls = Controller._escape, [0]

def failing(self, *args, **kwargs):
    calls[0] += 1
    return "the escape QP found no solution" if calls[0] % every == 0 else escape(self, *args, **kwargs)

Controller._escape = failing
if policy == "zero":
    Controller._brake = lambda self, t, q, h, skeleton, jacobians, qd_previous, reason: self._stop(t, q, reason)
simulate(load_scenario(source), out, process=False)
print(calls[0] // every)
"""


def _scenarios(names: list[str], folder: Path) -> list[tuple[str, str]]:
    """(label, scenario file or name); squeeze expands to its noise seeds 0-6."""
    import tomllib

    out = []
    for name in names:
        if name != "squeeze":
            out.append((name, name))
            continue
        text = (ROOT / "data" / "scenarios" / "squeeze.toml").read_text()
        seed = tomllib.loads(text)["seed"]
        for s in SQUEEZE_SEEDS:
            path = folder / f"squeeze_s{s}.toml"
            path.write_text(text.replace(f"seed = {seed}\n", f"seed = {s}\n", 1))
            out.append((f"squeeze (seed {s})", str(path)))
    return out


def _over_acceleration(path: Path, acceleration: np.ndarray) -> tuple[int, float]:
    from mcap.reader import make_reader

    qd, ts = [], []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/mjca/joint_command"]):
            qd.append(json.loads(message.data)["velocity"])
            ts.append(message.log_time * 1e-9)
    qdd = np.abs(np.diff(np.array(qd), axis=0)) / np.diff(ts)[:, None]
    ratio = qdd / acceleration
    return int((ratio > 1.001).any(axis=1).sum()), float(ratio.max())


def _run(label: str, source: str, policy: str, every: int, folder: Path, acceleration: np.ndarray) -> dict:
    from mjca.evaluate import evaluate_file

    out = folder / f"{label.replace(' ', '_').replace('(', '').replace(')', '')}_{policy}.mcap"
    done = subprocess.run([sys.executable, "-c", _CHILD, policy, str(every), source, str(out)], cwd=folder,
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, check=False)
    if done.returncode:
        raise RuntimeError(f"{label} ({policy}) failed:\n{done.stderr[-2000:]}")
    figures = evaluate_file(out)
    over, worst = _over_acceleration(out, acceleration)
    return {"failures": int(done.stdout.split()[-1]), "clearance_mm": 1000 * figures.min_clearance_m,
            "ssm_s": figures.ssm_violation_s, "collision": figures.collision, "over": over, "worst": worst}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", help=f"default: {' '.join(DEFAULTS)}")
    ap.add_argument("--every", type=int, default=20, help="the escape fails at every N-th call (default 20)")
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error(f"--every must be >= 1, got {args.every}")
    import mjca
    from mjca.control import ControlParams
    from mjca.control.filters import joint_limits

    acceleration = joint_limits(mjca.Robot.load("panda"), ControlParams()).acceleration
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        runs = [(label, source, policy) for label, source in _scenarios(args.scenarios or list(DEFAULTS), folder)
                for policy in ("brake", "zero")]
        with ThreadPoolExecutor(2) as pool:
            results = list(pool.map(lambda r: _run(*r, args.every, folder, acceleration), runs))
    print(f"Every {args.every}th escape fails. Per policy: closest true clearance (mm), time below S_p "
          "closing (s), collision, failures injected, commands beyond an acceleration limit (worst ratio).\n")
    print("| scenario | brake: mm | s | collision | failures | over (worst) | zero: mm | s | collision | failures "
          "| over (worst) |")
    print("|---|---:|---:|---|---:|---:|---:|---:|---|---:|---:|")
    for k in range(0, len(runs), 2):
        cells = []
        for r in results[k:k + 2]:
            cells += [f"{r['clearance_mm']:.1f}", f"{r['ssm_s']:.3f}", "yes" if r["collision"] else "no",
                      str(r["failures"]), f"{r['over']} ({r['worst']:.1f}x)"]
        print(f"| {runs[k][0]} | " + " | ".join(cells) + " |")
    for policy, column in (("brake", 0), ("zero", 1)):
        mine = results[column::2]
        print(f"\n{policy}: worst clearance {min(r['clearance_mm'] for r in mine):.1f} mm, worst time below S_p "
              f"closing {max(r['ssm_s'] for r in mine):.3f} s, collisions {sum(r['collision'] for r in mine)}, "
              f"commands beyond an acceleration limit {sum(r['over'] for r in mine)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
