"""The fast path's cloud stages (``mjca.fastpath``): the voxel grid fed in chunks, and exact
k-nearest-neighbour outlier removal on a grid, with their reusable buffers; and the two as
plain functions (``voxel_downsample_fast``, ``statistical_outlier_mask_fast``), each Open3D's
result (``mjca.cloud``) without Open3D."""

from __future__ import annotations

import numpy as np

from ._kernels import knn as knn_kernels
from ._kernels import voxel as voxel_kernels
from .distance import check_points

__all__ = ["voxel_downsample_fast", "statistical_outlier_mask_fast"]

# The kNN grid never has more cells than this (it grows its cells instead).
_KNN_MAX_CELLS = 1 << 22
# Fewer points than this are searched in one thread (a hand-over costs about 50 us).
_KNN_SPLIT_POINTS = 2048


def _pow2_at_least(n: int) -> int:
    size = 2
    while size < n:
        size *= 2
    return size


class _Scratch:
    """Per-point buffers of the stages after the voxel grid, allocated once and reused frame
    after frame; they grow (never shrink) to the largest cloud of voxels seen."""

    def __init__(self, n_points: int):
        self.capacity = 0
        self.ensure(n_points)

    def ensure(self, n: int) -> None:
        """Room for clouds of n points."""
        if n <= self.capacity and self.capacity:
            return
        n = max(int(n), 2 * self.capacity, 1024)
        self.capacity = n
        self.d = np.empty(n)
        self.cells = np.empty(n, dtype=np.int64)
        self.order = np.empty(n, dtype=np.int64)
        self.sorted_points = np.empty((3, n))
        self.near = np.empty(n)
        self.near1 = np.empty(n)  # the second thread's (``_mean_knn`` with a pool)
        self.inside = np.empty(n, dtype=np.bool_)
        self.amb_part = np.empty(n, dtype=np.int64)
        self.amb_index = np.empty(n, dtype=np.int64)
        self.amb_link = np.empty((n, 3), dtype=np.float32)


class _VoxelGrid:
    """The voxel grid's hash table and per-voxel sums (``mjca._kernels.voxel``), fed points
    chunk by chunk; its size follows the voxels seen (it grows, never shrinks), not the points.

    Args:
        voxel_size: m. slots: room for this many voxels at first.
    """

    def __init__(self, voxel_size: float, slots: int = 4096):
        self.voxel_size = float(voxel_size)
        self._keys = np.empty(voxel_kernels.KEY_BLOCK, dtype=np.int64)  # a block's keys, scratch
        self._allocate(_pow2_at_least(2 * slots))
        self.m = 0

    def _allocate(self, size: int) -> None:
        self.table_keys = np.full(size, -1, dtype=np.int64)
        self.table_slots = np.empty(size, dtype=np.int32)
        slots = size // 2
        self.slot_keys = np.empty(slots, dtype=np.int64)
        self.slot_pos = np.empty(slots, dtype=np.int64)
        self.sums = np.empty((slots, 3))
        self.counts = np.empty(slots, dtype=np.int64)
        self.out = np.empty((slots, 3))

    def _grow(self) -> None:
        m, keys, sums, counts = self.m, self.slot_keys, self.sums, self.counts
        self._allocate(2 * len(self.table_keys))
        self.slot_keys[:m], self.sums[:m], self.counts[:m] = keys[:m], sums[:m], counts[:m]
        voxel_kernels.voxel_rehash(self.slot_keys, m, self.table_keys, self.table_slots, self.slot_pos)

    def begin(self, anchor: np.ndarray) -> None:
        """A new grid anchored at ``anchor`` (3,), m."""
        if self.m:  # a grid left unfinished (an error on the way): empty its table
            self.table_keys.fill(-1)
        self.m = 0
        self.anchor = anchor

    def add(self, points: np.ndarray, n: int) -> bool:
        """Add points[:n] (in their order); False where a voxel index is out of range (the
        grid is then unusable until ``begin``)."""
        start = 0
        while start < n:
            used, self.m = voxel_kernels.voxel_accumulate(
                points[start:n], n - start, self.anchor, self.voxel_size, self.table_keys, self.table_slots,
                self.slot_keys, self.slot_pos, self.sums, self.counts, self.m, self._keys,
            )
            if used < 0:
                return False
            start += used
            if start < n:
                self._grow()
        return True

    def finish(self) -> np.ndarray:
        """(m, 3) the centroids (a view into a reused buffer), the table emptied for ``begin``."""
        m = self.m
        voxel_kernels.voxel_finish(self.sums, self.counts, m, self.slot_pos, self.table_keys, self.out)
        self.m = 0
        return self.out[:m]


def _voxelize(points: np.ndarray, n: int, anchor: np.ndarray | None, grid: _VoxelGrid) -> np.ndarray:
    """Voxel centroids of points[:n] (a view into the grid's buffer); anchor None: Open3D's own grid."""
    if n == 0:
        return grid.out[:0]
    if anchor is None:
        lo = np.empty(3)
        voxel_kernels.min_bound(points, n, lo)
        anchor = lo - grid.voxel_size * 0.5
    grid.begin(anchor)
    if not grid.add(points, n):  # a voxel index beyond 2^20: numpy, same sums in the same order
        grid.begin(anchor)
        return _voxelize_numpy(points[:n], grid.voxel_size, anchor)
    return grid.finish()


def _voxelize_numpy(points: np.ndarray, voxel_size: float, anchor: np.ndarray) -> np.ndarray:
    index = np.floor((points - anchor) / voxel_size).astype(np.int64)
    _, first, inverse, counts = np.unique(index, axis=0, return_index=True, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    # np.bincount adds the weights in input order, as Open3D's accumulation does
    sums = np.stack([np.bincount(inverse, weights=points[:, j], minlength=len(counts)) for j in range(3)], axis=1)
    centroids = sums / counts[:, None].astype(np.float64)
    return centroids[np.argsort(first, kind="stable")]


class _KnnGrid:
    """The kNN search grid: origin, cell edges (``cell`` across, ``zcell`` along z, the columns'
    axis), dims and its per-cell starts (CSR, rebuilt by each call), allocated once for a box
    (the crop box) or per call for a cloud's bounding box."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, cell: float, zcell: float | None = None):
        extent = np.maximum(np.asarray(upper, dtype=np.float64) - lower, 0.0)
        cell = float(cell)
        zcell = cell if zcell is None else float(zcell)
        while float(np.prod(np.floor(extent / [cell, cell, zcell]) + 3)) > _KNN_MAX_CELLS:
            cell *= 1.26
            zcell *= 1.26
        self.cell, self.zcell = cell, zcell
        edges = np.array([cell, cell, zcell])
        self.origin = np.asarray(lower, dtype=np.float64) - edges
        self.dims = (np.floor(extent / edges) + 3).astype(np.int64)
        self.start = np.zeros(int(np.prod(self.dims)) + 1, dtype=np.int32)


def _knn_sorted(points: np.ndarray, neighbors: int, grid: _KnnGrid, scratch: _Scratch) -> tuple:
    """The points counting-sorted into the grid (``knn_sort``; a grid of their own bounding box
    where one lies outside it): the arguments ``knn_search`` starts with."""
    n = points.shape[0]
    k = min(int(neighbors), n)
    sorted_points = scratch.sorted_points  # (3, capacity): its rows contiguous
    if not knn_kernels.knn_sort(points, grid.origin, grid.cell, grid.zcell, grid.dims, grid.start, scratch.cells,
                                scratch.order, sorted_points):
        grid = _KnnGrid(points.min(axis=0), points.max(axis=0), grid.cell, grid.zcell)
        knn_kernels.knn_sort(points, grid.origin, grid.cell, grid.zcell, grid.dims, grid.start, scratch.cells,
                             scratch.order, sorted_points)
    return (n, k, grid.origin, grid.cell, grid.zcell, grid.dims, grid.start, scratch.cells, scratch.order,
            sorted_points)


def _mean_knn(points: np.ndarray, neighbors: int, grid: _KnnGrid, scratch: _Scratch, pool=None,
              split_from: int = _KNN_SPLIT_POINTS) -> np.ndarray:
    """(N,) d_i (a view into scratch.d), Open3D's definition (see ``mjca.cloud``).

    ``pool``: an executor with a thread to spare (``concurrent.futures``), which searches the
    second half of the sorted points while this thread searches the first (the kernel releases
    the GIL), from ``split_from`` points on; the same d_i bit for bit (each point's result does
    not depend on its range).
    """
    n = points.shape[0]
    out = scratch.d[:n]
    args = _knn_sorted(points, neighbors, grid, scratch)
    k = args[1]
    half = n if pool is None or n < max(split_from, 2) else n // 2
    later = None
    if half < n:
        later = pool.submit(knn_kernels.knn_search, *args, half, n, scratch.near1,
                            np.empty(max(k, 16)), out)
    try:
        knn_kernels.knn_search(*args, 0, half, scratch.near, np.empty(max(k, 16)), out)
    finally:
        if later is not None:
            later.result()
    return out


def _outlier_keep(d: np.ndarray, std_ratio: float, two_sided: bool) -> np.ndarray:
    keep = np.empty(d.shape[0], dtype=np.bool_)
    knn_kernels.outlier_keep(d, float(std_ratio), bool(two_sided), keep)
    return keep


def voxel_downsample_fast(points: np.ndarray, voxel_size: float, anchor: np.ndarray | None = None) -> np.ndarray:
    """``mjca.cloud.voxel_downsample`` without Open3D: the same centroids, in first-point order."""
    pts = check_points(points, "points")
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0 (m), got {voxel_size!r}")
    if anchor is not None:
        anchor = np.asarray(anchor, dtype=np.float64)
        if anchor.shape != (3,) or not np.isfinite(anchor).all():
            raise ValueError(f"anchor must be a finite (3,) point, got {anchor!r}")
    pts = np.ascontiguousarray(pts)
    return _voxelize(pts, len(pts), anchor, _VoxelGrid(voxel_size, max(len(pts), 16))).copy()


def statistical_outlier_mask_fast(
    points: np.ndarray, neighbors: int = 20, std_ratio: float = 3.0, two_sided: bool = False,
    cell: float | None = None,
) -> np.ndarray:
    """``mjca.cloud.statistical_outlier_mask`` without Open3D (exact kNN on a grid).

    Args:
        cell: the search grid's edge, m (default: from the cloud's density); it changes the
            speed only, never the result.
    """
    pts = np.ascontiguousarray(check_points(points, "points"))
    if neighbors < 1:
        raise ValueError(f"neighbors must be >= 1, got {neighbors!r}")
    if not np.isfinite(std_ratio) or std_ratio < 0:
        raise ValueError(f"std_ratio must be >= 0, got {std_ratio!r}")
    n = pts.shape[0]
    if n < 2:
        return np.zeros(n, dtype=bool)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if cell is None:
        extent = np.maximum(hi - lo, 1e-6)
        cell = float(np.cbrt(np.prod(extent) * neighbors / n))
    d = _mean_knn(pts, neighbors, _KnnGrid(lo, hi, cell), _Scratch(n))
    return _outlier_keep(d, std_ratio, two_sided)


