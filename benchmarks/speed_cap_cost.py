"""What ``ControlParams.ssm_speed_cap`` costs a controller step (issue 17), in one run.

Two QP-mode controllers, the cap off and on, stepped in alternating blocks of 100 on the
cases of ``avoidance_step.py`` (inside, near, wave); prints each one's median step, in
microseconds, their ratio, and whether the two arms ended at the same joint positions.

Run: .venv/bin/python benchmarks/speed_cap_cost.py
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import avoidance_step as ab  # noqa: E402

from mjca import Robot  # noqa: E402
from mjca.control import ControlParams, Controller, HoldTask  # noqa: E402


def main() -> int:
    robot = Robot.load("panda")
    print("| case | cap off, us | cap on, us | on / off | same joint positions |")
    print("|---|---:|---:|---:|---|")
    for case in ("inside", "near", "wave"):
        ctls = {on: Controller(robot, HoldTask(robot.end_effector(ab.HOME)), ControlParams(ssm_speed_cap=on))
                for on in (False, True)}
        times = {on: [] for on in ctls}
        q = {on: ab.HOME.copy() for on in ctls}
        t = {on: 0.0 for on in ctls}
        for ctl in ctls.values():
            ctl.update(ab.frame(robot, ab.HOME, 0.0, ab.offset_at(case, 0.0)), 0.0)
        for block in range(30):  # the first two blocks of each are a warm-up
            for on, ctl in ctls.items():
                for _ in range(100):
                    now = t[on]
                    if now - ctl._frame_stamp >= 1.0 / 30.0 - 1e-9:
                        ctl.update(ab.frame(robot, q[on], now, ab.offset_at(case, now)), now)
                    start = time.perf_counter()
                    cmd = ctl.step(now, q[on])
                    elapsed = time.perf_counter() - start
                    if case == "wave":
                        q[on] = q[on] + cmd.qd * 0.002
                    if block >= 2:
                        times[on].append(elapsed)
                    t[on] += 0.002
        off, on = (1e6 * float(np.median(times[k])) for k in (False, True))
        print(f"| {case} | {off:.1f} | {on:.1f} | {on / off:.2f} | {np.array_equal(q[False], q[True])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
