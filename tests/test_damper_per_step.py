"""A QP damper stands for its obstacle point's segment (shadow, reach): at every control step its
point is that segment's nearest point to the skeleton segment of the step, and its row's
distance and normal are the closest pair's (``_control_kernels.damper_points_at``,
``segment_damper_rows``; the controller through ``step_geometry``)."""

from types import SimpleNamespace

import numpy as np
import pytest

from mjca._control_kernels import damper_rows, segment_damper_rows
from mjca.control import ControlParams, Controller, HoldTask
from mjca.distance import shadow_offsets, skeleton_distance


def _brute_pair(o, e, a, b, samples=4001):
    """The closest pair of segments O -> O + e and A -> B by dense sampling of both (the
    oracle): (distance, the obstacle point, the skeleton point)."""
    s = np.linspace(0.0, 1.0, samples)
    obstacle = o + s[:, None] * e  # (S, 3)
    # per obstacle sample, its exact nearest skeleton point (a point-segment projection), then
    # the best obstacle sample refined by a second, finer pass around it
    def nearest(points):
        d = b - a
        length2 = float(d @ d)
        t = np.clip((points - a) @ d / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(points))
        p = a + t[:, None] * d
        return np.linalg.norm(points - p, axis=1), p

    gaps, _ = nearest(obstacle)
    i = int(np.argmin(gaps))
    lo, hi = s[max(i - 1, 0)], s[min(i + 1, samples - 1)]
    fine = o + np.linspace(lo, hi, samples)[:, None] * e
    gaps, feet = nearest(fine)
    j = int(np.argmin(gaps))
    # both segments sampled (coarser): their minimum agrees with the refined one to a step
    coarse = np.linspace(0.0, 1.0, 601)[:, None]
    both = np.linalg.norm((o + coarse * e)[:, None] - (a + coarse * (b - a))[None], axis=2).min()
    step = (np.linalg.norm(e) + np.linalg.norm(b - a)) / 600
    assert gaps[j] - 1e-12 <= both <= gaps[j] + step
    return float(gaps[j]), fine[j], feet[j]


def _one_segment(a, b, nq=3, seed=0):
    """A skeleton of one segment A -> B with random Jacobians at both ends (m/rad)."""
    skeleton = np.ascontiguousarray(np.array([a, b], dtype=np.float64))
    jacobians = np.ascontiguousarray(np.random.default_rng(seed).normal(size=(2, 3, nq)))
    return skeleton, jacobians


def test_segment_rows_against_a_brute_force_pair():
    """Random obstacle segments against random skeleton segments: the row's distance is the
    sampled minimum (to 1e-4 m) and its normal points from the obstacle's nearest point to
    the skeleton's (n^T of the interpolated Jacobian at that point)."""
    rng = np.random.default_rng(16)
    radius = 0.05
    for trial in range(40):
        a, b = rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.3, 0.3, 3)
        o = rng.uniform(-0.5, 0.5, 3)
        e = rng.normal(size=3) * rng.uniform(0.02, 0.4)
        skeleton, jacobians = _one_segment(a, b, seed=trial)
        rows, d, points = segment_damper_rows(o[None], e[None], np.zeros(1, dtype=np.int64), skeleton, jacobians,
                                              np.array([radius]))
        gap, q_obstacle, p_skeleton = _brute_pair(o, e, a, b)
        assert d[0] == pytest.approx(gap - radius, abs=1e-4)
        # the point lies on the obstacle segment, at the pair's obstacle end
        t = float((points[0] - o) @ e / (e @ e))
        assert -1e-9 <= t <= 1 + 1e-9 and np.linalg.norm(o + t * e - points[0]) < 1e-9
        if gap > 1e-3:
            normal = (p_skeleton - q_obstacle) / gap
            ab = b - a
            sigma = float(np.clip((p_skeleton - a) @ ab / (ab @ ab), 0.0, 1.0))
            expect = normal @ ((1 - sigma) * jacobians[0] + sigma * jacobians[1])
            assert np.allclose(rows[0], expect, atol=2e-3 * max(1.0, np.abs(expect).max()))


def test_degenerate_segments():
    """A zero offset is the point itself (bit for bit the point rows); parallel segments give
    their constant gap; a zero-length skeleton segment measures to its one point."""
    radii = np.array([0.1])
    zero = np.zeros(1, dtype=np.int64)
    skeleton, jacobians = _one_segment([0.0, 0.0, 0.0], [0.0, 0.0, 0.5])
    o = np.array([[0.3, 0.1, 0.2]])
    rows, d, points = segment_damper_rows(o, np.zeros((1, 3)), zero, skeleton, jacobians, radii)
    rows_point, d_point = damper_rows(o, zero, skeleton, jacobians, radii)
    assert (points == o).all() and (rows == rows_point).all() and (d == d_point).all()
    # parallel, overlapping: the gap is the lines' distance, 0.3 m
    rows, d, points = segment_damper_rows(np.array([[0.3, 0.0, -0.2]]), np.array([[0.0, 0.0, 0.4]]), zero,
                                          skeleton, jacobians, radii)
    assert d[0] == pytest.approx(0.3 - 0.1, abs=1e-12)
    assert 0.0 <= points[0, 2] <= 0.2 and points[0, 0] == pytest.approx(0.3)
    # the normal is -x (from the obstacle towards the axis)
    sigma = points[0, 2] / 0.5
    assert np.allclose(rows[0], -((1 - sigma) * jacobians[0, 0] + sigma * jacobians[1, 0]), atol=1e-12)
    # parallel, not overlapping: the nearest ends, (0.3, 0, 0.7) to (0, 0, 0.5)
    _, d, points = segment_damper_rows(np.array([[0.3, 0.0, 0.7]]), np.array([[0.0, 0.0, 0.3]]), zero, skeleton,
                                       jacobians, radii)
    assert d[0] == pytest.approx(np.hypot(0.3, 0.2) - 0.1, abs=1e-12)
    assert np.allclose(points[0], [0.3, 0.0, 0.7])
    # a zero-length skeleton segment (a point at the origin): the obstacle segment's nearest point to it
    point_skeleton, point_jacobians = _one_segment([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    _, d, points = segment_damper_rows(np.array([[0.2, -0.4, 0.1]]), np.array([[0.0, 0.8, 0.0]]), zero,
                                       point_skeleton, point_jacobians, radii)
    assert np.allclose(points[0], [0.2, 0.0, 0.1]) and d[0] == pytest.approx(np.hypot(0.2, 0.1) - 0.1, abs=1e-12)
    # an obstacle segment through the axis: distance -R, a zero row (no direction)
    rows, d, _ = segment_damper_rows(np.array([[-0.2, 0.0, 0.25]]), np.array([[0.4, 0.0, 0.0]]), zero, skeleton,
                                     jacobians, radii)
    assert d[0] == pytest.approx(-0.1, abs=1e-12) and not rows.any()


def _shadow_frame(panda, q):
    """A frame of a blob beside the forearm with shadows away from a camera beyond it
    (``FrameResult.segments``, as ``Pipeline`` hands them)."""
    skeleton = panda.skeleton_points(q)
    centre = 0.5 * (skeleton[2] + skeleton[3]) + np.array([0.22, 0.0, 0.05])
    blob = centre + 0.03 * np.random.default_rng(4).normal(size=(60, 3))
    offsets = shadow_offsets(blob, np.array([1.8, 0.0, 0.9]), 0.15)
    distance = skeleton_distance(blob, skeleton, panda.radii, offsets=offsets)
    return SimpleNamespace(stamp=0.0, q=q, skeleton=skeleton, obstacles=blob, distance=distance,
                           forces=np.zeros((len(skeleton), 3)), segments=(blob, offsets)), blob, offsets


def test_the_controller_moves_each_damper_point_along_its_segment(panda):
    """The arm moved since the frame: at the step, every damper's point is its segment's
    nearest point to the step's skeleton segment (the pipeline's projection of that segment
    at the step's skeleton), and the step's rows (``_escape``'s buffers: the kernel's) are the
    point rows of those points; with ``damper_distance = "seen"`` the points stay the seen
    points, bit for bit."""
    from mjca.distance import project_onto_segments

    q0 = panda.home
    frame, blob, offsets = _shadow_frame(panda, q0)
    ctl = Controller(panda, HoldTask(panda.end_effector(q0)), ControlParams(avoidance="qp", damper_distance="step"))
    ctl.update(frame, 0.0)
    starts, held = ctl._dampers
    assert len(starts) >= 2 and np.abs(held).sum() > 0.0
    q1 = q0 + np.array([0.15, -0.1, 0.1, 0.12, 0.0, -0.1, 0.0])  # the arm moved before this step
    ctl.step(0.002, q1)
    skeleton = panda.skeleton_points(q1)
    projection = project_onto_segments(blob, skeleton, panda.radii, offsets=offsets)
    index = [int(np.flatnonzero((blob == s).all(axis=1))[0]) for s in starts]
    for point, i, k in zip(ctl._damper_points, index, ctl._damper_segments):
        assert np.allclose(point, projection.obstacle[i, k], atol=1e-12)
    jacobians = np.ascontiguousarray(panda.skeleton_jacobians(q1))
    _, d = damper_rows(np.ascontiguousarray(ctl._damper_points), ctl._damper_segments, skeleton, jacobians,
                       panda.radii)
    assert np.allclose(d, projection.envelope_distance[index, ctl._damper_segments], atol=1e-12)
    # "pipeline": the frame's nearest points of the segments, held through the step
    held = Controller(panda, HoldTask(panda.end_effector(q0)), ControlParams(avoidance="qp"))
    held.update(frame, 0.0)
    at_frame = project_onto_segments(blob, frame.skeleton, panda.radii, offsets=offsets)
    held.step(0.002, q1)
    assert np.array_equal(held._damper_points, at_frame.obstacle[index, held._damper_segments])
    # "seen": the seen points, unchanged by the step
    seen = Controller(panda, HoldTask(panda.end_effector(q0)), ControlParams(avoidance="qp", damper_distance="seen"))
    seen.update(frame, 0.0)
    before = seen._damper_points.copy()
    seen.step(0.002, q1)
    assert (seen._damper_points == before).all() and not seen._dampers[1].any()
    assert all((blob == p).all(axis=1).any() for p in before)


def test_kernel_and_python_escape_agree_with_moving_dampers(panda):
    """The same frame and arm motion, the step kernel's answers taken (the default) and every
    escape step solved in Python (``_fast_escape = False``, the reference): the same commands
    (to 1e-12: proxsuite's answer moves by an ulp with memory layout) over 60 steps towards
    the blob, the dampers' points moving along their shadows."""
    q0 = panda.home
    frame, _, _ = _shadow_frame(panda, q0)
    target = panda.end_effector(q0) + np.array([0.25, 0.0, 0.0])
    params = ControlParams(avoidance="qp", damper_distance="step")
    fast, slow = (Controller(panda, HoldTask(target), params) for _ in range(2))
    slow._fast_escape = False
    q, first, dampers = q0.copy(), None, 0
    for ctl in (fast, slow):
        ctl.update(frame, 0.0)
    for i in range(1, 61):
        a, b = fast.step(0.002 * i, q), slow.step(0.002 * i, q)
        assert a.state == b.state and a.dampers == b.dampers
        np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-12)
        assert np.array_equal(fast._damper_points, slow._damper_points)
        first = fast._damper_points.copy() if first is None else first
        dampers += a.dampers
        q = q + b.qd * 0.002
    assert dampers > 0 and np.abs(fast._damper_points - first).max() > 1e-4  # the points followed the arm


def test_normal_cones_of_segments():
    """``ssm.normal_cones`` with the dampers' segments: a damper whose point lies on a shadow
    (none of the seen points) gets the cone of its obstacle's segments within the window (the
    largest angle between its normal and theirs, brute force), where the seen points alone
    gave it none."""
    from mjca.control.ssm import normal_cones
    from mjca.distance import project_onto_segments

    skeleton = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.6]])
    radii = np.array([0.05])
    # a small blob 0.2 m beside the segment, its shadows 0.1 m long towards it and down
    rng = np.random.default_rng(3)
    blob = np.array([0.25, 0.0, 0.3]) + 0.02 * rng.normal(size=(30, 3))
    offsets = np.tile([-0.08, 0.0, -0.06], (30, 1))
    proj = project_onto_segments(blob, skeleton, radii, offsets=offsets)
    i = int(np.argmin(proj.envelope_distance[:, 0]))
    point = proj.obstacle[i, 0][None]
    window = 0.02
    theta = normal_cones(blob, point, np.zeros(1, dtype=np.int64), skeleton, radii, window, 0.05, offsets,
                         np.array([i]))
    # brute force: the normals of every segment within the window of the damper's distance
    d = proj.envelope_distance[:, 0]
    near = d <= d[i] + window
    normals = proj.closest[near, 0] - proj.obstacle[near, 0]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    own = proj.closest[i, 0] - proj.obstacle[i, 0]
    own /= np.linalg.norm(own)
    expect = float(np.arccos(np.clip(normals @ own, -1.0, 1.0)).max())
    assert expect > 0.01 and theta[0] == pytest.approx(expect, abs=1e-9)
    # without the segments the damper's point is none of the seen points: no cone
    assert normal_cones(blob, point, np.zeros(1, dtype=np.int64), skeleton, radii, window, 0.05)[0] == 0.0
