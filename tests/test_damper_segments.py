"""The QP's dampers measure the pipeline's own distance (SPEC 10.1-10.2, 10.5): a damper's
point is the nearest point of its obstacle point's segment (shadow, reach), so that each
damper's distance at the frame's skeleton is the pipeline's, and its normal that distance's
gradient (``escape.obstacle_damper_points`` with ``offsets``, the controller through
``FrameResult.segments``)."""

import numpy as np
import pytest

from mjca import Pipeline, PipelineParams
from mjca._control_kernels import damper_rows
from mjca.camera import CameraIntrinsics
from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.escape import obstacle_damper_points
from mjca.transforms import look_at

# one vertical segment from z = 0.6 down to z = 0.4 at the origin, radius 0.09
SKELETON = np.array([[0.0, 0.0, 0.6], [0.0, 0.0, 0.4]])
RADII = np.array([0.09])


def _capsule_distance(p: np.ndarray) -> np.ndarray:
    """(N,) brute force: the envelope distance of (N, 3) points to the vertical capsule above."""
    z = np.clip(p[:, 2], 0.4, 0.6)
    return np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2 + (p[:, 2] - z) ** 2) - 0.09


def test_a_damper_is_the_nearest_point_of_its_points_segment():
    """A box's far face seen at y = 0.30, its shadows 0.25 m long back towards the segment and
    down: every damper lies on a shadow, at its distance's minimum along it (sampled every
    0.1 mm), and the first is the nearest of all of them."""
    x, z = np.meshgrid(np.linspace(-0.1, 0.1, 11), np.linspace(0.62, 0.70, 5))
    face = np.column_stack([x.ravel(), np.full(x.size, 0.30), z.ravel()])
    ray = np.array([0.0, -0.9, -0.3])
    offsets = np.tile(0.25 * ray / np.linalg.norm(ray), (len(face), 1))
    chosen, segments = obstacle_damper_points(face, SKELETON, RADII, 0.5, 2, 0.05, offsets)
    assert len(chosen) == 2 and (segments == 0).all()
    s = np.linspace(0.0, 1.0, 2501)
    samples = face[:, None] + s[None, :, None] * offsets[:, None]  # (N, S, 3)
    d = _capsule_distance(samples.reshape(-1, 3)).reshape(len(face), len(s))
    best = np.unravel_index(np.argmin(d), d.shape)
    assert np.allclose(chosen[0], samples[best], atol=2e-4)
    got = _capsule_distance(chosen)
    assert got[0] == pytest.approx(d.min(), abs=1e-6)
    # each damper on some shadow, at that shadow's minimum
    for point, value in zip(chosen, got):
        gap = np.linalg.norm(samples - point, axis=2)
        i = int(np.argmin(gap.min(axis=1)))
        assert gap[i].min() < 2e-4 and value == pytest.approx(d[i].min(), abs=1e-6)
    # the seen points alone are farther (the far face): 0.20 m and more
    seen, _ = obstacle_damper_points(face, SKELETON, RADII, 0.5, 2, 0.05)
    assert _capsule_distance(seen).min() > 0.2 > got.max() + 0.05
    # zero offsets: the points themselves
    same, _ = obstacle_damper_points(face, SKELETON, RADII, 0.5, 2, 0.05, np.zeros_like(face))
    assert np.allclose(same, seen)
    with pytest.raises(ValueError, match="offsets"):
        obstacle_damper_points(face, SKELETON, RADII, 0.5, 2, 0.05, offsets[:-1])


def test_the_controllers_dampers_measure_the_pipelines_distance(panda):
    """A pipeline with shadows and reaches (the defaults) on a blob near the forearm: the
    controller's nearest damper, measured by the step's own kernel at the frame's skeleton, is
    the frame's distance, and every damper's distance is at least it."""
    q = panda.home
    skeleton = panda.skeleton_points(q)
    intrinsics = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
    T = look_at(np.array([1.6, 0.3, 1.0]), np.array([0.3, 0.0, 0.4]))
    pipeline = Pipeline(panda, intrinsics, T, PipelineParams(backend="reference"))
    centre = 0.5 * (skeleton[2] + skeleton[3]) + np.array([0.0, 0.22, 0.05])
    blob = centre + 0.03 * np.random.default_rng(4).normal(size=(60, 3))
    frame = pipeline.process_points(blob, q, 0.0)
    assert frame.segments is not None and np.abs(frame.segments[1]).max() > 0.05  # shadows
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams(avoidance="qp"))
    ctl.update(frame, 0.0)
    points, segments = ctl._damper_points, ctl._damper_segments
    assert len(points) >= 1
    jacobians = np.ascontiguousarray(panda.skeleton_jacobians(q))
    _, d = damper_rows(np.ascontiguousarray(points), segments, skeleton, jacobians, panda.radii)
    assert d.min() == pytest.approx(frame.distance.distance, abs=1e-9)
    # the seen points' distances are larger: the shadows came nearer
    seen, seen_segments = obstacle_damper_points(blob, skeleton, panda.radii, 0.45, 4, 0.1)
    _, d_seen = damper_rows(np.ascontiguousarray(seen), seen_segments, skeleton, jacobians, panda.radii)
    assert d_seen.min() > frame.distance.distance + 1e-3
