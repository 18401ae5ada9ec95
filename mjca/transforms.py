"""Rigid transforms on numpy arrays. ``T_a_b`` (4, 4) maps points in frame b into frame a."""

from __future__ import annotations

import numpy as np

__all__ = ["transform_points", "look_at", "make_transform", "quaternion_xyzw_to_matrix"]


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation (m)."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """(N, 3) points in frame a from (N, 3) points in frame b (m): p_a = T_a_b @ p_b.

    ``T_a_b``: (4, 4) homogeneous transform. Raises ``ValueError`` for a wrong shape or a
    non-finite value in either.
    """
    T = np.asarray(T_a_b, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        shown = T.tolist() if T.shape == (4, 4) else f"shape {T.shape}"
        raise ValueError(f"T_a_b must be a finite (4, 4) transform, got {shown}")
    points = np.asarray(points_b, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_b must have shape (N, 3), got {points.shape}")
    return points @ T[:3, :3].T + T[:3, 3]


def check_transform(T: np.ndarray, name: str) -> np.ndarray:
    """Validate a (4, 4) rigid transform (orthonormal rotation, last row 0 0 0 1)."""
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4) or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite (4, 4) transform, got {arr.tolist() if arr.size <= 16 else arr.shape}")
    rotation = arr[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
        raise ValueError(f"{name} must have a proper rotation block, got {rotation.tolist()}")
    if not np.allclose(arr[3], [0, 0, 0, 1]):
        raise ValueError(f"{name} must end with the row [0, 0, 0, 1], got {arr[3].tolist()}")
    return arr


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) T_base_camera of an optical camera frame (x right, y down, z forward) at
    ``position`` looking at ``target``, with ``up`` pointing up in the image.

    Args: position, target: (3,) base frame, m. up: (3,) a base-frame direction.

    Raises ``ValueError`` for a non-finite or wrongly shaped argument, and when the viewing
    direction is parallel to ``up`` or zero.
    """
    vectors = {"position": position, "target": target, "up": up}
    for name, value in vectors.items():
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (3,) or not np.isfinite(arr).all():
            raise ValueError(f"look_at: {name} must be 3 finite numbers, got {arr.tolist()}")
    p, t, u = (np.asarray(v, dtype=np.float64) for v in vectors.values())
    forward = t - p
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError(f"look_at: position {p.tolist()} and target {t.tolist()} coincide")
    z = forward / norm
    x = np.cross(z, u)
    if np.linalg.norm(x) < 1e-6:
        raise ValueError(f"look_at: viewing direction {z.tolist()} is parallel to up {u.tolist()}")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), p)


def quaternion_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion given as (x, y, z, w) (ROS order); normalised first."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(q).all() or n < 1e-9:
        raise ValueError(f"quaternion_xyzw must be 4 finite values, not all zero, got {q.tolist()}")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
