"""``ControlParams.ssm_points = "step"``: the QP's damper rows keep the frame's held points
(``damper_distance = "pipeline"``) while the speed and separation monitoring (the closing rows,
the rows ahead, the speed cap's test and its cones) reads each damper's point re-found on its
obstacle segment at the step's skeleton (``QPEscape._step_monitor_rows``). Each against an
oracle of its own: the closest pair of two segments by dense sampling, the rows n^T J_P
written out, the closing rows' law in numpy."""

from types import SimpleNamespace

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask
from mjca.distance import skeleton_distance
from mjca.errors import InputError


def _brute_pair(o, e, a, b, samples=20001):
    """The closest pair of segments O -> O + e and A -> B: the obstacle segment sampled
    densely, each sample's exact foot on A -> B (a point-segment projection), refined once
    around the best sample. Returns (gap, obstacle point, skeleton point)."""
    d = b - a

    def feet(points):
        t = np.clip((points - a) @ d / float(d @ d), 0.0, 1.0)
        p = a + t[:, None] * d
        return np.linalg.norm(points - p, axis=1), p

    s = np.linspace(0.0, 1.0, samples)
    gaps, _ = feet(o + s[:, None] * e)
    i = int(np.argmin(gaps))
    fine = o + np.linspace(s[max(i - 1, 0)], s[min(i + 1, samples - 1)], samples)[:, None] * e
    gaps, p = feet(fine)
    j = int(np.argmin(gaps))
    return float(gaps[j]), fine[j], p[j]


def _foot(point, a, b):
    """The point of segment A -> B nearest ``point``."""
    t = float(np.clip((point - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0))
    return a + t * (b - a)


def _row(obstacle, foot, k, skeleton, jacobians):
    """n^T J_P at the pair: n from the obstacle point to the skeleton point, J_P interpolated
    along segment k at the foot."""
    axis = skeleton[k + 1] - skeleton[k]
    sigma = float(np.clip((foot - skeleton[k]) @ axis / (axis @ axis), 0.0, 1.0))
    n = (foot - obstacle) / np.linalg.norm(foot - obstacle)
    return n @ ((1.0 - sigma) * jacobians[k] + sigma * jacobians[k + 1])


def _frame(panda, q):
    """A blob beside the forearm, each of its points standing for a segment 0.3 m long across
    the forearm along y (``FrameResult``'s segments, as ``Pipeline`` hands them: a reach
    through the padding), centred on the point, so that its nearest point slides along it as
    the first joint turns the arm."""
    skeleton = panda.skeleton_points(q)
    centre = 0.5 * (skeleton[2] + skeleton[3]) + np.array([0.2, 0.0, 0.05])
    blob = centre + 0.03 * np.random.default_rng(4).normal(size=(60, 3))
    starts = blob - np.array([0.0, 0.15, 0.0])
    offsets = np.tile([0.0, 0.3, 0.0], (len(blob), 1))
    distance = skeleton_distance(starts, skeleton, panda.radii, offsets=offsets)
    frame = SimpleNamespace(stamp=0.0, q=q, skeleton=skeleton, obstacles=starts, distance=distance,
                            forces=np.zeros((len(skeleton), 3)), segments=(starts, offsets))
    return frame, starts, offsets


def test_the_parameter():
    assert ControlParams().ssm_points == "step"
    assert ControlParams(ssm_points="step").ssm_points == "step"
    with pytest.raises(InputError, match="ssm_points"):
        ControlParams(ssm_points="seen")


def test_step_monitor_rows_against_a_brute_force_pair(panda):
    """The arm moved since the frame: each active damper's monitoring point is its segment's
    closest pair with the step's skeleton segment (sampled), its row n^T J_P there and its
    distance the QP's (aged) distance less the held point's gap plus the pair's; the QP's
    damper points stay the frame's."""
    q0 = panda.home
    frame, blob, offsets = _frame(panda, q0)
    ctl = Controller(panda, HoldTask(panda.end_effector(q0)), ControlParams(avoidance="qp", ssm_points="step"))
    ctl.update(frame, 0.0)
    held = ctl._damper_points.copy()
    segments = ctl._damper_segments.copy()
    q1 = q0 + np.array([0.15, -0.1, 0.1, 0.12, 0.0, -0.1, 0.0])
    ctl.step(0.002, q1)
    assert np.array_equal(ctl._damper_points, held)  # the QP's rows: the frame's points
    skeleton = np.ascontiguousarray(panda.skeleton_points(q1))
    jacobians = np.ascontiguousarray(panda.skeleton_jacobians(q1))
    radii = panda.radii
    m = len(held)
    assert m >= 2
    # the held points' rows as the QP has them, every damper active, aged by 0.01 m
    a_held = np.array([_row(held[j], _foot(held[j], skeleton[k], skeleton[k + 1]), k, skeleton, jacobians)
                       for j, k in enumerate(segments)])
    gap_held = np.array([np.linalg.norm(held[j] - _foot(held[j], skeleton[k], skeleton[k + 1])) - radii[k]
                         for j, k in enumerate(segments)])
    ctl._distance_rows = gap_held - 0.01
    ctl._active_rows = np.arange(m)
    a_step, d_step, points = ctl._step_monitor_rows(a_held, m, skeleton, jacobians)
    starts, offs, index = ctl._damper_frame
    moved = 0.0
    for j, k in enumerate(segments):
        o, e = starts[index[j]], offs[index[j]]
        gap, obstacle, foot = _brute_pair(o, e, skeleton[k], skeleton[k + 1])
        assert np.linalg.norm(points[j] - obstacle) < 1e-4
        assert d_step[j] == pytest.approx(gap - radii[k] - 0.01, abs=1e-8)
        expect = _row(obstacle, foot, k, skeleton, jacobians)
        np.testing.assert_allclose(a_step[j], expect, atol=2e-3 * max(1.0, np.abs(expect).max()))
        moved = max(moved, float(np.linalg.norm(points[j] - held[j])))
    assert moved > 1e-3  # the points followed the arm along their shadows
    # a payload's damper (an active index past the obstacle points) keeps its row and distance
    a_mixed = np.vstack([a_held[:1], np.full((1, panda.nq), 7.0)])
    ctl._distance_rows = np.array([gap_held[0], 0.123])
    ctl._active_rows = np.array([0, m])
    a_step, d_step, _ = ctl._step_monitor_rows(a_mixed, 2, skeleton, jacobians)
    assert (a_step[1] == 7.0).all() and d_step[1] == 0.123


def test_at_the_frame_pose_the_step_points_are_the_held_ones(panda):
    """At the frame's own skeleton the re-found points are the held points (to rounding), so
    the hybrid's first command is the held mode's."""
    q0 = panda.home
    frame, _, _ = _frame(panda, q0)
    target = panda.end_effector(q0) + np.array([0.2, 0.0, 0.0])
    a = Controller(panda, HoldTask(target), ControlParams(avoidance="qp"))
    b = Controller(panda, HoldTask(target), ControlParams(avoidance="qp", ssm_points="step"))
    for ctl in (a, b):
        ctl.update(frame, 0.0)
    ca, cb = a.step(0.002, q0), b.step(0.002, q0)
    skeleton = np.ascontiguousarray(panda.skeleton_points(q0))
    jacobians = np.ascontiguousarray(panda.skeleton_jacobians(q0))
    _, _, points = b._step_monitor_rows(np.zeros((0, panda.nq)), 0, skeleton, jacobians)
    np.testing.assert_allclose(points, b._damper_points, atol=1e-12)
    assert ca.state == cb.state
    np.testing.assert_allclose(ca.qd, cb.qd, atol=1e-9)


def _closing_law(a, d, protective, band, gain, opening, tie, weight, opening_weight):
    """``ssm.closing_rows``' law in numpy: the dampers within ``band`` of the closest (S_p
    counted as a distance) may close at most at gain x their share of the band past the tie;
    those within ``tie`` must open at ``opening``; each row weighted."""
    low = min(d.min(), protective)
    r = d - low
    near = r < band
    rows = [weight * a[near]]
    bounds = [-weight * gain * np.maximum(r[near] - tie, 0.0) / (band - tie)]
    tied = r <= tie
    rows.append(opening_weight * a[tied])
    bounds.append(np.full(int(tied.sum()), opening_weight * opening))
    return np.vstack(rows), np.concatenate(bounds)


def _escape_steps(panda, ctl, frame, q0, steps=15):
    """The controller's escape steps towards the frame's blob, from q0 moved since the frame,
    through ``_escape`` (the Python sequence, ``_fast_escape = False``), whose buffers hold the
    rows the step's kernel wrote (``_escape_kernels.control_step``): per escape step (q,
    qd_previous, active damper count c, floor rows, closing rows, the active dampers' indices
    and aged distances, the row buffers a and b, the monitor's values)."""
    ctl._fast_escape = False
    calls = []
    escape = ctl._escape

    def spy(t, q, h, skeleton, jacobians, qd_nom, qd_previous, n_obstacle, n_floor, squeezed, n_closing=0,
            *rest, **kw):
        out = escape(t, q, h, skeleton, jacobians, qd_nom, qd_previous, n_obstacle, n_floor, squeezed, n_closing,
                     *rest, **kw)
        calls.append((q.copy(), qd_previous.copy(), n_obstacle, n_floor, n_closing,
                      ctl._active_rows[:n_obstacle].copy(), ctl._distance_rows[:n_obstacle].copy(),
                      ctl._a_rows.copy(), ctl._b_rows.copy(), list(ctl._ssm_values)))
        return out

    ctl._escape = spy
    ctl.update(frame, 0.0)
    q = q0 + np.array([0.1, -0.05, 0.05, 0.1, 0.0, -0.05, 0.0])
    for i in range(1, steps + 1):
        q = q + ctl.step(0.002 * i, q).qd * 0.002
    return calls


def _step_point_rows(panda, ctl, q_step, active, d_aged):
    """The oracle of the step points: each active damper's point re-found on its obstacle
    segment at q_step by brute force (``_brute_pair``), its row (m/rad) and its distance aged
    as the QP's (m); and every held damper point with the active ones replaced (base frame, m)."""
    starts, offs, index = ctl._damper_frame
    held, segments = ctl._damper_points, ctl._damper_segments
    skeleton = panda.skeleton_points(q_step)
    jacobians = panda.skeleton_jacobians(q_step)
    a_orc, d_orc, obstacles = np.empty((len(active), panda.nq)), np.empty(len(active)), held.copy()
    for r, j in enumerate(active):
        k = segments[j]
        gap, obstacle, foot = _brute_pair(starts[index[j]], offs[index[j]], skeleton[k], skeleton[k + 1])
        held_gap = np.linalg.norm(held[j] - _foot(held[j], skeleton[k], skeleton[k + 1]))
        a_orc[r] = _row(obstacle, foot, k, skeleton, jacobians)
        d_orc[r] = d_aged[r] - held_gap + gap
        obstacles[j] = obstacle
    return a_orc, d_orc, obstacles, skeleton, jacobians


def test_the_closing_rows_read_the_step_points(panda):
    """Steps towards the blob with the arm moved since the frame: at every escape step the
    closing rows after the dampers (``_escape``'s buffers) are the closing law of the step
    points' rows and distances (the brute-force pair's), not of the held points'."""
    q0 = panda.home
    frame, blob, offsets = _frame(panda, q0)
    target = panda.end_effector(q0) + np.array([0.3, 0.0, 0.0])
    ctl = Controller(panda, HoldTask(target), ControlParams(avoidance="qp", ssm_points="step"))
    calls = _escape_steps(panda, ctl, frame, q0)
    assert calls
    closing = ctl._closing_vector
    checked, differ = 0, 0.0
    for q_step, _, c, n_floor, _, active, d_aged, a_rows, b_rows, values in calls:
        a_orc, d_orc, _, _, _ = _step_point_rows(panda, ctl, q_step, active, d_aged)
        rows, bounds = _closing_law(a_orc, d_orc, values[4], *closing[1:7])
        m = c + n_floor
        k = len(bounds)
        np.testing.assert_allclose(b_rows[m:m + k], bounds, atol=1e-3 * max(1.0, closing[5]))
        np.testing.assert_allclose(a_rows[m:m + k], rows, atol=3e-3 * max(1.0, np.abs(rows).max()))
        checked += k
        # the held points' rows (the QP's dampers, the buffers' first c) give other closing rows
        held_rows, _ = _closing_law(a_rows[:c], d_aged, values[4], *closing[1:7])
        differ = max(differ, float(np.abs(held_rows[:k] - rows[:len(held_rows[:k])]).max()))
    assert checked > 0 and differ > 1e-2


def test_a_pincer_below_s_p_is_never_closed_on_with_the_step_points(panda):
    """``tests/test_ssm_escape.py``'s pincer (a small object 4 cm from the forearm's envelope, a
    board 6 cm on the other side, still; frames at 30 Hz, q integrated exactly) with the
    monitoring on the step's points: below S_p no command moves the closest robot point toward
    the obstacles faster than 0.01 m/s (the brute-force clearance's rate along the command, by
    finite differences)."""
    from control_fixtures import HOME, scripted_frame, segment_frame

    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams(ssm_points="step"))
    mid, axis, side, up = segment_frame(panda, q)
    r = panda.radii[1]
    grid = np.array([(u, v) for u in np.linspace(-0.15, 0.15, 7) for v in np.linspace(-0.15, 0.15, 7)])
    points = np.vstack([mid + (r + 0.04) * side, mid - (r + 0.06) * side + grid[:, :1] * axis + grid[:, 1:] * up])

    def clearance(qq):
        return skeleton_distance(points, panda.skeleton_points(qq), panda.radii).distance

    checked, worst = 0, -np.inf
    for i in range(200):
        t = i * 0.002
        if i % 16 == 0:
            ctl.update(scripted_frame(panda, q, points, t), t)
        cmd = ctl.step(t, q)
        assert cmd.state == "avoid" and np.isfinite(cmd.qd).all()
        c = clearance(q)
        closing = -(clearance(q + cmd.qd * 1e-6) - c) / 1e-6
        if cmd.protective_separation is not None and c < cmd.protective_separation:
            worst = max(worst, closing)
            checked += 1
        q = q + cmd.qd * 0.002
    assert checked > 150 and worst <= 0.01
    assert clearance(q) >= 0.04 - 1e-3
