"""One definition per formula (issue 15): the formulas both backends use are one function each,
and each is held to an independent statement of it here (numpy or plain Python, written in
the test): eq. (8)'s merge, eq. (6)'s magnitude, the capsule test, the joint permutation."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mjca
from mjca.forces import SQUEEZE_TOLERANCE, joint_forces, merge_forces, repulsion_magnitude


def merge_oracle(f1: np.ndarray, f2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (8) as numpy states it (the reference's former code): the direction of the sum, the
    larger magnitude; one alone where the other is zero; the larger where they cancel."""
    total = f1 + f2
    n1, n2, nt = (np.linalg.norm(f, axis=-1) for f in (f1, f2, total))
    zero1, zero2 = n1 == 0.0, n2 == 0.0
    squeezed = ~zero1 & ~zero2 & (nt < SQUEEZE_TOLERANCE)
    safe = np.where(nt >= SQUEEZE_TOLERANCE, nt, 1.0)
    out = np.where(squeezed[..., None], np.where((n1 >= n2)[..., None], f1, f2),
                   total / safe[..., None] * np.maximum(n1, n2)[..., None])
    out = np.where(zero1[..., None], f2, out)
    out = np.where((zero2 & ~zero1)[..., None], f1, out)
    return out, squeezed


def test_merge_forces_is_eq8_bit_for_bit(rng):
    f1 = rng.normal(0.0, 10.0, (200, 3))
    f2 = rng.normal(0.0, 10.0, (200, 3))
    f1[:20] = 0.0  # one contribution zero, then the other, then both
    f2[10:30] = 0.0
    f2[40:60] = -f1[40:60]  # cancelling: squeezed
    f2[60:70] = -f1[60:70] * (1.0 + 1e-17)
    got, squeezed = merge_forces(f1, f2)
    want, want_squeezed = merge_oracle(f1, f2)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(squeezed, want_squeezed)
    assert squeezed[40:60].all() and not squeezed[70:].any()
    # any (..., 3) shape; a single pair's flag is a numpy bool
    got, squeezed = merge_forces(f1.reshape(4, 50, 3), f2.reshape(4, 50, 3))
    np.testing.assert_array_equal(got, want.reshape(4, 50, 3))
    assert squeezed.shape == (4, 50)
    force, flag = merge_forces(f1[45], f2[45])
    assert isinstance(flag, np.bool_) and flag and force.shape == (3,)


def test_the_pipelines_merge_is_merge_forces(rng):
    """The forces at the inner joints are merge_forces of the segments' contributions."""
    skeleton = np.cumsum(rng.normal(0.0, 0.15, (8, 3)), axis=0)
    radii = np.full(7, 0.06)
    points = skeleton[rng.integers(0, 8, 300)] + rng.normal(0.0, 0.15, (300, 3))
    for mode in ("all", "nearest"):
        result = joint_forces(points, skeleton, radii, mode=mode)
        merged, squeezed = merge_forces(result.segment_forces[:-1, 1], result.segment_forces[1:, 0])
        np.testing.assert_array_equal(result.forces[1:-1], merged)
        np.testing.assert_array_equal(result.squeezed[1:-1], squeezed)
        assert np.abs(result.forces).sum() > 0


def test_repulsion_magnitude_is_the_forces_magnitude(rng):
    d = np.concatenate([rng.uniform(-0.1, 0.4, 500), [0.0, 0.15, 0.3, np.nextafter(0.3, 0.0), -np.inf, np.inf]])
    oracle = [0.0 if x >= 0.3 else 60.0 / (1.0 + math.exp(min((2.0 * x / 0.3 - 1.0) * 6.0, 700.0))) for x in d]
    np.testing.assert_array_equal(repulsion_magnitude(d), oracle)
    # the forces of one point per segment: |F_A| + |F_B| = v(d_e) of that point (eq. (7))
    skeleton = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.4], [0.3, 0.0, 0.6]])
    point = np.array([[0.12, 0.05, 0.2]])
    result = joint_forces(point, skeleton, np.array([0.05, 0.05]))
    v = repulsion_magnitude(result.nearest_distance)
    total = np.linalg.norm(result.segment_forces, axis=2).sum(axis=1)
    np.testing.assert_allclose(total, v, rtol=1e-14, atol=0)


def capsule_oracle(points: np.ndarray, skeleton: np.ndarray, radii: np.ndarray, padding: float) -> np.ndarray:
    """SPEC 3's capsule test, numpy: |O - P| - R_k <= padding for some segment k."""
    a, b = skeleton[:-1], skeleton[1:]
    ab = b - a
    length_sq = (ab * ab).sum(axis=1)
    sigma = np.where(length_sq > 0, ((points[:, None] - a) * ab).sum(axis=2) / np.where(length_sq > 0, length_sq, 1.0),
                     0.0)
    closest = a + np.clip(sigma, 0.0, 1.0)[..., None] * ab
    return (np.linalg.norm(points[:, None] - closest, axis=2) - radii <= padding).any(axis=1)


def test_the_self_filters_capsule_test_is_spec3(panda, rng):
    q = panda.home
    skeleton = panda.skeleton_points(q)
    points = skeleton[rng.integers(0, len(skeleton), 600)] + rng.normal(0.0, 0.12, (600, 3))
    meshes = mjca.SelfFilter(panda).robot_mask(points, q)
    capsules = mjca.SelfFilter(panda, capsules=True).robot_mask(points, q)
    oracle = capsule_oracle(points, skeleton, panda.radii, panda.padding)
    assert oracle.sum() > 50 and (~oracle).sum() > 50
    np.testing.assert_array_equal(capsules, meshes | oracle)
    # a zero-length segment is a sphere around its point
    from mjca._kernels.skeleton import capsule_mask

    dots = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    inside = np.zeros(len(points), dtype=bool)
    capsule_mask(points, dots, np.array([0.3]), 0.05, inside)
    np.testing.assert_array_equal(inside, np.linalg.norm(points, axis=1) <= 0.35)


def test_pinocchio_q_is_the_joint_name_mapping(panda, rng):
    q = rng.uniform(-1.0, 1.0, panda.nq)
    out = panda.pinocchio_q(q)
    model = panda.model
    for i, name in enumerate(panda.joint_names):
        assert out[model.joints[model.getJointId(name)].idx_q] == q[i]
    buffer = np.empty(panda.nq)
    assert panda.pinocchio_q(q, buffer) is buffer
    np.testing.assert_array_equal(buffer, out)


@pytest.mark.parametrize("backend", ["fast", "reference"])
def test_both_backends_report_the_same_keys_in_the_same_order(panda, backend):
    intrinsics = mjca.CameraIntrinsics(64, 48, 45.7, 45.7, 31.5, 23.5)
    T = mjca.look_at((1.8, 0.0, 0.9), (0.4, 0.0, 0.4))
    result = mjca.Pipeline(panda, intrinsics, T, mjca.PipelineParams(backend=backend)).process(
        np.full((48, 64), 1500, np.uint16), panda.home)
    assert list(result.timings) == ["flying_pixels", "deproject", "crop", "voxel", "outliers", "self_filter",
                                    "isolated", "total", "hold", "distance", "forces"]
    assert list(result.counts) == ["valid", "flying_pixels", "crop", "voxel", "outliers", "self_filter",
                                   "robot_removed", "isolated", "held"]
    assert result.counts["crop"] > 100
