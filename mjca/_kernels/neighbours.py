"""Compiled neighbour counting on a uniform grid (numba, ``cache=True``): the isolated-point
stage of the fast path (``mjca.fastpath.FastFrame.isolated_mask``).

The obstacle space of a bare cell holds a few dozen points, but one of a furnished room holds
thousands (a table top, a shelf inside the workspace: about 7000 at a 2 cm voxel grid), where a
brute-force pair loop costs O(N^2). Here the points are binned into cubes of edge ``radius``
(every neighbour within ``radius`` lies in one of the 27 cubes around a point's own), sorted by
cube, and each point's count stops at ``cap``, the threshold asked about: O(N log N) to sort,
then O(N cap) at most. The distance test is the reference's, |p_i - p_j|^2 <= r^2.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def capped_neighbour_counts(points, radius, cap, out):
    """out[i] = min(cap, the number of other points within ``radius`` of point i).

    Args:
        points: (N, 3) float64, m, finite. radius: m, > 0. cap: int >= 1.
        out: (N,) int64, written.
    """
    n = points.shape[0]
    if n == 0:
        return
    lo0, lo1, lo2 = points[0, 0], points[0, 1], points[0, 2]
    hi0, hi1, hi2 = lo0, lo1, lo2
    for i in range(n):
        lo0 = min(lo0, points[i, 0])
        lo1 = min(lo1, points[i, 1])
        lo2 = min(lo2, points[i, 2])
        hi0 = max(hi0, points[i, 0])
        hi1 = max(hi1, points[i, 1])
        hi2 = max(hi2, points[i, 2])
    inv = 1.0 / radius
    d0 = np.int64((hi0 - lo0) * inv) + 3  # a margin cube on each side: the 27-cube walk never wraps
    d1 = np.int64((hi1 - lo1) * inv) + 3
    d2 = np.int64((hi2 - lo2) * inv) + 3
    cells = np.empty(n, dtype=np.int64)
    c0 = np.empty(n, dtype=np.int64)
    c1 = np.empty(n, dtype=np.int64)
    c2 = np.empty(n, dtype=np.int64)
    for i in range(n):
        c0[i] = np.int64((points[i, 0] - lo0) * inv) + 1
        c1[i] = np.int64((points[i, 1] - lo1) * inv) + 1
        c2[i] = np.int64((points[i, 2] - lo2) * inv) + 1
        cells[i] = (c0[i] * d1 + c1[i]) * d2 + c2[i]
    order = np.argsort(cells, kind="mergesort")
    keys = cells[order]
    r2 = radius * radius
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        count = 0
        for a in range(-1, 2):
            for b in range(-1, 2):
                row = ((c0[i] + a) * d1 + (c1[i] + b)) * d2 + c2[i]
                start = np.searchsorted(keys, row - 1)
                stop = np.searchsorted(keys, row + 1, side="right")
                for s in range(start, stop):
                    j = order[s]
                    if j == i:
                        continue
                    ex = x - points[j, 0]
                    ey = y - points[j, 1]
                    ez = z - points[j, 2]
                    if ex * ex + ey * ey + ez * ez <= r2:
                        count += 1
                        if count >= cap:
                            break
                if count >= cap:
                    break
            if count >= cap:
                break
        out[i] = count
