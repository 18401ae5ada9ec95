"""Tests of mjca.control (SPEC 7 and 9) against independent oracles and closed-loop simulation."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.signal
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mjca.control import (
    Command,
    ControlParams,
    Controller,
    HoldTask,
    PolygonTask,
    SavitzkyGolay,
    TrajectoryTask,
    limit_joint_velocity,
    repulsive_torque,
    savgol_coefficients,
)
from mjca.distance import skeleton_distance
from mjca.forces import joint_forces

DT = 0.002
EMPTY = np.empty((0, 3))
# The Panda's own per-joint limits (Franka's data sheet), written out as the oracle of
# data/robots/panda.toml and mjca.control.filters.joint_limits.
PANDA_ACCELERATION = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
PANDA_JERK = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])


def frame(forces, distance, obstacles=None):
    """A stand-in for the pipeline's FrameResult: forces (n+1, 3) N, distance m."""
    return SimpleNamespace(forces=np.asarray(forces, dtype=float), distance=distance, obstacles=obstacles)


def zero_frame(robot):
    return frame(np.zeros((len(robot.skeleton_frames), 3)), math.inf)


def command_is_finite(cmd: Command) -> bool:
    arrays = [cmd.qd, cmd.qdd, cmd.f_att, cmd.tau_att, cmd.tau_rep, cmd.end_effector]
    if cmd.target is not None:
        arrays.append(cmd.target)
    scalars = [cmd.t, cmd.task_time, cmd.error] + ([] if cmd.min_distance is None else [cmd.min_distance])
    return all(np.isfinite(a).all() for a in arrays) and all(math.isfinite(s) for s in scalars)


def compress(states):
    return [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]


# --------------------------------------------------------------------------- torques


def test_repulsive_torque_equals_virtual_work(panda, rng):
    """tau . e_i = sum_j F_j . dJ_j/dq_i, with dJ_j/dq_i by central differences of FK."""
    h = 1e-6
    n = len(panda.skeleton_frames)
    for _ in range(5):
        q = rng.uniform(panda.lower + 0.05, panda.upper - 0.05)
        forces = rng.normal(scale=50.0, size=(n, 3))
        dpoints = np.empty((panda.nq, n, 3))  # d J_j / d q_i
        for i in range(panda.nq):
            e = np.zeros(panda.nq)
            e[i] = h
            dpoints[i] = (panda.skeleton_points(q + e) - panda.skeleton_points(q - e)) / (2 * h)
        for j in range(n):
            only = np.zeros_like(forces)
            only[j] = forces[j]
            expected = np.einsum("ik,k->i", dpoints[:, j], forces[j])
            np.testing.assert_allclose(repulsive_torque(panda, q, only), expected, atol=1e-6 * 50, rtol=1e-6)
        expected_sum = np.einsum("ijk,jk->i", dpoints, forces)
        np.testing.assert_allclose(repulsive_torque(panda, q, forces), expected_sum, atol=1e-5, rtol=1e-6)


def test_repulsive_torque_accepts_joint_forces_and_checks_shape(panda):
    q = panda.home
    ee = panda.end_effector(q)
    pts = ee + np.array([[0.15, 0.0, 0.0]])
    jf = joint_forces(pts, panda.skeleton_points(q), panda.radii)
    assert np.linalg.norm(jf.forces) > 0
    np.testing.assert_array_equal(repulsive_torque(panda, q, jf), repulsive_torque(panda, q, jf.forces))
    with pytest.raises(ValueError, match="forces"):
        repulsive_torque(panda, q, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="forces"):
        repulsive_torque(panda, q, np.full((4, 3), np.nan))
    with pytest.raises(ValueError, match="q"):
        repulsive_torque(panda, q[:6], np.zeros((4, 3)))


# --------------------------------------------------------------------------- Savitzky-Golay


@pytest.mark.parametrize("window,order", [(9, 2), (5, 2), (7, 3), (3, 0), (11, 4), (2, 1), (21, 2), (4, 3)])
def test_savgol_coefficients_match_scipy(window, order):
    expected = scipy.signal.savgol_coeffs(window, order, pos=window - 1, use="dot")
    np.testing.assert_allclose(savgol_coefficients(window, order), expected, atol=1e-12)


def test_savgol_w9_order2_hand_values():
    # Hand derivation: the causal quadratic fit's weights are (W=9) in 1/330:
    # [42, -6, -34, -42, -30, 2, 54, 126, 218] (oldest first).
    expected = np.array([42, -6, -34, -42, -30, 2, 54, 126, 218]) / 330.0
    np.testing.assert_allclose(savgol_coefficients(9, 2), expected, atol=1e-14)


@pytest.mark.parametrize("window,order", [(9, 2), (7, 3), (5, 1)])
def test_savgol_filter_passes_polynomials(window, order, rng):
    filt = SavitzkyGolay(window, order, dim=3)
    coeffs = rng.normal(size=(order + 1, 3))
    times = np.arange(40) * 0.1
    values = sum(coeffs[p] * times[:, None] ** p for p in range(order + 1))
    out = np.array([filt.push(v).copy() for v in values])
    np.testing.assert_allclose(out[window - 1 :], values[window - 1 :], atol=1e-10)
    # A degree above the order is not passed: the check above can fail.
    filt.reset()
    bent = values + 5.0 * (times[:, None] ** (order + 1))
    out2 = np.array([filt.push(v).copy() for v in bent])
    assert np.max(np.abs(out2[window - 1 :] - bent[window - 1 :])) > 1e-6


def test_savgol_filter_step_overshoot_is_about_21_percent():
    filt = SavitzkyGolay(9, 2, dim=1)
    out = np.array([filt.push(np.array([0.0 if k < 5 else 1.0]))[0] for k in range(30)])
    coeffs = scipy.signal.savgol_coeffs(9, 2, pos=8, use="dot")
    # After m samples of the step the output is the sum of the m newest coefficients.
    partial = np.cumsum(coeffs[::-1])
    np.testing.assert_allclose(out[5:14], partial, atol=1e-12)
    assert out.max() == pytest.approx(40.0 / 33.0, abs=1e-12)  # hand: (218+126+54+2)/330
    assert out.max() - 1.0 == pytest.approx(0.21, abs=0.005)
    np.testing.assert_allclose(out[14:], 1.0, atol=1e-12)


def test_savgol_ring_buffer_matches_direct_dot(rng):
    filt = SavitzkyGolay(9, 2, dim=2)
    h = savgol_coefficients(9, 2)
    x = rng.normal(size=(50, 2))
    padded = np.vstack([np.zeros((8, 2)), x])
    for k in range(50):
        y = filt.push(x[k])
        np.testing.assert_allclose(y, h @ padded[k : k + 9], atol=1e-12)
    # advance(): the caller writes the sample and filters; the same values as push.
    other = SavitzkyGolay(9, 2, dim=2)
    for k in range(50):
        row, buffer, slot = other.advance()
        buffer[slot] = x[k]
        np.testing.assert_allclose(row @ buffer, h @ padded[k : k + 9], atol=1e-12)


def test_savgol_bad_arguments():
    with pytest.raises(ValueError, match="window"):
        savgol_coefficients(2, 2)
    with pytest.raises(ValueError, match="order"):
        savgol_coefficients(5, -1)
    with pytest.raises(ValueError, match="window"):
        savgol_coefficients(5.0, 2)
    sg = SavitzkyGolay(5, 2, 2)
    first = sg.push(np.array([1.0, 2.0])).copy()
    for bad in ([np.nan, 0.0], [1.0, 2.0, 3.0]):
        with pytest.raises(ValueError, match="sample"):
            sg.push(np.array(bad))
    sg.reset()
    np.testing.assert_array_equal(sg.push(np.array([1.0, 2.0])), first)  # a rejected sample left no trace


# --------------------------------------------------------------------------- tasks


def test_polygon_vertices_normal_x_by_hand():
    c = np.array([0.5, 0.1, 0.4])
    task = PolygonTask(c, 0.1, 6, [2.0, 0.0, 0.0], 6.0)
    # n = x: a = n x z = (0, -1, 0), b = n x a = (0, 0, -1).
    s3 = math.sqrt(3) / 2
    offsets = np.array(
        [
            [0, -0.1, 0],
            [0, -0.05, -0.1 * s3],
            [0, 0.05, -0.1 * s3],
            [0, 0.1, 0],
            [0, 0.05, 0.1 * s3],
            [0, -0.05, 0.1 * s3],
        ]
    )
    np.testing.assert_allclose(task.vertices, c + offsets, atol=1e-15)
    np.testing.assert_allclose(task.desired(0.0), c + offsets[0], atol=1e-15)


def test_polygon_vertices_normal_along_z_by_hand():
    c = np.array([0.4, 0.0, 0.5])
    up = PolygonTask(c, 0.2, 4, [0, 0, 1], 4.0)
    # n = z: a = n x x = (0, 1, 0), b = n x a = (-1, 0, 0).
    expected = c + np.array([[0, 0.2, 0], [-0.2, 0, 0], [0, -0.2, 0], [0.2, 0, 0]])
    np.testing.assert_allclose(up.vertices, expected, atol=1e-15)
    down = PolygonTask(c, 0.2, 4, [0, 0, -3], 4.0)
    # n = -z: a = n x x = (0, -1, 0), b = n x a = (-1, 0, 0).
    expected = c + np.array([[0, -0.2, 0], [-0.2, 0, 0], [0, 0.2, 0], [0.2, 0, 0]])
    np.testing.assert_allclose(down.vertices, expected, atol=1e-15)


def test_polygon_general_normal_is_in_plane():
    task = PolygonTask([0, 0, 0], 0.3, 5, [1, 2, 3], 5.0)
    n = np.array([1, 2, 3]) / math.sqrt(14)
    np.testing.assert_allclose(task.vertices @ n, 0.0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(task.vertices, axis=1), 0.3, atol=1e-15)
    a = np.cross(n, [0, 0, 1])
    np.testing.assert_allclose(task.vertices[0], 0.3 * a / np.linalg.norm(a), atol=1e-15)


def test_polygon_timing_speed_and_period():
    c = np.array([0.5, 0.0, 0.4])
    sides, period, r = 6, 6.0, 0.1
    task = PolygonTask(c, r, sides, [1, 0, 0], period)
    for k in range(sides + 1):
        np.testing.assert_allclose(task.desired(k * period / sides), task.vertices[k % sides], atol=1e-12)
    # Midpoint of edge 2 at the middle of its time slot.
    np.testing.assert_allclose(task.desired(2.5), 0.5 * (task.vertices[2] + task.vertices[3]), atol=1e-12)
    # Periodic.
    for t in (0.3, 1.7, 4.9):
        np.testing.assert_allclose(task.desired(t + period), task.desired(t), atol=1e-12)
        np.testing.assert_allclose(task.desired(t + 3 * period), task.desired(t), atol=1e-12)
    # Constant speed: the hexagon's perimeter 6 r over the period.
    speed = 6 * r / period
    assert task.speed == pytest.approx(speed, rel=1e-12)
    times = np.linspace(0.0, period, 6001)
    points = np.array([task.desired(t) for t in times])
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1) / np.diff(times)
    # Steps that do not straddle a vertex move at exactly the speed; the others are shorter.
    straddle = np.floor(times[:-1] * sides / period + 1e-9) != np.floor(times[1:] * sides / period - 1e-9)
    np.testing.assert_allclose(steps[~straddle], speed, rtol=1e-6)
    assert np.all(steps <= speed * (1 + 1e-6))
    assert abs(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)) - 6 * r) < 1e-4
    # velocity() is the derivative along the edges.
    for t in (0.25, 1.4, 3.3, 5.9):
        fd = (task.desired(t + 1e-6) - task.desired(t - 1e-6)) / 2e-6
        np.testing.assert_allclose(task.velocity(t), fd, atol=1e-6)


def test_trajectory_task():
    def circle(t):
        return np.array([0.5 + 0.1 * math.cos(t), 0.1 * math.sin(t), 0.4])

    task = TrajectoryTask(circle)
    np.testing.assert_allclose(task.desired(1.0), circle(1.0))
    np.testing.assert_allclose(task.velocity(1.0), [-0.1 * math.sin(1.0), 0.1 * math.cos(1.0), 0.0], atol=1e-7)
    given_velocity = TrajectoryTask(circle, velocity=lambda t: np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(given_velocity.velocity(0.0), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="fn"):
        TrajectoryTask(lambda t: [np.nan, 0, 0]).desired(0.0)
    with pytest.raises(ValueError, match="fn"):
        TrajectoryTask(lambda t: [0, 0]).desired(0.0)
    with pytest.raises(ValueError, match="fn"):
        TrajectoryTask("not callable")


def test_hold_task_from_configuration(panda):
    task = HoldTask.from_configuration(panda, panda.home)
    np.testing.assert_array_equal(task.desired(12.0), panda.end_effector(panda.home))
    np.testing.assert_array_equal(task.velocity(3.0), np.zeros(3))


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(radius=0.0), "radius"),
        (dict(radius=-0.1), "radius"),
        (dict(radius=float("nan")), "radius"),
        (dict(sides=2), "sides"),
        (dict(sides=4.0), "sides"),
        (dict(normal=[0, 0, 0]), "normal"),
        (dict(normal=[1, 0]), "normal"),
        (dict(period=0.0), "period"),
        (dict(period=float("inf")), "period"),
        (dict(center=[0, 0]), "center"),
        (dict(center=[0, np.nan, 0]), "center"),
    ],
)
def test_polygon_bad_parameters(kwargs, name):
    args = dict(center=[0.5, 0, 0.4], radius=0.1, sides=6, normal=[1, 0, 0], period=6.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        PolygonTask(**args)


def test_hold_task_bad_target_and_time():
    with pytest.raises(ValueError, match="target"):
        HoldTask([0, 0])
    with pytest.raises(ValueError, match="target"):
        HoldTask([0, np.inf, 0])
    with pytest.raises(ValueError, match="task_time"):
        HoldTask([0, 0, 0]).desired(np.nan)
    with pytest.raises(ValueError, match="task_time"):
        PolygonTask([0, 0, 0], 0.1, 3, [1, 0, 0], 1.0).desired(np.inf)


# --------------------------------------------------------------------------- parameters


def test_control_params_defaults_and_toml_round_trip(tmp_path):
    p = ControlParams()
    assert p.control_rate == 500.0 and p.dt == pytest.approx(0.002)
    assert p.watchdog_timeout == 0.1 and p.rho == 0.30 and p.return_tolerance == 0.001
    assert (p.savgol_window, p.savgol_order) == (9, 2)
    changed = p.replace(v_att=12.5, savgol_window=11, feedforward=False)
    path = tmp_path / "c.toml"
    path.write_text(changed.to_toml())
    assert ControlParams.from_toml(path) == changed
    path.write_text("[control]\njoint_damping = 12\nrho = 0.25\n")
    loaded = ControlParams.from_toml(path)
    assert loaded.joint_damping == 12.0 and isinstance(loaded.joint_damping, float) and loaded.rho == 0.25
    path.write_text("no_such_gain = 1.0\n")
    with pytest.raises(ValueError, match="no_such_gain"):
        ControlParams.from_toml(path)
    path.write_text("watchdog_timeout = -1.0\n")
    with pytest.raises(ValueError, match="watchdog_timeout"):
        ControlParams.from_toml(path)


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(watchdog_timeout=-0.1), "watchdog_timeout"),
        (dict(watchdog_timeout=0.001), "watchdog_timeout"),
        (dict(control_rate=0.0), "control_rate"),
        (dict(savgol_window=2, savgol_order=2), "savgol_window"),
        (dict(savgol_window=9.0), "savgol_window"),
        (dict(savgol_order=-1), "savgol_order"),
        (dict(velocity_scale=1.5), "velocity_scale"),
        (dict(velocity_scale=0.0), "velocity_scale"),
        (dict(jerk_limit=0.0), "jerk_limit"),
        (dict(acceleration_limit=-1.0), "acceleration_limit"),
        (dict(acceleration_limit=float("inf")), "acceleration_limit"),
        (dict(rho=float("nan")), "rho"),
        (dict(hysteresis=-0.01), "hysteresis"),
        (dict(joint_damping=-1.0), "joint_damping"),
        (dict(position_margin=0.0), "position_margin"),
        (dict(return_tolerance=0.0), "return_tolerance"),
        (dict(feedforward=1), "feedforward"),
        (dict(v_att="30"), "v_att"),
    ],
)
def test_control_params_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ControlParams(**kwargs)


# --------------------------------------------------------------------------- limits


def test_limit_joint_velocity_by_hand():
    lower, upper = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    vmax = np.array([1.0, 2.0])
    # Each joint to its own bound: (3, 2) -> (1, 2); the saturated first joint slows no other.
    out = limit_joint_velocity(np.array([3.0, 2.0]), np.zeros(2), lower, upper, vmax, 0.1, 0.002)
    np.testing.assert_allclose(out, [1.0, 2.0])
    out = limit_joint_velocity(np.array([-3.0, 0.5]), np.zeros(2), lower, upper, vmax, 0.1, 0.002)
    np.testing.assert_allclose(out, [-1.0, 0.5])
    # Inside the margin: the cap towards the limit is vmax * s / margin.
    out = limit_joint_velocity(np.array([1.0, -2.0]), np.array([0.95, -0.98]), lower, upper, vmax, 0.1, 0.002)
    np.testing.assert_allclose(out, [0.5, -0.4])
    # Away from a limit: not restricted.
    out = limit_joint_velocity(np.array([-1.0, 2.0]), np.array([1.0, -1.0]), lower, upper, vmax, 0.1, 0.002)
    np.testing.assert_allclose(out, [-1.0, 2.0])
    # At and past a limit: zero outward.
    out = limit_joint_velocity(np.array([1.0, -1.0]), np.array([1.0, -1.2]), lower, upper, vmax, 0.1, 0.002)
    np.testing.assert_array_equal(out, [0.0, 0.0])
    # Held for 0.1 s: 0.02 rad from the limit allows 0.2 rad/s (the margin's ramp alone, 0.2 too
    # at vmax 1: so take vmax 2, whose ramp allows 0.4)
    out = limit_joint_velocity(np.array([2.0, 0.0]), np.array([0.98, 0.0]), lower, upper, np.array([2.0, 2.0]),
                               0.1, 0.1)
    np.testing.assert_allclose(out, [0.2, 0.0])
    # Held for 0.1 s, then braked at 12.5 rad/s^2 (the Panda's joint 4), 0.19 rad from the limit
    # (beyond the margin): v = 12.5 (sqrt(0.1^2 + 2 0.19 / 12.5) - 0.1) = 1.2624... rad/s, at
    # which the hold's 0.1 v and the braking's v^2 / 25 cover the 0.19 rad exactly
    out = limit_joint_velocity(np.array([-2.0, 2.0]), np.array([-0.81, 0.0]), lower, upper, np.array([2.35, 2.35]),
                               0.1, 0.1, acceleration=np.array([12.5, 12.5]))
    assert 1.2624 < -out[0] < 1.2625 and out[1] == 2.0
    assert abs(0.1 * -out[0] + out[0] ** 2 / 25.0 - 0.19) < 1e-12
    # no acceleration limit: the hold alone, 0.19 / 0.1
    out = limit_joint_velocity(np.array([-2.0]), np.array([-0.81]), lower[:1], upper[:1], np.array([2.35]), 0.1, 0.1,
                               acceleration=np.array([np.inf]))
    np.testing.assert_allclose(out, [-1.9], rtol=0, atol=1e-15)


@pytest.mark.parametrize(
    "change, name",
    [
        (dict(qd=[np.nan, 0.0]), "qd must be finite"),
        (dict(q=[0.0, np.inf]), "q must be finite"),
        (dict(qd=[1.0, 0.0, 0.0]), "must have shape"),
        (dict(velocity_limits=[-1.0, 1.0]), "velocity_limits must be > 0"),
        (dict(lower=[0.5, -1.0], upper=[0.0, 1.0]), "lower must be <= upper"),
        (dict(margin=0.0), "margin"),
        (dict(hold_time=0.0), "hold_time"),
        (dict(hold_time=float("nan")), "hold_time"),
        (dict(acceleration=[0.0, 1.0]), "acceleration"),
        (dict(acceleration=[1.0]), "acceleration"),
    ],
)
def test_limit_joint_velocity_rejects_bad_input(change, name):
    args = dict(qd=[1.0, 0.0], q=[0.0, 0.0], lower=[-1.0, -1.0], upper=[1.0, 1.0], velocity_limits=[1.0, 1.0],
                margin=0.1, hold_time=0.002)
    args.update(change)
    with pytest.raises(ValueError, match=name):
        limit_joint_velocity(**args)


# --------------------------------------------------------------------------- properties

forces_strategy = hnp.arrays(np.float64, (4, 3), elements=st.floats(-1000.0, 1000.0, allow_nan=False))
distance_strategy = st.one_of(st.floats(-0.2, 1.0), st.just(math.inf))


def q_strategy(robot):
    return st.tuples(*[st.floats(float(lo), float(hi)) for lo, hi in zip(robot.lower, robot.upper)]).map(np.array)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_commands_finite_and_within_velocity_limits(panda, data):
    q0 = data.draw(q_strategy(panda), "q0")
    offset = data.draw(hnp.arrays(np.float64, 3, elements=st.floats(-0.3, 0.3)), "offset")
    ctl = Controller(panda, HoldTask(panda.end_effector(q0) + offset))
    vmax = ctl.params.velocity_scale * panda.velocity_limits
    t = 0.0
    q = q0.copy()
    for _ in range(data.draw(st.integers(1, 4), "frames")):
        ctl.update(frame(data.draw(forces_strategy), data.draw(distance_strategy)), t)
        for _ in range(data.draw(st.integers(1, 25), "steps")):
            cmd = ctl.step(t, q)
            assert command_is_finite(cmd)
            assert cmd.state in ("task", "avoid", "return", "protective_stop")
            assert np.all(np.abs(cmd.qd) <= vmax * (1 + 1e-12))
            assert np.all(np.abs(cmd.qdd) <= PANDA_ACCELERATION * (1 + 1e-12))
            nxt = q + cmd.qd * DT
            assert np.all(nxt <= panda.upper + 1e-12) and np.all(nxt >= panda.lower - 1e-12)
            # held until the watchdog would stop (the next step late), still within the limits
            held = q + cmd.qd * ctl.params.watchdog_timeout
            assert np.all(held <= panda.upper + 1e-12) and np.all(held >= panda.lower - 1e-12)
            q = np.clip(nxt, panda.lower, panda.upper)
            t += DT


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_joint_at_limit_is_never_pushed_further(panda, data):
    q = data.draw(q_strategy(panda), "q")
    joint = data.draw(st.integers(0, panda.nq - 1), "joint")
    at_upper = data.draw(st.booleans(), "at_upper")
    q[joint] = panda.upper[joint] if at_upper else panda.lower[joint]
    target = panda.end_effector(q) + data.draw(hnp.arrays(np.float64, 3, elements=st.floats(-0.5, 0.5)))
    ctl = Controller(panda, HoldTask(target))
    t = 0.0
    for _ in range(3):
        ctl.update(frame(data.draw(forces_strategy), data.draw(distance_strategy)), t)
        for _ in range(10):
            cmd = ctl.step(t, q)
            if at_upper:
                assert cmd.qd[joint] <= 0.0
            else:
                assert cmd.qd[joint] >= 0.0
            t += DT


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_stale_inputs_stop_within_one_period(panda, data):
    q = data.draw(q_strategy(panda), "q")
    # floor_height None: a random posture may put a link below the floor, whose damper then
    # commands the QP's answer (acceleration-bounded, not jerk-bounded: SPEC 10.5)
    ctl = Controller(panda, HoldTask(panda.end_effector(q) + np.array([0.1, 0.0, 0.0])), ControlParams(floor_height=None))
    forces = data.draw(forces_strategy)
    ctl.update(frame(forces, data.draw(distance_strategy)), 0.0)
    t = 0.0
    moving = False
    for _ in range(20):
        cmd = ctl.step(t, q)
        moving |= bool(np.any(cmd.qd != 0))
        t += DT
    which = data.draw(st.sampled_from(["frame", "joint_state"]), "which")
    timeout = ctl.params.watchdog_timeout
    late = data.draw(st.floats(timeout * 1.001, 5.0), "late")
    if which == "frame":
        t_stale = late  # the frame at 0.0 is now older than the timeout
        cmd = ctl.step(t_stale, q)
    else:
        t_stale = t
        cmd = ctl.step(t_stale, q, q_stamp=t_stale - late)
        assert "joint state" in cmd.reason
    assert cmd.state == "stopped"
    assert np.array_equal(cmd.qd, np.zeros(panda.nq))
    assert command_is_finite(cmd)
    # Fresh inputs again: the restart is smooth (the memory was reset): one step of jerk.
    ctl.update(frame(forces, 1.0), t_stale + DT)
    cmd = ctl.step(t_stale + DT, q)
    assert cmd.state != "stopped"
    p = ctl.params
    assert np.all(np.abs(cmd.qd) <= p.jerk_limit * DT * DT * (1 + 1e-9))


# --------------------------------------------------------------------------- watchdog and bad input


def test_stopped_before_first_frame_and_with_frame_in_future(panda):
    ctl = Controller(panda, HoldTask.from_configuration(panda, panda.home))
    cmd = ctl.step(0.0, panda.home)
    assert cmd.state == "stopped" and "no valid frame" in cmd.reason
    assert np.array_equal(cmd.qd, np.zeros(7)) and cmd.min_distance is None
    ctl.update(zero_frame(panda), 0.5)  # a stamp from the future: clocks disagree
    assert ctl.step(0.002, panda.home).state == "stopped"
    ctl.update(zero_frame(panda), 0.004)
    cmd = ctl.step(0.004, panda.home)
    assert cmd.state == "task" and cmd.reason == ""


def test_controller_not_stepped_for_too_long_stops(panda):
    ctl = Controller(panda, HoldTask.from_configuration(panda, panda.home))
    ctl.update(zero_frame(panda), 0.0)
    assert ctl.step(0.0, panda.home).state == "task"
    ctl.update(zero_frame(panda), 0.5)
    cmd = ctl.step(0.5, panda.home)
    assert cmd.state == "stopped" and "not stepped" in cmd.reason
    assert ctl.step(0.502, panda.home).state != "stopped"


def test_non_finite_inside_gives_zero_stopped_command(panda):
    ee = panda.end_effector(panda.home)
    huge = TrajectoryTask(lambda t: ee, velocity=lambda t: np.array([1e308, 0.0, 0.0]))
    ctl = Controller(panda, huge)
    ctl.update(zero_frame(panda), 0.0)
    for k in range(3):  # already at the target: task state, where D_x * 1e308 overflows
        cmd = ctl.step(k * DT, panda.home)
        assert cmd.state == "stopped" and "non-finite" in cmd.reason
        assert np.array_equal(cmd.qd, np.zeros(7)) and command_is_finite(cmd)
    def broken(t):
        waypoints = []
        return waypoints[int(t)]  # a task with a bug: IndexError

    ctl = Controller(panda, TrajectoryTask(broken))
    ctl.update(zero_frame(panda), 0.0)
    cmd = ctl.step(0.0, panda.home)
    assert cmd.state == "stopped" and "IndexError" in cmd.reason and np.array_equal(cmd.qd, np.zeros(7))
    nan_task = TrajectoryTask(lambda t: [np.nan, 0.0, 0.0])
    ctl = Controller(panda, nan_task)
    ctl.update(zero_frame(panda), 0.0)
    cmd = ctl.step(0.0, panda.home)
    assert cmd.state == "stopped" and np.array_equal(cmd.qd, np.zeros(7)) and command_is_finite(cmd)


def test_bad_inputs_raise_naming_the_argument(panda):
    ctl = Controller(panda, HoldTask.from_configuration(panda, panda.home))
    ctl.update(zero_frame(panda), 0.0)
    with pytest.raises(ValueError, match="q must have 7"):
        ctl.step(0.0, panda.home[:6])
    bad = panda.home.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match="q must be finite"):
        ctl.step(0.0, bad)
    with pytest.raises(ValueError, match="t must be finite"):
        ctl.step(np.inf, panda.home)
    with pytest.raises(ValueError, match="q_stamp"):
        ctl.step(0.0, panda.home, q_stamp=np.nan)
    ctl.step(0.0, panda.home)
    with pytest.raises(ValueError, match="t must increase"):
        ctl.step(0.0, panda.home)
    with pytest.raises(ValueError, match="forces"):
        ctl.update(frame(np.zeros((3, 3)), 1.0), 0.002)
    # A rejected frame is discarded: the controller stops rather than use the old one.
    assert ctl.step(0.002, panda.home).state == "stopped"
    with pytest.raises(ValueError, match="forces must be finite"):
        ctl.update(frame(np.full((4, 3), np.inf), 1.0), 0.004)
    with pytest.raises(ValueError, match="distance"):
        ctl.update(frame(np.zeros((4, 3)), float("nan")), 0.004)
    with pytest.raises(ValueError, match="stamp"):
        ctl.update(frame(np.zeros((4, 3)), 1.0), float("nan"))
    with pytest.raises(ValueError, match="frame_result"):
        ctl.update(object(), 0.004)
    with pytest.raises(ValueError, match="frame_result must have 'forces' and 'distance'"):
        ctl.update(object())  # what is missing first, not its stamp
    with pytest.raises(ValueError, match="obstacles"):
        ctl.update(frame(np.zeros((4, 3)), 1.0, obstacles=np.zeros((5, 2))), 0.004)
    with pytest.raises(ValueError, match="params"):
        Controller(panda, HoldTask([0, 0, 0]), params={"rho": 0.3})
    with pytest.raises(ValueError, match="task"):
        Controller(panda, object())


def test_jerk_and_acceleration_bounds_on_a_force_step(panda):
    # ssm off: the frames carry no nearest point, so below S_p the arm would make the protective stop
    ctl = Controller(panda, HoldTask.from_configuration(panda, panda.home), ControlParams(avoidance="forces", ssm=False))
    p = ctl.params
    q = panda.home.copy()
    forces, distance = np.zeros((4, 3)), math.inf
    amax, jmax = PANDA_ACCELERATION, np.minimum(PANDA_JERK, p.jerk_limit)
    t, previous, deltas, qdds, states = 0.0, np.zeros(7), [], [], []
    for k in range(200):
        if k == 20:  # a step in the repulsive forces: the switch task -> avoid
            forces = np.zeros((4, 3))
            forces[2:] = [[-60.0, 0.0, 0.0], [-60.0, 0.0, 30.0]]
            distance = 0.02
        if k % 16 == 0 or k == 20:
            ctl.update(frame(forces, distance), t)
        cmd = ctl.step(t, q)
        states.append(cmd.state)
        deltas.append(np.abs(cmd.qdd - previous))
        qdds.append(np.abs(cmd.qdd))
        previous = cmd.qdd
        q = q + cmd.qd * DT
        t += DT
    deltas, qdds = np.array(deltas), np.array(qdds)
    assert compress(states) == ["task", "avoid"]
    assert np.all(qdds <= amax * (1 + 1e-12))  # each joint within its own bounds
    assert np.all(deltas <= jmax * DT * (1 + 1e-9))
    # The bound was active at the switch (so the check above could fail without it) ...
    assert np.sum(np.isclose(deltas[20:], jmax * DT, rtol=1e-9)) >= 2
    # ... and the arm still reacts within a camera frame: a joint at its full acceleration by then,
    at_bound = np.isclose(qdds[20:37], amax, rtol=1e-9)
    assert at_bound.any()
    # while a joint not at its bound was not slowed with it (clipped per joint, not scaled).
    assert (qdds[20:37][at_bound.any(axis=1)] < 0.9 * amax).any()
    assert np.all(qdds[:20] < 1e-9)


# --------------------------------------------------------------------------- state machine


def test_way_back_must_be_clear_before_returning(panda):
    """Obstacle points still near the pause configuration keep the arm in avoid (one entry)."""
    q = panda.home.copy()
    ctl = Controller(panda, HoldTask.from_configuration(panda, q), ControlParams(ssm=False))  # the arm is held still
    zero = np.zeros((4, 3))
    ee = panda.end_effector(q)
    near_pause = ee[None, :] + np.array([[0.0, 0.0, 0.15]])  # within rho of the paused skeleton
    t, states = 0.0, []

    def run(seconds, fr):
        nonlocal t
        for k in range(int(round(seconds / DT))):
            if k % 16 == 0:
                ctl.update(fr, t)
            states.append(ctl.step(t, q).state)  # the arm does not move (q held)
            t += DT

    run(0.1, frame(zero, math.inf, EMPTY))
    run(0.1, frame(zero, 0.1, near_pause))  # danger: avoid
    # Clear of the current arm (distance 1 m), but the way back is blocked.
    run(1.0, frame(zero, 1.0, near_pause))
    assert states[-1] == "avoid"
    run(0.5, frame(zero, math.inf, EMPTY))
    assert compress(states) == ["task", "avoid", "return", "task"]
    assert ctl.avoid_entries == 1
    # Hysteresis: distances between rho and rho + hysteresis do not leave avoid.
    run(0.1, frame(zero, 0.2, EMPTY))
    run(1.0, frame(zero, ctl.params.rho + 0.5 * ctl.params.hysteresis, EMPTY))
    assert states[-1] == "avoid" and ctl.avoid_entries == 2


def _stopped_then_resumed(panda, params=None):
    q = panda.home.copy()
    ctl = Controller(panda, PolygonTask(panda.end_effector(q) + [0.0, 0.05, 0.0], 0.05, 6, [1, 0, 0], 6.0), params)
    ctl.update(zero_frame(panda), 0.0)
    assert ctl.step(0.0, q).state == "task"  # vertex 0 is where the end-effector is
    t = 0.0
    for _ in range(50):
        t += DT
        ctl.update(zero_frame(panda), t)
        cmd = ctl.step(t, q)
    assert cmd.state == "task" and cmd.task_time == pytest.approx(50 * DT)
    frozen = cmd.task_time
    cmd = ctl.step(t + 0.2, q)  # the frame at t is now stale
    assert cmd.state == "stopped" and cmd.task_time == frozen
    t += 0.2 + DT
    ctl.update(zero_frame(panda), t)
    cmd = ctl.step(t, q)  # the arm is ~ 5 mm behind the desired point: go back first
    assert cmd.state == "return" and cmd.task_time == frozen
    return ctl, cmd, frozen, q


def test_stop_in_task_resumes_through_return(panda):
    ctl, cmd, frozen, q = _stopped_then_resumed(panda)
    # the return's reference (mjca.control.return_path) sets off from the end-effector along the
    # straight line to the paused point: one step of acceleration a, a h^2 along it
    goal, start = ctl.task.desired(frozen), panda.end_effector(q)
    along = (goal - start) / np.linalg.norm(goal - start)
    np.testing.assert_allclose(cmd.target, start + ctl.params.return_acceleration * DT * DT * along, atol=1e-12)
    # the paper's return: the target is the paused point itself
    paper, cmd, frozen, _ = _stopped_then_resumed(panda, ControlParams(return_speed=0.0))
    np.testing.assert_allclose(cmd.target, paper.task.desired(frozen))


# --------------------------------------------------------------------------- closed loop


def ball(center, radius=0.04, n=60, seed=1):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return np.asarray(center) + radius * v * rng.uniform(0.0, 1.0, (n, 1)) ** (1 / 3)


def simulate(robot, task, obstacles_at, seconds, lag=0.0, params=None, q0=None):
    """Kinematic closed loop: 500 Hz control, 30 Hz frames, q += qd_actual dt.

    qd_actual follows the command perfectly (lag 0) or through a first-order lag (s).
    Returns the commands, the configurations, and the true distances (after each step).
    """
    ctl = Controller(robot, task, params)
    q = (robot.home if q0 is None else q0).copy()
    qd_actual = np.zeros(robot.nq)
    next_frame = 0.0
    commands, qs, true_d = [], [], []
    for i in range(int(round(seconds / DT))):
        t = i * DT
        points = obstacles_at(t)
        if t >= next_frame - 1e-12:
            skeleton = robot.skeleton_points(q)
            fr = SimpleNamespace(
                forces=joint_forces(points, skeleton, robot.radii),
                distance=skeleton_distance(points, skeleton, robot.radii),
                obstacles=points,
            )
            ctl.update(fr, t)
            next_frame += 1.0 / 30.0
        cmd = ctl.step(t, q)
        qd_actual = cmd.qd if lag == 0 else qd_actual + (cmd.qd - qd_actual) * DT / lag
        q = q + qd_actual * DT
        commands.append(cmd)
        qs.append(q)
        skeleton = robot.skeleton_points(q)
        true_d.append(skeleton_distance(points, skeleton, robot.radii).distance if len(points) else math.inf)
    return ctl, commands, np.array(qs), np.array(true_d)


@pytest.mark.parametrize("lag", [0.0, 0.02])
def test_closed_loop_avoidance_and_return(panda, lag):
    q0 = panda.home
    target = panda.end_effector(q0)
    obstacle = ball(target + np.array([0.18, 0.0, 0.05]))
    t_on, t_off = 0.2, 1.5
    ctl, cmds, qs, true_d = simulate(  # the paper's law (the QP holds stop_distance instead: test_control_qp)
        panda, HoldTask(target), lambda t: obstacle if t_on <= t < t_off else EMPTY, 7.0, lag=lag,
        params=ControlParams(avoidance="forces"),
    )
    times = np.array([c.t for c in cmds])
    states = [c.state for c in cmds]
    assert all(command_is_finite(c) for c in cmds)
    on = (times >= t_on) & (times < t_off)
    d_on = true_d[on]
    initial = d_on[0]
    assert initial < 0.06  # the ball starts deep inside rho, near the hand
    assert d_on.min() >= initial - 0.002  # pushed away at once, never nearer
    assert d_on[-1] > 0.18 and d_on[-1] - initial > 0.12  # substantially further away
    assert compress(states) == ["task", "avoid", "return", "task"]
    assert ctl.avoid_entries == 1
    # Avoid starts with the first frame that sees the ball (no later than one frame).
    first_avoid = times[states.index("avoid")]
    assert t_on <= first_avoid <= t_on + 1.0 / 30.0 + 1e-9
    resumed = max(i for i in range(len(states)) if states[i] != "task") + 1
    errors = np.linalg.norm(np.array([panda.end_effector(q) for q in qs]) - target, axis=1)
    assert errors.max() > 0.1  # it really moved away
    assert times[resumed] < 5.0  # back in time
    assert cmds[resumed].error <= 1e-3
    assert errors[-1] < 1e-3  # return position error within 1 mm
    # The 7-DOF posture came back too (null-space term): no drift.
    assert np.abs(qs[-1] - q0).max() < 0.02


def test_closed_loop_polygon_tracking(panda):
    q0 = panda.home
    center = panda.end_effector(q0)
    period = 8.0
    task = PolygonTask(center, 0.08, 6, [1, 0, 0], period)
    ctl, cmds, qs, _ = simulate(panda, task, lambda t: EMPTY, 1.5 + period)
    states = [c.state for c in cmds]
    assert compress(states) == ["return", "task"]  # goes to vertex 0 first
    start = states.index("task")
    assert cmds[start].task_time == 0.0 and cmds[start].error <= 1e-3
    ee = np.array([panda.end_effector(q) for q in qs])
    # Error w.r.t. the desired point at each step's task time (after the step's motion).
    in_task = [i for i in range(len(cmds)) if states[i] == "task"]
    errors = np.array([np.linalg.norm(ee[i] - task.desired(cmds[i].task_time + DT)) for i in in_task])
    assert cmds[-1].task_time > period  # once round (and more)
    # Paper's Experiment 2: 2.589 mm; here about 1.2 mm (hexagon r = 8 cm, 0.06 m/s).
    assert errors.max() < 3e-3
    assert np.sqrt(np.mean(errors**2)) < 1e-3
    # Every vertex was visited within a few mm.
    for v in task.vertices:
        assert np.min(np.linalg.norm(ee[in_task] - v, axis=1)) < 3e-3


def test_compiled_step_kernels_equal_their_numpy_forms(panda):
    from mjca import _control_kernels as ck
    from mjca.control import limit_joint_velocity

    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(panda.lower, panda.upper)
        _, jacobians, mass = panda.dynamics(q)
        b = rng.normal(size=panda.nq) * 10
        np.testing.assert_allclose(ck.solve_spd(mass, b), np.linalg.solve(mass, b), rtol=1e-9, atol=1e-12)
        j = jacobians[-1]  # the damped pseudo-inverse J^T (J J^T + mu^2 I)^-1, written out
        np.testing.assert_allclose(ck.damped_pinv(j, 0.01**2), j.T @ np.linalg.inv(j @ j.T + 0.01**2 * np.eye(3)),
                                   atol=1e-10)
        qd = rng.normal(size=panda.nq) * 3
        near = np.where(rng.random(panda.nq) < 0.3, panda.upper - rng.uniform(0, 0.15, panda.nq), q)
        vmax = 0.9 * panda.velocity_limits
        for acceleration in (panda.acceleration_limits, np.full(panda.nq, np.inf)):
            np.testing.assert_allclose(
                ck.limit_velocity(qd, near, panda.lower, panda.upper, vmax, acceleration, 0.1, 0.002),
                limit_joint_velocity(qd, near, panda.lower, panda.upper, vmax, 0.1, 0.002, acceleration),
                rtol=0, atol=1e-15,
            )
    assert np.isnan(ck.solve_spd(-np.eye(3), np.ones(3))).all()  # not positive definite


def test_compiled_dynamics_equal_pinocchio_frame_jacobians(panda):
    """skeleton_dynamics on Robot.pinocchio_pass = Robot.dynamics (Pinocchio's own frame
    Jacobians, which test_robot holds to finite differences)."""
    from mjca import _control_kernels as ck

    rng = np.random.default_rng(11)
    for _ in range(50):
        q = rng.uniform(panda.lower, panda.upper)
        skeleton, jac_world, mass_upper = panda.pinocchio_pass(q)
        jacobians, mass = ck.skeleton_dynamics(
            jac_world, skeleton, panda.skeleton_support, panda.pinocchio_order, mass_upper
        )
        want_skeleton, want_jacobians, want_mass = panda.dynamics(q)
        np.testing.assert_array_equal(skeleton, want_skeleton)
        np.testing.assert_allclose(jacobians, want_jacobians, rtol=0, atol=1e-13)
        np.testing.assert_allclose(mass, want_mass, rtol=0, atol=1e-13)
        assert (mass == mass.T).all()


def _core_numpy(p, robot, mass, jacobians, forces, ee, q, qd, qdd_prev, q_posture, target, v_des,
                attract, feedforward, history, h):
    """The step's equations (module docstring of mjca.control) in plain numpy: the oracle of
    the compiled control_core. history: the W-1 older raw accelerations, oldest first."""
    j_ee = jacobians[-1]
    tau_rep = np.einsum("jkn,jk->n", jacobians, forces)
    f_att, qd_ff, qdd_posture, error = np.zeros(3), np.zeros(robot.nq), np.zeros(robot.nq), 0.0
    if attract:
        e = target - ee
        error = np.linalg.norm(e)
        v_ref = v_des if feedforward else np.zeros(3)
        direction = e / error if error > 0 else np.zeros(3)
        f_att = p.v_att * np.tanh(error / p.rho_att) * direction + p.cartesian_damping * (v_ref - j_ee @ qd)
        j_pinv = j_ee.T @ np.linalg.inv(j_ee @ j_ee.T + p.pinv_damping**2 * np.eye(3))
        if feedforward:
            qd_ff = j_pinv @ v_des
        null = np.eye(robot.nq) - j_pinv @ j_ee
        qdd_posture = null @ (p.posture_gain * (q_posture - q))
    tau_att = j_ee.T @ f_att
    qdd_raw = np.linalg.solve(mass, p.inertia_scale * tau_rep + tau_att) + qdd_posture - p.joint_damping * (qd - qd_ff)
    coeffs = scipy.signal.savgol_coeffs(p.savgol_window, p.savgol_order, pos=p.savgol_window - 1, use="dot")
    qdd = coeffs @ np.vstack([history, qdd_raw])
    # per joint: the Panda's own acceleration bound, then its jerk bound (capped by jerk_limit)
    amax, jmax = PANDA_ACCELERATION, np.minimum(PANDA_JERK, p.jerk_limit)
    qdd = np.minimum(np.maximum(qdd, -amax), amax)
    qdd = np.minimum(np.maximum(qdd, qdd_prev - jmax * h), qdd_prev + jmax * h)
    vmax = p.velocity_scale * robot.velocity_limits
    qd_new = np.minimum(np.maximum(qd + qdd * h, -vmax), vmax)
    qd_new = limit_joint_velocity(qd_new, q, robot.lower, robot.upper, vmax, p.position_margin, p.watchdog_timeout,
                                  amax)
    return qd_new, qdd, f_att, tau_att, tau_rep, error, qdd_raw


@pytest.mark.parametrize("attract,feedforward", [(True, True), (True, False), (False, False)])
def test_compiled_control_core_equals_the_numpy_equations(panda, attract, feedforward):
    from mjca import _control_kernels as ck

    rng = np.random.default_rng(5)
    p = ControlParams()
    ctl = Controller(panda, HoldTask(panda.end_effector(panda.home)), p)
    w = p.savgol_window
    coeffs = scipy.signal.savgol_coeffs(w, p.savgol_order, pos=w - 1, use="dot")
    bounds = np.stack([panda.lower, panda.upper, p.velocity_scale * panda.velocity_limits, PANDA_ACCELERATION,
                       np.minimum(PANDA_JERK, p.jerk_limit)])
    np.testing.assert_array_equal(bounds, ctl._bounds[:5])
    np.testing.assert_array_equal(ctl._bounds[5], PANDA_JERK)  # the QP's box: the Panda's own jerk limits
    limited = clipped = 0
    for trial in range(60):
        q = rng.uniform(panda.lower, panda.upper)
        skeleton, jacobians, mass = panda.dynamics(q)
        ee = skeleton[-1]
        forces = rng.normal(size=skeleton.shape) * rng.choice([0.0, 5.0, 60.0])
        qd = rng.normal(size=panda.nq) * rng.choice([0.5, 3.0])
        qdd_prev = rng.uniform(-1.0, 1.0, panda.nq) * PANDA_ACCELERATION  # within the bounds, as the state is
        q_posture = q + rng.normal(size=panda.nq) * 0.1
        target = ee + rng.normal(size=3) * rng.choice([0.0, 1e-9, 0.01, 0.3])
        v_des = rng.normal(size=3) * 0.1
        h = rng.choice([0.002, 0.0021])
        slot = int(rng.integers(w))
        ring = rng.normal(size=(w, panda.nq))
        history = np.array([ring[(slot + 1 + j) % w] for j in range(w - 1)])
        row = np.empty(w)
        row[(slot + 1 + np.arange(w)) % w] = coeffs
        qd_state, qdd_state = qd.copy(), qdd_prev.copy()
        ok, qd_new, qdd, f_att, tau_att, tau_rep, error = ck.control_core(
            mass, jacobians, forces, ee, q, qd_state, qdd_state, q_posture, target, v_des,
            attract, feedforward, ctl._gains, row, ring, slot, bounds, h,
        )
        want = _core_numpy(p, panda, mass, jacobians, forces, ee, q, qd, qdd_prev, q_posture, target, v_des,
                           attract, feedforward, history, h)
        assert ok
        for got, expected in zip((qd_new, qdd, f_att, tau_att, tau_rep), want[:5]):
            np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
        assert error == pytest.approx(want[5], abs=1e-15)
        np.testing.assert_allclose(ring[slot], want[6], rtol=1e-9, atol=1e-9)  # the raw sample went in
        np.testing.assert_array_equal(qd_state, qd_new)  # the state moved on
        np.testing.assert_array_equal(qdd_state, qdd)
        limited += not np.allclose(qd_new, qd + qdd * h)
        clipped += bool(np.isclose(np.abs(qdd), PANDA_ACCELERATION).any())
    assert limited > 0  # some trials reached the velocity or position limits
    assert clipped > 0  # ... and some the acceleration limits
    # A non-finite value anywhere: not ok, and the state is left alone.
    qd_state = np.zeros(panda.nq)
    ok, *_ = ck.control_core(
        mass, jacobians, np.full_like(forces, np.nan), ee, q, qd_state, qdd_state, q_posture, target, v_des,
        attract, feedforward, ctl._gains, row, ring, slot, bounds, 0.002,
    )
    assert not ok and (qd_state == 0).all()


@pytest.mark.parametrize("bad", [np.zeros((1, 3)), np.zeros(4), np.array([np.nan, 0.0, 0.0]), "xyz"])
def test_a_task_giving_a_malformed_point_stops_the_arm(panda, bad):
    class Broken:
        def desired(self, task_time):
            return bad

        def velocity(self, task_time):
            return np.zeros(3)

    ctl = Controller(panda, Broken())
    ctl.update(zero_frame(panda), 0.002)
    for t in (0.002, 0.004):
        command = ctl.step(t, panda.home, t)
        assert command.state == "stopped" and (command.qd == 0).all() and command.reason


def test_a_task_giving_other_array_types_is_followed(panda):
    """Lists, integers, strided views: the same commands as a plain float64 array."""
    target = panda.end_effector(panda.home) + np.array([0.02, -0.01, 0.03])
    variants = [target, target.tolist(), np.ascontiguousarray(np.stack([target, target])[:, ::-1][:, ::-1][0])]
    strided = np.empty(6)
    strided[::2] = target
    variants.append(strided[::2])
    runs = []
    for value in variants:
        task = SimpleNamespace(desired=lambda t, v=value: v, velocity=lambda t: [0, 0, 0])
        ctl = Controller(panda, task)
        ctl.update(zero_frame(panda), 0.002)
        runs.append(np.array([ctl.step(0.002 * (i + 1), panda.home, 0.002 * (i + 1)).qd for i in range(5)]))
    assert np.abs(runs[0]).max() > 0
    for run in runs[1:]:
        np.testing.assert_array_equal(run, runs[0])
