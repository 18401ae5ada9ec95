"""The return state's reference (``mjca.control.return_path``): the trapezoid worked by hand,
and the controller's way back in closed loop against the paper's attraction alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.return_path import ReturnPath

H = 0.002


def run_path(path: ReturnPath, seconds: float, rate=lambda t: 1.0):
    points, speeds = [], []
    for i in range(int(round(seconds / H))):
        point, velocity = path.advance(H, rate(i * H))
        points.append(point)
        speeds.append(velocity)
    return np.array(points), np.array(speeds)


def test_trapezoid_by_hand():
    # 1 m at 0.5 m/s, 1 m/s^2: 0.5 s up (0.125 m), 1.5 s at 0.5 m/s (0.75 m), 0.5 s down (0.125 m):
    # at the goal after D/v + v/a = 2.5 s; at 0.5 s 0.125 m along, at 1.0 s 0.375 m.
    start, goal = np.array([0.2, -0.1, 0.5]), np.array([0.2, 0.9, 0.5])
    path = ReturnPath(start, goal, speed=0.5, acceleration=1.0)
    points, velocities = run_path(path, 3.0)
    along = points[:, 1] + 0.1
    speed = np.linalg.norm(velocities, axis=1)
    t = (np.arange(len(points)) + 1) * H
    assert np.allclose(points[:, [0, 2]], [0.2, 0.5])  # on the straight line
    assert np.all(np.diff(along) >= -1e-15) and along.max() <= 1.0 + 1e-12  # never back, never past
    assert speed.max() <= 0.5 + 1e-12
    change = np.abs(np.diff(speed))
    arrival = int(np.argmax(speed[1:] == 0.0))  # the step that reaches the goal reads 0 m/s
    assert np.delete(change, arrival).max() <= 1.0 * H + 1e-9  # the acceleration bound, both ways
    assert change[arrival] <= 2.0 * H + 1e-9
    assert along[np.searchsorted(t, 0.5 - 1e-9)] == pytest.approx(0.125, abs=1e-3)
    assert along[np.searchsorted(t, 1.0 - 1e-9)] == pytest.approx(0.375, abs=1.5e-3)
    arrived = t[np.argmax(along >= 1.0)]
    assert arrived == pytest.approx(2.5, abs=0.02)
    assert np.array_equal(points[-1], goal) and speed[-1] == 0.0 and path.done
    # the velocity is the derivative of the point (the feed-forward is the reference's own)
    assert np.allclose(np.diff(along) / H, speed[1:], atol=1.0 * H + 1e-9)


def test_rate_scales_the_cruise_and_zero_holds():
    path = ReturnPath(np.zeros(3), np.array([1.0, 0.0, 0.0]), speed=0.4, acceleration=2.0)
    points, velocities = run_path(path, 1.0, rate=lambda t: 0.25)
    assert np.linalg.norm(velocities, axis=1).max() == pytest.approx(0.1, abs=1e-12)
    held = path.travelled
    for _ in range(50):
        point, velocity = path.advance(H, 0.0)
    assert path.travelled == pytest.approx(held, abs=0.1 * H)  # stops within one step's braking
    assert np.all(velocity == 0.0)


def test_zero_length_and_bad_values():
    path = ReturnPath(np.ones(3), np.ones(3), speed=0.3, acceleration=1.0)
    point, velocity = path.advance(H)
    assert path.done and np.array_equal(point, np.ones(3)) and not velocity.any()
    for bad in (dict(speed=0.0), dict(speed=math.nan), dict(acceleration=-1.0)):
        kwargs = dict(speed=0.3, acceleration=1.0) | bad
        with pytest.raises(ValueError, match=next(iter(bad))):
            ReturnPath(np.zeros(3), np.ones(3), **kwargs)
    with pytest.raises(ValueError, match="finite"):
        ReturnPath(np.array([0.0, math.inf, 0.0]), np.ones(3), speed=0.3, acceleration=1.0)


def test_params_validate_return_speed():
    assert ControlParams(return_speed=0.0).return_speed == 0.0  # the paper's return
    with pytest.raises(ValueError, match="return_speed"):
        ControlParams(return_speed=-0.1)
    with pytest.raises(ValueError, match="return_acceleration"):
        ControlParams(return_acceleration=0.0)


def way_back(panda, params, seconds):
    """Closed loop from a displaced posture (the controller starts in return): q += qd dt."""
    target = panda.end_effector(panda.home)
    q = panda.home + np.array([0.6, -0.35, 0.0, -0.3, 0.0, 0.2, 0.0])
    ctl = Controller(panda, HoldTask(target), params)
    frame = type("Frame", (), {})()
    frame.forces = np.zeros((len(panda.skeleton_frames), 3))
    frame.distance = math.inf
    frame.obstacles = np.empty((0, 3))
    states, ee, times = [], [], []
    for i in range(int(round(seconds / H))):
        t = i * H
        if i % 17 == 0:  # a frame about every 1/30 s, nothing in view
            ctl.update(frame, t)
        cmd = ctl.step(t, q)
        q = q + cmd.qd * H
        states.append(cmd.state)
        ee.append(panda.end_effector(q))
        times.append(t)
    return np.array(times), states, np.array(ee), target


def test_closed_loop_return_follows_the_reference(panda):
    params = ControlParams(return_speed=0.3, return_acceleration=1.0, ssm=False)
    times, states, ee, target = way_back(panda, params, 3.5)
    distance = float(np.linalg.norm(ee[0] - target))
    assert 0.2 < distance < 0.6
    speed = np.linalg.norm(np.diff(ee, axis=0), axis=1) / H
    assert speed.max() <= 0.3 * 1.15  # the cruise speed, a tracking overshoot at most
    resumed = states.index("task")
    # the trapezoid's time (D / v + v / a) and the attraction's settling to 1 mm (< 0.6 s)
    assert times[resumed] <= distance / 0.3 + 0.3 / 1.0 + 0.6
    assert np.linalg.norm(ee[-1] - target) <= 1e-3
    # the paper's return (the attraction alone) is slower: here 1.6 s against 1.27 s, its speed
    # unbounded by any reference (0.47 m/s at its peak) and its end an exponential creep
    times0, states0, ee0, _ = way_back(panda, ControlParams(return_speed=0.0, ssm=False), 3.5)
    resumed0 = states0.index("task") if "task" in states0 else len(states0)
    assert resumed0 > resumed


def test_settled_waits_for_the_reference_and_the_hold():
    path = ReturnPath(np.zeros(3), np.array([0.0, 0.0, 0.01]), speed=0.5, acceleration=1.0)
    assert not path.settled(0.0, True, 0.1)  # the reference is still on its way
    while not path.done:
        path.advance(H)
    assert not path.settled(1.0, True, 0.1)  # arrived: the hold starts now
    assert not path.settled(1.05, True, 0.1)
    assert not path.settled(1.08, False, 0.1)  # a break (the overshoot's swing) starts it again
    assert not path.settled(1.10, True, 0.1)
    assert not path.settled(1.19, True, 0.1)
    assert path.settled(1.2 + 1e-9, True, 0.1)
    at_goal = ReturnPath(np.ones(3), np.ones(3), speed=0.5, acceleration=1.0)
    assert at_goal.settled(0.0, True, 0.1) and not at_goal.settled(0.0, False, 0.1)
