"""Point-to-skeleton distance, SPEC section 4 (the paper's eqs. (3)-(4)).

The skeleton is a chain of points J_0 ... J_n in the base frame; segment k runs from J_k to
J_{k+1} and carries an envelope capsule of radius R_k. For an obstacle point O and a segment
A -> B::

    sigma = ((O - A) . (B - A)) / ((B - A) . (B - A))
    P     = A + clamp(sigma, 0, 1) (B - A)
    d_e   = |O - P| - R_k          (negative inside the envelope)

A zero-length segment (A == B) is a sphere of radius R_k around A: sigma is taken as 0.

Occlusion (SPEC 10.1, Flacco et al. 2015's depth-space distance): a camera at C sees only the
near side of an obstacle; what lies behind a seen point O along its viewing ray is unknown. With
``occlusion_depth`` L > 0 and the ``viewpoint`` C, O stands for its shadow, the segment
O + t L (O - C) / |O - C|, t in [0, 1], and the distance of segment k is that between the
skeleton segment and the shadow, minus R_k (the closest pair of two segments). P is then the
skeleton point of that pair and ``obstacle_point`` the shadow's. Where P is nearer the camera
than O, the shadow's nearest point is O itself and the distance is the plain one.

Payloads (SPEC 10.3): a carried object is measured to its own surface, as segment n + p of
the projection (``PosedPayloads``; ``Robot.posed_payloads``). A box, cylinder or sphere is
measured exactly (its signed distance, negative inside); a mesh by its oriented bounding box,
which contains it, so that its distance is never read too large and the same exact kernel
serves. The payload's columns have R = 0 and sigma = 0: P is the nearest point of its surface
(P_e = P), and its force acts at one skeleton joint (``PosedPayloads.joints``, the carrying
link's; ``mjca.forces``). An obstacle segment (a shadow or a reach) is measured by the
minimum of the signed distance along it, which is convex for a convex shape: golden-section
search to 1e-9 of its length. Inside a payload (a point the self-filter would have removed),
P is the nearest surface point mirrored through O, so that P - O is the way out, as a
capsule's axis point is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "PAYLOAD_KINDS",
    "PosedPayloads",
    "SegmentProjection",
    "NearPairs",
    "DistanceResult",
    "project_onto_segments",
    "project_near",
    "skeleton_distance",
    "segment_minima",
    "distance_result",
    "check_points",
    "check_skeleton",
    "check_occlusion",
    "shadow_offsets",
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


#: The primitives the distance stage measures a payload by (a mesh: its oriented bounding box).
PAYLOAD_KINDS = ("box", "cylinder", "sphere")


@dataclass(frozen=True)
class PosedPayloads:
    """The carried payloads at one configuration, as the distance stage measures them.

    Attributes (P payloads):
        names: their names. links: the links that carry them.
        kinds: (P,) int, index into ``PAYLOAD_KINDS``.
        dims: (P, 3) m: a box's half edges; a cylinder's (radius, half length, 0) along its z;
            a sphere's (radius, 0, 0).
        T_base_shape: (P, 4, 4) the primitive's frame (centred on it) in the base frame.
        joints: (P,) int, the skeleton joint whose force the payload's adds to (``mjca.forces``).
    """

    names: tuple[str, ...]
    links: tuple[str, ...]
    kinds: np.ndarray
    dims: np.ndarray
    T_base_shape: np.ndarray
    joints: np.ndarray

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def empty(cls) -> "PosedPayloads":
        return cls((), (), np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 4, 4)),
                   np.zeros(0, dtype=np.int64))

    def signed_distance(self, points_base: np.ndarray) -> np.ndarray:
        """(N, P) each point's signed distance to each payload's surface (negative inside), m."""
        points = check_points(points_base, "points_base")
        return project_payloads(points, None, self).envelope_distance


@dataclass(frozen=True)
class SegmentProjection:
    """Every point projected onto every skeleton segment.

    Attributes (N points, n segments):
        sigma: (N, n) position along each segment, clamped to [0, 1].
        closest: (N, n, 3) closest skeleton point P of each segment, base frame, m.
        axis_distance: (N, n) |O - P|, m.
        envelope_distance: (N, n) |O - P| - R_k, m (negative inside the envelope).
        obstacle: (N, n, 3) the obstacle-side point each distance is measured to, base frame,
            m: O itself, or with occlusion the nearest point of O's shadow to segment k.

    With payloads (``project_onto_segments(..., payloads=)``) every array has n + P columns,
    column n + p the payload's (sigma 0, P on its surface, the signed distance as d_e).
    """

    sigma: np.ndarray
    closest: np.ndarray
    axis_distance: np.ndarray
    envelope_distance: np.ndarray
    obstacle: np.ndarray


def check_occlusion(viewpoint, occlusion_depth: float) -> tuple[np.ndarray | None, float]:
    """Validate a viewpoint ((3,) camera centre, base frame, m, or None) and an occlusion depth
    (m, >= 0); (None, 0.0) means no occlusion."""
    depth = float(occlusion_depth)
    if not np.isfinite(depth) or depth < 0:
        raise ValueError(f"occlusion_depth must be >= 0 (m), got {occlusion_depth!r}")
    if depth == 0.0:
        return None, 0.0
    if viewpoint is None:
        raise ValueError("occlusion_depth > 0 needs the viewpoint (the camera centre, base frame)")
    c = np.asarray(viewpoint, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"viewpoint must be a finite (3,) point, got {viewpoint!r}")
    return np.ascontiguousarray(c), depth


def shadow_offsets(points: np.ndarray, viewpoint: np.ndarray, occlusion_depth: float) -> np.ndarray:
    """(N, 3) each point's shadow as an offset: occlusion_depth (O - C) / |O - C| (m, base
    frame), zero for a point at the viewpoint C (it has no ray). Compiled
    (``mjca._kernels.skeleton.shadow_offsets``)."""
    from ._kernels.skeleton import shadow_offsets as kernel

    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.empty_like(pts)
    kernel(pts, np.ascontiguousarray(viewpoint, dtype=np.float64).reshape(3), float(occlusion_depth), out)
    return out


def project_payloads(points: np.ndarray, offsets: np.ndarray | None, payloads: PosedPayloads) -> SegmentProjection:
    """(N, 3) validated points (or the segments O_i -> O_i + offsets[i]) measured to the
    surfaces of P posed payloads: a ``SegmentProjection`` of P columns (the module docstring;
    compiled, ``mjca._kernels.payload.project_payloads``)."""
    from ._kernels.payload import project_payloads as kernel

    def arg(a, dtype=np.float64):  # one compiled signature: writable, contiguous (copied only if not)
        return np.require(a, dtype=dtype, requirements=("C", "W"))

    pts = arg(points)
    n_points, n_payloads = pts.shape[0], len(payloads)
    ext = np.zeros_like(pts) if offsets is None else arg(offsets)
    sigma = np.zeros((n_points, n_payloads))
    closest = np.empty((n_points, n_payloads, 3))
    axis_distance = np.empty((n_points, n_payloads))
    envelope = np.empty((n_points, n_payloads))
    obstacle = np.empty((n_points, n_payloads, 3))
    kernel(pts, ext, arg(payloads.T_base_shape), arg(payloads.kinds, np.int64), arg(payloads.dims),
           closest, axis_distance, envelope, obstacle)
    return SegmentProjection(sigma, closest, axis_distance, envelope, obstacle)


def _join(a: SegmentProjection, b: SegmentProjection) -> SegmentProjection:
    """The columns of ``a`` then those of ``b``."""
    return SegmentProjection(*(np.concatenate([x, y], axis=1) for x, y in (
        (a.sigma, b.sigma), (a.closest, b.closest), (a.axis_distance, b.axis_distance),
        (a.envelope_distance, b.envelope_distance), (a.obstacle, b.obstacle))))


def project_onto_segments(
    points: np.ndarray, skeleton_points: np.ndarray, radii: np.ndarray,
    viewpoint: np.ndarray | None = None, occlusion_depth: float = 0.0, offsets: np.ndarray | None = None,
    payloads: PosedPayloads | None = None,
) -> SegmentProjection:
    """Project (N, 3) points (or the segments they stand for) onto the n segments of an
    (n+1, 3) skeleton with (n,) radii.

    All inputs in metres, base frame. Inputs are assumed validated (see ``skeleton_distance``;
    ``check_occlusion`` for ``viewpoint`` and ``occlusion_depth``). Point i stands for the
    segment O_i -> O_i + offsets[i] where ``offsets`` ((N, 3), m) is given, else with a depth
    > 0 for its shadow (``shadow_offsets``), else for itself. ``payloads``: P more columns,
    the distances to the payloads' surfaces (``project_payloads``). The loops are compiled
    (``mjca._kernels.skeleton.project`` and ``project_extended``; numba, loaded on first use).
    """
    from ._kernels.skeleton import project, project_extended

    pts = np.ascontiguousarray(points, dtype=np.float64)
    joints = np.ascontiguousarray(skeleton_points, dtype=np.float64)
    r = np.ascontiguousarray(radii, dtype=np.float64)
    n_points, n_segments = pts.shape[0], r.shape[0]
    sigma = np.empty((n_points, n_segments))
    closest = np.empty((n_points, n_segments, 3))
    axis_distance = np.empty((n_points, n_segments))
    envelope = np.empty((n_points, n_segments))
    obstacle = np.empty((n_points, n_segments, 3))
    if offsets is None and occlusion_depth > 0.0:
        offsets = shadow_offsets(pts, viewpoint, float(occlusion_depth))
    if offsets is not None:
        ext = np.ascontiguousarray(offsets, dtype=np.float64)
        if ext.shape != pts.shape:
            raise ValueError(f"offsets must have the points' shape {pts.shape}, got {ext.shape}")
        project_extended(pts, ext, joints, r, sigma, closest, axis_distance, envelope, obstacle)
    else:
        project(pts, joints, r, sigma, closest, axis_distance, envelope, obstacle)
    out = SegmentProjection(sigma, closest, axis_distance, envelope, obstacle)
    if payloads is not None and len(payloads):
        out = _join(out, project_payloads(pts, offsets, payloads))
    return out


@dataclass(frozen=True)
class NearPairs:
    """The (point, column) pairs of a projection nearer than a bound (``project_near``): what
    the forces need of it (SPEC 5-6 look at d_e < rho only), without (N, n) arrays.

    Attributes (M pairs, listed point by point, columns in order):
        point: (M,) int64 the point's index. column: (M,) int64 its segment (n + p: payload p).
        sigma, axis_distance, envelope_distance: (M,). closest, obstacle: (M, 3), base frame,
            m. As ``SegmentProjection``'s entries at [point, column]; with ``seen`` the
            obstacle is the point itself and axis_distance |O - P| (the forces' seen direction).
    """

    point: np.ndarray
    column: np.ndarray
    sigma: np.ndarray
    closest: np.ndarray
    axis_distance: np.ndarray
    envelope_distance: np.ndarray
    obstacle: np.ndarray

    @classmethod
    def from_projection(cls, proj: SegmentProjection, bound: float) -> "NearPairs":
        """The pairs of a dense projection with d_e < ``bound``, in the same order."""
        point, column = np.nonzero(proj.envelope_distance < bound)
        return cls(point, column, proj.sigma[point, column], proj.closest[point, column],
                   proj.axis_distance[point, column], proj.envelope_distance[point, column],
                   proj.obstacle[point, column])


class _PairBuffer:
    """The growing arrays ``project_near`` lists its pairs in."""

    def __init__(self, capacity: int):
        self.point = np.empty(capacity, dtype=np.int64)
        self.column = np.empty(capacity, dtype=np.int64)
        self.sigma = np.empty(capacity)
        self.closest = np.empty((capacity, 3))
        self.axis_distance = np.empty(capacity)
        self.envelope_distance = np.empty(capacity)
        self.obstacle = np.empty((capacity, 3))

    def arrays(self) -> tuple:
        return (self.point, self.column, self.sigma, self.closest, self.axis_distance, self.envelope_distance,
                self.obstacle)

    def grown(self, m: int, capacity: int) -> "_PairBuffer":
        out = _PairBuffer(capacity)
        for a, b in zip(out.arrays(), self.arrays()):
            a[:m] = b[:m]
        return out

    def pairs(self, m: int) -> NearPairs:
        return NearPairs(*(a[:m].copy() for a in self.arrays()))


def project_near(
    points: np.ndarray, skeleton_points: np.ndarray, radii: np.ndarray, bound: float,
    offsets: np.ndarray | None = None, payloads: PosedPayloads | None = None, seen: bool = False,
) -> tuple["DistanceResult", NearPairs]:
    """``distance_result(points, radii, project_onto_segments(...))`` and the projection's pairs
    with d_e < ``bound`` (``NearPairs``), computed point by point without (N, n) arrays:
    the same numbers (the same compiled formulas, ``mjca._kernels.skeleton.project_near``).

    Args:
        points: (N, 3) validated points, N >= 1, base frame, m. skeleton_points: (n+1, 3).
        radii: (n,). bound: m (the forces' rho). offsets: (N, 3) point i stands for the
            segment O_i -> O_i + offsets[i] (its shadow or reach), m; None: the points.
        payloads: P more columns (``project_payloads``, (N, P) arrays: P is small).
        seen: the pairs' obstacle is the point itself (``NearPairs``).
    """
    from ._kernels.skeleton import _surface, near_payloads, nearest_pair
    from ._kernels.skeleton import project_near as kernel

    pts = np.ascontiguousarray(points, dtype=np.float64)
    joints = np.ascontiguousarray(skeleton_points, dtype=np.float64)
    r = np.ascontiguousarray(radii, dtype=np.float64)
    n_points, n_seg = pts.shape[0], r.shape[0]
    extended = offsets is not None
    ext = np.ascontiguousarray(offsets, dtype=np.float64) if extended else np.zeros((1, 3))
    if extended and ext.shape != pts.shape:
        raise ValueError(f"offsets must have the points' shape {pts.shape}, got {ext.shape}")
    n_pay = len(payloads) if payloads is not None else 0
    distances = np.empty(n_points)
    nearest = np.empty(n_points, dtype=np.int64)
    buf = _PairBuffer(max(2 * n_points, 4 * (n_seg + n_pay)))
    i, m = 0, 0
    while True:
        i, m = kernel(pts, ext, extended, joints, r, float(bound), bool(seen), i, m, distances, nearest,
                      *buf.arrays())
        if i == n_points:
            break
        buf = buf.grown(m, 2 * len(buf.point))
    pay = None
    if n_pay:
        pay = project_payloads(pts, ext if extended else None, payloads)
        if len(buf.point) - m < n_points * n_pay:
            buf = buf.grown(m, m + n_points * n_pay)
        m = near_payloads(pts, n_seg, float(bound), bool(seen), pay.sigma, pay.closest, pay.axis_distance,
                          pay.envelope_distance, pay.obstacle, distances, nearest, m, *buf.arrays())
    obstacle, robot_point, surface = np.empty(3), np.empty(3), np.empty(3)
    i, k = nearest_pair(pts, ext, extended, joints, r, distances, nearest, obstacle, robot_point, surface)
    if k >= n_seg:  # a payload's surface: R = 0 (``distance_result``)
        obstacle[:] = pay.obstacle[i, k - n_seg]
        robot_point[:] = pay.closest[i, k - n_seg]
        _surface(obstacle, robot_point, 0.0, surface)
    result = DistanceResult(float(distances[i]), obstacle, robot_point, surface, int(k), distances)
    return result, buf.pairs(m)


@dataclass(frozen=True)
class DistanceResult:
    """The minimum robot-obstacle distance of one frame (SPEC 4).

    Attributes:
        distance: minimum envelope distance d_e over all points and segments, m
            (``inf`` when there are no obstacle points; negative inside an envelope).
        obstacle_point: (3,) O_min, the nearest obstacle point (with occlusion: the nearest
            point of its shadow), base frame, or None.
        robot_point: (3,) P, the closest point on the skeleton axis, base frame, or None.
        surface_point: (3,) P_e, the point on the envelope surface towards O_min, or None.
        segment: index k of the nearest segment (J_k -> J_{k+1}), -1 with no points; n + p
            for payload p (then P and P_e are the nearest point of its surface).
        distances: (N,) each point's envelope distance (minimum over segments and payloads), m.
    """

    distance: float
    obstacle_point: np.ndarray | None
    robot_point: np.ndarray | None
    surface_point: np.ndarray | None
    segment: int
    distances: np.ndarray


def skeleton_distance(
    points_base: np.ndarray, skeleton_points: np.ndarray, radii: np.ndarray,
    *, viewpoint: np.ndarray | None = None, occlusion_depth: float = 0.0, offsets: np.ndarray | None = None,
    payloads: PosedPayloads | None = None,
) -> DistanceResult:
    """Minimum distance between obstacle points (or their shadows) and the skeleton's envelope
    capsules.

    Args:
        points_base: (N, 3) obstacle points, base frame, m.
        skeleton_points: (n+1, 3) skeleton joints J_0 ... J_n, base frame, m.
        radii: (n,) envelope radius R_k of segment k, m.
        viewpoint: (3,) the camera centre, base frame, m (needed with occlusion_depth > 0).
        occlusion_depth: length of each point's shadow behind it along its viewing ray, m
            (SPEC 10.1; 0: the paper's point distance).
        offsets: (N, 3) point i stands for the segment O_i -> O_i + offsets[i], m (instead
            of its shadow; ``FrameResult.distance_at`` hands in the pipeline's own).
        payloads: the carried payloads at the skeleton's configuration (``Robot.posed_payloads``):
            their surfaces count as segments n, n + 1, ... (SPEC 10.3).

    Returns:
        A ``DistanceResult``. With N = 0: distance inf, points None, segment -1.
    """
    points = check_points(points_base, "points_base")
    joints, r = check_skeleton(skeleton_points, radii)
    c, depth = check_occlusion(viewpoint, occlusion_depth)
    if offsets is not None:
        offsets = check_points(offsets, "offsets")
        if offsets.shape != points.shape:
            raise ValueError(f"offsets must have shape {points.shape}, got {offsets.shape}")
    if points.shape[0] == 0:
        return DistanceResult(np.inf, None, None, None, -1, np.empty(0))
    return distance_result(points, r, project_onto_segments(points, joints, r, c, depth, offsets, payloads))


def segment_minima(
    points_base: np.ndarray, skeletons: np.ndarray, radii: np.ndarray, *, offsets: np.ndarray | None = None,
    reference: np.ndarray | None = None,
) -> np.ndarray:
    """(m, n) each segment's least envelope distance d_k to the points, for each of m skeletons, m:
    ``skeleton_distance(points, skeletons[j][k:k + 2], radii[k:k + 1]).distance`` at [j, k],
    to the bit, in one compiled call (``mjca._kernels.skeleton.segment_minima``); inf for every
    entry without points. The controller's look-ahead and the approach speeds score many
    configurations against one frame with it.

    Args:
        points_base: (N, 3) obstacle points, base frame, m.
        skeletons: (m, n+1, 3) skeleton joints, base frame, m; radii: (n,) m.
        offsets: (N, 3) point i stands for the segment O_i -> O_i + offsets[i], m (the
            pipeline's ``FrameResult.segments``); None: the points themselves.
        reference: (n+1, 3) a skeleton near all of them (default: the first), m: only the points
            that can be nearest to a segment, given its ends' moves from the reference, are
            measured. It changes the cost, never the result.
    """
    from ._kernels.skeleton import segment_minima as kernel

    points = check_points(points_base, "points_base")
    r = np.asarray(radii, dtype=np.float64)
    stack = np.asarray(skeletons, dtype=np.float64)
    if stack.ndim != 3 or stack.shape[1:] != (r.shape[0] + 1, 3) or r.ndim != 1:
        raise ValueError(f"skeletons must have shape (m, {r.shape[0] + 1}, 3) for {r.shape[0]} radii, "
                         f"got {stack.shape}")
    if not np.isfinite(stack).all():
        raise ValueError("skeletons must be finite")
    if not np.isfinite(r).all() or (r < 0).any():
        raise ValueError(f"radii must be finite and >= 0, got {r.tolist()}")
    extended = offsets is not None
    if extended:
        offsets = check_points(offsets, "offsets")
        if offsets.shape != points.shape:
            raise ValueError(f"offsets must have shape {points.shape}, got {offsets.shape}")
    out = np.empty((stack.shape[0], r.shape[0]))
    if stack.shape[0] == 0:
        return out
    if reference is None:
        reference = stack[0]
    ref, _ = check_skeleton(reference, r)
    kernel(np.ascontiguousarray(points), np.ascontiguousarray(offsets) if extended else np.zeros((1, 3)), extended,
           np.ascontiguousarray(stack), np.ascontiguousarray(r), np.ascontiguousarray(ref), out)
    return out


def distance_result(points: np.ndarray, r: np.ndarray, proj: SegmentProjection) -> DistanceResult:
    """The ``DistanceResult`` of N >= 1 validated points from their projection.

    ``obstacle_point`` is ``proj.obstacle[i, k]`` (the point, or its shadow's nearest point). Per point the nearest segment (the first on ties), then the nearest point (the first on
    ties); P_e = P + R_k (O - P) / |O - P|, or P itself for a point on the axis (any direction
    is as near). Compiled (``mjca._kernels.skeleton.nearest_point``). A projection with payload columns
    beyond the n radii takes R = 0 for them.
    """
    from ._kernels.skeleton import nearest_point

    r = np.asarray(r, dtype=np.float64)
    extra = proj.envelope_distance.shape[1] - r.shape[0]
    if extra > 0:
        r = np.concatenate([r, np.zeros(extra)])
    distances = np.empty(points.shape[0])
    surface = np.empty(3)
    i, k = nearest_point(
        proj.obstacle, proj.closest, proj.envelope_distance, np.ascontiguousarray(r, dtype=np.float64),
        distances, surface,
    )
    obstacle = proj.obstacle[i, k].copy()
    robot_point = proj.closest[i, k].copy()
    return DistanceResult(float(distances[i]), obstacle, robot_point, surface, int(k), distances)
