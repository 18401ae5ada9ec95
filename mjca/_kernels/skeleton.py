"""Point-skeleton distance (SPEC 4, 10.1): ``mjca.distance.project_onto_segments``,
``distance_result`` and the self-filter's capsule test (SPEC 3)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def _segment_point(x, y, z, a0, a1, a2, b0, b1, b2, length_sq):
    """SPEC 4 for one point (x, y, z) and one segment A -> A + (b0, b1, b2) of squared length
    ``length_sq``: (sigma clamped to [0, 1], 0 for a zero-length segment; P = A + sigma (B - A);
    |O - P|), the formulas of ``mjca.distance``'s module docstring. The one definition that the
    projection (``project``) and the capsule test (``capsule_mask``) share."""
    s = 0.0
    if length_sq > 0.0:
        dot = (x - a0) * b0 + (y - a1) * b1 + (z - a2) * b2
        s = min(max(dot / length_sq, 0.0), 1.0)
    c0 = a0 + s * b0
    c1 = a1 + s * b1
    c2 = a2 + s * b2
    d0 = x - c0
    d1 = y - c1
    d2 = z - c2
    return s, c0, c1, c2, math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)


@njit(**_JIT)
def capsule_mask(points, skeleton, radii, padding, inside):
    """inside[i] = point i lies within R_k + padding of some skeleton segment (SPEC 3): the
    capsule test of both self-filters (``mjca.selffilter.SelfFilter.robot_mask`` and the fast
    path), |O - P| - R_k <= padding with P of ``_segment_point``. Returns the count."""
    n = points.shape[0]
    nseg = radii.shape[0]
    total = 0
    for i in range(n):
        hit = False
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for k in range(nseg):
            a0, a1, a2 = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
            b0 = skeleton[k + 1, 0] - a0
            b1 = skeleton[k + 1, 1] - a1
            b2 = skeleton[k + 1, 2] - a2
            length_sq = b0 * b0 + b1 * b1 + b2 * b2
            dist = _segment_point(x, y, z, a0, a1, a2, b0, b1, b2, length_sq)[4]
            if dist - radii[k] <= padding:
                hit = True
                break
        inside[i] = hit
        total += hit
    return total


@njit(**_JIT)
def project(points, skeleton, radii, sigma, closest, axis_distance, envelope, obstacle):
    """``mjca.distance.project_onto_segments`` into preallocated (N, n), (N, n, 3) arrays;
    obstacle[i, k] = O_i (the point the distance is measured to, for every segment)."""
    n = points.shape[0]
    nseg = radii.shape[0]
    for k in range(nseg):
        a0, a1, a2 = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
        b0 = skeleton[k + 1, 0] - a0
        b1 = skeleton[k + 1, 1] - a1
        b2 = skeleton[k + 1, 2] - a2
        length_sq = b0 * b0 + b1 * b1 + b2 * b2
        for i in range(n):
            x, y, z = points[i, 0], points[i, 1], points[i, 2]
            s, c0, c1, c2, dist = _segment_point(x, y, z, a0, a1, a2, b0, b1, b2, length_sq)
            sigma[i, k] = s
            closest[i, k, 0] = c0
            closest[i, k, 1] = c1
            closest[i, k, 2] = c2
            axis_distance[i, k] = dist
            envelope[i, k] = dist - radii[k]
            obstacle[i, k, 0] = x
            obstacle[i, k, 1] = y
            obstacle[i, k, 2] = z


@njit(**_JIT)
def _segment_segment(x, y, z, e0, e1, e2, e, a0, a1, a2, d0, d1, d2):
    """The closest pair of points of the skeleton segment A -> A + (d0, d1, d2) and the obstacle
    segment O -> O + (e0, e1, e2) (O = (x, y, z), e = |e|^2; Ericson, Real-Time Collision
    Detection, 5.1.9, as ``mjca.sim.truth.segment_segment_distance``): (s, P = A + s (B - A),
    Q = the obstacle segment's point, |Q - P|). The one definition that ``project_extended``
    and ``project_near`` share."""
    eps = 1e-15
    r0 = a0 - x
    r1 = a1 - y
    r2 = a2 - z
    a = d0 * d0 + d1 * d1 + d2 * d2
    f = e0 * r0 + e1 * r1 + e2 * r2
    s = 0.0
    t = 0.0
    if a <= eps and e <= eps:
        s = 0.0
        t = 0.0
    elif a <= eps:
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = d0 * r0 + d1 * r1 + d2 * r2
        if e <= eps:
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = d0 * e0 + d1 * e1 + d2 * e2
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    p0 = a0 + s * d0
    p1 = a1 + s * d1
    p2 = a2 + s * d2
    q0 = x + t * e0
    q1 = y + t * e1
    q2 = z + t * e2
    w0 = q0 - p0
    w1 = q1 - p1
    w2 = q2 - p2
    return s, p0, p1, p2, q0, q1, q2, math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)


@njit(**_JIT)
def project_extended(points, offsets, skeleton, radii, sigma, closest, axis_distance, envelope, obstacle):
    """``project`` for obstacle segments: point i stands for the segment O_i -> O_i + offsets[i]
    (its shadow, SPEC 10.1, or its reach through the self-filter's padding). Per skeleton
    segment k the closest pair of ``_segment_segment``: sigma = s, closest = A + s (B - A),
    obstacle = the obstacle segment's point, axis_distance = their distance, envelope =
    axis_distance - R_k. A zero offset is the point itself."""
    n = points.shape[0]
    nseg = radii.shape[0]
    for i in range(n):
        e0 = offsets[i, 0]
        e1 = offsets[i, 1]
        e2 = offsets[i, 2]
        e = e0 * e0 + e1 * e1 + e2 * e2
        for k in range(nseg):
            a0, a1, a2 = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
            d0 = skeleton[k + 1, 0] - a0
            d1 = skeleton[k + 1, 1] - a1
            d2 = skeleton[k + 1, 2] - a2
            s, p0, p1, p2, q0, q1, q2, dist = _segment_segment(
                points[i, 0], points[i, 1], points[i, 2], e0, e1, e2, e, a0, a1, a2, d0, d1, d2)
            sigma[i, k] = s
            closest[i, k, 0] = p0
            closest[i, k, 1] = p1
            closest[i, k, 2] = p2
            obstacle[i, k, 0] = q0
            obstacle[i, k, 1] = q1
            obstacle[i, k, 2] = q2
            axis_distance[i, k] = dist
            envelope[i, k] = dist - radii[k]


@njit(**_JIT)
def _pair(points, offsets, extended, skeleton, i, k):
    """Point (or obstacle segment) i against skeleton segment k: (s, P, Q, |Q - P|), Q the
    obstacle-side point; ``project``'s formula for a point, ``project_extended``'s for a segment."""
    x, y, z = points[i, 0], points[i, 1], points[i, 2]
    a0, a1, a2 = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
    d0 = skeleton[k + 1, 0] - a0
    d1 = skeleton[k + 1, 1] - a1
    d2 = skeleton[k + 1, 2] - a2
    if extended:
        e0, e1, e2 = offsets[i, 0], offsets[i, 1], offsets[i, 2]
        return _segment_segment(x, y, z, e0, e1, e2, e0 * e0 + e1 * e1 + e2 * e2, a0, a1, a2, d0, d1, d2)
    s, c0, c1, c2, dist = _segment_point(x, y, z, a0, a1, a2, d0, d1, d2, d0 * d0 + d1 * d1 + d2 * d2)
    return s, c0, c1, c2, x, y, z, dist


@njit(**_JIT)
def segment_minima(points, offsets, extended, skeletons, radii, reference, out):
    """out[j, k] = min_i d_e(i, segment k of skeletons[j]): the (m, n) least envelope distance of
    the points (or, with ``extended``, the obstacle segments O_i -> O_i + offsets[i]) to each
    segment of each of the (m, n+1, 3) skeletons, ``_pair``'s formula (the same bits as
    ``project``'s and ``project_extended``'s columns' minima); inf without points.

    Exact pruning against the (n+1, 3) ``reference`` skeleton: moving a segment's ends by at
    most delta moves each of its points by at most delta, so d_e changes by at most delta, and
    in ascending order of the reference distances d0_i the search stops once d0_i - delta
    exceeds the least found (1e-9 m of slack for the rounding): the minimum is the one of
    every point, at the cost of the points that can be nearest."""
    n = points.shape[0]
    nseg = radii.shape[0]
    m = skeletons.shape[0]
    if n == 0:
        for j in range(m):
            for k in range(nseg):
                out[j, k] = np.inf
        return
    d0 = np.empty((nseg, n))
    for k in range(nseg):
        for i in range(n):
            d0[k, i] = _pair(points, offsets, extended, reference, i, k)[7] - radii[k]
    for k in range(nseg):
        order = np.argsort(d0[k])
        for j in range(m):
            skeleton = skeletons[j]
            delta = 0.0
            for e in range(k, k + 2):
                w0 = skeleton[e, 0] - reference[e, 0]
                w1 = skeleton[e, 1] - reference[e, 1]
                w2 = skeleton[e, 2] - reference[e, 2]
                delta = max(delta, math.sqrt(w0 * w0 + w1 * w1 + w2 * w2))
            best = np.inf
            for idx in range(n):
                i = order[idx]
                if d0[k, i] - delta > best + 1e-9:
                    break
                d = _pair(points, offsets, extended, skeleton, i, k)[7] - radii[k]
                if d < best:
                    best = d
            out[j, k] = best


@njit(**_JIT)
def project_near(points, offsets, extended, skeleton, radii, bound, seen, i_start, m_start, distances, nearest,
                 pair_point, pair_column, sigma, closest, axis_distance, envelope, obstacle):
    """``project`` (or ``project_extended`` with ``extended``) without (N, n) arrays: per point
    its least d_e over the segments (``distances``, the first segment on ties in ``nearest``),
    and the pairs (point, segment) with d_e < ``bound`` listed (point by point, segments in
    order) with their sigma, P, |O - P| (``axis_distance``), d_e and O (the obstacle-side
    point; with ``seen`` the point O_i itself, and |O_i - P|, the forces' seen direction).

    From point ``i_start`` on, the pairs from ``m_start`` on, as far as the pair arrays (M) hold
    a point's n pairs. Returns (the next point, N where done; the number of pairs).

    Exact pruning of the obstacle segments (``extended``): every point of O_i -> O_i +
    offsets[i] lies within |offsets[i]| of O_i, so d_e >= lb_k = |O_i - P_k| - |offsets[i]| -
    R_k (P_k the point of segment k nearest O_i, ``_segment_point``; 1e-9 m less for the
    rounding). A segment with lb_k >= ``bound`` and lb_k above the d_e of the segment of least
    lb_k (computed first) has no pair and cannot be the point's nearest, nor tie with it: its
    d_e is not computed. The others are, in order, so the results are every segment's.
    """
    n = points.shape[0]
    nseg = radii.shape[0]
    capacity = pair_point.shape[0]
    m = m_start
    lb = np.empty(nseg)
    for i in range(i_start, n):
        if capacity - m < nseg:
            return i, m
        if nseg == 0:
            distances[i] = np.inf
            nearest[i] = 0
            continue
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        k_first = 0
        if extended:
            own = math.sqrt(offsets[i, 0] ** 2 + offsets[i, 1] ** 2 + offsets[i, 2] ** 2) + 1e-9
            for k in range(nseg):
                a0, a1, a2 = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
                b0 = skeleton[k + 1, 0] - a0
                b1 = skeleton[k + 1, 1] - a1
                b2 = skeleton[k + 1, 2] - a2
                lb[k] = _segment_point(x, y, z, a0, a1, a2, b0, b1, b2, b0 * b0 + b1 * b1 + b2 * b2)[4] \
                    - radii[k] - own
                if lb[k] < lb[k_first]:
                    k_first = k
        else:
            for k in range(nseg):
                lb[k] = -np.inf  # the point's own distances: nothing cheaper bounds them
        f_s, f_p0, f_p1, f_p2, f_q0, f_q1, f_q2, f_dist = _pair(points, offsets, extended, skeleton, i, k_first)
        d_first = f_dist - radii[k_first]
        d_min = np.inf
        k_min = -1
        for k in range(nseg):
            if k == k_first:
                s, p0, p1, p2, q0, q1, q2, dist = f_s, f_p0, f_p1, f_p2, f_q0, f_q1, f_q2, f_dist
            elif lb[k] >= bound and lb[k] > d_first:
                continue
            else:
                s, p0, p1, p2, q0, q1, q2, dist = _pair(points, offsets, extended, skeleton, i, k)
            d = dist - radii[k]
            if k_min < 0 or d < d_min:
                d_min = d
                k_min = k
            if d < bound:
                pair_point[m] = i
                pair_column[m] = k
                sigma[m] = s
                closest[m, 0] = p0
                closest[m, 1] = p1
                closest[m, 2] = p2
                envelope[m] = d
                if seen:
                    w0 = p0 - x
                    w1 = p1 - y
                    w2 = p2 - z
                    obstacle[m, 0] = x
                    obstacle[m, 1] = y
                    obstacle[m, 2] = z
                    axis_distance[m] = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                else:
                    obstacle[m, 0] = q0
                    obstacle[m, 1] = q1
                    obstacle[m, 2] = q2
                    axis_distance[m] = dist
                m += 1
        distances[i] = d_min
        nearest[i] = k_min
    return n, m


@njit(**_JIT)
def near_payloads(points, n_seg, bound, seen, p_sigma, p_closest, p_axis, p_envelope, p_obstacle, distances, nearest,
                  m_start, pair_point, pair_column, sigma, closest, axis_distance, envelope, obstacle):
    """``project_near`` for the payload columns (a dense (N, P) projection, ``project_payloads``):
    each point's least d_e taken over them too (after the segments: a segment first on ties),
    their pairs with d_e < ``bound`` appended (column n_seg + p). The pair arrays must hold
    them all (N P more). Returns the number of pairs."""
    n, n_pay = p_envelope.shape
    m = m_start
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for p in range(n_pay):
            d = p_envelope[i, p]
            if d < distances[i]:
                distances[i] = d
                nearest[i] = n_seg + p
            if d < bound:
                pair_point[m] = i
                pair_column[m] = n_seg + p
                sigma[m] = p_sigma[i, p]
                for c in range(3):
                    closest[m, c] = p_closest[i, p, c]
                envelope[m] = d
                if seen:
                    w0 = p_closest[i, p, 0] - x
                    w1 = p_closest[i, p, 1] - y
                    w2 = p_closest[i, p, 2] - z
                    obstacle[m, 0] = x
                    obstacle[m, 1] = y
                    obstacle[m, 2] = z
                    axis_distance[m] = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
                else:
                    for c in range(3):
                        obstacle[m, c] = p_obstacle[i, p, c]
                    axis_distance[m] = p_axis[i, p]
                m += 1
    return m


@njit(**_JIT)
def nearest_pair(points, offsets, extended, skeleton, radii, distances, nearest, obstacle, closest, surface):
    """The frame's nearest point (the first on ties) of ``project_near``'s ``distances``, its
    segment k (a skeleton segment: k < n), O_min and P recomputed by ``_pair``, and P_e as
    ``nearest_point`` forms it, into obstacle, closest, surface (3,). Returns (i, k)."""
    best_i = 0
    best = distances[0]
    for i in range(1, distances.shape[0]):
        if distances[i] < best:
            best = distances[i]
            best_i = i
    k = nearest[best_i]
    if k < radii.shape[0]:
        s, p0, p1, p2, q0, q1, q2, dist = _pair(points, offsets, extended, skeleton, best_i, k)
        obstacle[0], obstacle[1], obstacle[2] = q0, q1, q2
        closest[0], closest[1], closest[2] = p0, p1, p2
        _surface(obstacle, closest, radii[k], surface)
    return best_i, k


@njit(**_JIT)
def _surface(obstacle, closest, r, surface):
    """P_e = P + R (O - P) / |O - P|, P itself for a point on the axis (SPEC 4)."""
    o0 = obstacle[0] - closest[0]
    o1 = obstacle[1] - closest[1]
    o2 = obstacle[2] - closest[2]
    norm = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    if norm > 0.0:
        surface[0] = closest[0] + r * o0 / norm
        surface[1] = closest[1] + r * o1 / norm
        surface[2] = closest[2] + r * o2 / norm
    else:
        for c in range(3):
            surface[c] = closest[c]


@njit(**_JIT)
def nearest_point(obstacle, closest, envelope, radii, distances, surface):
    """SPEC 4 from a projection: distances[i] = min over segments of d_e (the first segment on
    ties), the nearest point i (the first on ties), its segment k, and surface = P_e, the point
    on the envelope surface towards obstacle[i, k] (O_min, or its shadow's nearest point; P
    itself for a point on the axis). Returns (i, k)."""
    n, n_seg = envelope.shape
    best = np.inf
    best_i = 0
    best_k = 0
    for i in range(n):
        k_min = 0
        d_min = envelope[i, 0]
        for k in range(1, n_seg):
            if envelope[i, k] < d_min:
                d_min = envelope[i, k]
                k_min = k
        distances[i] = d_min
        if d_min < best or i == 0:
            best = d_min
            best_i = i
            best_k = k_min
    _surface(obstacle[best_i, best_k], closest[best_i, best_k], radii[best_k], surface)
    return best_i, best_k


@njit(**_JIT)
def shadow_offsets(points, viewpoint, depth, out):
    """out[i] = depth (O_i - C) / |O_i - C|, zero where O_i = C (``mjca.distance.shadow_offsets``:
    |.| summed x, y, z, then (depth (O - C)) / |O - C|, numpy's order of operations)."""
    c0, c1, c2 = viewpoint[0], viewpoint[1], viewpoint[2]
    for i in range(points.shape[0]):
        r0 = points[i, 0] - c0
        r1 = points[i, 1] - c1
        r2 = points[i, 2] - c2
        norm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if norm > 0.0:
            out[i, 0] = (depth * r0) / norm
            out[i, 1] = (depth * r1) / norm
            out[i, 2] = (depth * r2) / norm
        else:
            out[i, 0] = 0.0
            out[i, 1] = 0.0
            out[i, 2] = 0.0
