"""The QP escape's box holds the robot's own jerk limits (``ControlParams.qp_jerk``): the box
kernel against the limits written out, and a closed-loop pincer whose escape reversed joints'
accelerations in one step without it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjca import _control_kernels as kernels
from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.filters import qp_jerk_limits

from control_fixtures import HOME, scripted_frame
from test_control_fast_escape import _blobs
from test_control_limits import PANDA_ACCELERATION, PANDA_JERK

H = 0.002


def _box_written_out(q, qd_prev, qdd_prev, lower, upper, vmax, acceleration, jerk, margin, hold_time, h):
    """The box as the docstrings state it, in numpy: the position limits' speeds (ramped over
    ``margin``, and no farther than the limit in ``hold_time``), the acceleration's reach of the
    last command, that reach within jerk h of the last acceleration (the acceleration box where
    the last acceleration lies beyond it), and the limits' own speed, clamped, where the two
    do not meet."""
    up, down = np.maximum(upper - q, 0.0), np.maximum(q - lower, 0.0)
    hi_v = np.minimum(np.minimum(vmax * np.minimum(up / margin, 1.0), up / hold_time), vmax)
    lo_v = -np.minimum(np.minimum(vmax * np.minimum(down / margin, 1.0), down / hold_time), vmax)
    acc_lo = np.maximum(-acceleration, qdd_prev - jerk * h)
    acc_hi = np.minimum(acceleration, qdd_prev + jerk * h)
    beyond = acc_lo > acc_hi
    acc_lo, acc_hi = np.where(beyond, -acceleration, acc_lo), np.where(beyond, acceleration, acc_hi)
    low, high = np.maximum(lo_v, qd_prev + acc_lo * h), np.minimum(hi_v, qd_prev + acc_hi * h)
    apart = low > high
    held = np.clip(qd_prev, lo_v, hi_v)
    return np.where(apart, held, low), np.where(apart, held, high)


def test_the_jerk_box_is_the_limits_written_out(panda):
    rng = np.random.default_rng(7)
    vmax = 0.9 * panda.velocity_limits
    checked_jerk = checked_beyond = 0
    for _ in range(400):
        q = rng.uniform(panda.lower - 0.05, panda.upper + 0.05)
        qd_prev = rng.uniform(-1.2, 1.2, 7) * vmax
        qdd_prev = rng.uniform(-1.3, 1.3, 7) * PANDA_ACCELERATION
        lo, hi = kernels.jerk_velocity_box(q, qd_prev, qdd_prev, panda.lower, panda.upper, vmax, PANDA_ACCELERATION,
                                           PANDA_JERK, 0.1, 0.1, H)
        want = _box_written_out(q, qd_prev, qdd_prev, panda.lower, panda.upper, vmax, PANDA_ACCELERATION, PANDA_JERK,
                                0.1, 0.1, H)
        np.testing.assert_allclose(lo, want[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(hi, want[1], rtol=0, atol=1e-15)
        assert (lo <= hi).all()
        # where the limits leave room, every velocity of the box is within the jerk limit of the
        # last acceleration, and the box is narrower than the acceleration's alone
        plain = kernels.velocity_box(q, qd_prev, panda.lower, panda.upper, vmax, PANDA_ACCELERATION, 0.1, 0.1, H)
        inside = (np.abs(qdd_prev) <= PANDA_ACCELERATION) & (hi > lo)
        for edge in (lo, hi):
            jerk = ((edge - qd_prev) / H - qdd_prev) / H
            assert (np.abs(jerk[inside]) <= PANDA_JERK[inside] * (1 + 1e-9)).all()
        checked_jerk += int(((hi - lo) < (plain[1] - plain[0]) - 1e-12).sum())
        checked_beyond += int((np.abs(qdd_prev) > PANDA_ACCELERATION).sum())
    assert checked_jerk > 500 and checked_beyond > 200


def test_an_infinite_jerk_limit_is_the_acceleration_box_bit_for_bit(panda):
    rng = np.random.default_rng(8)
    vmax = 0.9 * panda.velocity_limits
    for _ in range(200):
        q = rng.uniform(panda.lower - 0.05, panda.upper + 0.05)
        qd_prev = rng.uniform(-1.2, 1.2, 7) * vmax
        qdd_prev = rng.uniform(-3.0, 3.0, 7) * PANDA_ACCELERATION
        got = kernels.jerk_velocity_box(q, qd_prev, qdd_prev, panda.lower, panda.upper, vmax, PANDA_ACCELERATION,
                                        np.full(7, math.inf), 0.1, 0.1, H)
        plain = kernels.velocity_box(q, qd_prev, panda.lower, panda.upper, vmax, PANDA_ACCELERATION, 0.1, 0.1, H)
        np.testing.assert_array_equal(got[0], plain[0])
        np.testing.assert_array_equal(got[1], plain[1])


def test_the_qp_jerk_limits_are_the_robots_own(panda):
    np.testing.assert_array_equal(qp_jerk_limits(panda), PANDA_JERK)
    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp"))
    np.testing.assert_array_equal(ctl._bounds[5], PANDA_JERK)
    off = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp", qp_jerk=False))
    assert off._bounds.shape[0] == 5


def _pincer_jerks(panda, **settings):
    """The largest |jerk| / the Panda's limit over the avoid steps of ``test_control_fast_escape``'s
    pincer on the forearm (closed loop, 2 ms steps), and the avoid steps' count. 350 steps:
    from step 372 joint 4 nears its lower limit fast, and the box's position limit (no farther
    than the limit in ``hold_time``) then brakes it beyond its acceleration limit, with either
    box: not this test's subject."""
    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp", **settings))
    q, t, stamp = HOME.copy(), 0.0, None
    commands, states = [], []
    for _ in range(350):
        if stamp is None or t - stamp >= 1.0 / 30.0 - 1e-9:
            stamp = t
            ctl.update(scripted_frame(panda, q, _blobs(panda, t), t), t)
        c = ctl.step(t, q)
        assert np.isfinite(c.qd).all()
        commands.append(c.qd.copy())
        states.append(c.state)
        if t >= 0.25:
            q = q + H * c.qd
        t += H
    qd = np.array(commands)
    jerk = np.diff(qd, n=2, axis=0) / H**2
    avoid = np.array([s == "avoid" for s in states])[2:] & np.array([s == "avoid" for s in states])[:-2]
    assert (np.abs(np.diff(qd, axis=0)) / H <= PANDA_ACCELERATION * (1 + 1e-9)).all()
    return float((np.abs(jerk[avoid]) / PANDA_JERK).max()), int(avoid.sum())


@pytest.mark.slow
def test_the_escape_holds_the_robots_jerk_limits_where_it_did_not(panda):
    """The pincer's escape without the bound reverses joints' full accelerations from one 2 ms
    step to the next (jerk up to 2x the Panda's limits: chattering between two active sets);
    with it (the default) no avoid step's command exceeds them."""
    without, steps = _pincer_jerks(panda, qp_jerk=False)
    assert steps > 150 and without > 1.5
    bound, steps = _pincer_jerks(panda)
    assert steps > 150 and bound <= 1.0 + 1e-9
