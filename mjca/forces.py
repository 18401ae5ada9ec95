"""Repulsive forces at the skeleton joints, SPEC sections 5-6 (the paper's eqs. (5)-(11)).

An obstacle point O with closest skeleton point P on segment k (SPEC 4) repels the robot with

    F(O) = v(d_e(O)) u(O),   u(O) = (P - O) / |P - O|                      (5)
    v(d) = V_max / (1 + exp((2 d / rho - 1) alpha)),  v(d) = 0 for d >= rho   (6)

so the force points from the obstacle to the robot. Forces act only at the joints J_0 ... J_n
of the skeleton, never at P: a force at P on segment A -> B is split as F_A = (1 - sigma) F and
F_B = sigma F (7). Each segment k has its own dangerous set S_k (points with d_e < rho for that
segment). Its magnitude at A and B is set by the nearest point O_min of S_k alone; the direction
is that of the split forces summed over all of S_k (11), or u(O_min) in the nearest-only mode
(9)-(10). A joint shared by two segments merges their contributions with (8).

Choices where the SPEC is silent (all vectors in the base frame, metres and newtons):

- An obstacle point lying exactly on a segment's axis (|P - O| = 0) has no defined direction.
  Its direction u(O) is taken as the zero vector: it adds nothing to a direction sum, but it
  still counts in S_k and, being the nearest possible point (d_e = -R_k), sets the magnitude.
  In the "all" mode the direction then comes from the other points of S_k; if there are none
  (or in the "nearest" mode with such an O_min) the segment contributes zero force. Nothing is
  NaN. Such a point lies inside the robot's own envelope and is normally removed by the
  self-filter (SPEC 3) before it gets here.
- O_min is the point of S_k with the smallest d_e for segment k, the first index on ties.
- A payload (SPEC 10.3, segment n + p of the projection, ``mjca.distance``) is a segment of
  its own whose S_p, O_min and direction sum are those of eqs. (9)-(11) with sigma = 0: its
  whole contribution acts at one skeleton joint, ``PosedPayloads.joints[p]`` (the carrying
  link's: the forces of SPEC 6 act at the skeleton's joints only, and J_j^T F then moves that
  joint, with the payload, away from the obstacle). It is merged there, after the skeleton's
  own merge, with eq. (8) (``merge_forces``: the direction of the sum, the larger magnitude).
- A contribution counts as "zero" in the merge (8) when its norm is exactly 0 (a segment with
  S_k empty, or sigma_min = 0 at B, or 1 - sigma_min = 0 at A); the general formula gives the
  same result there anyway, so the merge is continuous as one contribution fades out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mjca.distance import NearPairs, SegmentProjection, check_points, check_skeleton, project_onto_segments

__all__ = [
    "DEFAULT_V_MAX",
    "DEFAULT_RHO",
    "DEFAULT_ALPHA",
    "SQUEEZE_TOLERANCE",
    "DIRECTION_TOLERANCE",
    "MODES",
    "repulsion_magnitude",
    "split_force",
    "merge_forces",
    "JointForces",
    "joint_forces",
]

DEFAULT_V_MAX = 60.0
"""V_max of eq. (6), N (the paper's experiments)."""
DEFAULT_RHO = 0.30
"""rho of eq. (6), the dangerous distance threshold, m."""
DEFAULT_ALPHA = 6.0
"""alpha of eq. (6), the shape factor, dimensionless."""
SQUEEZE_TOLERANCE = 1e-9
"""|F1 + F2| below this (N) at a shared joint means the joint is squeezed (SPEC 6)."""
DIRECTION_TOLERANCE = 1e-12
"""A direction sum of eq. (11) with a smaller norm gives a zero contribution (SPEC 6)."""
MODES = ("all", "nearest")
"""Direction modes of ``joint_forces``: all points of S_k (11) or the nearest only (9)-(10)."""

def _check_parameters(v_max: float, rho: float, alpha: float) -> tuple[float, float, float]:
    """Validate the parameters of eq. (6) and return them as floats."""
    values = {}
    for name, value in (("v_max", v_max), ("rho", rho), ("alpha", alpha)):
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a finite number, got {value!r}") from None
        if not math.isfinite(f):
            raise ValueError(f"{name} must be finite, got {value!r}")
        values[name] = f
    if values["v_max"] < 0.0:
        raise ValueError(f"v_max must be >= 0, got {v_max!r}")
    if values["rho"] <= 0.0:
        raise ValueError(f"rho must be > 0, got {rho!r}")
    if values["alpha"] <= 0.0:
        raise ValueError(f"alpha must be > 0, got {alpha!r}")
    return values["v_max"], values["rho"], values["alpha"]


def _magnitude(d: np.ndarray, v_max: float, rho: float, alpha: float) -> np.ndarray:
    """Eq. (6) on an already validated float array (no checks): the compiled formula the
    forces use (``mjca._kernels.forces.repulsion``), element by element."""
    from ._kernels.forces import magnitudes

    flat = np.ascontiguousarray(d, dtype=np.float64).reshape(-1)
    out = np.empty_like(flat)
    magnitudes(flat, float(v_max), float(rho), float(alpha), out)
    return out.reshape(np.shape(d))


def repulsion_magnitude(
    d,
    v_max: float = DEFAULT_V_MAX,
    rho: float = DEFAULT_RHO,
    alpha: float = DEFAULT_ALPHA,
):
    """Magnitude v(d) of the repulsive force, eq. (6).

    v(d) = V_max / (1 + exp((2 d / rho - 1) alpha)) for d < rho, and exactly 0 for d >= rho.
    So v(0) = V_max / (1 + e^-alpha) (about 0.9975 V_max with alpha = 6), v(rho / 2) = V_max / 2,
    and v just below rho is V_max / (1 + e^alpha) (about 0.0025 V_max); the small jump to 0 at
    rho is the paper's. Negative d (inside the envelope) gives values between v(0) and V_max.

    Args:
        d: envelope distance(s) d_e, m; a scalar or an array of any shape. +inf gives 0,
            -inf gives V_max; NaN is rejected.
        v_max: V_max >= 0, N.
        rho: dangerous distance threshold > 0, m.
        alpha: shape factor > 0.

    Returns:
        v with the shape of ``d``, N; a Python float when ``d`` is a scalar.

    Raises:
        ValueError: a parameter out of range or non-finite, or NaN in ``d``.
    """
    v_max, rho, alpha = _check_parameters(v_max, rho, alpha)
    arr = np.asarray(d, dtype=np.float64)
    if np.isnan(arr).any():
        raise ValueError(f"d must not contain NaN, got {np.count_nonzero(np.isnan(arr))} NaN value(s)")
    v = _magnitude(arr, v_max, rho, alpha)
    if arr.ndim == 0:
        return float(v)
    return v


def split_force(force, sigma) -> tuple[np.ndarray, np.ndarray]:
    """Split a force at P on segment A -> B onto the segment's end joints, eq. (7).

    F_A = (1 - sigma) F and F_B = sigma F, i.e. the shares |P - B| / L and |A - P| / L of a
    segment of length L, so F_A + F_B = F.

    Args:
        force: (..., 3) force(s) F at P, base frame, N.
        sigma: (...) position(s) of P along the segment, in [0, 1] (0 at A, 1 at B);
            broadcast against ``force[..., 0]``.

    Returns:
        (F_A, F_B), each (..., 3), base frame, N.

    Raises:
        ValueError: ``force`` not (..., 3) or non-finite, ``sigma`` outside [0, 1] or NaN.
    """
    f = np.asarray(force, dtype=np.float64)
    if f.ndim < 1 or f.shape[-1] != 3:
        raise ValueError(f"force must have shape (..., 3), got {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError("force must be finite")
    s = np.asarray(sigma, dtype=np.float64)
    if np.isnan(s).any() or (s < 0.0).any() or (s > 1.0).any():
        raise ValueError(f"sigma must lie in [0, 1], got {s.tolist()}")
    s = s[..., None]
    return (1.0 - s) * f, s * f


def merge_forces(f_before, f_after) -> tuple[np.ndarray, np.ndarray]:
    """Merge the two contributions at a shared joint, eq. (8).

    F = (F1 + F2) / |F1 + F2| * max(|F1|, |F2|), with F1 from the segment before the joint
    (nearer the base) and F2 from the segment after it. Where one contribution is zero the
    other is kept as it is. Where both are nonzero and |F1 + F2| < 1e-9 N the joint is squeezed
    between obstacles: the contribution of larger magnitude is kept (``f_before`` on a tie)
    and the joint is flagged. The result is never NaN, and |F| = max(|F1|, |F2|) always.

    Args:
        f_before: (..., 3) F1, base frame, N.
        f_after: (..., 3) F2, base frame, N (same shape).

    Returns:
        (force, squeezed): force (..., 3), base frame, N; squeezed (...) bool. For a single
        pair of (3,) vectors, squeezed is a NumPy bool scalar.

    Raises:
        ValueError: shapes differ or are not (..., 3), or non-finite values.
    """
    f1 = np.asarray(f_before, dtype=np.float64)
    f2 = np.asarray(f_after, dtype=np.float64)
    for name, f in (("f_before", f1), ("f_after", f2)):
        if f.ndim < 1 or f.shape[-1] != 3:
            raise ValueError(f"{name} must have shape (..., 3), got {f.shape}")
        if not np.isfinite(f).all():
            raise ValueError(f"{name} must be finite")
    if f1.shape != f2.shape:
        raise ValueError(f"f_before and f_after must have the same shape, got {f1.shape} and {f2.shape}")
    from ._kernels.forces import merge_pairs

    shape = f1.shape
    a = np.ascontiguousarray(f1.reshape(-1, 3))
    b = np.ascontiguousarray(f2.reshape(-1, 3))
    out = np.empty_like(a)
    squeezed = np.empty(a.shape[0], dtype=np.bool_)
    merge_pairs(a, b, SQUEEZE_TOLERANCE, out, squeezed)  # the formula the pipeline's merge runs
    return out.reshape(shape), squeezed.reshape(shape[:-1])[()]


@dataclass(frozen=True)
class JointForces:
    """The repulsive forces of one frame at the skeleton joints (SPEC 6).

    Attributes (n segments, n+1 joints; base frame, N and m; arrays are read-only; with P
    payloads the per-segment arrays have n + P rows, row n + p the payload's, its force at A):
        forces: (n+1, 3) force at each joint J_0 ... J_n after the merge (8), N.
        squeezed: (n+1,) bool, True where a shared joint's contributions cancelled (SPEC 6).
        segment_forces: (n, 2, 3) contribution of segment k at its joints (A = J_k, B = J_{k+1}),
            before the merge, N. Zero for a segment with S_k empty.
        dangerous_counts: (n,) int, number of points in S_k.
        nearest_index: (n,) int, index of O_min of S_k in the input points, -1 when S_k is empty.
        nearest_distance: (n,) d_e(O_min) for segment k, m; inf when S_k is empty.
        nearest_sigma: (n,) sigma(O_min) for segment k; NaN when S_k is empty.
        mode: the direction mode used, "all" or "nearest".
    """

    forces: np.ndarray
    squeezed: np.ndarray
    segment_forces: np.ndarray
    dangerous_counts: np.ndarray
    nearest_index: np.ndarray
    nearest_distance: np.ndarray
    nearest_sigma: np.ndarray
    mode: str

    @property
    def magnitudes(self) -> np.ndarray:
        """(n+1,) |force| at each joint, N."""
        return np.linalg.norm(self.forces, axis=1)


def _read_only(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def joint_forces(
    points_base: np.ndarray,
    skeleton_points: np.ndarray,
    radii: np.ndarray,
    *,
    v_max: float = DEFAULT_V_MAX,
    rho: float = DEFAULT_RHO,
    alpha: float = DEFAULT_ALPHA,
    mode: str = "all",
    payloads=None,
) -> JointForces:
    """Repulsive forces at the skeleton joints from an obstacle cloud, SPEC 6 (eqs. (7)-(11)).

    For each segment k from A = J_k to B = J_{k+1}, S_k is the set of points with
    d_e < rho for that segment (its own P and R_k, whether or not another segment is nearer).
    With O_min the point of S_k of smallest d_e (first index on ties), sigma_min = sigma(O_min)
    and v_min = v(d_e(O_min)) of eq. (6), the segment contributes

        F^k_A = (1 - sigma_min) v_min * s_A / |s_A|,   F^k_B = sigma_min v_min * s_B / |s_B|

    with, in the "all" mode (11), s_A = sum over S_k of (1 - sigma) v u and s_B = sum of
    sigma v u, and in the "nearest" mode (9)-(10), s_A = s_B = u(O_min). Here
    u(O) = (P - O) / |P - O| points from the obstacle to the robot. A sum with |s| < 1e-12 gives
    a zero contribution, so does S_k empty. The magnitudes do not depend on how many points
    S_k holds. A point on the axis (|P - O| = 0) has u = 0 (see the module docstring).
    The end joints J_0 and J_n keep their single contribution; each inner joint merges the
    contributions of its two segments with eq. (8) (``merge_forces``).

    Args:
        points_base: (N, 3) obstacle points S_all, base frame, m. N = 0 gives zero forces.
        skeleton_points: (n+1, 3) joints J_0 ... J_n, base frame, m (n >= 1).
        radii: (n,) envelope radius R_k >= 0 of each segment, m.
        v_max: V_max >= 0 of eq. (6), N.
        rho: dangerous distance threshold > 0, m.
        alpha: shape factor > 0 of eq. (6).
        mode: "all" (eq. (11), the default) or "nearest" (eqs. (9)-(10)).
        payloads: the carried payloads at the skeleton's configuration (a
            ``mjca.distance.PosedPayloads``, ``Robot.posed_payloads``), or None.

    Returns:
        A ``JointForces``; ``forces`` is (n+1, 3), base frame, N.

    Raises:
        ValueError: wrong shapes, non-finite points, negative radii, parameters out of range,
            or an unknown mode; the message names the argument.
    """
    v_max, rho, alpha = _check_parameters(v_max, rho, alpha)
    if not isinstance(mode, str) or mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    points = np.ascontiguousarray(check_points(points_base, "points_base"))
    joints, r = check_skeleton(skeleton_points, radii)
    n = r.shape[0]
    proj = project_onto_segments(points, joints, r, payloads=payloads) if points.shape[0] else None
    return _forces_result(points, proj, n, v_max, rho, alpha, mode, payloads)


def _forces_result(points, proj, n: int, v_max: float, rho: float, alpha: float, mode: str,
                   payloads=None) -> JointForces:
    """``joint_forces``'s result from validated points and their projection (None: no points;
    a ``SegmentProjection`` or the ``NearPairs`` of one with d_e < rho at least; with
    ``payloads``, its columns n + p are theirs).

    The loops are compiled (``mjca._kernels.forces.segment_forces`` and ``merge_joints``, numba): the
    direction sums run over the points in index order.
    """
    from ._kernels.forces import merge_joints, segment_forces

    joints_of = np.zeros(0, dtype=np.int64) if payloads is None else np.asarray(payloads.joints, dtype=np.int64)
    rows = n + len(joints_of)
    if isinstance(proj, SegmentProjection):
        if proj.sigma.shape[1] != rows:
            raise ValueError(f"the projection has {proj.sigma.shape[1]} columns, expected {rows} (segments + payloads)")
        proj = NearPairs.from_projection(proj, rho)
    segment = np.zeros((rows, 2, 3))
    counts = np.zeros(rows, dtype=np.int64)
    index = np.full(rows, -1, dtype=np.int64)
    dist = np.full(rows, np.inf)
    sig = np.full(rows, np.nan)
    if proj is not None:
        segment_forces(
            proj.point, proj.column, proj.obstacle, proj.sigma, proj.closest, proj.axis_distance,
            proj.envelope_distance, v_max, rho, alpha, mode == "all", DIRECTION_TOLERANCE, segment, counts, index,
            dist, sig,
        )
    forces = np.zeros((n + 1, 3))
    squeezed = np.zeros(n + 1, dtype=bool)
    merge_joints(np.ascontiguousarray(segment[:n]), SQUEEZE_TOLERANCE, forces, squeezed)
    for p, j in enumerate(joints_of):  # each payload's contribution at its joint, eq. (8)
        contribution = segment[n + p, 0]
        if contribution.any():
            merged, pinched = merge_forces(forces[j], contribution)
            forces[j] = merged
            squeezed[j] |= bool(pinched)
    _read_only(forces, squeezed, segment, counts, index, dist, sig)
    return JointForces(forces, squeezed, segment, counts, index, dist, sig, mode)
