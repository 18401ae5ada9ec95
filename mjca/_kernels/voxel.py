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
def _hash(key, shift, mask):
    return ((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> shift) & mask


#: points whose voxel keys are computed at once (a fixed 32 KB of the caller's, ``keys``)
KEY_BLOCK = 4096


@njit(**_JIT)
def _voxel_keys(points, b0, b1, anchor, voxel_size, keys):
    """keys[:b1 - b0] = the voxel keys of points[b0:b1] (index floor((p - anchor) / voxel_size)
    per axis, offset by 2^20, 21 bits each); False where an index does not fit. No branch, so
    that the compiler vectorises the divisions."""
    a0, a1, a2 = anchor[0], anchor[1], anchor[2]
    bad = False
    for i in range(b0, b1):
        ix = np.int64(math.floor((points[i, 0] - a0) / voxel_size)) + _OFFSET
        iy = np.int64(math.floor((points[i, 1] - a1) / voxel_size)) + _OFFSET
        iz = np.int64(math.floor((points[i, 2] - a2) / voxel_size)) + _OFFSET
        bad |= (ix < 0) | (iy < 0) | (iz < 0) | (ix > _MASK21) | (iy > _MASK21) | (iz > _MASK21)
        keys[i - b0] = (ix << 42) | (iy << 21) | iz
    return not bad


@njit(**_JIT)
def voxel_accumulate(points, n, anchor, voxel_size, table_keys, table_slots, slot_keys, slot_pos, sums, counts, m,
                     keys):
    """Add the first n points to a voxel grid of m voxels so far: Open3D's voxel grid exactly,
    fed in pieces (the image pass's chunks) or at once.

    Voxel index floor((p - anchor) / voxel_size) per axis, as Open3D's
    ``VoxelDownSample(AndTrace)``; each voxel sums its points in input order (``voxel_finish``
    divides by their count, as Open3D's ``AccumulatedPoint`` does). Voxels get their slots in
    the order of their first point. An open-addressing hash table (``table_keys`` int64, -1
    where empty, and ``table_slots`` int32, a power-of-two length S) maps voxel keys to slots;
    per slot its key and table position (``slot_keys``, ``slot_pos``), sum and count, room for
    S / 2 slots. The keys are computed ``KEY_BLOCK`` points at a time into ``keys`` (int64, at
    least that long), a loop the compiler vectorises.

    Consecutive points mostly fall into one voxel (a row of pixels crosses a voxel in a few):
    the current voxel's sum and count are held in registers while its run lasts and stored
    when the key changes (the same additions in the same order, so the same sums bit for bit,
    without a load and store per point).

    Returns (points used, m): fewer points than n where the table is half full (the caller
    grows it with ``voxel_rehash`` and goes on from there), or (-1, m) where a voxel index
    does not fit 21 bits (the caller falls back to numpy; the grid is then unusable until
    emptied).
    """
    size = table_keys.shape[0]
    bits = 0
    while (1 << bits) < size:
        bits += 1
    mask = np.uint64(size - 1)
    shift = np.uint64(64 - bits)
    limit = size // 2
    last = _EMPTY  # the key of the voxel whose running sum is held (no voxel yet)
    slot = 0
    sx = sy = sz = 0.0
    count = np.int64(0)
    block = keys.shape[0]
    for b0 in range(0, n, block):
        b1 = min(b0 + block, n)
        if not _voxel_keys(points, b0, b1, anchor, voxel_size, keys):
            _store(sums, counts, slot, last, sx, sy, sz, count)
            return -1, m
        for i in range(b0, b1):
            key = keys[i - b0]
            if key != last:
                _store(sums, counts, slot, last, sx, sy, sz, count)
                h = _hash(key, shift, mask)
                while True:
                    k = table_keys[h]
                    if k == key:
                        slot = table_slots[h]
                        break
                    if k == _EMPTY:
                        if m >= limit:
                            return i, m
                        table_keys[h] = key
                        table_slots[h] = m
                        slot_keys[m] = key
                        slot_pos[m] = h
                        slot = m
                        sums[m, 0] = 0.0
                        sums[m, 1] = 0.0
                        sums[m, 2] = 0.0
                        counts[m] = 0
                        m += 1
                        break
                    h = (h + np.uint64(1)) & mask
                last = key
                sx, sy, sz, count = sums[slot, 0], sums[slot, 1], sums[slot, 2], counts[slot]
            sx += points[i, 0]
            sy += points[i, 1]
            sz += points[i, 2]
            count += 1
    _store(sums, counts, slot, last, sx, sy, sz, count)
    return n, m


@njit(**_JIT)
def _store(sums, counts, slot, key, sx, sy, sz, count):
    """Write a held running sum back to its slot (none held while key is -1)."""
    if key != _EMPTY:
        sums[slot, 0] = sx
        sums[slot, 1] = sy
        sums[slot, 2] = sz
        counts[slot] = count


@njit(**_JIT)
def voxel_rehash(slot_keys, m, table_keys, table_slots, slot_pos):
    """Insert the m voxels' keys into an empty (all -1) table of another size, slot s at key
    slot_keys[s], updating ``slot_pos``."""
    size = table_keys.shape[0]
    bits = 0
    while (1 << bits) < size:
        bits += 1
    mask = np.uint64(size - 1)
    shift = np.uint64(64 - bits)
    for s in range(m):
        h = _hash(slot_keys[s], shift, mask)
        while table_keys[h] != _EMPTY:
            h = (h + np.uint64(1)) & mask
        table_keys[h] = slot_keys[s]
        table_slots[h] = s
        slot_pos[s] = h


@njit(**_JIT)
def voxel_finish(sums, counts, m, slot_pos, table_keys, out):
    """out[:m] = the m voxels' centroids (sum / count, Open3D's); the table emptied again."""
    for s in range(m):
        c = np.float64(counts[s])
        out[s, 0] = sums[s, 0] / c
        out[s, 1] = sums[s, 1] / c
        out[s, 2] = sums[s, 2] / c
        table_keys[slot_pos[s]] = _EMPTY


@njit(**_JIT)
def min_bound(points, n, out):
    """Component-wise minimum of the first n points into out (3,)."""
    for j in range(3):
        out[j] = np.inf
    for i in range(n):
        for j in range(3):
            if points[i, j] < out[j]:
                out[j] = points[i, j]
