"""Statistical outlier removal (SPEC 2.2): exact k nearest neighbours on a grid and Open3D's
decision (``mjca.cloud.statistical_outlier_mask``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT


@njit(**_JIT)
def _sum_below(buf, m, k, threshold):
    """Sum of the square roots of the k smallest of buf[:m], given their largest, the k-th
    smallest ``threshold``: those below it in buffer order, then its root once for each of the
    rest (ties and all). The one form every search path ends in, so that d_i does not depend
    on the path (nor on the radius a predecessor suggested)."""
    total = 0.0
    below = 0
    for a in range(m):
        x = buf[a]
        take = x < threshold
        total += math.sqrt(x) if take else 0.0
        below += take
    return total + (k - below) * math.sqrt(threshold)


@njit(**_JIT)
def _largest8(buf, m):
    """The eight largest of buf[:m] (float64, the candidates' squared distances, m^2; all >= 0),
    largest first (-1 for those beyond m): a min/max chain in registers, branch-free."""
    w0 = w1 = w2 = w3 = w4 = w5 = w6 = w7 = -1.0
    for a in range(m):
        x = buf[a]
        hi = max(w0, x)
        x = min(w0, x)
        w0 = hi
        hi = max(w1, x)
        x = min(w1, x)
        w1 = hi
        hi = max(w2, x)
        x = min(w2, x)
        w2 = hi
        hi = max(w3, x)
        x = min(w3, x)
        w3 = hi
        hi = max(w4, x)
        x = min(w4, x)
        w4 = hi
        hi = max(w5, x)
        x = min(w5, x)
        w5 = hi
        hi = max(w6, x)
        x = min(w6, x)
        w6 = hi
        w7 = max(w7, x)
    return w0, w1, w2, w3, w4, w5, w6, w7


@njit(**_JIT)
def _sum_k_smallest(buf, m, k, work):
    """(the sum of the square roots of the k smallest of buf[:m] (m >= k), the k-th smallest),
    branch-free where it counts; ``work``: at least max(k, 13) floats.

    Few more than k (the usual case, the search radius being a good guess): the k-th smallest
    is the smallest of the m - k + 1 largest, tracked by a min/max chain, in registers up to 8
    of them (``_largest8``), else in ``work`` up to 13. Many more: keep the k
    smallest sorted with a min/max chain. Then ``_sum_below``.
    """
    drop = m - k
    if drop <= 7:
        threshold = _largest8(buf, m)[drop]
        return _sum_below(buf, m, k, threshold), threshold
    if drop <= 12:
        for j in range(drop + 1):
            work[j] = -1.0
        for a in range(m):
            x = buf[a]
            for j in range(drop + 1):
                hi = max(work[j], x)
                x = min(work[j], x)
                work[j] = hi
        threshold = work[drop]
        return _sum_below(buf, m, k, threshold), threshold
    for j in range(k):
        work[j] = np.inf
    for a in range(m):
        x = buf[a]
        if x < work[k - 1]:
            for j in range(k):
                lo = min(work[j], x)
                x = max(work[j], x)
                work[j] = lo
    threshold = work[k - 1]
    return _sum_below(buf, m, k, threshold), threshold


@njit(**_JIT)
def _sum_k_smallest_near(buf, m, k, tau, work):
    """``_sum_k_smallest`` where about k of buf[:m] are <= ``tau`` (the predecessor's k-th
    squared distance): one pass counts the c values <= tau (and their largest); c = k: that
    largest is the k-th smallest; c > k: a min/max chain over them finds it (the smallest of
    their c - k + 1 largest), c < k: over the others (the (k - c)-th smallest of them). Then
    ``_sum_below``. Far from k (more than 8 off), ``_sum_k_smallest``. The same (sum, k-th)
    whatever tau is."""
    c = 0
    top = 0.0
    for a in range(m):
        x = buf[a]
        take = x <= tau
        c += take
        top = max(top, x if take else 0.0)
    if c == k:
        threshold = top
    elif c > k and c - k <= 8:
        keep = c - k + 1
        for j in range(keep):
            work[j] = -1.0
        for a in range(m):
            x = buf[a] if buf[a] <= tau else -1.0
            for j in range(keep):
                hi = max(work[j], x)
                x = min(work[j], x)
                work[j] = hi
        threshold = work[keep - 1]
    elif c < k and k - c <= 8:
        need = k - c
        for j in range(need):
            work[j] = np.inf
        for a in range(m):
            x = buf[a] if buf[a] > tau else np.inf
            for j in range(need):
                lo = min(work[j], x)
                x = max(work[j], x)
                work[j] = lo
        threshold = work[need - 1]
    else:
        return _sum_k_smallest(buf, m, k, work)
    return _sum_below(buf, m, k, threshold), threshold


@njit(**_JIT)
def knn_sort(points, origin, cell, zcell, dims, start, cells, order, sorted_points):
    """The counting sort that ``knn_search`` starts from: cells, the CSR starts, the order and
    the sorted coordinates. Returns False (and does nothing else) where a point lies outside the grid."""
    n = points.shape[0]
    o0, o1, o2 = origin[0], origin[1], origin[2]
    nx, ny, nz = dims[0], dims[1], dims[2]
    n_cells = nx * ny * nz
    for i in range(n):
        fx = (points[i, 0] - o0) / cell
        fy = (points[i, 1] - o1) / cell
        fz = (points[i, 2] - o2) * (1.0 / zcell)  # as knn_search computes it (rounding is monotone)
        if not (0.0 <= fx < nx and 0.0 <= fy < ny and 0.0 <= fz < nz):
            return False
        cells[i] = (int(fx) * ny + int(fy)) * nz + int(fz)
    for c in range(n_cells + 1):
        start[c] = 0
    for i in range(n):
        start[cells[i] + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    # scatter (start[c] advancing to the cell's end), then shift the starts back
    xs = sorted_points[0]
    ys = sorted_points[1]
    zs = sorted_points[2]
    for i in range(n):
        c = cells[i]
        p = start[c]
        start[c] = p + 1
        order[p] = i
        xs[p] = points[i, 0]
        ys[p] = points[i, 1]
        zs[p] = points[i, 2]
    for c in range(n_cells, 0, -1):
        start[c] = start[c - 1]
    start[0] = 0
    return True


@njit(**_JIT)
def knn_search(n, k, origin, cell, zcell, dims, start, cells, order, sorted_points, q_begin, q_end, near, work, out):
    """d_i of SPEC 2.2: the mean distance to the k nearest points (itself included), exact.

    The points are counting-sorted into a uniform grid of cells ``cell`` x ``cell`` x ``zcell``
    from ``origin`` (``dims`` cells per axis, z the fastest; every point must lie inside it;
    ``knn_sort``): ``start`` holds each cell's first position in the sorted order (CSR, one
    int32 per cell and one more, rebuilt by each call), ``sorted_points`` their coordinates
    (3, N), axis by axis, so that the cells of a column from z = a to z = b are one contiguous
    run. The points are searched in that order (a point's predecessor is then a neighbour):
    every candidate within a radius r (the previous point's k-th distance, grown by 10 %) is
    gathered from the columns of the (2s+1)^2 columns around its cell (s = floor(r /
    cell) + 1) that the ball of radius r touches, each from the cell to the cell its chord
    through the column reaches, their squared distances computed run by run and those within
    r kept as they come (branch-free, no list to follow); with at least k of them, the k nearest of all
    points are the k nearest of those (at most 12 more than k, the usual case: the smallest of
    the m - k + 1 largest by a min/max chain, ``_sum_k_smallest``; more: with the predecessor's
    k-th distance as a first threshold, ``_sum_k_smallest_near``). Otherwise r grows and the point is searched again;
    where the ball would cover more cells than four times the points, the search is brute
    force. d_i is the sum of the k smallest distances over k (k = min(m, N)): those below the
    k-th in the sorted order, then the k-th's once for each of the rest, the same whatever r
    was (so that ranges of points may be searched apart); Open3D sums them in ascending order:
    the two differ by rounding, about 1e-17 m.

    This call searches the points at sorted positions q_begin to q_end (of n, sorted by
    ``knn_sort``): out[order[q]] = d_i. The result of a point does not depend on where its
    range starts (nor on the radius its predecessor suggests), so that ranges may be searched
    apart (in threads, each with its own near and work) and give what one call over all gives.

    Args:
        n: the points sorted. k: neighbours (1 <= k <= n). origin: (3,). cell, zcell: m.
        dims: (3,) int64. start: int32 (prod(dims) + 1,). cells, order: int64 (n,), and
        sorted_points: float64 (3, >= n), ``knn_sort``'s. near: float64 (n,) scratch. work:
        float64 (max(k, 13),) scratch. out: float64 (n,) receives d_i.
    """
    o0, o1, o2 = origin[0], origin[1], origin[2]
    nx, ny, nz = dims[0], dims[1], dims[2]
    xs = sorted_points[0]
    ys = sorted_points[1]
    zs = sorted_points[2]
    # a point's cell spans origin + [c, c + 1) * cell up to rounding, which `slack` covers
    slack = 1e-9 * (1.0 + abs(o0) + abs(o1) + abs(o2) + (nx + ny) * cell + nz * zcell)
    inv_z = 1.0 / zcell
    r = 1.5 * cell
    tau = np.inf
    for q in range(q_begin, q_end):
        i = order[q]
        px, py, pz = xs[q], ys[q], zs[q]
        c = cells[i]
        cy = (c // nz) % ny
        cx = c // (ny * nz)
        # distances from p to its cell's faces (less the slack): the gaps to the columns around it
        fx0 = px - (o0 + cx * cell) - slack
        fx1 = (o0 + (cx + 1) * cell) - px - slack
        fy0 = py - (o1 + cy * cell) - slack
        fy1 = (o1 + (cy + 1) * cell) - py - slack
        while True:
            r2 = r * r
            s = int(r / cell) + 1
            if (2 * s + 1) ** 3 > 4 * n:
                for j in range(n):
                    ex = px - xs[j]
                    ey = py - ys[j]
                    ez = pz - zs[j]
                    near[j] = ex * ex + ey * ey + ez * ez
                m = n
                break
            m = 0
            x0 = max(cx - s, 0)
            x1 = min(cx + s, nx - 1)
            y0 = max(cy - s, 0)
            y1 = min(cy + s, ny - 1)
            for x in range(x0, x1 + 1):
                dx = x - cx
                gx = 0.0
                if dx > 0:
                    gx = (dx - 1) * cell + fx1
                elif dx < 0:
                    gx = (-dx - 1) * cell + fx0
                gx2 = gx * gx if gx > 0.0 else 0.0
                if gx2 > r2:
                    continue
                for y in range(y0, y1 + 1):
                    dy = y - cy
                    gy = 0.0
                    if dy > 0:
                        gy = (dy - 1) * cell + fy1
                    elif dy < 0:
                        gy = (-dy - 1) * cell + fy0
                    gxy2 = gx2 + (gy * gy if gy > 0.0 else 0.0)
                    if gxy2 > r2:
                        continue
                    # the column's cells that the ball's chord through it reaches (rounding
                    # being monotone, a point within it lies in those cells)
                    zr = math.sqrt(r2 - gxy2) + slack
                    za = max(int((pz - zr - o2) * inv_z), 0)
                    zb = min(int((pz + zr - o2) * inv_z), nz - 1)
                    base = (x * ny + y) * nz
                    a = start[base + za]
                    b = start[base + zb + 1]
                    if b <= a:
                        continue
                    for j in range(a, b):  # those within r, kept as they come (branch-free)
                        ex = px - xs[j]
                        ey = py - ys[j]
                        ez = pz - zs[j]
                        d2 = ex * ex + ey * ey + ez * ez
                        near[m] = d2
                        m += d2 <= r2
            if m >= k:
                break
            r *= 1.3
        if m - k <= 12:  # the usual case: a min/max chain over the m - k + 1 largest
            total, tau = _sum_k_smallest(near, m, k, work)
        else:
            total, tau = _sum_k_smallest_near(near, m, k, tau, work)
        out[i] = total / k
        # the next point is usually a neighbour: its k-th distance is about this one's
        r = math.sqrt(tau) * 1.1 + slack


@njit(**_JIT)
def outlier_keep(d, std_ratio, two_sided, keep):
    """Statistical outlier removal's decision from d_i (SPEC 2.2), as Open3D forms it: mu and
    sigma (Bessel) over all N points, points with d_i = 0 adding nothing to the sums but
    counting in N and N - 1; keep 0 < d_i < mu + k sigma (and d_i > mu - k sigma, two-sided).
    Returns the number kept."""
    n = d.shape[0]
    total = 0.0
    for i in range(n):
        if d[i] > 0.0:
            total += d[i]
    mu = total / n
    sq = 0.0
    for i in range(n):
        if d[i] > 0.0:
            sq += (d[i] - mu) * (d[i] - mu)
    sigma = math.sqrt(sq / (n - 1))
    upper = mu + std_ratio * sigma
    lower = mu - std_ratio * sigma
    m = 0
    for i in range(n):
        ok = d[i] > 0.0 and d[i] < upper
        if two_sided:
            ok = ok and d[i] > lower
        keep[i] = ok
        m += ok
    return m
