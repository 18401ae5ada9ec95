"""A frame's first steps load no compiled kernel: ``Controller._warm_up`` loads (or compiles)
every kernel a QP step may call before the first step, so that no step of a live controller
pays numba's 15-55 ms to load one (measured on pincer, session 11: the first pincer step took
54 ms, the first look-ahead 16 ms, the first way-back check 15 ms)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import numpy as np
    import numba.core.dispatcher as dispatcher

    import mjca
    from mjca.control import ControlParams, Controller, HoldTask
    from mjca.pipeline import FrameResult

    HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
    robot = mjca.Robot.load("panda")
    ctl = Controller(robot, HoldTask(robot.end_effector(HOME)), ControlParams())
    loaded, stepping = [], [False]
    compile_for_args = dispatcher.Dispatcher._compile_for_args

    def noted(self, *args, **kwargs):
        if stepping[0]:
            loaded.append(self.py_func.__module__ + "." + self.py_func.__name__)
        return compile_for_args(self, *args, **kwargs)

    dispatcher.Dispatcher._compile_for_args = noted
    rng = np.random.default_rng(0)
    skeleton = robot.skeleton_points(HOME)
    mid = 0.5 * (skeleton[1] + skeleton[2])
    q, states = HOME.copy(), set()
    for step in range(400):
        t = 0.002 * step
        if step % 17 == 0:  # a pincer closing on the forearm from both sides, with shadows
            gap = 0.30 - 0.45 * t
            points = np.vstack([mid + [0.0, gap, 0.0], mid - [0.0, gap, 0.0]]) + 0.02 * rng.normal(size=(2, 3))
            points = np.repeat(points, 20, axis=0) + 0.02 * rng.normal(size=(40, 3))
            offsets = 0.05 * (points - skeleton[0]) / np.linalg.norm(points - skeleton[0], axis=1, keepdims=True)
            frame_skeleton = robot.skeleton_points(q)
            distance = mjca.skeleton_distance(points, frame_skeleton, robot.radii, offsets=offsets)
            ctl.update(FrameResult(t, q.copy(), frame_skeleton, points, distance,
                                   np.zeros((len(frame_skeleton), 3)), segments=(points, offsets)), t)
        stepping[0] = True
        cmd = ctl.step(t, q)
        stepping[0] = False
        states.add(cmd.state)
        q = q + cmd.qd * 0.002
    print(sorted(states), "loaded:", loaded)
""")


def test_no_kernel_loads_at_a_step():
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    line = run.stdout.strip().splitlines()[-1]
    assert "'avoid'" in line, line  # the pincer reached the dampers (their kernels were called)
    assert line.endswith("loaded: []"), line
