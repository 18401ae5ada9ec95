"""Compiled kernels (numba, ``cache=True``) of the simulator's fast path.

- ``noisy_millimetres``: the per-pixel part of ``KinectV2Noise.apply`` and ``to_millimetres``
  in one pass. The random draws and the transcendental functions (arccos, z^1.5) stay with
  numpy, in the reference's calls, so that every number is the reference's: the kernel only
  adds, multiplies, compares and rounds, in the reference's order (IEEE, no fast-math).
- ``gather_pixels`` and ``put_terms``: ``NoiseTerms.of``'s moves of a frame's changed pixels.
- ``gather_rays`` and ``scatter_hits``: ``SceneRenderer.render``'s rays cast and their hits
  written into the images, ``SceneRenderer._finish``'s formulas in its order of operations.
- ``envelope_clearances``: ``truth.envelope_clearance`` of every obstacle, for the moving
  robot and for the robot held at q0, with ``np.interp``'s formula for the obstacles' paths.
- ``mesh_candidates``: the (part, probe) pairs of ``truth.mesh_clearance`` that can hold its
  minimum, by lower bounds (bounding spheres, the planes of the parts' boxes and hulls, the
  exact distance to their triangles) and an upper bound, so that Open3D's signed distance is
  asked only there (``truth.GroundTruth._mesh_clearance``).

Compiled into an empty cache in a few seconds (once per machine and source version), loaded
from numba's cache afterwards (see ``mjca._kernels``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .._kernels.selffilter import _triangle_distance_sq  # the one point-triangle distance (Ericson 5.1.5)

_JIT = dict(cache=True, nogil=True, fastmath=False, boundscheck=False)
# The ground truth's kernels take microseconds, at every control step of the main thread: they
# keep the GIL, since taking it back after each would wait for the frames' thread (simulate's
# overlap) far longer than the kernel runs.
_JIT_HELD = dict(_JIT, nogil=False)

SPHERE, CAPSULE, BOX = 0, 1, 2


# --------------------------------------------------------------------------- noise


@njit(**_JIT)
def noisy_millimetres(z, cos_incidence, theta, z15, normal, fly_draw, mix, drop_draw,
                      scale, edge_jump, flying_probability, dropout_probability, cos_grazing, out):
    """out (H, W) uint16 mm = to_millimetres(KinectV2Noise.apply(z, ...)) from the inputs.

    Args:
        z: (H, W) float64 exact depth, m. cos_incidence: (H, W) float32 |cos| of incidence.
        theta: (H, W) float64 incidence angle, clipped at the grazing limit, rad.
        z15: (H, W) float64 z ** 1.5. normal, fly_draw, mix, drop_draw: (H, W) float64, the
            generator's four draws in the reference's order.
        cos_grazing: cos of the largest incidence angle still measured.
    """
    h, w = z.shape
    half_pi = np.pi / 2
    for v in range(h):
        for u in range(w):
            d = z[v, u]
            if not d > 0:
                out[v, u] = 0
                continue
            th = theta[v, u]
            sigma_mm = 1.5 - 0.5 * d + 0.3 * (d * d) + 0.1 * z15[v, u] * (th * th) / ((half_pi - th) * (half_pi - th))
            sigma = scale * max(sigma_mm, 0.5) * 1e-3
            noisy = d + normal[v, u] * sigma
            # mixed pixels: the 4-neighbour across the largest jump (edge-padded: no neighbour
            # outside the image), in the reference's order up, down, left, right
            best, partner = 0.0, 0.0
            for k in range(4):
                if k == 0:
                    n = z[max(v - 1, 0), u]
                elif k == 1:
                    n = z[min(v + 1, h - 1), u]
                elif k == 2:
                    n = z[v, max(u - 1, 0)]
                else:
                    n = z[v, min(u + 1, w - 1)]
                jump = abs(n - d) if n > 0 else 0.0
                if jump > best:
                    best, partner = jump, n
            if best > edge_jump and fly_draw[v, u] < flying_probability:
                a = mix[v, u]
                noisy = a * noisy + (1.0 - a) * partner
            if cos_incidence[v, u] < cos_grazing or drop_draw[v, u] < dropout_probability:
                out[v, u] = 0
                continue
            if not (noisy > 0 and math.isfinite(noisy)):
                out[v, u] = 0
                continue
            mm = np.rint(noisy * 1000.0)
            out[v, u] = np.uint16(mm) if mm <= 65535 else 0


@njit(**_JIT)
def gather_pixels(depth, cosine, index, depth_out, cosine_out):
    """depth_out[:N], cosine_out[:N] = depth[index], cosine[index].

    Args:
        depth: (P,) float32 flat z-depth image, m. cosine: (P,) float32 flat |cos| of incidence.
        index: (N,) flat pixel indices in 0..P-1. depth_out, cosine_out: (>= N,) of their dtypes.
    """
    for i in range(index.shape[0]):
        depth_out[i] = depth[index[i]]
        cosine_out[i] = cosine[index[i]]


@njit(**_JIT)
def put_terms(theta, z15, theta_static, z15_static, last, index, theta_new, z15_new):
    """The flat terms back to the static ones at ``last``, then ``theta_new``, ``z15_new`` at
    ``index`` (``NoiseTerms.of``: the last frame's pixels first, as numpy's two assignments).

    Args:
        theta, z15: (P,) float64 flat incidence angle (rad) and depth^1.5 (m^1.5), written.
        theta_static, z15_static: (P,) float64, the static image's. last, index: flat pixel
            indices in 0..P-1. theta_new, z15_new: (len(index),) float64, the frame's at index.
    """
    for i in range(last.shape[0]):
        p = last[i]
        theta[p] = theta_static[p]
        z15[p] = z15_static[p]
    for i in range(index.shape[0]):
        p = index[i]
        theta[p] = theta_new[i]
        z15[p] = z15_new[i]


# --------------------------------------------------------------------------- rendering


@njit(**_JIT)
def gather_rays(rays, index, out):
    """out[:N] = rays[index]: (P, 6) float32 rays (origin, m, and unit direction, base frame),
    (N,) flat pixel indices in 0..P-1, out (>= N, 6) float32."""
    for i in range(index.shape[0]):
        p = index[i]
        for c in range(6):
            out[i, c] = rays[p, c]


@njit(**_JIT)
def scatter_hits(t_hit, normals, index, directions, z_per_range, depth, cosine):
    """The hits of the rays cast, into the flat images: ``SceneRenderer._finish``'s formulas.

    depth[p] = float32(float64(t) * z_per_range[p]) (0 where t is not finite) and
    cosine[p] = float32(|n . d|), the dot in float64 summed in numpy's einsum order, 0 where
    nothing is hit, for p = index[i].

    Args:
        t_hit: (N,) float32 ray parameter of each hit (inf: none), m.
        normals: (N, 3) float32 normals of the triangles hit.
        index: (N,) flat pixel index of each ray cast.
        directions: (P, 3) float64 unit ray directions, base frame. z_per_range: (P,) float64.
        depth, cosine: (P,) float32, written at ``index`` only.
    """
    for i in range(index.shape[0]):
        p = index[i]
        t = np.float64(t_hit[i])
        if math.isfinite(t):
            depth[p] = np.float32(t * z_per_range[p])
            dot = 0.0
            dot += np.float64(normals[i, 0]) * directions[p, 0]
            dot += np.float64(normals[i, 1]) * directions[p, 1]
            dot += np.float64(normals[i, 2]) * directions[p, 2]
            cosine[p] = np.float32(abs(dot))
        else:
            depth[p] = 0.0
            cosine[p] = 0.0


# --------------------------------------------------------------------------- ground truth


@njit(**_JIT)
def _interp(x, xp, fp):
    """``np.interp(x, xp, fp)`` for one x (its formula: the slope times the offset, plus fp)."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo, hi = 0, n - 1
    while hi - lo > 1:  # xp[lo] <= x < xp[hi]
        mid = (lo + hi) // 2
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    if xp[lo] == x:
        return fp[lo]
    slope = (fp[lo + 1] - fp[lo]) / (xp[lo + 1] - xp[lo])
    return slope * (x - xp[lo]) + fp[lo]


@njit(**_JIT)
def _dot(a0, a1, a2, b0, b1, b2):
    return a0 * b0 + a1 * b1 + a2 * b2


@njit(**_JIT)
def _clip01(x):
    return min(max(x, 0.0), 1.0)


@njit(**_JIT)
def _segment_segment(p, pe, q, qe):
    """``truth.segment_segment_distance`` (Ericson 5.1.9) of p-pe and q-qe, (3,) arrays."""
    d1x, d1y, d1z = pe[0] - p[0], pe[1] - p[1], pe[2] - p[2]
    d2x, d2y, d2z = qe[0] - q[0], qe[1] - q[1], qe[2] - q[2]
    rx, ry, rz = p[0] - q[0], p[1] - q[1], p[2] - q[2]
    a = _dot(d1x, d1y, d1z, d1x, d1y, d1z)
    e = _dot(d2x, d2y, d2z, d2x, d2y, d2z)
    f = _dot(d2x, d2y, d2z, rx, ry, rz)
    eps = 1e-15
    if a <= eps and e <= eps:
        return math.sqrt(_dot(rx, ry, rz, rx, ry, rz))
    if a <= eps:
        s, t = 0.0, _clip01(f / e)
    else:
        c = _dot(d1x, d1y, d1z, rx, ry, rz)
        if e <= eps:
            s, t = _clip01(-c / a), 0.0
        else:
            b = _dot(d1x, d1y, d1z, d2x, d2y, d2z)
            denom = a * e - b * b
            s = _clip01((b * f - c * e) / denom) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = _clip01(-c / a), 0.0
            elif t > 1.0:
                s, t = _clip01((b - c) / a), 1.0
    x = (p[0] + s * d1x) - (q[0] + t * d2x)
    y = (p[1] + s * d1y) - (q[1] + t * d2y)
    z = (p[2] + s * d1z) - (q[2] + t * d2z)
    return math.sqrt(x * x + y * y + z * z)


@njit(**_JIT)
def _point_box(px, py, pz, center, half):
    """``truth.point_box_distance`` of one point: signed distance to the box, m."""
    qx = abs(px - center[0]) - half[0]
    qy = abs(py - center[1]) - half[1]
    qz = abs(pz - center[2]) - half[2]
    ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
    return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0)


@njit(**_JIT)
def _segment_box(a, b, center, half):
    """``truth.segment_box_distance``: golden-section search along a-b, 60 steps."""
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    lo, hi = 0.0, 1.0
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1 = _point_box(a[0] + x1 * dx, a[1] + x1 * dy, a[2] + x1 * dz, center, half)
    f2 = _point_box(a[0] + x2 * dx, a[1] + x2 * dy, a[2] + x2 * dz, center, half)
    for _ in range(60):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = _point_box(a[0] + x1 * dx, a[1] + x1 * dy, a[2] + x1 * dz, center, half)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = _point_box(a[0] + x2 * dx, a[1] + x2 * dy, a[2] + x2 * dz, center, half)
    f0 = _point_box(a[0], a[1], a[2], center, half)
    fe = _point_box(b[0], b[1], b[2], center, half)
    return min(min(f0, fe), min(f1, f2))


@njit(**_JIT_HELD)
def obstacle_centers(t, times, coords, starts, out):
    """out (O, 3): each obstacle's centre at t (``ObstacleSpec.center``), base frame, m.

    Args:
        times: (sum K,) every path's times, one after the other. coords: (sum K, 3) its
            points. starts: (O + 1,) where each obstacle's rows begin (and the end).
    """
    for o in range(starts.shape[0] - 1):
        lo, hi = starts[o], starts[o + 1]
        for j in range(3):
            out[o, j] = _interp(t, times[lo:hi], coords[lo:hi, j])


@njit(**_JIT_HELD)
def envelope_clearances(skeleton, radii, shapes, centers, halves, radius, box_half, out):
    """out[o] = ``truth.envelope_clearance`` of obstacle o against the skeleton's capsules, m.

    Args:
        skeleton: (n+1, 3) base frame, m. radii: (n,) m. shapes: (O,) SPHERE, CAPSULE or BOX.
        centers: (O, 3) at this time. halves: (O, 3) half the capsule's axis (0 for a sphere).
        radius: (O,) m. box_half: (O, 3) half the box's edges, m.
    """
    p0 = np.empty(3)
    p1 = np.empty(3)
    for o in range(shapes.shape[0]):
        for j in range(3):
            p0[j] = centers[o, j] - halves[o, j]
            p1[j] = centers[o, j] + halves[o, j]
        best = np.inf
        for k in range(radii.shape[0]):
            if shapes[o] == BOX:
                d = _segment_box(skeleton[k], skeleton[k + 1], centers[o], box_half[o])
            else:
                d = _segment_segment(skeleton[k], skeleton[k + 1], p0, p1) - radius[o]
            d -= radii[k]
            if d < best:
                best = d
        out[o] = best


# --------------------------------------------------------------------------- mesh clearance bounds


@njit(**_JIT_HELD)
def _in_link(probes, j, rotations, translations, k):
    """(x, y, z) m: probe j of (P, 3) ``probes`` (base frame) in part k's link frame
    (``rotations[k]`` (3, 3) and ``translations[k]`` (3,): the link's pose in the base frame,
    so the point is R^T (p - t))."""
    x = probes[j, 0] - translations[k, 0]
    y = probes[j, 1] - translations[k, 1]
    z = probes[j, 2] - translations[k, 2]
    return (rotations[k, 0, 0] * x + rotations[k, 1, 0] * y + rotations[k, 2, 0] * z,
            rotations[k, 0, 1] * x + rotations[k, 1, 1] * y + rotations[k, 2, 1] * z,
            rotations[k, 0, 2] * x + rotations[k, 1, 2] * y + rotations[k, 2, 2] * z)


@njit(**_JIT_HELD)
def probe_bounds(probes, rotations, translations, centers, part_radii, part_lower, normals, offsets, plane_starts,
                 radius, margin, cutoff, planes, out):
    """out (K, P): lower bounds (m) of each part's signed distance at each probe, less ``radius``.

    ``planes`` < 0: the parts' bounding spheres' bounds, |p - c| - r (inf for every probe of
    a part whose ``part_lower``, a bound of them all, exceeds ``cutoff``). Otherwise the bounds in
    ``out`` not above ``cutoff`` are raised to their part's planes' (max over its bounding
    planes of n.p + o, less ``margin``: the planes of a convex set holding the mesh, whose
    signed distance is never above the mesh's), the first ``planes`` of each part's (0: all);
    the planes stop as soon as one puts the bound above ``cutoff``.

    Args:
        probes: (P, 3) base frame, m. rotations, translations: (K, 3, 3), (K, 3) the parts'
            link poses in the base frame. centers: (K, 3) the parts' bounding-sphere centres,
            base frame. part_radii: (K,) m. part_lower: (K,) m. normals, offsets: (M, 3) unit outward normals and
            (M,) offsets of the planes, link frames, one part's after another's from
            ``plane_starts`` (K + 1,). radius: the obstacle's, m. margin, cutoff: m.
    """
    for k in range(rotations.shape[0]):
        lo, hi = plane_starts[k], plane_starts[k + 1]
        if planes > 0:
            hi = min(hi, lo + planes)
        if planes < 0 and part_lower[k] > cutoff:
            for j in range(probes.shape[0]):
                out[k, j] = np.inf
            continue
        if planes < 0:
            cx, cy, cz = centers[k, 0], centers[k, 1], centers[k, 2]
            r = part_radii[k] + radius
            for j in range(probes.shape[0]):
                x, y, z = probes[j, 0] - cx, probes[j, 1] - cy, probes[j, 2] - cz
                out[k, j] = math.sqrt(x * x + y * y + z * z) - r
            continue
        limit = cutoff + radius + margin  # a plane value above it puts the bound above cutoff
        for j in range(probes.shape[0]):
            if not out[k, j] <= cutoff:
                continue
            px, py, pz = _in_link(probes, j, rotations, translations, k)
            plane = -np.inf
            for m in range(lo, hi):
                d = normals[m, 0] * px + normals[m, 1] * py + normals[m, 2] * pz + offsets[m]
                if d > plane:
                    plane = d
                    if plane > limit:
                        break
            plane -= radius + margin
            if plane > out[k, j]:
                out[k, j] = plane


@njit(**_JIT_HELD)
def _part_distance(probes, j, rotations, translations, k, triangles, face_starts):
    """The exact distance (m, float64) from probe j (base frame) to part k's triangles (its link
    frame: rotations[k], translations[k]; faces face_starts[k] to face_starts[k + 1])."""
    px, py, pz = _in_link(probes, j, rotations, translations, k)
    best = np.inf
    for f in range(face_starts[k], face_starts[k + 1]):
        d = _triangle_distance_sq(px, py, pz, triangles[f])
        if d < best:
            best = d
    return math.sqrt(best)


@njit(**_JIT_HELD)
def refine_bounds(probes, rotations, translations, triangles, face_starts, order, radius,
                  tolerance, upper, bounds):
    """Raise the bounds of the (part, probe) pairs ``order`` (flat indices into ``bounds``, by
    ascending bound) that could hold the minimum to the exact distance to the part's triangles
    less ``tolerance``, where the probe lies outside the part's hull (bound > -radius: the
    mesh's signed distance is then that distance, to the queries' rounding); returns the
    least upper bound of the minimum found (each exact distance plus ``tolerance``, or
    ``upper``), m. The pairs are visited until one's bound exceeds it.

    Args:
        triangles: (F, 3, 3) the parts' triangles (rows: corners), link frames, one part's
            after another's from ``face_starts`` (K + 1,). radius: the obstacle's, m. bounds: (K, P), as ``probe_bounds``.
    """
    n_probes = bounds.shape[1]
    for i in range(order.shape[0]):
        k, j = order[i] // n_probes, order[i] % n_probes
        bound = bounds[k, j]
        if bound > upper:
            break
        exact = _part_distance(probes, j, rotations, translations, k, triangles, face_starts) - radius
        upper = min(upper, exact + tolerance)
        if bound > -radius and exact - tolerance > bound:
            bounds[k, j] = exact - tolerance
    return upper


@njit(**_JIT_HELD)
def pair_distances(probes, rotations, translations, triangles, face_starts, ks, js, out):
    """out[i]: the exact distance (m) from probe js[i] (base frame) to part ks[i]'s triangles
    (``refine_bounds``' arrays), float64."""
    for i in range(ks.shape[0]):
        k, j = ks[i], js[i]
        out[i] = _part_distance(probes, j, rotations, translations, k, triangles, face_starts)


@njit(**_JIT_HELD)
def mesh_candidates(probes, poses, part_link, part_centers, part_radii, normals, offsets, plane_starts, triangles,
                    face_starts, radius, box_center, box_half, margin, tolerance, last_k,
                    last_j, bounds):
    """The (part, probe) pairs that can hold the minimum of the parts' signed distances at the
    probes less ``radius`` (``truth.GroundTruth._mesh_clearance``): ``bounds`` (K, P) their
    lower bounds, inf for the pairs that cannot; returns (an upper bound of the minimum, the
    part and probe of the least bound), m.

    The upper bound: the exact distance to the triangles (``pair_distances``) plus
    ``tolerance`` of the pair (last_k, last_j) (the last minimum's; last_k < 0: none) and of
    the pair nearest by bounding sphere. The lower bounds, each as far as needed: the bounding
    spheres' (a box obstacle's probes lie on the box: a part whose bounding sphere is farther
    from the box than the upper bound has none), the 6 box planes', the hull's
    (``probe_bounds``), then, by ascending bound while one is under the upper bound, the exact
    distance to the triangles less ``tolerance`` outside the hull.

    Args:
        probes: (P, 3) base frame, m. poses: (L, 4, 4) T_base_link of the parts' links.
        part_link: (K,) each part's row in ``poses``. part_centers: (K, 3) bounding-sphere
            centres, link frames. part_radii: (K,) m. normals, offsets, plane_starts: as
            ``probe_bounds``. triangles, face_starts: as
            ``refine_bounds``. box_center, box_half: (3,) the box obstacle's (box_half[0] < 0:
            not a box). margin: of the plane bounds, m.
    """
    n_parts, n_probes = part_link.shape[0], probes.shape[0]
    rotations = np.empty((n_parts, 3, 3))
    translations = np.empty((n_parts, 3))
    centers = np.empty((n_parts, 3))
    part_lower = np.full(n_parts, -np.inf)
    for k in range(n_parts):
        T = poses[part_link[k]]
        for a in range(3):
            translations[k, a] = T[a, 3]
            for b in range(3):
                rotations[k, a, b] = T[a, b]
        for a in range(3):
            centers[k, a] = (T[a, 0] * part_centers[k, 0] + T[a, 1] * part_centers[k, 1]
                             + T[a, 2] * part_centers[k, 2]) + T[a, 3]
        if box_half[0] >= 0:
            outside = _point_box(centers[k, 0], centers[k, 1], centers[k, 2], box_center, box_half)
            if outside > 0:
                part_lower[k] = outside - part_radii[k] - margin
    ks = np.empty(1, dtype=np.int64)
    js = np.empty(1, dtype=np.int64)
    exact = np.empty(1)
    upper = np.inf
    if last_k >= 0 and last_k < n_parts and last_j < n_probes:
        ks[0], js[0] = last_k, last_j
        pair_distances(probes, rotations, translations, triangles, face_starts, ks, js, exact)
        upper = exact[0] - radius + tolerance
    probe_bounds(probes, rotations, translations, centers, part_radii, part_lower, normals, offsets, plane_starts,
                 radius, margin, upper, -1, bounds)
    flat = bounds.reshape(-1)
    for i in range(flat.shape[0]):
        flat[i] -= margin  # the sphere's radius is float64's, the queries' mesh float32's
    i0 = np.argmin(flat)
    ks[0], js[0] = i0 // n_probes, i0 % n_probes
    pair_distances(probes, rotations, translations, triangles, face_starts, ks, js, exact)
    upper = min(upper, exact[0] - radius + tolerance)
    probe_bounds(probes, rotations, translations, centers, part_radii, part_lower, normals, offsets, plane_starts,
                 radius, margin, upper, 6, bounds)
    probe_bounds(probes, rotations, translations, centers, part_radii, part_lower, normals, offsets, plane_starts,
                 radius, margin, upper, 0, bounds)
    order = np.flatnonzero(flat <= upper)
    order = order[np.argsort(flat[order], kind="mergesort")]
    upper = refine_bounds(probes, rotations, translations, triangles, face_starts, order,
                          radius, tolerance, upper, bounds)
    best, i0 = np.inf, 0
    for i in range(flat.shape[0]):
        if flat[i] > upper:
            flat[i] = np.inf
        elif flat[i] < best:
            best, i0 = flat[i], i
    return upper, i0 // n_probes, i0 % n_probes
