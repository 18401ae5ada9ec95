"""Rigid transforms on numpy arrays. ``T_a_b`` (4, 4) maps points in frame b into frame a."""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "check_transform",
    "look_at",
    "make_transform",
    "quaternion_between",
    "quaternion_from_matrix",
    "quaternion_xyzw_to_matrix",
    "transform_points",
]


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


def quaternion_between(a, b) -> np.ndarray:
    """The unit quaternion (x, y, z, w) of the shortest rotation taking direction ``a`` onto ``b``
    ((3,) each, any length).

    A zero (or non-finite) ``b`` gives the identity; ``b`` opposite to ``a`` gives a half turn
    about an axis perpendicular to ``a``. Never NaN. ``ValueError`` for a zero or non-finite ``a``.
    """
    # Called a few times per frame by the writer: scalar arithmetic where numpy's would cost
    # more than the numbers, and numpy's own dot products (BLAS) where a sum has more than two
    # terms, so the results are those of the vector formulation bit for bit
    # (tests/test_transforms_quaternions.py holds it to that).
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"quaternion_between: a and b must be 3-vectors, got shapes {a.shape}, {b.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        na, nb = math.sqrt(a.dot(a)), math.sqrt(b.dot(b))  # np.linalg.norm
    if not (math.isfinite(na) and na > 1e-300):
        raise ValueError(f"quaternion_between: a must be a non-zero finite vector, got {a.tolist()}")
    if not (math.isfinite(nb) and nb > 1e-12 * max(1.0, na)):
        return np.array([0.0, 0.0, 0.0, 1.0])
    a, b = a / na, b / nb
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    q = np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0, 1.0 + float(a @ b)))  # np.cross
    norm = math.sqrt(q.dot(q))
    if norm < 1e-9:  # opposite: a half turn about any axis perpendicular to a
        other = np.eye(3)[int(np.argmin(np.abs(a)))]
        axis = np.cross(a, other)
        return np.append(axis / np.linalg.norm(axis), 0.0)
    return q / norm


def quaternion_from_matrix(rotation) -> np.ndarray:
    """The unit quaternion (x, y, z, w), w >= 0, of a (3, 3) rotation (or the rotation part of a
    (4, 4) transform). Shepperd's method: the largest of the trace and the diagonal terms picks
    the branch, so no division is by a small number.

    The matrix is not checked: one that is no rotation gives a meaningless quaternion, or a
    ``ValueError`` where a divisor is zero or NaN on the way.
    """
    # Scalar arithmetic on Python floats (the writer calls it for every link of every frame);
    # the norm is numpy's dot, as np.linalg.norm forms it.
    m = np.asarray(rotation, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] < 3 or m.shape[1] < 3:
        raise ValueError(f"quaternion_from_matrix: a (3, 3) or (4, 4) matrix is needed, got shape {m.shape}")
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m[:3, :3].tolist()
    trace = m00 + m11 + m22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    else:
        if m00 > m11 and m00 > m22:
            s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        elif m11 > m22:
            s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        else:
            s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        if not s > 0.0:
            raise ValueError(f"quaternion_from_matrix: not a rotation: {m[:3, :3].tolist()}")
        if m00 > m11 and m00 > m22:
            q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
        elif m11 > m22:
            q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
        else:
            q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    v = np.array(q)
    norm = math.sqrt(v.dot(v))
    if not norm > 0.0:
        raise ValueError(f"quaternion_from_matrix: not a rotation: {m[:3, :3].tolist()}")
    v /= norm
    return -v if v[3] < 0 else v
