"""The image pass of the fast path (``mjca.fastpath.FastFrame.image_to_voxels`` and
``image_to_cloud``): metres and validity, the flying-pixel test of ``mjca.camera.flying_pixel_mask``,
deprojection, the base frame and the crop, in one pass over the depth image (in chunks of rows)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def _convert_row(depth, v, scale, min_depth, max_depth, row):
    """row[1:-1] = depth[v] * scale (m), 0 where invalid (``valid_depth_mask``). Returns the count.

    Valid: finite, in [min_depth, max_depth], > 0 (a NaN fails every comparison, an infinity
    fails one of the bounds).
    """
    src = depth[v]
    n = 0
    for u in range(src.shape[0]):
        z = np.float64(src[u]) * scale
        ok = (z >= min_depth) & (z <= max_depth) & (z > 0.0)
        row[u + 1] = z if ok else 0.0
        n += ok
    return n


@njit(**_JIT)
def _flying_row(up, mid, down, abs_threshold, rel_threshold, max_fraction, flying, invalid_differ, z_lower,
                z_upper, keep_row, column):
    """Counts the pixels of the middle row that are valid and no flying pixel; keep_row[u] = 1
    for those whose depth also lies in [z_lower[u], z_upper[u]]. Branch-free, so that the
    compiler vectorises it.

    ``mjca.camera.flying_pixel_mask``: a valid pixel goes when more than ``max_fraction`` of its
    valid 8-neighbours differ from it by more than max(abs_threshold, rel_threshold * z), or
    when it has no valid neighbour (rows are padded with 0 = invalid). With ``invalid_differ``
    (every valid depth exceeds its own threshold: min_depth > abs_threshold, rel_threshold < 1)
    an invalid neighbour, at depth 0, always "differs", so the differing valid neighbours are
    the differing ones less the invalid ones, and the valid ones come from column sums
    (``column``: W+2 scratch): fewer operations, the same counts.
    """
    w = keep_row.shape[0]
    kept = 0
    if not flying:
        for u in range(w):
            zc = mid[u + 1]
            keep = zc > 0.0
            keep_row[u] = keep & (zc >= z_lower[u]) & (zc <= z_upper[u])
            kept += keep
        return kept
    if invalid_differ:
        for u in range(w + 2):
            column[u] = np.int64(up[u] > 0.0) + np.int64(mid[u] > 0.0) + np.int64(down[u] > 0.0)
        for u in range(w):
            zc = mid[u + 1]
            threshold = max(abs_threshold, rel_threshold * zc)
            differ = (
                (abs(up[u] - zc) > threshold) + (abs(up[u + 1] - zc) > threshold)
                + (abs(up[u + 2] - zc) > threshold) + (abs(mid[u] - zc) > threshold)
                + (abs(mid[u + 2] - zc) > threshold) + (abs(down[u] - zc) > threshold)
                + (abs(down[u + 1] - zc) > threshold) + (abs(down[u + 2] - zc) > threshold)
            )
            nv = column[u] + column[u + 1] + column[u + 2] - 1  # the centre is valid where it counts
            nd = differ - (8 - nv)
            keep = (zc > 0.0) & (nv > 0) & (nd <= max_fraction * nv)
            keep_row[u] = keep & (zc >= z_lower[u]) & (zc <= z_upper[u])
            kept += keep
        return kept
    for u in range(w):
        zc = mid[u + 1]
        threshold = max(abs_threshold, rel_threshold * zc)
        nv = np.int64(0)
        nd = np.int64(0)
        for zn in (up[u], up[u + 1], up[u + 2], mid[u], mid[u + 2], down[u], down[u + 1], down[u + 2]):
            b = zn > 0.0
            nv += b
            nd += b & (abs(zn - zc) > threshold)
        keep = (zc > 0.0) & (nv > 0) & (nd <= max_fraction * nv)
        keep_row[u] = keep & (zc >= z_lower[u]) & (zc <= z_upper[u])
        kept += keep
    return kept


@njit(**_JIT)
def _deproject_row(zs, offset, scale, keep_words, keep_row, words, w, v, ray_x, ray_y, rays, separable, rotation,
                   translation, lower, upper, out, n):
    """Deprojects row v's pixels with keep_row[u] != 0 (z = zs[u + offset] * scale, m: the
    converted ring row with scale 1, or the depth image's row as ``_convert_row`` converts it),
    moves them into the base frame and appends those in [lower, upper] (inclusive, the
    reference's crop test) to out from n on. Returns the new n.

    Shapes as ``image_to_cloud``'s: zs (W + offset,), keep_row uint8 (8 * words,) and
    keep_words its uint64 view (words,), out (M, 3) base-frame points, m; v the row.
    """
    r00, r01, r02 = rotation[0, 0], rotation[0, 1], rotation[0, 2]
    r10, r11, r12 = rotation[1, 0], rotation[1, 1], rotation[1, 2]
    r20, r21, r22 = rotation[2, 0], rotation[2, 1], rotation[2, 2]
    t0, t1, t2 = translation[0], translation[1], translation[2]
    lo0, lo1, lo2 = lower[0], lower[1], lower[2]
    hi0, hi1, hi2 = upper[0], upper[1], upper[2]
    for word in range(words):
        if keep_words[word] == 0:  # eight pixels at a time: most rows are mostly outside the crop
            continue
        for u in range(8 * word, min(8 * word + 8, w)):
            if keep_row[u] == 0:
                continue
            z = np.float64(zs[u + offset]) * scale
            if separable:
                x = ray_x[u] * z
                y = ray_y[v] * z
            else:
                x = rays[v, u, 0] * z
                y = rays[v, u, 1] * z
            px = x * r00 + y * r01 + z * r02 + t0
            py = x * r10 + y * r11 + z * r12 + t1
            pz = x * r20 + y * r21 + z * r22 + t2
            if px < lo0 or px > hi0 or py < lo1 or py > hi1 or pz < lo2 or pz > hi2:
                continue
            out[n, 0] = px
            out[n, 1] = py
            out[n, 2] = pz
            n += 1
    return n


@njit(**_JIT)
def image_to_cloud(
    depth, scale, min_depth, max_depth, ray_x, ray_y, rays, separable, rotation, translation, lower, upper,
    z_lower, z_upper, flying, abs_threshold, rel_threshold, max_fraction, ring, keep_row, column, out, v_start,
    v_end,
):
    """One pass over the image: metres, flying-pixel test, deprojection, base frame, crop; from
    row ``v_start`` on, as far as ``out`` has room for.

    Rows are converted into a ring of three padded rows as the pass reaches them. A kept
    pixel whose depth lies in its precomputed crop interval [z_lower, z_upper] (the depths at
    which its ray is inside the crop box, widened by rounding slack: a pre-test only) is
    deprojected, x = ray_x z, y = ray_y z, moved into the base frame, and kept where it lies
    in [lower, upper] (inclusive), the reference's test.

    Args:
        depth: (H, W) uint16 (scale 1e-3) or float (scale 1). min_depth, max_depth: m.
        ray_x, ray_y, rays, separable: the undistorted normalised rays. ``separable`` (an image
            without distortion): pixel (u, v)'s ray is (ray_x[u], ray_y[v]), (W,) and (H,)
            (``CameraIntrinsics.ray_axes``), and ``rays`` is not read; else it is rays[v, u],
            (H, W, 2) (``CameraIntrinsics.rays``). The same numbers either way.
        rotation, translation: T_base_camera's (3, 3) and (3,).
        lower, upper: (3,) crop box, base frame, m. z_lower, z_upper: (H, W) crop intervals.
        flying: apply the flying-pixel test (else every valid pixel is kept).
        ring: (3, W+2) float64 scratch. keep_row: uint8 scratch, W rounded up to a multiple
            of 8, zero beyond W. column: (W+2,) int64 scratch.
        out: (M, 3) float64, M >= W, receives the cropped points in row-major pixel order (the
            reference path's order). The pass stops before a row that might not fit.
        v_start: the first row: 0 starts the pass (and clears ``ring``); a later call goes
            on where the one before stopped, with the same ``ring``.
        v_end: the pass stops before this row (H: the whole image; less where another
            thread tests the rows from v_end on, ``keep_rows``).

    Returns:
        (valid, kept, cropped, v_next): valid pixels, pixels left after the flying-pixel test
        and points left after the crop, of this call's rows, and the row to go on from (v_end: done).
    """
    h, w = depth.shape
    valid = 0
    if v_start == 0:
        for i in range(3):
            for u in range(w + 2):
                ring[i, u] = 0.0
        valid = _convert_row(depth, 0, scale, min_depth, max_depth, ring[1])
    words = (w + 7) // 8
    keep_words = keep_row.view(np.uint64)
    row = keep_row[:w]
    invalid_differ = min_depth > abs_threshold and rel_threshold < 1.0
    kept = 0
    n = 0
    capacity = out.shape[0]
    for v in range(v_start, v_end):
        if capacity - n < w:  # a row adds at most W points
            return valid, kept, n, v
        up = ring[v % 3]
        mid = ring[(v + 1) % 3]
        down = ring[(v + 2) % 3]
        if v + 1 < h:
            converted = _convert_row(depth, v + 1, scale, min_depth, max_depth, down)
            if v + 1 < v_end:  # row v_end is counted by the pass that holds it
                valid += converted
        else:
            for u in range(w + 2):
                down[u] = 0.0
        kept += _flying_row(up, mid, down, abs_threshold, rel_threshold, max_fraction, flying, invalid_differ,
                            z_lower[v], z_upper[v], row, column)
        n = _deproject_row(mid, 1, 1.0, keep_words, keep_row, words, w, v, ray_x, ray_y, rays, separable,
                           rotation, translation, lower, upper, out, n)
    return valid, kept, n, v_end


@njit(**_JIT)
def keep_rows(depth, scale, min_depth, max_depth, z_lower, z_upper, flying, abs_threshold, rel_threshold,
              max_fraction, ring, column, keep, v_begin, v_end):
    """The per-pixel half of ``image_to_cloud`` on rows v_begin to v_end, so that two threads
    can share an image: keep[v, u] = 1 for the pixels it would deproject (valid, no flying
    pixel, depth in the crop interval), else 0. Returns (valid, kept), those rows' counts
    (``image_to_cloud``'s). The rows beside the range are converted for their neighbours'
    test, and counted by the call whose range holds them.

    Args: as ``image_to_cloud``'s; ring: (3, W+2) and column: (W+2,) scratch of this call's
    own; keep: (H, >= W) uint8, its rows' columns from W on zero, a multiple of 8 wide.
    """
    h, w = depth.shape
    for i in range(3):
        for u in range(w + 2):
            ring[i, u] = 0.0
    # row r lives in ring[(r + 1) % 3] (``image_to_cloud``'s ring)
    if v_begin > 0:
        _convert_row(depth, v_begin - 1, scale, min_depth, max_depth, ring[v_begin % 3])
    valid = 0
    if v_begin < v_end:
        valid = _convert_row(depth, v_begin, scale, min_depth, max_depth, ring[(v_begin + 1) % 3])
    invalid_differ = min_depth > abs_threshold and rel_threshold < 1.0
    kept = 0
    for v in range(v_begin, v_end):
        up = ring[v % 3]
        mid = ring[(v + 1) % 3]
        down = ring[(v + 2) % 3]
        if v + 1 < h:
            converted = _convert_row(depth, v + 1, scale, min_depth, max_depth, down)
            if v + 1 < v_end:
                valid += converted
        else:
            for u in range(w + 2):
                down[u] = 0.0
        kept += _flying_row(up, mid, down, abs_threshold, rel_threshold, max_fraction, flying, invalid_differ,
                            z_lower[v], z_upper[v], keep[v, :w], column)
    return valid, kept


@njit(**_JIT)
def deproject_kept(depth, scale, keep, ray_x, ray_y, rays, separable, rotation, translation, lower, upper, out,
                   v_start):
    """The other half of ``image_to_cloud``: the pixels ``keep_rows`` kept, deprojected, in
    the base frame and cropped, in row-major order, from row ``v_start`` on as far as ``out``
    has room for (a row adds at most W points). The same points, in the same order, as
    ``image_to_cloud``. Returns (cropped, v_next)."""
    h, w = depth.shape
    words = keep.shape[1] // 8
    n = 0
    capacity = out.shape[0]
    for v in range(v_start, h):
        if capacity - n < w:
            return n, v
        n = _deproject_row(depth[v], 0, scale, keep[v].view(np.uint64), keep[v], words, w, v, ray_x, ray_y, rays,
                           separable, rotation, translation, lower, upper, out, n)
    return n, h
