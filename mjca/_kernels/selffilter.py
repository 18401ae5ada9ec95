"""The collision-part half of the self-filter (SPEC 3) without Open3D where it is certain
(``mjca.fastpath.FastFrame.robot_mask``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def mesh_parts(
    points, inside, poses, part_link, centers, reaches, box_lo, box_hi, triangles, triangle_start,
    triangle_centers, triangle_radii, planes, plane_start, convex, padding, margin, amb_part, amb_index, amb_link,
):
    """The collision-part half of the self-filter (SPEC 3) without Open3D where it is certain.

    For each part (in the reference's order) and each point not yet inside (capsules, earlier
    parts): a point outside the part's bounding sphere or link-frame box, both grown by the
    padding, cannot be within the padding of the part nor inside it. Otherwise, in the link
    frame, with the part's triangles (the vertices as Open3D holds them, float32; largest
    first) and its convex hull's planes (n . x + b <= 0 inside, |n| = 1):

    - a hull plane farther than padding + margin: the part lies inside its hull, so the point
      is outside the part and farther than the padding: not the robot's (for this part);
    - a convex part (the mesh is its hull) and every plane nearer than -margin: inside it;
    - a triangle within padding - margin: the surface is that near, so Open3D's signed
      distance is <= padding whatever its sign: the robot's (a triangle whose bounding sphere,
      ``triangle_centers`` and ``triangle_radii``, lies farther than that is not tested: it
      cannot be, and the test decides the rest);
    - else the point is ambiguous: it is listed (part, point, link-frame coordinates as float32,
      computed as the reference computes them) for the reference's Open3D query.

    Returns the number of ambiguous entries (grouped by part, in part order), or -1 where
    they would overflow ``amb_part`` (``inside`` then holds what was certain so far).
    """
    n = points.shape[0]
    na = 0
    capacity = amb_part.shape[0]
    pin2 = (padding - margin) * (padding - margin) if padding > margin else -1.0
    # the bounding-sphere pre-test's reach beyond a triangle's sphere: padding - margin, and a
    # micrometre for rounding (the exact test decides every triangle it lets through)
    pin = padding - margin + 1e-6
    pout = padding + margin
    for part in range(part_link.shape[0]):
        link = part_link[part]
        r = poses[link]
        t0, t1, t2 = r[0, 3], r[1, 3], r[2, 3]
        c = centers[part]
        cb0 = r[0, 0] * c[0] + r[0, 1] * c[1] + r[0, 2] * c[2] + t0
        cb1 = r[1, 0] * c[0] + r[1, 1] * c[1] + r[1, 2] * c[2] + t1
        cb2 = r[2, 0] * c[0] + r[2, 1] * c[1] + r[2, 2] * c[2] + t2
        reach2 = reaches[part] * reaches[part]
        lo = box_lo[part]
        hi = box_hi[part]
        t_a = triangle_start[part]
        t_b = triangle_start[part + 1]
        f_a = plane_start[part]
        f_b = plane_start[part + 1]
        for i in range(n):
            if inside[i]:
                continue
            o0 = points[i, 0] - cb0
            o1 = points[i, 1] - cb1
            o2 = points[i, 2] - cb2
            if o0 * o0 + o1 * o1 + o2 * o2 > reach2:
                continue
            d0 = points[i, 0] - t0
            d1 = points[i, 1] - t1
            d2 = points[i, 2] - t2
            x = d0 * r[0, 0] + d1 * r[1, 0] + d2 * r[2, 0]
            y = d0 * r[0, 1] + d1 * r[1, 1] + d2 * r[2, 1]
            z = d0 * r[0, 2] + d1 * r[1, 2] + d2 * r[2, 2]
            if x < lo[0] or x > hi[0] or y < lo[1] or y > hi[1] or z < lo[2] or z > hi[2]:
                continue
            gap = -np.inf
            for f in range(f_a, f_b):
                gap = max(gap, planes[f, 0] * x + planes[f, 1] * y + planes[f, 2] * z + planes[f, 3])
                if gap > pout:
                    break
            if gap > pout:
                continue
            if convex[part] and gap < -margin:
                inside[i] = True
                continue
            near = False
            for tri in range(t_a, t_b if pin2 >= 0.0 else t_a):
                e0 = x - triangle_centers[tri, 0]
                e1 = y - triangle_centers[tri, 1]
                e2 = z - triangle_centers[tri, 2]
                reach = triangle_radii[tri] + pin
                if e0 * e0 + e1 * e1 + e2 * e2 > reach * reach:
                    continue
                if _triangle_distance_sq(x, y, z, triangles[tri]) <= pin2:
                    near = True
                    break
            if near:
                inside[i] = True
                continue
            if na == capacity:
                return -1
            amb_part[na] = part
            amb_index[na] = i
            amb_link[na, 0] = x
            amb_link[na, 1] = y
            amb_link[na, 2] = z
            na += 1
    return na


@njit(**_JIT)
def _triangle_distance_sq(x, y, z, tri):
    """Squared distance from (x, y, z) to the triangle tri = (a, b, c) rows (Ericson, Real-Time
    Collision Detection, 5.1.5: the closest point by Voronoi regions)."""
    ax, ay, az = tri[0, 0], tri[0, 1], tri[0, 2]
    abx, aby, abz = tri[1, 0] - ax, tri[1, 1] - ay, tri[1, 2] - az
    acx, acy, acz = tri[2, 0] - ax, tri[2, 1] - ay, tri[2, 2] - az
    apx, apy, apz = x - ax, y - ay, z - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz = x - tri[1, 0], y - tri[1, 1], z - tri[1, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        ex, ey, ez = apx - v * abx, apy - v * aby, apz - v * abz
        return ex * ex + ey * ey + ez * ez
    cpx, cpy, cpz = x - tri[2, 0], y - tri[2, 1], z - tri[2, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        ex, ey, ez = apx - w * acx, apy - w * acy, apz - w * acz
        return ex * ex + ey * ey + ez * ez
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        bcx, bcy, bcz = tri[2, 0] - tri[1, 0], tri[2, 1] - tri[1, 1], tri[2, 2] - tri[1, 2]
        ex, ey, ez = bpx - w * bcx, bpy - w * bcy, bpz - w * bcz
        return ex * ex + ey * ey + ez * ez
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    ex = apx - abx * v - acx * w
    ey = apy - aby * v - acy * w
    ez = apz - abz * v - acz * w
    return ex * ex + ey * ey + ez * ez


@njit(**_JIT)
def near_parts(points, centers, reaches, near):
    """near[i, p] = point i lies within reaches[p] of the posed bounding-sphere centre
    centers[p] (base frame, m): |O - c|^2 <= reach^2, summed x, y, z (numpy's order, so the
    same booleans as the numpy test this replaced). ``near``: (P, N) bool, written. Returns
    the number of near pairs (``mjca.selffilter.SelfFilter``'s parts near the points)."""
    n = points.shape[0]
    n_parts = centers.shape[0]
    count = 0
    for p in range(n_parts):
        c0, c1, c2 = centers[p, 0], centers[p, 1], centers[p, 2]
        reach2 = reaches[p] * reaches[p]
        for i in range(n):
            d0 = points[i, 0] - c0
            d1 = points[i, 1] - c1
            d2 = points[i, 2] - c2
            hit = d0 * d0 + d1 * d1 + d2 * d2 <= reach2
            near[p, i] = hit
            count += hit
    return count
