"""Issue 17's "no violation" in the QP escape (mjca.control.ssm.closing_rows): below S_p the
escape closes on no obstacle, even where the dampers trade one side of a pincer for the other."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.ssm import (CONE_ROWS, SSMParams, closing_rows, cone_normals, cone_rows, damper_approach_speeds,
                              normal_cones, opens_separation, predicted_closing_rows, protective_separation,
                              separation_speed_cap, stopping)
from mjca.distance import skeleton_distance

from control_fixtures import HOME, scripted_frame as _frame, segment_frame


def test_closing_rows_by_hand():
    """d = (0.10, 0.105, 0.14, 0.30), S_p 0.2, tie 0.02, band 0.07, gain 1, opening 0.01:
    d_0 = 0.10; r = (0, 0.005, 0.04, 0.20): rows for the first three, bounds 0, 0 and
    -(0.04 - 0.02) / 0.05 = -0.4 m/s, then the opening rows of the two tied ones; weighted."""
    a = np.arange(8.0).reshape(4, 2)
    rows, bounds = closing_rows(a, np.array([0.10, 0.105, 0.14, 0.30]), 0.2, 0.07, 1.0, 0.01, 0.02,
                                weight=100.0, opening_weight=10.0)
    np.testing.assert_allclose(rows, np.vstack([100 * a[:3], 10 * a[:2]]))
    np.testing.assert_allclose(bounds, [0.0, 0.0, -40.0, 0.1, 0.1], atol=1e-12)
    # above S_p the floor is S_p: d_0 = 0.2, only the 0.30 point is farther than the band
    rows, bounds = closing_rows(a, np.array([0.25, 0.26, 0.30, 0.40]), 0.2, 0.07, 1.0, 0.01, 0.02)
    assert len(rows) == 2 and bounds == pytest.approx(100 * -np.array([0.03, 0.04]) / 0.05)
    assert closing_rows(a, np.ones(4), None, 0.07, 1.0)[0].shape == (0, 2)  # ssm off: none


def test_predicted_closing_rows_by_hand():
    """Dampers at d = (0.30, 0.20, 0.24) m, the last one's obstacle approaching at 1 m/s, T =
    0.07 s, S_p 0.27, band 0.07, tie 0.02, gain 1 m/s, weight 100. As they are: the closest
    0.20 (no approach), the third 0.04 farther: -1 x (0.04 - 0.02) / 0.05 = -0.4 m/s allowed,
    the first beyond the band. Predicted: (0.30, 0.20, 0.17): the third is the closest (bound
    0, tighter than -0.4), the second 0.03 farther (-0.2, looser than its 0): one row, the
    third's, 100 a_3 qd >= 0. Without an approach (NaN, receding) none."""
    a = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    d = np.array([0.30, 0.20, 0.24])
    rows, bounds = predicted_closing_rows(a, d, np.array([0.0, 0.0, 1.0]), 0.07, 0.27, 0.07, 1.0, 0.02)
    np.testing.assert_allclose(rows, [[100.0, 100.0]])
    np.testing.assert_allclose(bounds, [0.0], atol=1e-12)
    # the same damper moving slower: predicted 0.225, 0.025 farther than the closest: the band
    # allows 1 x 0.005 / 0.05 = 0.1 m/s, but its obstacle approaches 0.25 m/s faster than the
    # closest's (still): it becomes the closest at that rate by itself, no approach
    rows, bounds = predicted_closing_rows(a, d, np.array([0.0, 0.0, 0.25]), 0.06, 0.27, 0.07, 1.0, 0.02)
    np.testing.assert_allclose(bounds, [0.0], atol=1e-12)
    # the closest's obstacle approaching too (0.2 m/s): predicted 0.188 and 0.225, 0.037 apart,
    # the band's 1 x 0.017 / 0.05 = 0.34 m/s less the 0.05 m/s the third gains on it: 0.29 m/s;
    # as they are (0.20, 0.24) the band's 0.4 less 0.05, 0.35: the prediction's is the tighter
    rows, bounds = predicted_closing_rows(a, d, np.array([0.0, 0.2, 0.25]), 0.06, 0.27, 0.07, 1.0, 0.02)
    np.testing.assert_allclose(rows, [[100.0, 100.0]])
    np.testing.assert_allclose(bounds, [-100.0 * (0.34 - 0.05)])
    # a point beyond the band predicted the closest (0.30 - 2 x 0.07 = 0.16): its only row, no
    # approach; the second, 0.04 farther than it now, keeps its own tighter row
    rows, bounds = predicted_closing_rows(a, d, np.array([2.0, 0.0, 0.0]), 0.07, 0.27, 0.07, 1.0, 0.02)
    np.testing.assert_allclose(rows, [[100.0, 0.0]])
    np.testing.assert_allclose(bounds, [0.0], atol=1e-12)
    for still in (np.array([np.nan, 0.0, -1.0]), np.zeros(3)):
        assert len(predicted_closing_rows(a, d, still, 0.07, 0.27, 0.07, 1.0, 0.02)[1]) == 0


def test_damper_approach_speeds_of_scripted_obstacles():
    """A vertical arm (segments 0-0.3 and 0.3-0.6 m, radius 0.05), a still obstacle point at
    x = 0.25 m and one coming along -x at 1 m/s (from x = -0.30 m), both beside segment 0,
    frames 1/30 s apart, the arm moving 2 cm toward the still one between them (0.6 m/s, were it
    counted): each damper reads its own
    obstacle's speed (0 and 1 m/s exactly: the arm's motion is not counted), filtered (a
    constant speed stays), a point new to a segment has none, and the moving one's speed does
    not leak onto the still one's (the segment's nearest)."""
    radii = np.array([0.05, 0.05])
    dt, v = 1.0 / 30.0, 1.0

    def skeleton(i):
        return np.array([[0.02 * i, 0.0, 0.0], [0.02 * i, 0.0, 0.3], [0.02 * i, 0.0, 0.6]])

    previous = None
    for i in range(3):
        points = np.array([[0.25, 0.0, 0.15], [-0.30 + v * dt * i, 0.0, 0.15], [0.0, 0.3 + 0.05 * i, 0.45]])
        segments = np.array([0, 0, 1]) if i < 2 else np.array([0, 0, 0])
        speeds, distances = damper_approach_speeds(points, segments, skeleton(i), radii, previous,
                                                   dt if previous else 0.0, 0.10, 0.05)
        expected = np.abs(points[:2, 0] - 0.02 * i) - 0.05  # beside segment 0's axis
        np.testing.assert_allclose(distances[:2], expected, atol=1e-12)
        if i == 0:
            assert np.isnan(speeds).all()
        else:
            np.testing.assert_allclose(speeds[:2], [0.0, v], atol=1e-9)
            # the third: segment 1's in frame 1 (moved 5 cm: the same obstacle), segment 0's in
            # frame 2 (no damper of segment 0 near it before): none
            assert (math.isfinite(speeds[2]) and abs(speeds[2]) < 3.0) if i == 1 else np.isnan(speeds[2])
        previous = (points, segments, skeleton(i), distances, speeds)


def test_a_pincer_below_s_p_is_never_closed_on(panda):
    """A small object 4 cm from the forearm's envelope on one side, a board of points 6 cm on
    the other, still (frames at 30 Hz, q integrated exactly): both dampers ask the forearm to
    recede, which no velocity meets. Below S_p no command may move the closest robot point
    toward the obstacles faster than 0.01 m/s (the clearance's rate along the command, by
    finite differences of the brute-force distance); without closing_rows the dampers' slack
    closed on one side at 0.5 m/s."""
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams())
    mid, axis, side, up = segment_frame(panda, q)
    r = panda.radii[1]
    grid = np.array([(u, v) for u in np.linspace(-0.15, 0.15, 7) for v in np.linspace(-0.15, 0.15, 7)])
    board = mid - (r + 0.06) * side + grid[:, :1] * axis + grid[:, 1:] * up
    points = np.vstack([mid + (r + 0.04) * side, board])

    def clearance(qq):
        return skeleton_distance(points, panda.skeleton_points(qq), panda.radii).distance

    dt, delta, checked, worst = 0.002, 1e-6, 0, -np.inf
    for i in range(200):
        t = i * dt
        if i % 16 == 0:
            ctl.update(_frame(panda, q, points, t), t)
        cmd = ctl.step(t, q)
        assert cmd.state == "avoid" and np.isfinite(cmd.qd).all()
        c = clearance(q)
        closing = -(clearance(q + cmd.qd * delta) - c) / delta
        if cmd.protective_separation is not None and c < cmd.protective_separation:
            worst = max(worst, closing)
            checked += 1
        q = q + cmd.qd * dt
    assert checked > 150
    assert worst <= 0.01
    assert clearance(q) >= 0.04 - 1e-3  # and it still does not sink in


def test_separation_speed_cap_by_hand():
    """v_h 1.6 m/s, T_r 0.069 s, C 0.02, Z_d 0.01, Z_r 0.001 m: S_p at rest = 1.6 x 0.069 +
    0.031 = 0.1414 m; at d = 0.18 m, T_max = (0.18 - 0.1414) / 1.6 = 0.024125 s and the cap is
    a_i T_max. A command on the cap's corner (every |qd_i| at it, the closest point still) has,
    by the standard's formula, S_p = d exactly."""
    params = SSMParams()
    a = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    rest = protective_separation(params, reaction=0.069, stopping_time=0.0, stopping_distance=0.0, v_r=0.0,
                                 intrusion=0.02)
    assert rest.protective_separation == pytest.approx(0.1414)
    cap = separation_speed_cap(0.18, rest, a)
    np.testing.assert_allclose(cap, a * (0.18 - 0.1414) / 1.6, rtol=1e-12)
    qd = cap * np.array([1, -1, 1, -1, 1, -1, 1])
    t_s, b = stopping(qd, a, 0.0)
    at_cap = protective_separation(params, reaction=0.069, stopping_time=t_s, stopping_distance=b, v_r=0.0,
                                   intrusion=0.02)
    assert at_cap.protective_separation == pytest.approx(0.18)
    # the terms of a moving arm give the same cap (only S_p at rest counts)
    assert separation_speed_cap(0.18, at_cap, a) == pytest.approx(cap)
    assert separation_speed_cap(0.14, rest, a) is None  # below S_p at rest: no speed is slow enough
    assert separation_speed_cap(math.inf, rest, a) is None


def test_opens_separation_by_hand():
    """d = (0.10, 0.11, 0.20), S_p 0.3, tie 0.02: the first two are tied; rows (1, 0), (0, 1),
    (-1, 0) m/rad. qd = (0.02, 0.01) recedes at 0.02 and 0.01 m/s: opens (at 0.01 m/s); qd =
    (0.02, 0.005) does not (0.005 < 0.01), though the untied third approaches in both."""
    a = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    d = np.array([0.10, 0.11, 0.20])
    assert opens_separation(a, d, 0.3, 0.02, 0.01, np.array([0.02, 0.01]))
    assert not opens_separation(a, d, 0.3, 0.02, 0.01, np.array([0.02, 0.005]))
    # above S_p the floor is S_p: d_0 = 0.3 - nothing within 0.02 of it but none below
    assert opens_separation(a, np.array([0.35, 0.36, 0.50]), 0.3, 0.02, 0.01, np.array([0.0, 0.0]))
    assert opens_separation(np.empty((0, 2)), np.empty(0), 0.3, 0.02, 0.01, np.zeros(2))


def test_opens_separation_along_the_cones():
    """A segment from the origin to (1, 0, 0), J_P = I (3 joints move the point along x, y, z).
    Damper 0: obstacle point (0.5, -0.2, 0), normal (0, 1, 0), row (0, 1, 0), a cone of 45
    degrees: tilt atan(tan 45 / cos 45) = 54.74 degrees, e_1 = n x x = (0, 0, -1), e_2 = n x e_1
    = (-1, 0, 0), so its rows are (0, c, -s), (-s, c, 0), (0, c, s), (s, c, 0), c = 0.5774, s =
    0.8165; damper 1: point (1.3, 0, 0) beyond the end, row (-1, 0, 0), no cone (theta 0);
    damper 2, untied: (0.5, 0.2, 0). qd = (-0.03, 0.02, 0) recedes from both tied at >= 0.02
    m/s (opens without cones) but along (s, c, 0) at 0.0115 - 0.0245 < 0.01; (-0.012, 0.035, 0):
    c 0.035 - s 0.012 = 0.0104 >= 0.01 opens; (-0.012, 0.034, 0): 0.0098 does not."""
    skeleton = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    jacobians = np.stack([np.eye(3), np.eye(3)])
    points = np.array([[0.5, -0.2, 0.0], [1.3, 0.0, 0.0], [0.5, 0.2, 0.0]])
    a = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    d = np.array([0.10, 0.11, 0.20])
    cones = (points, np.zeros(3, dtype=np.int64), skeleton, jacobians, np.radians([45.0, 0.0, 30.0]))
    assert opens_separation(a, d, 0.3, 0.02, 0.01, np.array([-0.03, 0.02, 0.0]))
    assert not opens_separation(a, d, 0.3, 0.02, 0.01, np.array([-0.03, 0.02, 0.0]), cones)
    assert opens_separation(a, d, 0.3, 0.02, 0.01, np.array([-0.012, 0.035, 0.0]), cones)
    assert not opens_separation(a, d, 0.3, 0.02, 0.01, np.array([-0.012, 0.034, 0.0]), cones)
    rows = cone_rows(points[:1], np.zeros(1, dtype=np.int64), skeleton, jacobians, np.radians([45.0]))[0]
    c, s = math.cos(math.atan(math.sqrt(2.0))), math.sin(math.atan(math.sqrt(2.0)))
    np.testing.assert_allclose(rows, [[0, c, -s], [-s, c, 0], [0, c, s], [s, c, 0]], atol=1e-12)


def test_cone_normals_hold_every_direction_of_the_cone(rng):
    """For random normals and half-angles, every velocity that keeps the polygon's rows
    (n_i^T v >= 0) keeps every direction of the round cone (m^T v >= 0, sampled on its rim):
    checked against a brute-force sample of velocities; the rows are unit and tilted by
    atan(tan(theta) / cos(pi / 4))."""
    normal = rng.normal(size=(20, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    theta = rng.uniform(0.0, 1.0, 20)
    rows = cone_normals(normal, theta)
    assert rows.shape == (20, CONE_ROWS, 3)
    np.testing.assert_allclose(np.linalg.norm(rows, axis=2), 1.0, atol=1e-12)
    tilt = np.arccos(np.clip(np.einsum("cki,ci->ck", rows, normal), -1, 1))
    np.testing.assert_allclose(tilt, np.arctan(np.tan(theta) / np.cos(np.pi / CONE_ROWS))[:, None] * np.ones(CONE_ROWS),
                               atol=1e-9)
    v = rng.normal(size=(2000, 3))
    phi = np.linspace(0.0, 2 * np.pi, 90, endpoint=False)
    for n, t, r in zip(normal, theta, rows):
        e1 = np.cross(n, [0.3, -0.5, 0.8])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        rim = np.cos(t) * n + np.sin(t) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        kept = v[(v @ r.T >= 0).all(axis=1)]
        assert len(kept) > 0 and (kept @ rim.T >= -1e-12).all()


def test_normal_cones_by_hand():
    """A segment along x from (0, 0, 0) to (1, 0, 0), radius 0.1; an obstacle of three points
    0.5 above its middle: (0.5, 0, 0.5) (the damper, d = 0.4), (0.55, 0, 0.505) (d 0.405) and
    (0.7, 0, 0.55) (d 0.45), chained 0.1 m apart; another obstacle (0.5, 0, -0.42), far from
    them. Within 0.02 of d = 0.4 the first two: theta = the angle between (0, 0, -1) and the
    second's normal (0, 0, -1) (its axis point is straight below it) = 0. Within 0.06 the third
    too: its normal is (0, 0, -1) as well (a cylinder's normals are all perpendicular to its
    axis), so theta stays 0; the cone counts the other obstacle at no window."""
    skeleton = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    points = np.array([[0.5, 0.0, 0.5], [0.55, 0.0, 0.505], [0.7, 0.0, 0.55], [0.5, 0.0, -0.42]])
    theta = normal_cones(points, points[[0, 3]], np.array([0, 0]), skeleton, np.array([0.1]), 0.06, 0.2)
    np.testing.assert_allclose(theta, [0.0, 0.0], atol=1e-12)
    # beyond the segment's end the axis point is the end: a point at (1.2, 0, 0.4) has normal
    # (-0.2, 0, -0.4) / |.|, 26.57 degrees from (0, 0, -1), d = 0.447 - 0.1 = 0.347; it is
    # chained to the damper through (0.7, 0, 0.55) (d 0.45) and (0.95, 0, 0.5) (d 0.4) with a
    # window of 0.06, not with a window of 0 (the chain is of the points within the window)
    points = np.vstack([points[:3], [[0.95, 0.0, 0.5], [1.2, 0.0, 0.4]]])
    theta = normal_cones(points, points[[0]], np.array([0]), skeleton, np.array([0.1]), 0.06, 0.3)
    assert np.degrees(theta[0]) == pytest.approx(np.degrees(np.arctan2(0.2, 0.4)))
    assert normal_cones(points, points[[0]], np.array([0]), skeleton, np.array([0.1]), 0.0, 0.3) == \
        pytest.approx([0.0])


def _cones_by_loops(points, index, segments, skeleton, radii, window, link):
    """``normal_cones``' definition point by point: the near points (within the largest
    damper distance + window of the skeleton), their chains (points <= link apart, found by a
    flood fill), and per damper the largest angle between its normal and the normals of its
    chain's points within the window of its distance."""
    def closest_on(k, p):
        a, b = skeleton[k], skeleton[k + 1]
        s = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        return a + s * (b - a)

    env = np.array([[np.linalg.norm(p - closest_on(k, p)) - radii[k] for k in range(len(radii))] for p in points])
    d_own = env[index, segments]
    near = [i for i in range(len(points)) if env[i].min() <= d_own.max() + window]
    label = {}
    for start in near:
        if start in label:
            continue
        label[start], todo = start, [start]
        while todo:
            i = todo.pop()
            for j in near:
                if j not in label and np.linalg.norm(points[i] - points[j]) <= link:
                    label[j] = start
                    todo.append(j)
    theta = np.zeros(len(index))
    for j, (i0, k) in enumerate(zip(index, segments)):
        n_j = closest_on(k, points[i0]) - points[i0]
        n_j /= np.linalg.norm(n_j)
        for i in near:
            if label[i] == label[i0] and env[i, k] <= d_own[j] + window:
                n = closest_on(k, points[i]) - points[i]
                theta[j] = max(theta[j], math.acos(min(max(n @ n_j / np.linalg.norm(n), -1.0), 1.0)))
    return theta


def test_normal_cones_against_loops_over_every_point(panda, rng):
    """Random clouds round the Panda's skeleton, dampers on several segments, windows 0-6 cm:
    ``normal_cones`` (vectorised over its dampers) against ``_cones_by_loops``, to the
    rounding of an arccos near 1 (1e-7 rad)."""
    skeleton = panda.skeleton_points(HOME)
    radii = panda.radii
    for trial in range(8):
        points = skeleton[rng.integers(0, len(skeleton), 150)] + rng.normal(scale=0.15, size=(150, 3))
        index = rng.choice(150, size=12, replace=False)
        segments = rng.integers(0, len(radii), 12)
        window = 0.06 * trial / 7
        theta = normal_cones(points, points[index], segments, skeleton, radii, window, 0.05)
        expected = _cones_by_loops(points, index, segments, skeleton, radii, window, 0.05)
        np.testing.assert_allclose(theta, expected, atol=1e-7)
        assert trial == 0 or expected.max() > 0.01  # wide cones among them


def test_a_pincer_seen_from_one_side_is_not_closed_on_below_s_p(panda):
    """A sphere (radius 0.04 m) 0.17 m from the forearm's envelope on one side, seen from above
    (its upper half only: the perceived nearest point and normal are the visible side's), a
    board of points 0.185 m on the other; both within stop_distance (0.20 m), both farther than
    S_p at rest (about 0.13 m). The dampers ask the forearm to recede from both, which no
    velocity meets; their least violation spent the joints' speed, S_p rose above the
    separation with the arm's own speed, and the escape, receding from the visible points,
    closed on the sphere's true surface at 0.02 m/s (6 such steps before the speed cap;
    squeeze's residual). No step may be below S_p with the closest robot point closing on the
    true surfaces (the sphere's exact distance, finite differences) faster than 0.01 m/s
    (``ssm_speed_cap``)."""
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams(ssm_speed_cap=True))
    mid, axis, side, up = segment_frame(panda, q)
    r, radius = panda.radii[1], 0.04
    grid = np.array([(u, v) for u in np.linspace(-0.15, 0.15, 7) for v in np.linspace(-0.15, 0.15, 7)])
    board = mid - (r + 0.185) * side + grid[:, :1] * axis + grid[:, 1:] * up
    centre = mid + (r + 0.17 + radius) * side
    u = np.random.default_rng(0).normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    points = np.vstack([centre + radius * u[u @ up > 0.0], board])

    def clearance(qq):
        skel = panda.skeleton_points(qq)
        return min(skeleton_distance(centre[None], skel, panda.radii).distance - radius,
                   skeleton_distance(board, skel, panda.radii).distance)

    dt, delta, below, violating = 0.002, 1e-6, 0, 0
    for i in range(250):
        t = i * dt
        if i % 16 == 0:
            ctl.update(_frame(panda, q, points, t), t)
        cmd = ctl.step(t, q)
        assert np.isfinite(cmd.qd).all()
        c = clearance(q)
        closing = -(clearance(q + cmd.qd * delta) - c) / delta
        if cmd.protective_separation is not None and c < cmd.protective_separation:
            below += 1
            violating += closing > 0.01
        q = q + cmd.qd * dt
    assert below > 50  # the case is below S_p (the arm's own speed) for a good part
    assert violating == 0
    assert clearance(q) >= 0.17 - 1e-3
