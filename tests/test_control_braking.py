"""The braking damper (``ControlParams.braking_damper``, SPEC 10.5): a damper row is also active
beyond d_i where its obstacle can be inside d_i within one reaction time and the arm, at its
joints' acceleration limits, could no longer shed the approach before d_s; such a row asks the
approach rate to stay under sqrt(2 a_n (d - d_s)), a_n = |n^T J| a_max. Checked against those
equations recomputed here in numpy from the skeleton's Jacobians."""

from __future__ import annotations

import math

import numpy as np

from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.filters import joint_limits

from control_fixtures import HOME, numpy_damper_rows as _rows, scripted_frame as _frame


def _run(panda, braking: bool, speed: float = 2.5):
    """A blob closing on the forearm at home from 0.7 m at ``speed`` (faster than the forearm,
    at 8 m/s^2 along the normal, can shed within d_i - d_s), seen at 30 Hz; the arm
    integrated exactly. Yields (t, q, command, controller) at every step until 0.25 s."""
    params = ControlParams(avoidance="qp", braking_damper=braking, ssm=False)
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), params)
    skeleton0 = panda.skeleton_points(q)
    target = 0.5 * (skeleton0[1] + skeleton0[2])  # the forearm's middle
    direction = np.array([0.0, 1.0, 0.0])
    blob = 0.03 * np.random.default_rng(3).normal(size=(40, 3))
    dt, period = params.dt, 1.0 / 30.0
    for i in range(int(0.25 / dt)):
        t = i * dt
        if i % int(round(period / dt)) == 0:
            centre = target + direction * (0.7 + panda.radii[1] - speed * t)
            ctl.update(_frame(panda, q, centre + blob, t), t)
        cmd = ctl.step(t, q)
        yield t, q, cmd, ctl
        q = q + cmd.qd * dt


def test_the_braking_damper_holds_its_law_beyond_d_i(panda):
    params = ControlParams(avoidance="qp")
    acceleration = joint_limits(panda, params).acceleration
    beyond = 0
    for t, q, cmd, ctl in _run(panda, braking=True):
        assert np.isfinite(cmd.qd).all()
        if ctl.approach is None:
            continue
        for row, d, v in _rows(panda, ctl, q, t):
            braking = math.sqrt(2.0 * (np.abs(row) @ acceleration) * max(d - params.stop_distance, 0.0))
            if params.influence_distance <= d < params.influence_distance + v * ctl.reaction_time and v > braking:
                # the row's law: the approach rate v - n^T J qd at most sqrt(2 a_n (d - d_s))
                assert row @ cmd.qd >= v - braking - 1e-6 - cmd.slack
                beyond += 1
    assert beyond > 10


def test_without_it_the_arm_waits_for_d_i(panda):
    """The same approach: with the braking damper the arm starts to recede while every damper
    is still beyond d_i; without it, it stands still until one comes within d_i."""
    params = ControlParams(avoidance="qp")
    first = {}
    for braking in (True, False):
        for t, q, cmd, ctl in _run(panda, braking):
            if np.abs(cmd.qd).max() > 1e-6:
                rows = _rows(panda, ctl, q, t)
                first[braking] = min(d for _, d, _ in rows)
                break
    assert first[True] > params.influence_distance
    assert first[False] < params.influence_distance
