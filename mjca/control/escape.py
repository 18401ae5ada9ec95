"""A finite look-ahead for the escapes the QP's first-order dampers cannot see (SPEC 10.5).

A velocity damper knows the distance's gradient at the closest point only. Where a link is
squeezed from opposite sides (a pincer), both normals lie in the squeeze's plane and oppose
each other: no velocity opens both, so the QP spends slack, yet the link may still escape by
a finite move the gradients do not show (along its own axis, out past the obstacles' edges:
the distance does not change to first order until the link's end clears them).

When the dampers need slack, ``lookahead_escape`` tries a small fixed set of joint velocity
directions over a finite horizon against the frame's own distance function (the pipeline's:
``FrameResult.distance_at``, its shadows and held points included), the world frozen as last
seen but each segment's obstacles closing at their approach speeds (``mjca.control.approach``),
and returns the one whose worst predicted distance (half-way and at the horizon's end) is
largest, if it beats standing still. The candidates: each joint alone,
both ways, and the most constrained point moving along each base axis, both ways (its
Jacobian's damped pseudo-inverse); each scaled so that its fastest joint is at its velocity
limit. The controller then steers the QP towards it (the QP's objective), the dampers kept.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LOOKAHEAD_HORIZON", "escape_candidates", "lookahead_escape", "obstacle_damper_points"]

#: s: the look-ahead's horizon. At its velocity limit (2.2-2.6 rad/s on the Panda) a joint
#: turns 0.65-0.78 rad in it, about 0.3 m at the hand: past a hand-sized obstacle's edge.
LOOKAHEAD_HORIZON = 0.3


def escape_candidates(point_jacobian: np.ndarray, vmax: np.ndarray, damping: float = 1e-2) -> np.ndarray:
    """(2 n_q + 6, n_q) joint velocity directions, rad/s: +-each joint at its limit, then the
    point of (3, n_q) ``point_jacobian`` moving +-x, +-y, +-z (damped least squares, damping
    in m), each scaled to put its fastest joint at its limit ``vmax`` (n_q,) rad/s."""
    vmax = np.asarray(vmax, dtype=np.float64)
    nq = len(vmax)
    joints = np.vstack([np.diag(vmax), -np.diag(vmax)])
    j = np.asarray(point_jacobian, dtype=np.float64).reshape(3, nq)
    pinv = j.T @ np.linalg.inv(j @ j.T + damping**2 * np.eye(3))  # (n_q, 3)
    cartesian = np.vstack([pinv.T, -pinv.T])  # (6, n_q)
    scale = np.abs(cartesian / vmax).max(axis=1)
    cartesian = cartesian[scale > 1e-12] / scale[scale > 1e-12, None]
    return np.vstack([joints, cartesian])


def lookahead_escape(q: np.ndarray, candidates: np.ndarray, horizon: float, lower: np.ndarray, upper: np.ndarray,
                     distances_of, closing: np.ndarray) -> np.ndarray | None:
    """The best escape direction (n_q,) rad/s among (c, n_q) ``candidates``, or None.

    ``distances_of(qs)``: (m, n) each segment's minimum envelope distance at each of the
    (m, n_q) configurations qs, m (called once, with all of them: the still arm's q first);
    ``closing``: (n,) each segment's obstacle approach speed, m/s (>= 0; the obstacles are
    taken to close on each segment at it). A candidate u is scored by the predicted distances
    d_k(q + u tau) - closing_k tau of every segment k at tau = H/2 and H (q clipped to
    [lower, upper]), sorted worst first and compared leximin (the worst, then the next worst
    where the worst ties...), and so is standing still (u = 0); the best candidate is
    returned where it beats standing still.
    """
    q = np.asarray(q, dtype=np.float64)
    closing = np.asarray(closing, dtype=np.float64)
    candidates = np.asarray(candidates, dtype=np.float64).reshape(-1, q.shape[0])
    times = (0.5 * horizon, horizon)
    moved = [np.clip(q + candidates * tau, lower, upper) for tau in times]  # each (c, n_q)
    configurations = np.concatenate([q[None], moved[0], moved[1]])
    distances = np.asarray(distances_of(configurations), dtype=np.float64)
    if distances.shape != (len(configurations), closing.shape[0]):
        raise ValueError(f"distances_of must return shape {(len(configurations), closing.shape[0])}, "
                         f"got {distances.shape}")
    c = len(candidates)
    # every segment's predicted distance at both times, worst first: compared leximin, so that a
    # segment the move does not change (its worst figure the same for every candidate) does not
    # hide what the move does to the others
    best, best_score = None, np.sort(np.concatenate([distances[0] - closing * tau for tau in times]))
    scores = np.sort(np.concatenate([distances[1:1 + c] - closing * times[0],
                                     distances[1 + c:] - closing * times[1]], axis=1), axis=1)
    for u, candidate in zip(candidates, scores):
        if _leximin_better(candidate, best_score):
            best, best_score = u, candidate
    return best


def _leximin_better(a: np.ndarray, b: np.ndarray, tolerance: float = 1e-9) -> bool:
    """Whether sorted a beats sorted b leximin: at the first place they differ by more than
    ``tolerance`` (m: rounding, not a gain), a is larger."""
    with np.errstate(invalid="ignore"):  # inf - inf: a segment without points in both
        differ = np.flatnonzero(~(np.abs(a - b) <= tolerance) & ~(a == b))
    return bool(differ.size) and bool(a[differ[0]] > b[differ[0]])


def obstacle_damper_points(points_base: np.ndarray, skeleton: np.ndarray, radii: np.ndarray, reach: float,
                           per_segment: int, link: float,
                           offsets: np.ndarray | None = None, return_index: bool = False) -> tuple:
    """A damper for every obstacle and segment pair (SPEC 10.5): the obstacle points nearer
    than ``reach`` (envelope distance, m) to the skeleton, grouped into obstacles (connected
    chains of points less than ``link`` m apart); per segment, the nearest point of each
    obstacle within ``reach``, nearest first, up to ``per_segment``; the slots left, the
    nearest points at least ``link`` from those taken (``damper_points``' rule).

    Unlike points taken nearest first at a separation, a large obstacle (a board, many points)
    cannot take every one of a segment's dampers and leave a small one on the other side
    without any (measured on the bundled pincer_board: the board's four points took the hand
    segment's four slots, and the small object, 1 m/s on the other side, got a damper only
    when nearer than all four): each obstacle has its own first.

    The distance is the pipeline's (SPEC 10.1-10.2): with ``offsets`` point i stands for the
    segment O_i -> O_i + offsets[i] (its shadow along its viewing ray, or its reach through the
    self-filter's padding: ``FrameResult.segments``), the points are chosen by their segments'
    distances, and a damper's point is the nearest point of its segment to the skeleton segment
    (the pipeline's ``obstacle_point``): at the frame's skeleton each damper's distance is the
    pipeline's, and its normal that distance's gradient. Why: with the seen points the
    dampers' distances ran 50-90 mm above the pipeline's on a box coming down onto the upper
    arm whose bottom the camera could not see (the seed-1 family's family1_06), and their
    normals were those of the seen far face, which sent the shoulder up into the box (true
    clearance 6 mm; 39 mm with the segments' points, the oracle's 39 mm).

    These points are the frame's: the controller moves each along its segment at every
    control step, to its nearest point to the skeleton segment of that step
    (``mjca._control_kernels.damper_points_at``; ``return_index`` gives the chosen segments).

    Args:
        points_base: (M, 3) obstacle points, base frame, m. skeleton: (n+1, 3), m; radii: (n,) m.
        offsets: (M, 3) each point's segment as an offset, m; None: the points themselves.
        return_index: also return each damper's index into ``points_base``.

    Returns:
        ((m, 3) points, (m,) their segments k), m <= n * per_segment; with ``return_index``
        ((m, 3), (m,), (m,) int64 the index i of each damper's O_i).
    """
    from ..distance import project_onto_segments
    from .avoidance import point_chains, separated_nearest

    points = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64)
    empty = (np.empty((0, 3)), np.empty(0, dtype=np.int64)) + ((np.empty(0, dtype=np.int64),) if return_index else ())
    if len(points) == 0:
        return empty
    if offsets is not None:
        offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
        if offsets.shape != points.shape:
            raise ValueError(f"offsets must have the points' shape {points.shape}, got {offsets.shape}")
    projection = project_onto_segments(points, skeleton, radii, offsets=offsets)
    envelope = projection.envelope_distance  # (M, n): the segments' distances where given
    near = np.flatnonzero(envelope.min(axis=1) < reach)
    if near.size == 0:
        return empty
    label = point_chains(points[near], link)
    chosen, segments, index = [], [], []
    for k in range(len(radii)):
        d = envelope[near, k]
        order = np.lexsort((d, label))  # by obstacle, nearest first within each
        first = order[np.r_[True, label[order][1:] != label[order][:-1]]]  # each obstacle's nearest point
        first = first[d[first] < reach]
        taken = first[np.argsort(d[first], kind="stable")][:per_segment]
        # the slots left: nearest first, at least ``link`` from those taken (an obstacle that
        # wraps round the link, one cluster, still shows its other sides)
        taken = separated_nearest(points[near], d, reach, per_segment, link, taken)
        for i in taken:
            # the pipeline's nearest point of the point's segment (the point itself without one)
            chosen.append(projection.obstacle[near[i], k])
            segments.append(k)
            index.append(near[i])
    if not chosen:
        return empty
    out = np.array(chosen), np.array(segments, dtype=np.int64)
    return out + (np.array(index, dtype=np.int64),) if return_index else out
