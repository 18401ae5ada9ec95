"""The fast path's image pass split into its three stages, for ``benchmarks/run.py``'s stage
timings only (the library runs them fused: ``mjca._kernels.image.image_to_cloud``).

Compiled on first use and not cached (``cache=False``): numba's cache would not notice a
change of the library's row kernels they call.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mjca._kernels.image import _convert_row, _flying_row

_JIT = dict(cache=False, nogil=True, fastmath=False, boundscheck=False)


@njit(**_JIT)
def fill_depth(depth, scale, min_depth, max_depth, z_padded):
    """Write depth (H, W) * scale (m) into z_padded[1:-1, 1:-1], 0 where invalid.

    The border of ``z_padded`` is never written (it stays 0: no neighbour). Returns the number
    of valid pixels.
    """
    n = 0
    for v in range(depth.shape[0]):
        n += _convert_row(depth, v, scale, min_depth, max_depth, z_padded[v + 1])
    return n


@njit(**_JIT)
def flying_mask(z_padded, abs_threshold, rel_threshold, max_fraction, z_lower, z_upper, keep, column):
    """The flying-pixel test alone (for stage timings): the count of pixels kept, and
    keep (H, W) uint8 = kept and in the crop interval (with z_lower = 0, z_upper = inf: kept)."""
    n = 0
    for v in range(keep.shape[0]):
        n += _flying_row(z_padded[v], z_padded[v + 1], z_padded[v + 2], abs_threshold, rel_threshold,
                         max_fraction, True, False, z_lower[v], z_upper[v], keep[v], column)
    return n


@njit(**_JIT)
def deproject(z_padded, rays, keep, rotation, translation, out):
    """Base-frame points of the kept pixels, row-major (for stage timings). Returns the count."""
    h, w = keep.shape
    n = 0
    for v in range(h):
        for u in range(w):
            if keep[v, u] == 0:
                continue
            z = z_padded[v + 1, u + 1]
            x = rays[v, u, 0] * z
            y = rays[v, u, 1] * z
            for i in range(3):
                out[n, i] = x * rotation[i, 0] + y * rotation[i, 1] + z * rotation[i, 2] + translation[i]
            n += 1
    return n


@njit(**_JIT)
def crop(points, n, lower, upper, out):
    """Copy the first n points inside [lower, upper] (inclusive) to out. Returns the count."""
    m = 0
    for i in range(n):
        inside = True
        for j in range(3):
            c = points[i, j]
            if c < lower[j] or c > upper[j]:
                inside = False
                break
        if inside:
            for j in range(3):
                out[m, j] = points[i, j]
            m += 1
    return m
