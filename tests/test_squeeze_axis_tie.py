"""``ControlParams.ssm_axis_tie``: the opening rows of the closing law (``ssm.closing_rows``:
a damper within the tie of the closest must open) also at the robot's axis points tied with
each tied damper's nearest one (``_escape_kernels.axis_tie_rows``; issue 17's ``squeeze``:
the forearm, turning, closed on the true sphere at a point 0.19 of its length from the
damper's nearest one while that one receded). Each against an oracle of its own: the axis
sampled densely, the rows n^T J written out; the compiled step against the Python sequence."""

import numpy as np
import pytest

from mjca._escape_kernels import axis_tie_rows
from mjca.control import ControlParams, Controller, HoldTask
from mjca.errors import InputError

from test_ssm_step_points import _closing_law, _escape_steps, _foot, _frame, _step_point_rows


def _sampled_axis_rows(points, segments, active, distance, skeleton, jacobians, protective, tie, opening, weight,
                       qd_last, at_rest, speeds, reaction, samples=200001):
    """The law by sampling. None where the separation (the smallest d) is at or above S_p at
    rest and an active damper's obstacle moves more than half the tie in a reaction time (the
    speed cap may act there). Else for each tied damper (d - low <= tie, low = min(min d,
    S_p)) the axis points A(s) of its segment with |A(s) - O| <= min_s |A(s) - O| + (tie -
    (d - low)), sampled; at each end of that stretch 5 mm or more from the nearest sample
    whose rate along n (from O to A(s)) under the last command is below the nearest
    sample's, the row weight n^T J(s) and the bound weight x opening."""
    nq = jacobians.shape[2]
    none = np.zeros((0, nq)), np.zeros(0)
    low = distance.min()
    moving = [speeds[segments[j]] for j in active if j < len(points) and np.isfinite(speeds[segments[j]])]
    if not low < at_rest and len(moving) and not max(moving) * reaction <= 0.5 * tie:
        return none
    low = min(low, protective)
    s = np.linspace(0.0, 1.0, samples)
    rows, bounds = [], []
    for r, j in enumerate(active):
        if j >= len(points):
            continue
        spare = tie - (distance[r] - low)
        if spare < 0.0:
            continue
        k = segments[j]
        a, b = skeleton[k], skeleton[k + 1]
        along = a + s[:, None] * (b - a)
        g = np.linalg.norm(along - points[j], axis=1)
        i0 = int(np.argmin(g))
        inside = np.flatnonzero(g <= g[i0] + spare)
        length = np.linalg.norm(b - a)

        def row(i):
            n = (along[i] - points[j]) / g[i]
            return n @ ((1.0 - s[i]) * jacobians[k] + s[i] * jacobians[k + 1])

        base = row(i0) @ qd_last
        for i in (inside[0], inside[-1]):
            if abs(s[i] - s[i0]) * length < 0.005 or row(i) @ qd_last >= base:
                continue
            rows.append(weight * row(i))
            bounds.append(weight * opening)
    if not rows:
        return none
    return np.array(rows), np.array(bounds)


def test_the_parameter():
    assert ControlParams().ssm_axis_tie is True  # the default since session 10
    assert ControlParams(ssm_axis_tie=True).ssm_axis_tie is True
    with pytest.raises(InputError, match="ssm_axis_tie"):
        ControlParams(ssm_axis_tie=1)


def test_axis_tie_rows_against_a_sampled_axis(panda):
    """Points about the forearm and the hand, some tied with the closest (within the tie),
    some not, one payload damper (skipped): the kernel's rows and bounds are the sampled law's,
    in the dampers' order (the lower end first)."""
    q = panda.home
    skeleton = panda.skeleton_points(q)
    jacobians = panda.skeleton_jacobians(q)
    rng = np.random.default_rng(7)
    points, segments = [], []
    for k, (sigma, gap) in enumerate([(0.5, 0.15), (0.3, 0.155), (0.8, 0.19), (0.1, 0.16)]):
        seg = 1 + k % 2
        a, b = skeleton[seg], skeleton[seg + 1]
        axis = (b - a) / np.linalg.norm(b - a)
        side = np.cross(axis, rng.normal(size=3))
        side /= np.linalg.norm(side)
        points.append(a + sigma * (b - a) + gap * side)
        segments.append(seg)
    points, segments = np.array(points), np.array(segments, dtype=np.int64)
    active = np.array([0, 1, 2, 3, 4], dtype=np.int64)  # 4: a payload's damper (>= m)
    distance = np.array([np.linalg.norm(points[j] - _foot(points[j], skeleton[segments[j]],
                                                          skeleton[segments[j] + 1])) - panda.radii[segments[j]]
                         for j in range(4)] + [0.5])
    protective, tie, opening, weight = 0.3, 0.02, 0.01, 100.0
    radii = np.asarray(panda.radii, dtype=float)
    rows, bounds = np.zeros((20, panda.nq)), np.zeros(20)
    still, moving = np.zeros(len(radii)), np.full(len(radii), 0.5)
    counts = []
    for qd_last in (rng.normal(size=panda.nq), rng.normal(size=panda.nq), np.zeros(panda.nq)):
        for at_rest, speeds in ((1.0, moving), (0.0, still), (0.0, moving), (0.0, np.zeros(0))):
            n = axis_tie_rows(points, segments, active, distance, skeleton, jacobians, radii, protective, tie,
                              opening, weight, qd_last, at_rest, speeds, 0.1, rows, bounds, 20)
            want_rows, want_bounds = _sampled_axis_rows(
                points, segments, active, distance, skeleton, jacobians, protective, tie, opening, weight, qd_last,
                at_rest, speeds if len(speeds) else np.full(len(radii), np.nan), 0.1)
            assert n == len(want_bounds)
            np.testing.assert_allclose(bounds[:n], want_bounds)
            np.testing.assert_allclose(rows[:n], want_rows, atol=2e-3 * weight)
            counts.append(n)
    # below S_p at rest or the obstacles still: some rows (at most both ends of the two tied
    # dampers); above it with an obstacle moving: none; a still arm: none (no end turns closer)
    assert max(counts) >= 2 and max(counts) <= 4 and counts[2] == 0 and counts[-4:] == [0, 0, 0, 0]
    # no room: none written
    assert axis_tie_rows(points, segments, active, distance, skeleton, jacobians, radii, protective, tie, opening,
                         weight, np.ones(panda.nq), 0.2, still, 0.1, rows, bounds, 0) == 0


def test_the_closing_rows_end_with_the_tied_axis_rows(panda):
    """``tests/test_ssm_step_points.py``'s steps towards the blob, the arm moved since the
    frame, with ``ssm_axis_tie``: at every escape step the rows after the dampers' and the
    floor's are the closing law of the step points' rows (the brute-force pair's), then the
    sampled axis law at the step points (some at least); without the option the closing rows
    alone."""
    q0 = panda.home
    frame, _, _ = _frame(panda, q0)
    target = panda.end_effector(q0) + np.array([0.3, 0.0, 0.0])
    checked = {}
    for on in (True, False):
        ctl = Controller(panda, HoldTask(target), ControlParams(avoidance="qp", ssm_axis_tie=on))
        calls = _escape_steps(panda, ctl, frame, q0)
        assert calls
        segments = ctl._damper_segments
        closing = ctl._closing_vector
        count = 0
        for q_step, qd_last, c, n_floor, n_closing, active, d_aged, a_rows, b_rows, values in calls:
            a_orc, d_orc, obstacles, skeleton, jacobians = _step_point_rows(panda, ctl, q_step, active, d_aged)
            rows, bounds = _closing_law(a_orc, d_orc, values[4], *closing[1:7])
            if on:
                at_rest = values[4] - values[1] * values[2] - values[6] - values[3]
                speeds = ctl._escape_speeds if len(ctl._escape_speeds) else np.full(len(panda.radii), np.nan)
                tie_rows, tie_bounds = _sampled_axis_rows(obstacles, segments, active, d_orc, skeleton, jacobians,
                                                          values[4], closing[4], closing[3], closing[6], qd_last,
                                                          at_rest, speeds, values[11])
                rows, bounds = np.vstack([rows, tie_rows]), np.concatenate([bounds, tie_bounds])
            m = c + n_floor
            assert n_closing == len(bounds)
            np.testing.assert_allclose(b_rows[m:m + n_closing], bounds, atol=1e-3 * max(1.0, closing[5]))
            np.testing.assert_allclose(a_rows[m:m + n_closing], rows, atol=3e-3 * max(1.0, np.abs(rows).max()))
            count += len(tie_bounds) if on else 0
        checked[on] = count
    assert checked[True] > 0


def test_compiled_escape_with_the_axis_rows_is_the_python_sequence(panda, monkeypatch):
    """``tests/test_control_fast_escape.py``'s closed loop of a sphere and a board closing on
    the forearm (S_p grown by a fast person) with ``ssm_axis_tie``: the compiled step's
    commands (``_separation_kernels.qp_step_state``) are the Python sequence's (``_fast_escape =
    False``) bit for bit at every step where no proxsuite solve ran, to 1e-12 at the others;
    the axis rows are written at most steps and the compiled sequence answers at some."""
    from control_fixtures import HOME, lockstep
    from test_control_fast_escape import _count_proxsuite, _sphere_and_board, _spy_module

    calls = _count_proxsuite(monkeypatch)
    # (``qp_jerk`` off: this scene was laid out for the compiled sequence to answer without the
    # jerk bound; ``test_control_fast_escape`` holds the two paths together with it)
    params = ControlParams(avoidance="qp", human_speed=4.0, ssm_axis_tie=True, qp_jerk=False)
    fast = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow._fast_escape = False
    kernel = fast._separation_kernels.qp_step_state
    seen = {"compiled": 0, "exact": 0, "axis_rows": 0}

    def spy(*args):
        out = kernel(*args)
        seen["compiled"] += out[12] == 1
        return out

    fast._separation_kernels = _spy_module(fast._separation_kernels, spy)
    escape = slow._escape

    def counted(*args, **kw):  # the Python sequence's rows after the closing law's: the axis rows
        skeleton, jacobians, c, n_floor = args[3], args[4], args[7], args[8]
        n_closing = args[10] if len(args) > 10 else kw.get("n_closing", 0)
        if c:
            a_monitor, d_monitor, _ = slow._step_monitor_rows(slow._a_rows[:c], c, skeleton, jacobians)
            _, bounds = _closing_law(a_monitor, d_monitor, slow._ssm_values[4], *slow._closing_vector[1:7])
            assert n_closing >= len(bounds)
            seen["axis_rows"] += n_closing > len(bounds)
        return escape(*args, **kw)

    slow._escape = counted
    steps = 250
    seen["exact"] = lockstep(panda, fast, slow, _sphere_and_board, steps, calls)
    # (the axis rows at most steps; the certificate holds less often with them: more proxsuite
    # solves, so fewer steps answered by the compiled sequence than with the defaults)
    assert seen["compiled"] >= 5 and seen["exact"] > steps // 3 and seen["axis_rows"] > steps // 2
