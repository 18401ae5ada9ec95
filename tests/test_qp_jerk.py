"""The QP escape's box holds the robot's own jerk limits (``ControlParams.qp_jerk``): the box
kernel against the limits written out, and a closed-loop pincer whose escape reversed joints'
accelerations in one step without it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from mjca import _control_kernels as kernels
from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.filters import joint_limits

from control_fixtures import HOME, scripted_frame
from test_control_fast_escape import _blobs
from test_control_limits import PANDA_ACCELERATION, PANDA_JERK

H = 0.002


def _box_written_out(q, qd_prev, qdd_prev, lower, upper, vmax, acceleration, jerk, margin, hold_time, h):
    """The box as the docstrings state it, in numpy and scipy: the position limits' speeds
    (ramped over ``margin``, and short of the limit when held for ``hold_time``, then braked at
    the acceleration limit), no faster toward a limit than lets the next step's acceleration,
    within jerk h of this one's, come back within that limit's speed there (the root of
    2 qd - qd_prev + j h^2 = -B(s + h qd), by scipy's brentq), the acceleration's reach of the
    last command, that reach within jerk h of the last acceleration (the acceleration box where
    the last acceleration lies beyond it); where the two do not meet, the reach's nearest speed
    if braking at once from it still stops short of the limit, else the limits' own speed.""" 
    up, down = np.maximum(upper - q, 0.0), np.maximum(q - lower, 0.0)

    def stop(s):  # held for hold_time, then braked at the acceleration limit: v T + v^2 / 2a = s
        return acceleration * (np.sqrt(hold_time**2 + 2.0 * s / acceleration) - hold_time)

    def speed(s):
        return np.minimum(np.minimum(vmax * np.minimum(s / margin, 1.0), stop(s)), vmax)

    hi_v, lo_v = speed(up), -speed(down)
    turn = jerk * h * h
    for i in range(len(q)):
        def opening(v, i=i):  # the next step's fastest opening less the lower limit's speed there
            return 2.0 * v - qd_prev[i] + turn[i] + speed(np.maximum(down + h * v, 0.0))[i]

        def closing(v, i=i):
            return 2.0 * v - qd_prev[i] - turn[i] - speed(np.maximum(up - h * v, 0.0))[i]

        if opening(0.0) > 0.0 and opening(lo_v[i]) < 0.0:
            lo_v[i] = scipy.optimize.brentq(opening, lo_v[i], 0.0, xtol=1e-14)
        elif opening(0.0) <= 0.0:
            lo_v[i] = 0.0
        if closing(0.0) < 0.0 and closing(hi_v[i]) > 0.0:
            hi_v[i] = scipy.optimize.brentq(closing, 0.0, hi_v[i], xtol=1e-14)
        elif closing(0.0) >= 0.0:
            hi_v[i] = 0.0
    acc_lo = np.maximum(-acceleration, qdd_prev - jerk * h)
    acc_hi = np.minimum(acceleration, qdd_prev + jerk * h)
    beyond = acc_lo > acc_hi
    acc_lo, acc_hi = np.where(beyond, -acceleration, acc_lo), np.where(beyond, acceleration, acc_hi)
    reach_lo, reach_hi = qd_prev + acc_lo * h, qd_prev + acc_hi * h
    low, high = np.maximum(lo_v, reach_lo), np.minimum(hi_v, reach_hi)
    apart = low > high
    # apart: the reach's nearest speed where braking at once still stops short of the limit
    near = np.where(reach_hi < lo_v, reach_hi, reach_lo)
    stoppable = (near >= -np.minimum(np.sqrt(2 * acceleration * down), vmax)) & (
        near <= np.minimum(np.sqrt(2 * acceleration * up), vmax))
    held = np.where(stoppable, near, np.clip(qd_prev, lo_v, hi_v))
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
        np.testing.assert_allclose(lo, want[0], rtol=0, atol=1e-9)  # (four fixed-point passes against a root)
        np.testing.assert_allclose(hi, want[1], rtol=0, atol=1e-9)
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
    np.testing.assert_array_equal(joint_limits(panda, ControlParams()).hardware_jerk, PANDA_JERK)
    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp"))
    np.testing.assert_array_equal(ctl._bounds[5], PANDA_JERK)
    off = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp", qp_jerk=False))
    assert off._bounds.shape[0] == 5


def _pincer_jerks(panda, **settings):
    """The largest |jerk| / the Panda's limit over the avoid steps of ``test_control_fast_escape``'s
    pincer on the forearm (closed loop, 2 ms steps), and the avoid steps' count. From step
    372 joint 4 nears its lower limit at 1.96 rad/s: the position limit brakes it within its
    acceleration limit (before session 13's braking bound, at up to 19.4 rad/s^2)."""
    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp", **settings))
    q, t, stamp = HOME.copy(), 0.0, None
    commands, states = [], []
    for _ in range(400):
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


@pytest.mark.parametrize("box", ["velocity", "jerk", "limit_velocity"])
def test_a_joint_driven_at_its_limit_brakes_within_its_acceleration(panda, box):
    """Joint 4 driven at its velocity limit toward its lower limit, each step's command the
    fastest the limits allow that way: it stops short of the limit, never braking beyond its
    acceleration limit (the box's speed held for ``hold_time`` then braked at it); with the hold
    alone (s / hold_time, an infinite acceleration in the position bound) the nominal path
    brakes at 1.56x its limit."""
    vmax = 0.9 * panda.velocity_limits
    inf = np.full(7, math.inf)

    def run(position_acceleration):
        q, qd, qdd = HOME.copy(), np.zeros(7), np.zeros(7)
        qd[3] = -vmax[3]
        braking = []
        for _ in range(600):
            if box == "limit_velocity":  # the nominal path: the acceleration limit, then the position clip
                want = np.maximum(qd - PANDA_ACCELERATION * H, -vmax)
                new = kernels.limit_velocity(want, q, panda.lower, panda.upper, vmax, position_acceleration, 0.1, 0.1)
            elif box == "velocity":
                new = kernels.velocity_box(q, qd, panda.lower, panda.upper, vmax, PANDA_ACCELERATION, 0.1, 0.1, H)[0]
            else:
                new = kernels.jerk_velocity_box(q, qd, qdd, panda.lower, panda.upper, vmax, PANDA_ACCELERATION,
                                                PANDA_JERK, 0.1, 0.1, H)[0]
            qdd = (new - qd) / H
            braking.append(qdd[3])
            qd = new
            q = q + H * qd
            assert q[3] >= panda.lower[3]
        assert abs(qd[3]) < 1e-3 and q[3] - panda.lower[3] < 0.01  # stopped at the limit
        return max(braking) / PANDA_ACCELERATION[3]

    assert run(PANDA_ACCELERATION) <= 1.0 + 1e-9
    if box == "limit_velocity":
        assert run(inf) > 1.5


def test_commands_taken_anywhere_in_the_jerk_box_keep_every_limit(panda):
    """Random walks of commands, each anywhere in its step's box (the ends most often, as the
    QP's answers are), pushed toward the joints' limits: no command beyond a velocity,
    acceleration or jerk limit, no joint past a position limit. The box's look-ahead at a
    position limit is what keeps the next box from emptying (``_joint_box``; without it,
    squeeze's noise seeds 3 and 4 took a wrist joint riding its position limit's speed to
    1.25-1.35x its jerk limit)."""
    vmax = 0.9 * panda.velocity_limits
    rng = np.random.default_rng(11)
    worst_jerk = worst_acceleration = 0.0
    for walk in range(40):
        q = rng.uniform(panda.lower + 0.3, panda.upper - 0.3)
        qd, qdd = np.zeros(7), np.zeros(7)
        toward = rng.choice([-1.0, 1.0], 7)
        for step in range(400):
            lo, hi = kernels.jerk_velocity_box(q, qd, qdd, panda.lower, panda.upper, vmax, PANDA_ACCELERATION,
                                               PANDA_JERK, 0.1, 0.1, H)
            pick = rng.random(7)
            new = np.where(pick < 0.4, np.where(toward > 0, hi, lo),
                           np.where(pick < 0.6, np.where(toward > 0, lo, hi), lo + rng.random(7) * (hi - lo)))
            if step % 97 == 0:
                toward = rng.choice([-1.0, 1.0], 7)
            acc = (new - qd) / H
            worst_jerk = max(worst_jerk, float((np.abs(acc - qdd) / H / PANDA_JERK).max()))
            worst_acceleration = max(worst_acceleration, float((np.abs(acc) / PANDA_ACCELERATION).max()))
            assert (np.abs(new) <= vmax * (1 + 1e-12)).all()
            qd, qdd = new, acc
            q = q + H * qd
            assert (q >= panda.lower - 1e-9).all() and (q <= panda.upper + 1e-9).all()
    assert worst_acceleration <= 1.0 + 1e-9
    assert worst_jerk <= 1.0 + 1e-6
