"""The control step's fused kernels (issue 16's benchmark: one compiled call for the geometry and
S_p, one for the command and the escape's rows) against independent statements: the skeleton
against Pinocchio's own forward kinematics, S_p against ``mjca.control.ssm``'s functions on a
damper row recomputed in numpy, ``ssm.closing_rows`` (compiled) against its law in numpy, and a
controller's monitoring against the same functions on Pinocchio's Jacobians."""

from __future__ import annotations

import numpy as np
import pytest
from control_fixtures import HOME, numpy_closing_rows, scripted_frame

from mjca import _control_kernels as ck
from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.ssm import CLOSING_WEIGHT, OPENING_WEIGHT, closing_rows, protective_separation, speed_scale, stopping


def test_compiled_forward_kinematics_is_pinocchios_to_the_bit(panda, rng):
    chain = panda.kinematic_chain
    assert chain is not None  # the Panda's joints all turn about their z axes
    out = np.empty((len(panda.skeleton_frames), 3))
    for _ in range(200):
        q = rng.uniform(panda.lower - 0.5, panda.upper + 0.5)
        ck.chain_points(q, *chain, out)
        np.testing.assert_array_equal(out, panda.skeleton_points(q))


def _numpy_row(skeleton, jacobians, point, k):
    """n^T J at the point of segment k nearest ``point`` (the damper's row, from its equation)."""
    a, b = skeleton[k], skeleton[k + 1]
    sigma = np.clip((point - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    p = a + sigma * (b - a)
    n = (p - point) / np.linalg.norm(p - point)
    return n @ ((1 - sigma) * jacobians[k] + sigma * jacobians[k + 1])


@pytest.mark.parametrize("held", [True, False])
def test_compiled_monitor_equals_the_ssm_functions(panda, rng, held):
    params = ControlParams()
    terms = params.ssm_params()
    deceleration = np.full(panda.nq, 7.5) + rng.uniform(0.0, 5.0, panda.nq)
    for trial in range(20):
        q = rng.uniform(panda.lower, panda.upper)
        skeleton, jacobians, _ = panda.dynamics(q)
        qd = rng.normal(scale=0.5, size=panda.nq)
        k = int(rng.integers(0, len(panda.radii)))
        point = skeleton[k] + rng.normal(scale=0.3, size=3)
        speeds = rng.normal(scale=1.5, size=len(panda.radii))
        speeds[rng.random(len(speeds)) < 0.3] = np.nan
        separation, reaction, voxel = rng.uniform(0.0, 1.0), rng.uniform(0.05, 0.2), 0.02
        numbers = np.array([separation, reaction, terms.human_speed, voxel, terms.perception_uncertainty,
                            terms.position_uncertainty, params.slowdown_margin, params.hysteresis])
        out, row = np.empty(len(ck.SSM_OUT)), np.empty(panda.nq)
        points = point.reshape(1, 3) if held else np.empty((0, 3))
        segments = np.array([k] if held else [], dtype=np.int64)
        measured = speeds if trial % 3 else np.empty(0)
        assert ck.monitor_numbers(points, segments, skeleton, jacobians, panda.radii, qd, deceleration, measured,
                                  numbers, out, row)
        expect_row = _numpy_row(skeleton, jacobians, point, k) if held else np.zeros(panda.nq)
        np.testing.assert_allclose(row, expect_row, rtol=0, atol=1e-12)
        v_r = -float(expect_row @ qd)
        approach = speeds[k] if held and trial % 3 else None
        t_s, b = stopping(qd, deceleration, v_r)
        want = protective_separation(terms, reaction=reaction, stopping_time=t_s, stopping_distance=b, v_r=v_r,
                                     intrusion=voxel, approach_speed=approach)
        got = dict(zip(ck.SSM_OUT, out))
        for name, value in (("robot_speed", v_r), ("human_speed", want.human_speed), ("stopping_time", t_s),
                            ("stopping_distance", b), ("protective_separation", want.protective_separation),
                            ("human", want.human), ("robot", want.robot), ("intrusion", want.intrusion),
                            ("reaction", reaction)):
            assert got[name] == pytest.approx(value, abs=1e-12), name
        s_p = want.protective_separation
        assert got["rate"] == pytest.approx(speed_scale(separation, s_p, params.slowdown_margin), abs=1e-9)
        assert got["below"] == float(separation < s_p)
        assert got["clear"] == float(separation >= s_p + params.hysteresis)


def test_the_closing_rows_are_their_law_restated_in_numpy(rng):
    """ssm.closing_rows (its compiled body, which the QP step's kernel calls too) against the
    law restated in numpy (control_fixtures.numpy_closing_rows), row for row."""
    band, gain, opening, tie = 0.04, 1.0, 0.01, 0.02
    seen_rows = 0
    for _ in range(200):
        m = int(rng.integers(0, 10))
        a = rng.normal(size=(m, 7))
        distance = rng.uniform(0.0, 0.3, m)
        distance[rng.random(m) < 0.3] = distance.min(initial=0.1)  # ties with the closest
        protective = rng.uniform(-0.1, 0.4)
        want_rows, want_bounds = numpy_closing_rows(a, distance, protective, band, gain, opening, tie,
                                                    CLOSING_WEIGHT, OPENING_WEIGHT)
        rows, bounds = closing_rows(a, distance, protective, band, gain, opening, tie)
        assert rows.shape == want_rows.shape
        np.testing.assert_allclose(rows, want_rows, rtol=1e-15, atol=0)
        np.testing.assert_allclose(bounds, want_bounds, rtol=1e-15, atol=1e-18)
        seen_rows += len(bounds)
    assert seen_rows > 200  # first and second rows both occur
    assert closing_rows(np.ones((2, 7)), np.array([0.1, 0.2]), None, band, gain)[0].shape == (0, 7)


def test_a_controllers_monitoring_is_the_ssm_functions_at_its_step(panda):
    """The step's S_p (its fused kernel) from the last command, on Pinocchio's Jacobians."""
    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="forces"))
    points = panda.skeleton_points(HOME)[2] + np.array([[0.25, 0.05, 0.0]])
    ctl.update(scripted_frame(panda, HOME, points, 0.0), 0.0)
    q, t = HOME.copy(), 0.0
    for _ in range(5):
        t += 0.002
        qd_last = ctl._qd.copy()
        command = ctl.step(t, q)
        skeleton, jacobians, _ = panda.dynamics(q)
        k = int(ctl._monitor._segment[0])
        v_r = -float(_numpy_row(skeleton, jacobians, ctl._monitor._point[0], k) @ qd_last)
        t_s, b = stopping(qd_last, ctl.limits.acceleration, v_r)
        want = protective_separation(ctl.params.ssm_params(), reaction=ctl.ssm_reaction_time(), stopping_time=t_s,
                                     stopping_distance=b, v_r=v_r, intrusion=0.02,
                                     approach_speed=float(ctl.approach.speeds[k]))
        got = ctl.monitoring
        assert got.terms.protective_separation == pytest.approx(want.protective_separation, abs=1e-12)
        assert got.robot_speed == pytest.approx(v_r, abs=1e-12)
        assert command.protective_separation == got.terms.protective_separation
        assert got.separation == ctl._distance and got.below == (ctl._distance < want.protective_separation)
        q = q + command.qd * 0.002


def test_fastest_approach_against_numpy():
    """``_control_kernels.fastest_approach``: the largest finite speed of the active obstacle
    dampers' segments (payloads' dampers, indices from n_points on, not counted), -inf where
    none, against numpy's masked max."""
    from mjca._control_kernels import fastest_approach

    rng = np.random.default_rng(5)
    for _ in range(50):
        n_points, n = int(rng.integers(0, 6)), 4
        segments = rng.integers(0, n, size=n_points).astype(np.int64)
        speeds = rng.normal(size=n)
        speeds[rng.uniform(size=n) < 0.3] = np.nan
        active = rng.integers(0, n_points + 3, size=int(rng.integers(0, 5))).astype(np.int64)
        obstacle = active[active < n_points]
        values = speeds[segments[obstacle]] if len(obstacle) else np.empty(0)
        values = values[np.isfinite(values)]
        expected = float(values.max()) if len(values) else -np.inf
        assert fastest_approach(active, segments, speeds, n_points) == expected
