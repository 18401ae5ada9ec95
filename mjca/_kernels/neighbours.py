"""Compiled neighbour searches on a uniform grid (numba, ``cache=True``): the isolated-point
stage of the fast path (``mjca.fastpath.FastFrame.isolated_mask``) and the obstacles' chains
of points (``mjca.control.avoidance.point_chains``: the controller's obstacles, its dampers' normal cones).

The obstacle space of a bare cell holds a few dozen points, but one of a furnished room holds
thousands (a table top, a shelf inside the workspace: about 7000 at a 2 cm voxel grid), where a
brute-force pair loop costs O(N^2). Here the points are binned into cubes of edge ``radius``
(every neighbour within ``radius`` lies in one of the 27 cubes around a point's own), by a
counting sort, and each point's count stops at ``cap``, the threshold asked about: O(N) to
sort, then O(N cap) at most where the cubes are dense. The distance test is the reference's, |p_i - p_j|^2 <= r^2.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def _binned(points, radius):
    """The points binned by counting sort into cubes of edge >= ``radius`` (a margin cube on
    each side of their bounding box, so that the 27-cube walk never wraps): (cells (N,) each
    point's cube, start (cubes + 1,) int32 each cube's first slot, order (N,) int32 the point
    in each slot, sorted_points (N, 3) the points in slot order, d1, d2 the grid's strides).
    N >= 1."""
    n = points.shape[0]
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
    d0 = np.int64((hi0 - lo0) * inv) + 3
    d1 = np.int64((hi1 - lo1) * inv) + 3
    d2 = np.int64((hi2 - lo2) * inv) + 3
    if d0 * d1 * d2 > 8 * n + 4096:
        # a sparse cloud over a large box: fewer cubes than the box holds, by a coarser edge
        # (the walk needs cubes of edge >= radius only)
        scale = (d0 * d1 * d2 / (8.0 * n + 4096)) ** (1.0 / 3.0)
        inv = inv / scale
        d0 = np.int64((hi0 - lo0) * inv) + 3
        d1 = np.int64((hi1 - lo1) * inv) + 3
        d2 = np.int64((hi2 - lo2) * inv) + 3
    cells = np.empty(n, dtype=np.int64)
    start = np.zeros(d0 * d1 * d2 + 1, dtype=np.int32)
    for i in range(n):
        c = ((np.int64((points[i, 0] - lo0) * inv) + 1) * d1 + (np.int64((points[i, 1] - lo1) * inv) + 1)) * d2 \
            + np.int64((points[i, 2] - lo2) * inv) + 1
        cells[i] = c
        start[c + 1] += 1
    for c in range(d0 * d1 * d2):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, dtype=np.int32)
    sorted_points = np.empty((n, 3))
    for i in range(n):
        c = cells[i]
        s = fill[c]
        order[s] = i
        sorted_points[s, 0] = points[i, 0]
        sorted_points[s, 1] = points[i, 1]
        sorted_points[s, 2] = points[i, 2]
        fill[c] = s + 1
    return cells, start, order, sorted_points, d1, d2


@njit(**_JIT)
def _around(c, a, stride0, d2):
    """Cube a (0-26; 13 is cube c itself) of the 3 x 3 x 3 around cube c of ``_binned``'s grid
    (strides stride0 = d1 d2, d2)."""
    return c + (a // 9 - 1) * stride0 + ((a // 3) % 3 - 1) * d2 + (a % 3 - 1)


@njit(**_JIT)
def capped_neighbour_counts(points, radius, cap, out):
    """out[i] = min(cap, the number of other points within ``radius`` of point i).

    The points are binned into cubes of edge ``radius`` (``_binned``): per cube its points,
    contiguous. Each point looks at its own cube first (where most of its neighbours are),
    then the 26 around it, and stops at ``cap``.

    Args:
        points: (N, 3) float64, m, finite. radius: m, > 0. cap: int >= 1.
        out: (N,) int64, written.
    """
    n = points.shape[0]
    if n == 0:
        return
    cells, start, order, sorted_points, d1, d2 = _binned(points, radius)
    r2 = radius * radius
    stride0 = d1 * d2
    for s_i in range(n):
        i = order[s_i]
        x, y, z = sorted_points[s_i, 0], sorted_points[s_i, 1], sorted_points[s_i, 2]
        c = cells[i]
        count = 0
        # its own cube first, then the 26 around it (the own cube skipped there)
        for a in range(-1, 27):
            if a < 0:
                cc = c
            else:
                if a == 13:
                    continue
                cc = _around(c, a, stride0, d2)
            for s in range(start[cc], start[cc + 1]):
                if s == s_i:
                    continue
                ex = x - sorted_points[s, 0]
                ey = y - sorted_points[s, 1]
                ez = z - sorted_points[s, 2]
                if ex * ex + ey * ey + ez * ez <= r2:
                    count += 1
                    if count >= cap:
                        break
            if count >= cap:
                break
        out[i] = count


@njit(**_JIT)
def _root(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@njit(**_JIT)
def chain_labels(points, link, labels):
    """labels[i] = the chain of point i: points i and j are in one chain where a path of points,
    each within ``link`` of the next (|p - q|^2 <= link^2), joins them (the connected components
    of that graph, as scipy's ``connected_components`` of ``cKDTree.query_pairs``' pairs, without
    listing the pairs: a dense obstacle has dozens within ``link`` of each point). Each chain's
    label is the least index among its points. O(N) to bin (``_binned``), then each pair of
    neighbouring cubes' points once.

    Args:
        points: (N, 3) float64, m, finite. link: m, > 0. labels: (N,) int64, written.
    """
    n = points.shape[0]
    if n == 0:
        return
    cells, start, order, sorted_points, d1, d2 = _binned(points, link)
    parent = np.arange(n)
    r2 = link * link
    stride0 = d1 * d2
    for s_i in range(n):
        i = order[s_i]
        x, y, z = sorted_points[s_i, 0], sorted_points[s_i, 1], sorted_points[s_i, 2]
        c = cells[i]
        for a in range(27):
            cc = _around(c, a, stride0, d2)
            for s in range(max(start[cc], s_i + 1), start[cc + 1]):  # each pair once: the later slot
                ex = x - sorted_points[s, 0]
                ey = y - sorted_points[s, 1]
                ez = z - sorted_points[s, 2]
                if ex * ex + ey * ey + ez * ez <= r2:
                    ri = _root(parent, i)
                    rj = _root(parent, order[s])
                    if ri != rj:
                        if ri < rj:
                            parent[rj] = ri
                        else:
                            parent[ri] = rj
    for i in range(n):
        labels[i] = _root(parent, i)
