"""Repulsive forces (SPEC 5-6): eq. (6)'s magnitude, the per-segment contributions and the merge
(8) (``mjca.forces``)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import JIT as _JIT

# exp() overflows float64 above about 709.78; any exponent beyond this gives v = 0 to within
# float64 anyway (V_max / e^700 underflows relative to V_max).
MAX_EXPONENT = 700.0


@njit(**_JIT)
def repulsion(d, v_max, rho, alpha):
    """Eq. (6), v(d) = V_max / (1 + exp((2 d / rho - 1) alpha)) for d < rho, 0 beyond (the
    exponent capped at ``MAX_EXPONENT``): the one definition of ``mjca.forces.repulsion_magnitude``
    and of ``segment_forces``."""
    if not d < rho:
        return 0.0
    return v_max / (1.0 + math.exp(min((2.0 * d / rho - 1.0) * alpha, MAX_EXPONENT)))


@njit(**_JIT)
def magnitudes(d, v_max, rho, alpha, out):
    """out[i] = v(d[i]) of ``repulsion`` for a flat array d (``mjca.forces.repulsion_magnitude``)."""
    for i in range(d.shape[0]):
        out[i] = repulsion(d[i], v_max, rho, alpha)


@njit(**_JIT)
def segment_forces(point, column, obstacle, sigma, closest, axis_distance, envelope, v_max, rho, alpha, all_points,
                   direction_tolerance, segment, counts, index, dist, sig):
    """SPEC 5-6 per segment, ``mjca.forces.joint_forces`` before the merge (8).

    From the pairs of a point-segment projection (``mjca.distance.NearPairs``: pair j is
    point[j] against segment column[j], listed in point order for each segment): S_k = the
    points with d_e < rho; O_min the first of the smallest d_e; v of eq. (6) (0 at and beyond
    rho; the exponent capped at 700); u = (P - O) / |P - O| with O = obstacle[j] (the point
    itself, or the nearest point of its shadow; zero on the axis); the direction sums of eq.
    (11) over the points in index order (or u(O_min) in the nearest mode), magnitudes
    (1 - sigma_min) v_min at A and sigma_min v_min at B, a sum shorter than
    ``direction_tolerance`` giving zero.

    Writes segment (n, 2, 3), counts, index (-1: S_k empty), dist (inf), sig (NaN).
    """
    n_pairs = column.shape[0]
    nseg = segment.shape[0]
    for k in range(nseg):
        cnt = 0
        j_min = -1
        d_min = np.inf
        sa0 = 0.0
        sa1 = 0.0
        sa2 = 0.0
        sb0 = 0.0
        sb1 = 0.0
        sb2 = 0.0
        for j in range(n_pairs):
            if column[j] != k:
                continue
            d = envelope[j]
            if not d < rho:
                continue
            cnt += 1
            if d < d_min:
                d_min = d
                j_min = j
            if all_points:
                v = repulsion(d, v_max, rho, alpha)
                r = axis_distance[j]
                if r != 0.0:
                    s = sigma[j]
                    u0 = (closest[j, 0] - obstacle[j, 0]) / r
                    u1 = (closest[j, 1] - obstacle[j, 1]) / r
                    u2 = (closest[j, 2] - obstacle[j, 2]) / r
                    wa = (1.0 - s) * v
                    wb = s * v
                    sa0 += wa * u0
                    sa1 += wa * u1
                    sa2 += wa * u2
                    sb0 += wb * u0
                    sb1 += wb * u1
                    sb2 += wb * u2
        counts[k] = cnt
        for e in range(2):
            for c in range(3):
                segment[k, e, c] = 0.0
        if cnt == 0:
            index[k] = -1
            dist[k] = np.inf
            sig[k] = np.nan
            continue
        s_min = sigma[j_min]
        v_min = repulsion(d_min, v_max, rho, alpha)
        index[k] = point[j_min]
        dist[k] = d_min
        sig[k] = s_min
        if not all_points:
            r = axis_distance[j_min]
            if r != 0.0:
                sa0 = (closest[j_min, 0] - obstacle[j_min, 0]) / r
                sa1 = (closest[j_min, 1] - obstacle[j_min, 1]) / r
                sa2 = (closest[j_min, 2] - obstacle[j_min, 2]) / r
            sb0, sb1, sb2 = sa0, sa1, sa2
        na = math.sqrt(sa0 * sa0 + sa1 * sa1 + sa2 * sa2)
        nb = math.sqrt(sb0 * sb0 + sb1 * sb1 + sb2 * sb2)
        ma = (1.0 - s_min) * v_min
        mb = s_min * v_min
        if na > direction_tolerance:
            segment[k, 0, 0] = ma * (sa0 / na)
            segment[k, 0, 1] = ma * (sa1 / na)
            segment[k, 0, 2] = ma * (sa2 / na)
        if nb > direction_tolerance:
            segment[k, 1, 0] = mb * (sb0 / nb)
            segment[k, 1, 1] = mb * (sb1 / nb)
            segment[k, 1, 2] = mb * (sb2 / nb)


@njit(**_JIT)
def _merge_pair(f1, f2, squeeze_tolerance, out):
    """Eq. (8) for one joint: out (3,) = (F1 + F2) / |F1 + F2| max(|F1|, |F2|); F1 or F2 alone
    where the other is exactly zero; the larger (F1 on a tie) where both are nonzero and
    |F1 + F2| < ``squeeze_tolerance`` (squeezed). Returns squeezed. The one definition of
    ``merge_joints`` and ``mjca.forces.merge_forces``."""
    t0 = f1[0] + f2[0]
    t1 = f1[1] + f2[1]
    t2 = f1[2] + f2[2]
    n1 = math.sqrt(f1[0] * f1[0] + f1[1] * f1[1] + f1[2] * f1[2])
    n2 = math.sqrt(f2[0] * f2[0] + f2[1] * f2[1] + f2[2] * f2[2])
    nt = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    zero1 = n1 == 0.0
    zero2 = n2 == 0.0
    sq = (not zero1) and (not zero2) and nt < squeeze_tolerance
    if zero1:
        for c in range(3):
            out[c] = f2[c]
    elif zero2:
        for c in range(3):
            out[c] = f1[c]
    elif sq:
        for c in range(3):
            out[c] = f1[c] if n1 >= n2 else f2[c]
    else:  # nt >= squeeze_tolerance > 0 here
        scale = max(n1, n2)
        out[0] = t0 / nt * scale
        out[1] = t1 / nt * scale
        out[2] = t2 / nt * scale
    return sq


@njit(**_JIT)
def merge_pairs(f1, f2, squeeze_tolerance, out, squeezed):
    """``_merge_pair`` row by row: (M, 3) f1, f2 into (M, 3) out and (M,) squeezed."""
    for i in range(f1.shape[0]):
        squeezed[i] = _merge_pair(f1[i], f2[i], squeeze_tolerance, out[i])


@njit(**_JIT)
def merge_joints(segment, squeeze_tolerance, forces, squeezed):
    """Eq. (8) at the inner joints (``_merge_pair``), end joints as they are."""
    nseg = segment.shape[0]
    for c in range(3):
        forces[0, c] = segment[0, 0, c]
        forces[nseg, c] = segment[nseg - 1, 1, c]
    squeezed[0] = False
    squeezed[nseg] = False
    for j in range(1, nseg):
        squeezed[j] = _merge_pair(segment[j - 1, 1], segment[j, 0], squeeze_tolerance, forces[j])
