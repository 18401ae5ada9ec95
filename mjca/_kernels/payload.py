"""Distances to the carried payloads' surfaces (SPEC 10.3, ``mjca.distance.project_payloads``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def _payload_sd(kind, h0, h1, h2, x, y, z):
    """Signed distance of a payload-frame point to a primitive centred at 0 (negative inside), m.
    kind 0: box of half edges (h0, h1, h2); 1: cylinder along z, radius h0, half length h1;
    2: sphere of radius h0 (``mjca.distance.PAYLOAD_KINDS``)."""
    if kind == 0:
        q0, q1, q2 = abs(x) - h0, abs(y) - h1, abs(z) - h2
        m0, m1, m2 = max(q0, 0.0), max(q1, 0.0), max(q2, 0.0)
        return math.sqrt(m0 * m0 + m1 * m1 + m2 * m2) + min(max(q0, max(q1, q2)), 0.0)
    if kind == 1:
        qr, qz = math.sqrt(x * x + y * y) - h0, abs(z) - h1
        mr, mz = max(qr, 0.0), max(qz, 0.0)
        return math.sqrt(mr * mr + mz * mz) + min(max(qr, qz), 0.0)
    return math.sqrt(x * x + y * y + z * z) - h0


@njit(**_JIT)
def _payload_closest(kind, h0, h1, h2, x, y, z, out):
    """out (3,) = the primitive's surface point nearest the payload-frame point (x, y, z)."""
    if kind == 0:
        q0, q1, q2 = abs(x) - h0, abs(y) - h1, abs(z) - h2
        out[0] = min(max(x, -h0), h0)
        out[1] = min(max(y, -h1), h1)
        out[2] = min(max(z, -h2), h2)
        if q0 <= 0.0 and q1 <= 0.0 and q2 <= 0.0:  # inside: onto the nearest face
            if q0 >= q1 and q0 >= q2:
                out[0] = h0 if x >= 0.0 else -h0
            elif q1 >= q2:
                out[1] = h1 if y >= 0.0 else -h1
            else:
                out[2] = h2 if z >= 0.0 else -h2
        return
    if kind == 1:
        rho = math.sqrt(x * x + y * y)
        qr, qz = rho - h0, abs(z) - h1
        ux, uy = (x / rho, y / rho) if rho > 0.0 else (1.0, 0.0)
        if qr <= 0.0 and qz <= 0.0:  # inside: the nearer of the mantle and a cap
            if qr >= qz:
                out[0], out[1], out[2] = h0 * ux, h0 * uy, z
            else:
                out[0], out[1], out[2] = x, y, (h1 if z >= 0.0 else -h1)
            return
        r = min(rho, h0)
        out[0], out[1], out[2] = r * ux, r * uy, min(max(z, -h1), h1)
        return
    norm = math.sqrt(x * x + y * y + z * z)
    if norm > 0.0:
        out[0], out[1], out[2] = h0 * x / norm, h0 * y / norm, h0 * z / norm
    else:
        out[0], out[1], out[2] = h0, 0.0, 0.0


@njit(**_JIT)
def _rises(kind, h0, h1, h2, x, y, z, ex, ey, ez, local):
    """True where (x, y, z) lies outside the primitive and the distance does not fall along
    (ex, ey, ez): the gradient (x - P) / |x - P| of the distance outside a convex body, P the
    nearest surface point, has a non-negative component along the direction. ``local`` (3,)
    is scratch."""
    if _payload_sd(kind, h0, h1, h2, x, y, z) <= 0.0:
        return False
    _payload_closest(kind, h0, h1, h2, x, y, z, local)
    return (x - local[0]) * ex + (y - local[1]) * ey + (z - local[2]) * ez >= 0.0


@njit(**_JIT)
def project_payloads(points, offsets, T_base_shape, kinds, dims, closest, axis_distance, envelope, obstacle):
    """``mjca.distance.project_payloads``: the obstacle segments O_i -> O_i + offsets[i] (a zero
    offset: the point) against P payload primitives posed by T_base_shape (P, 4, 4). Per pair
    the segment's point of least signed distance (exact for a point and for a sphere; else
    golden-section search, the signed distance being convex along a segment), obstacle = that
    point, closest = its nearest surface point (mirrored through it inside), axis_distance =
    their distance, envelope = the signed distance. Writes (N, P) and (N, P, 3) arrays."""
    n = points.shape[0]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    local = np.empty(3)
    for p in range(T_base_shape.shape[0]):
        kind = kinds[p]
        h0, h1, h2 = dims[p, 0], dims[p, 1], dims[p, 2]
        R = T_base_shape[p, :3, :3]
        t0, t1, t2 = T_base_shape[p, 0, 3], T_base_shape[p, 1, 3], T_base_shape[p, 2, 3]
        for i in range(n):
            d0, d1, d2 = points[i, 0] - t0, points[i, 1] - t1, points[i, 2] - t2
            x = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2  # R^T (O - t)
            y = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
            z = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
            e0, e1, e2 = offsets[i, 0], offsets[i, 1], offsets[i, 2]
            ex = R[0, 0] * e0 + R[1, 0] * e1 + R[2, 0] * e2
            ey = R[0, 1] * e0 + R[1, 1] * e1 + R[2, 1] * e2
            ez = R[0, 2] * e0 + R[1, 2] * e1 + R[2, 2] * e2
            length_sq = ex * ex + ey * ey + ez * ez
            s = 0.0
            if length_sq > 0.0:
                if kind == 2:  # a sphere: the segment's point nearest the centre
                    s = min(max(-(x * ex + y * ey + z * ez) / length_sq, 0.0), 1.0)
                elif _rises(kind, h0, h1, h2, x, y, z, ex, ey, ez, local):
                    s = 0.0  # outside, the distance is smooth and convex along the segment
                elif _rises(kind, h0, h1, h2, x + ex, y + ey, z + ez, -ex, -ey, -ez, local):
                    s = 1.0
                else:
                    lo, hi = 0.0, 1.0
                    a = hi - ratio * (hi - lo)
                    b = lo + ratio * (hi - lo)
                    fa = _payload_sd(kind, h0, h1, h2, x + a * ex, y + a * ey, z + a * ez)
                    fb = _payload_sd(kind, h0, h1, h2, x + b * ex, y + b * ey, z + b * ez)
                    for _ in range(45):  # 0.618^45: 4e-10 of the segment's length
                        if fa < fb:
                            hi, b, fb = b, a, fa
                            a = hi - ratio * (hi - lo)
                            fa = _payload_sd(kind, h0, h1, h2, x + a * ex, y + a * ey, z + a * ez)
                        else:
                            lo, a, fa = a, b, fb
                            b = lo + ratio * (hi - lo)
                            fb = _payload_sd(kind, h0, h1, h2, x + b * ex, y + b * ey, z + b * ez)
                    s, best = (a, fa) if fa < fb else (b, fb)
                    f0 = _payload_sd(kind, h0, h1, h2, x, y, z)
                    f1 = _payload_sd(kind, h0, h1, h2, x + ex, y + ey, z + ez)
                    if f0 <= best and f0 <= f1:
                        s = 0.0
                    elif f1 < best:
                        s = 1.0
            ox, oy, oz = x + s * ex, y + s * ey, z + s * ez
            sd = _payload_sd(kind, h0, h1, h2, ox, oy, oz)
            _payload_closest(kind, h0, h1, h2, ox, oy, oz, local)
            if sd < 0.0:  # inside: P - O the way out (the module docstring of mjca.distance)
                local[0], local[1], local[2] = 2.0 * ox - local[0], 2.0 * oy - local[1], 2.0 * oz - local[2]
            w0, w1, w2 = ox - local[0], oy - local[1], oz - local[2]
            for c in range(3):
                obstacle[i, p, c] = R[c, 0] * ox + R[c, 1] * oy + R[c, 2] * oz + T_base_shape[p, c, 3]
                closest[i, p, c] = R[c, 0] * local[0] + R[c, 1] * local[1] + R[c, 2] * local[2] + T_base_shape[p, c, 3]
            axis_distance[i, p] = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            envelope[i, p] = sd
