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
def project_extended(points, offsets, skeleton, radii, sigma, closest, axis_distance, envelope, obstacle):
    """``project`` for obstacle segments: point i stands for the segment O_i -> O_i + offsets[i]
    (its shadow, SPEC 10.1, or its reach through the self-filter's padding). Per skeleton
    segment k the closest pair of points of A -> B and the obstacle segment (Ericson, Real-Time
    Collision Detection, 5.1.9, as ``mjca.sim.truth.segment_segment_distance``): sigma = s,
    closest = A + s (B - A), obstacle = the obstacle segment's point, axis_distance = their
    distance, envelope = axis_distance - R_k. A zero offset is the point itself."""
    n = points.shape[0]
    nseg = radii.shape[0]
    eps = 1e-15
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
            r0 = a0 - points[i, 0]
            r1 = a1 - points[i, 1]
            r2 = a2 - points[i, 2]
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
            q0 = points[i, 0] + t * e0
            q1 = points[i, 1] + t * e1
            q2 = points[i, 2] + t * e2
            w0 = q0 - p0
            w1 = q1 - p1
            w2 = q2 - p2
            dist = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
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
    o0 = obstacle[best_i, best_k, 0] - closest[best_i, best_k, 0]
    o1 = obstacle[best_i, best_k, 1] - closest[best_i, best_k, 1]
    o2 = obstacle[best_i, best_k, 2] - closest[best_i, best_k, 2]
    norm = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    r = radii[best_k]
    if norm > 0.0:
        surface[0] = closest[best_i, best_k, 0] + r * o0 / norm
        surface[1] = closest[best_i, best_k, 1] + r * o1 / norm
        surface[2] = closest[best_i, best_k, 2] + r * o2 / norm
    else:
        for c in range(3):
            surface[c] = closest[best_i, best_k, c]
    return best_i, best_k
