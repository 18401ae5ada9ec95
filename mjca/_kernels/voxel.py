"""The voxel grid (``mjca.cloud.voxel_downsample``, Open3D's exactly)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT


_EMPTY = np.int64(-1)
_OFFSET = np.int64(1 << 20)
_MASK21 = np.int64((1 << 21) - 1)


@njit(**_JIT)
def voxel_centroids(points, n, anchor, voxel_size, table_keys, table_slots, sums, counts, out):
    """One centroid per occupied voxel of the first n points, Open3D's voxel grid exactly.

    Voxel index floor((p - anchor) / voxel_size) per axis, as Open3D's
    ``VoxelDownSample(AndTrace)``; each voxel sums its points in input order and divides by
    their count, as Open3D's ``AccumulatedPoint`` does. Voxels come out in the order of their
    first point. An open-addressing hash table (``table_keys`` int64 and ``table_slots`` int32,
    a power-of-two length >= 2n) maps voxel keys to slots.

    Returns the number of voxels m (centroids in out[:m]), or -1 where a voxel index does not
    fit 21 bits (the caller falls back to numpy).
    """
    size = max(2 * n, 2)
    bits = 1
    while (1 << bits) < size:
        bits += 1
    size = 1 << bits
    if size > table_keys.shape[0]:
        return -1
    mask = np.uint64(size - 1)
    shift = np.uint64(64 - bits)
    for i in range(size):
        table_keys[i] = _EMPTY
    m = 0
    a0, a1, a2 = anchor[0], anchor[1], anchor[2]
    for i in range(n):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        ix = np.int64(math.floor((x - a0) / voxel_size)) + _OFFSET
        iy = np.int64(math.floor((y - a1) / voxel_size)) + _OFFSET
        iz = np.int64(math.floor((z - a2) / voxel_size)) + _OFFSET
        if ix < 0 or iy < 0 or iz < 0 or ix > _MASK21 or iy > _MASK21 or iz > _MASK21:
            return -1
        key = (ix << 42) | (iy << 21) | iz
        h = (np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift
        h &= mask
        while True:
            k = table_keys[h]
            if k == key:
                slot = table_slots[h]
                break
            if k == _EMPTY:
                table_keys[h] = key
                table_slots[h] = m
                slot = m
                sums[m, 0] = 0.0
                sums[m, 1] = 0.0
                sums[m, 2] = 0.0
                counts[m] = 0
                m += 1
                break
            h = (h + np.uint64(1)) & mask
        sums[slot, 0] += x
        sums[slot, 1] += y
        sums[slot, 2] += z
        counts[slot] += 1
    for s in range(m):
        c = np.float64(counts[s])
        out[s, 0] = sums[s, 0] / c
        out[s, 1] = sums[s, 1] / c
        out[s, 2] = sums[s, 2] / c
    return m


@njit(**_JIT)
def min_bound(points, n, out):
    """Component-wise minimum of the first n points into out (3,)."""
    for j in range(3):
        out[j] = np.inf
    for i in range(n):
        for j in range(3):
            if points[i, j] < out[j]:
                out[j] = points[i, j]
