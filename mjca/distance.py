"""Point-to-skeleton distance, SPEC section 4 (the paper's eqs. (3)-(4)).

The skeleton is a chain of points J_0 ... J_n in the base frame; segment k runs from J_k to
J_{k+1} and carries an envelope capsule of radius R_k. For an obstacle point O and a segment
A -> B::

    sigma = ((O - A) . (B - A)) / ((B - A) . (B - A))
    P     = A + clamp(sigma, 0, 1) (B - A)
    d_e   = |O - P| - R_k          (negative inside the envelope)

A zero-length segment (A == B) is a sphere of radius R_k around A: sigma is taken as 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "SegmentProjection",
    "DistanceResult",
    "project_onto_segments",
    "skeleton_distance",
    "check_points",
    "check_skeleton",
]


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Validate an (N, 3) array of finite points and return it as float64.

    Raises ``ValueError`` naming ``name`` for a wrong shape or a non-finite value.
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if arr.size and not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name} must be finite; row {bad} is {arr[bad].tolist()}")
    return arr


def check_skeleton(skeleton_points: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a skeleton, (n+1, 3) points in metres, and its (n,) non-negative radii."""
    joints = check_points(skeleton_points, "skeleton_points")
    if joints.shape[0] < 2:
        raise ValueError(f"skeleton_points needs at least 2 points, got {joints.shape[0]}")
    r = np.asarray(radii, dtype=np.float64)
    if r.shape != (joints.shape[0] - 1,):
        raise ValueError(
            f"radii must have shape ({joints.shape[0] - 1},) for {joints.shape[0]} skeleton points, "
            f"got {r.shape}"
        )
    if not np.isfinite(r).all() or (r < 0).any():
        raise ValueError(f"radii must be finite and >= 0, got {r.tolist()}")
    return joints, r


@dataclass(frozen=True)
class SegmentProjection:
    """Every point projected onto every skeleton segment.

    Attributes (N points, n segments):
        sigma: (N, n) position along each segment, clamped to [0, 1].
        closest: (N, n, 3) closest skeleton point P of each segment, base frame, m.
        axis_distance: (N, n) |O - P|, m.
        envelope_distance: (N, n) |O - P| - R_k, m (negative inside the envelope).
    """

    sigma: np.ndarray
    closest: np.ndarray
    axis_distance: np.ndarray
    envelope_distance: np.ndarray


def project_onto_segments(
    points: np.ndarray, skeleton_points: np.ndarray, radii: np.ndarray
) -> SegmentProjection:
    """Project (N, 3) points onto the n segments of an (n+1, 3) skeleton with (n,) radii.

    All inputs in metres, base frame. Inputs are assumed validated (see ``skeleton_distance``).
    """
    a = skeleton_points[:-1]  # (n, 3)
    ab = skeleton_points[1:] - a  # (n, 3)
    length_sq = np.einsum("ij,ij->i", ab, ab)  # (n,)
    ao = points[:, None, :] - a[None, :, :]  # (N, n, 3)
    # A zero-length segment degenerates to its start point; dividing by 1 keeps sigma = 0.
    safe = np.where(length_sq > 0.0, length_sq, 1.0)
    sigma = np.clip(np.einsum("pij,ij->pi", ao, ab) / safe, 0.0, 1.0)
    sigma = np.where(length_sq > 0.0, sigma, 0.0)
    closest = a[None, :, :] + sigma[:, :, None] * ab[None, :, :]
    axis_distance = np.linalg.norm(points[:, None, :] - closest, axis=2)
    return SegmentProjection(sigma, closest, axis_distance, axis_distance - radii[None, :])


@dataclass(frozen=True)
class DistanceResult:
    """The minimum robot-obstacle distance of one frame (SPEC 4).

    Attributes:
        distance: minimum envelope distance d_e over all points and segments, m
            (``inf`` when there are no obstacle points; negative inside an envelope).
        obstacle_point: (3,) O_min, the nearest obstacle point, base frame, or None.
        robot_point: (3,) P, the closest point on the skeleton axis, base frame, or None.
        surface_point: (3,) P_e, the point on the envelope surface towards O_min, or None.
        segment: index k of the nearest segment (J_k -> J_{k+1}), -1 with no points.
        distances: (N,) each point's envelope distance (minimum over segments), m.
    """

    distance: float
    obstacle_point: np.ndarray | None
    robot_point: np.ndarray | None
    surface_point: np.ndarray | None
    segment: int
    distances: np.ndarray


def skeleton_distance(
    points_base: np.ndarray, skeleton_points: np.ndarray, radii: np.ndarray
) -> DistanceResult:
    """Minimum distance between obstacle points and the skeleton's envelope capsules.

    Args:
        points_base: (N, 3) obstacle points, base frame, m.
        skeleton_points: (n+1, 3) skeleton joints J_0 ... J_n, base frame, m.
        radii: (n,) envelope radius R_k of segment k, m.

    Returns:
        A ``DistanceResult``. With N = 0: distance inf, points None, segment -1.
    """
    points = check_points(points_base, "points_base")
    joints, r = check_skeleton(skeleton_points, radii)
    if points.shape[0] == 0:
        return DistanceResult(np.inf, None, None, None, -1, np.empty(0))
    proj = project_onto_segments(points, joints, r)
    per_point_segment = np.argmin(proj.envelope_distance, axis=1)
    distances = np.take_along_axis(proj.envelope_distance, per_point_segment[:, None], 1)[:, 0]
    i = int(np.argmin(distances))
    k = int(per_point_segment[i])
    obstacle = points[i].copy()
    robot_point = proj.closest[i, k].copy()
    offset = obstacle - robot_point
    norm = float(np.linalg.norm(offset))
    if norm > 0.0:
        surface = robot_point + r[k] * offset / norm
    else:
        # The obstacle lies on the axis: any direction is as near; report P itself.
        surface = robot_point.copy()
    return DistanceResult(float(distances[i]), obstacle, robot_point, surface, k, distances)
