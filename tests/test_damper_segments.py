"""The QP's dampers measure the pipeline's own distance (SPEC 10.1-10.2, 10.5): a damper's
point is the nearest point of its obstacle point's segment (shadow, reach), so that each
damper's distance at the frame's skeleton is the pipeline's, and its normal that distance's
gradient (``escape.obstacle_damper_points`` with ``offsets``, the controller through
``FrameResult.segments``)."""

from types import SimpleNamespace

import numpy as np
import pytest

from mjca._control_kernels import damper_rows
from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.escape import obstacle_damper_points
from mjca.distance import shadow_offsets, skeleton_distance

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
    """A frame with shadows (as ``Pipeline`` hands them: ``FrameResult.segments``) of a blob
    near the forearm, seen from the front: the controller's nearest damper, measured by the
    step's own kernel at the frame's skeleton, is the frame's distance (``skeleton_distance``
    of the segments, ``FrameResult.distance_at``'s), and the seen points read farther."""
    q = panda.home
    skeleton = panda.skeleton_points(q)
    centre = 0.5 * (skeleton[2] + skeleton[3]) + np.array([0.25, 0.0, 0.05])
    blob = centre + 0.03 * np.random.default_rng(4).normal(size=(60, 3))
    offsets = shadow_offsets(blob, np.array([1.8, 0.0, 0.9]), 0.10)  # the camera beyond the blob
    distance = skeleton_distance(blob, skeleton, panda.radii, offsets=offsets)
    frame = SimpleNamespace(stamp=0.0, q=q, skeleton=skeleton, obstacles=blob, distance=distance,
                            forces=np.zeros((len(skeleton), 3)), segments=(blob, offsets))
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams(avoidance="qp"))
    ctl.update(frame, 0.0)
    points, segments = ctl._damper_points, ctl._damper_segments
    assert len(points) >= 1
    jacobians = np.ascontiguousarray(panda.skeleton_jacobians(q))
    _, d = damper_rows(np.ascontiguousarray(points), segments, skeleton, jacobians, panda.radii)
    assert d.min() == pytest.approx(distance.distance, abs=1e-9)
    # the seen points' distances are larger: the shadows came nearer
    seen = skeleton_distance(blob, skeleton, panda.radii).distance
    assert seen > distance.distance + 0.02
    # damper_distance = "seen" (before session 7): the seen points themselves
    old = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams(avoidance="qp", damper_distance="seen"))
    old.update(frame, 0.0)
    _, d_old = damper_rows(np.ascontiguousarray(old._damper_points), old._damper_segments, skeleton, jacobians,
                           panda.radii)
    assert d_old.min() == pytest.approx(seen, abs=1e-9)
    with pytest.raises(ValueError, match="damper_distance"):
        ControlParams(damper_distance="hidden")
