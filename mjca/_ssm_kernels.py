"""Compiled pieces of ``ControlParams.ssm_speed_cap`` (SPEC 10.6; numba, cached on disk like
``mjca._escape_kernels``): the QP escape's test of whether its command's own speed puts the
arm below S_p without opening the separation, and the capped box of its second solve
(``QPEscape._within_separation``), in one call.

``speed_cap_box`` is the composition of the laws of ``mjca.control.ssm``'s public functions
(``separation_speed_cap``, ``opens_separation`` with ``cone_rows``' normal-uncertainty cones),
whose one body each is here (``cap_time``, ``opens_separation``, ``cone_rows_into``: the public
functions call them), and of the obstacles' stillness test; the tests hold them to numpy
oracles of their own. Compiled, a step's test
costs a few microseconds where the numpy calls cost about a millisecond (measured on
``benchmarks/speed_cap_cost.py``'s ``inside`` case: 0.8 ms of ``cone_rows`` and 0.55 ms of
``opens_separation`` a step, against 36 proxsuite calls in 3000 solves: the capped solve itself
was already the active-set certificate's).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._control_kernels import fastest_approach
from ._escape_kernels import closing_rows_into

__all__ = ["speed_cap_box", "cone_speeds", "cone_rows_into", "cone_normals_into", "cone_normals_all",
           "cone_rows_all", "at_rest", "cap_time", "tied_dampers",
           "opens_separation", "predicted_rows_into", "CAP_NUMBERS", "KEEP", "CAPPED", "CONES_NEEDED"]

# The order of ``speed_cap_box``'s ``numbers``: the held separation d (m), S_p (m), v_h (m/s),
# T_r (s), C, Z_d, Z_r (m), the tie (m), the opening speed (m/s), the cones' row count and
# their widest tilt (rad).
CAP_NUMBERS = ("separation", "protective", "human_speed", "reaction", "intrusion", "perception", "position",
               "tie", "opening", "cone_rows", "max_cone_angle")
# ``speed_cap_box``'s answers: the command stands; the capped box is written (solve again);
# the tied dampers' normal cones are needed first (``ssm.normal_cones``; call again with them).
KEEP, CAPPED, CONES_NEEDED = 0, 1, -1


@njit(cache=True, nogil=True)
def cone_normals_into(n, theta, count, max_angle, out):
    """The body of ``mjca.control.ssm.cone_normals`` for one unit normal (3,) ``n`` and
    half-angle ``theta`` (rad) into (count, 3) ``out``: n_i = cos(t) n + sin(t) (cos(phi_i) e_1
    + sin(phi_i) e_2), phi_i = 2 pi i / count, tan(t) = tan(theta) / cos(pi / count), t capped
    at ``max_angle``; e_1 = n x (the axis n is least along, the first of equals), e_2 = n x e_1."""
    least = 0
    for r in range(1, 3):
        if abs(n[r]) < abs(n[least]):
            least = r
    e = np.zeros(3)
    e[least] = 1.0
    e1 = np.empty(3)
    e1[0] = n[1] * e[2] - n[2] * e[1]
    e1[1] = n[2] * e[0] - n[0] * e[2]
    e1[2] = n[0] * e[1] - n[1] * e[0]
    e1 /= math.sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2])
    e2 = np.empty(3)
    e2[0] = n[1] * e1[2] - n[2] * e1[1]
    e2[1] = n[2] * e1[0] - n[0] * e1[2]
    e2[2] = n[0] * e1[1] - n[1] * e1[0]
    tilt = min(math.atan(math.tan(min(theta, max_angle)) / math.cos(math.pi / count)), max_angle)
    for c in range(count):
        phi = 2.0 * math.pi * c / count
        out[c] = math.cos(tilt) * n + math.sin(tilt) * (math.cos(phi) * e1 + math.sin(phi) * e2)


@njit(cache=True, nogil=True)
def cone_rows_into(point, segment, skeleton, jacobians, theta, count, max_angle, out):
    """The body of ``mjca.control.ssm.cone_rows`` for one damper (obstacle point (3,) ``point``
    of ``segment``, half-angle ``theta`` rad) into (count, nq) ``out``, m/rad: the rows n_i^T
    J_P of ``cone_normals_into`` around n = (P - O) / |P - O|, P the point of the segment's axis
    nearest O (sigma along it), J_P = (1 - sigma) J_k + sigma J_(k+1). Returns False (``out``
    zero) where O is on the axis (|P - O| < 1e-12). skeleton (n+1, 3) m, jacobians (n+1, 3, nq)
    m/rad."""
    k = segment
    nq = jacobians.shape[2]
    axis = skeleton[k + 1] - skeleton[k]
    length2 = axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]
    sigma = 0.0
    if length2 > 0.0:
        sigma = ((point[0] - skeleton[k, 0]) * axis[0] + (point[1] - skeleton[k, 1]) * axis[1]
                 + (point[2] - skeleton[k, 2]) * axis[2]) / length2
        sigma = min(max(sigma, 0.0), 1.0)
    n = skeleton[k] + sigma * axis - point
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if not norm >= 1e-12:
        out[:] = 0.0
        return False
    n /= norm
    jac = (1.0 - sigma) * jacobians[k] + sigma * jacobians[k + 1]  # J_P, (3, nq)
    normals = np.empty((count, 3))
    cone_normals_into(n, theta, count, max_angle, normals)
    for c in range(count):
        for i in range(nq):
            out[c, i] = normals[c, 0] * jac[0, i] + normals[c, 1] * jac[1, i] + normals[c, 2] * jac[2, i]
    return True


@njit(cache=True, nogil=True)
def cone_speeds(point, segment, skeleton, jacobians, theta, count, max_angle, qd, out):
    """The rates (m/s) of ``cone_rows_into``'s ``count`` rows around one damper at qd (nq,)
    rad/s into (count,) ``out``, NaN for a row that is zero (``opens_separation`` drops those:
    no constraint; all of them where the point is on the segment's axis)."""
    nq = qd.shape[0]
    rows = np.empty((count, nq))
    cone_rows_into(point, segment, skeleton, jacobians, theta, count, max_angle, rows)
    for c in range(count):
        rate = 0.0
        size = 0.0
        for i in range(nq):
            size += abs(rows[c, i])
            rate += rows[c, i] * qd[i]
        out[c] = rate if size > 0.0 else math.nan


@njit(cache=True, nogil=True)
def cone_normals_all(normal, theta, count, max_angle, out):
    """``cone_normals_into`` of each of (c, 3) ``normal`` and (c,) ``theta`` into (c, count, 3)
    ``out``."""
    for j in range(normal.shape[0]):
        cone_normals_into(normal[j], theta[j], count, max_angle, out[j])


@njit(cache=True, nogil=True)
def cone_rows_all(points, segments, skeleton, jacobians, theta, count, max_angle, out):
    """``cone_rows_into`` of each of (c, 3) ``points``, (c,) ``segments`` and ``theta`` into
    (c, count, nq) ``out``."""
    for j in range(points.shape[0]):
        cone_rows_into(points[j], segments[j], skeleton, jacobians, theta[j], count, max_angle, out[j])


@njit(cache=True, nogil=True)
def at_rest(human_speed, reaction, intrusion, perception, position):
    """S_p,0 = v_h T_r + C + Z_d + Z_r, m: S_p of a robot at rest (``ssm.protective_at_rest``)."""
    return human_speed * reaction + intrusion + perception + position


@njit(cache=True, nogil=True)
def cap_time(separation, human_speed, reaction, intrusion, perception, position):
    """T_max = (d - S_p,0) / v_h, s: the largest stopping time at which S_p does not exceed the
    separation d (m) for a robot point that does not approach (``ssm.separation_speed_cap``);
    NaN where there is none (d not finite, v_h <= 0 or d <= S_p,0)."""
    if not math.isfinite(separation) or not human_speed > 0.0:
        return math.nan
    t_max = (separation - at_rest(human_speed, reaction, intrusion, perception, position)) / human_speed
    return t_max if t_max > 0.0 else math.nan


@njit(cache=True, nogil=True)
def tied_dampers(distance, protective, tie, out):
    """The dampers within ``tie`` (m) of the closest, d_j - min(min_k d_k, S_p) <= tie
    (``ssm.closing_rows``' tied points; ``protective`` S_p, m): their indices into (c,) int64
    ``out``; returns how many."""
    low = protective
    for r in range(distance.shape[0]):
        low = min(low, distance[r])
    nt = 0
    for r in range(distance.shape[0]):
        if distance[r] - low <= tie:
            out[nt] = r
            nt += 1
    return nt


@njit(cache=True, nogil=True)
def opens_separation(a, distance, protective, tie, opening, qd, cones, points, segments, skeleton, jacobians, theta,
                     count, max_angle):
    """The body of ``mjca.control.ssm.opens_separation``: whether qd opens the separation over
    (c,) ``distance``'s tied dampers (``tied_dampers``), their rows (c, nq) ``a`` and, where
    ``cones``, the normal cones of their own obstacle points (c, 3) ``points`` of ``segments``
    (half-angles (c,) ``theta``; ``_opens``)."""
    c = distance.shape[0]
    tied = np.empty(c, dtype=np.int64)
    nt = tied_dampers(distance, protective, tie, tied)
    rates = np.empty(count)
    active = np.arange(c)
    return _opens(a, tied, nt, qd, opening, cones, active, c, theta, points, segments, skeleton, jacobians, count,
                  max_angle, rates) != 0


@njit(cache=True, nogil=True)
def _opens(a, tied, nt, qd, opening, cones, active, n_points, theta, points, segments, skeleton, jacobians,
           count, max_angle, rates):
    """``ssm.opens_separation`` of qd over the nt ``tied`` dampers: 1 where it opens, 0 where
    not, -1 where the tied dampers' own rows open and their cones are not known (``cones``
    False). A payload's damper (active index >= n_points) or one with theta 0 has no cone."""
    for t in range(nt):
        s = 0.0
        for i in range(qd.shape[0]):
            s += a[tied[t], i] * qd[i]
        if not s >= opening:
            return 0
    if not cones:
        return -1
    for t in range(nt):
        j = active[tied[t]]
        if j >= n_points or not theta[j] > 0.0:
            continue
        cone_speeds(points[j], segments[j], skeleton, jacobians, theta[j], count, max_angle, qd, rates)
        for c in range(count):
            if rates[c] < opening:  # (NaN: a zero row, met)
                return 0
    return 1


@njit(cache=True, nogil=True)
def speed_cap_box(qd, arm, has_arm, a, distance, active, points, segments, speeds, skeleton, jacobians,
                  deceleration, theta, cones, numbers, lo, hi, box):
    """Whether the QP escape's command qd must be solved again with the joint speeds capped
    (``QPEscape._within_separation``), and that box: ``KEEP``, ``CAPPED`` (box (2, nq) holds
    lo_c, hi_c) or ``CONES_NEEDED`` (call again with ``cones`` True and ``theta`` of the frame).

    CAPPED where all of these hold (the numpy functions of ``mjca.control.ssm``):
    - the cap exists, |qd_i| <= cap_i = a_i (d - S_p,0) / v_h with S_p,0 = v_h T_r + C + Z_d +
      Z_r (``separation_speed_cap``; none where d is not finite, v_h <= 0 or d <= S_p,0), and
      some joint exceeds it;
    - the active dampers' obstacles are still to within the perception's uncertainty over one
      reaction time: the largest finite approach speed v_k of their segments (payloads'
      dampers not counted) has v_k T_r <= Z_d (no ``speeds``: still). Slowing the arm is safe
      only then: an obstacle that approaches is escaped at the dampers' pace (measured on
      pincer_board: the cap slowed the escape from the board while the sphere fell at 1 m/s,
      102 -> 59 mm);
    - qd, or the arm's measured velocity ``arm`` (where ``has_arm``), does not open the
      separation (``opens_separation`` against S_p' = max(S_p, S_p,0 + v_h max_i |qd_i| / a_i),
      the tie and the opening speed, along each tied damper's cone, ``cone_rows``).
    The box is lo_c = max(lo, min(-cap, hi)), hi_c = min(hi, max(cap, lo)): within this step's
    acceleration box, a joint above the cap decelerating at its limit.

    Args:
        qd, arm: (nq,) rad/s. a: (c, nq) the active obstacle dampers' rows, m/rad; distance:
            (c,) their distances, m; active: (c,) their indices into the damper points (the
            payloads' from len(points) on). points: (P, 3) the obstacles' damper points, m;
            segments: (P,) theirs. speeds: (n,) the segments' approach speeds, m/s (NaN: none),
            or (0,). skeleton (n+1, 3) m, jacobians (n+1, 3, nq) m/rad. deceleration: (nq,)
            rad/s^2, > 0. theta: (P,) the cones' half-angles, rad (read only where ``cones``).
            numbers: ``CAP_NUMBERS``' values. lo, hi: (nq,) this step's box, rad/s.
    """
    nq = qd.shape[0]
    separation, protective, v_h, reaction = numbers[0], numbers[1], numbers[2], numbers[3]
    perception = numbers[5]
    tie, opening = numbers[7], numbers[8]
    count = int(numbers[9])
    max_angle = numbers[10]
    t_max = cap_time(separation, v_h, reaction, numbers[4], perception, numbers[6])
    if not t_max > 0.0:  # (NaN: no cap)
        return KEEP
    rest = at_rest(v_h, reaction, numbers[4], perception, numbers[6])
    over = False
    t_s = 0.0
    for i in range(nq):
        if abs(qd[i]) > deceleration[i] * t_max:
            over = True
        t_s = max(t_s, abs(qd[i]) / deceleration[i])
    if not over:
        return KEEP
    c = distance.shape[0]
    n_points = points.shape[0]
    if speeds.shape[0] > 0:  # the obstacles still over one reaction time
        fastest = fastest_approach(active[:c], segments, speeds, n_points)
        if fastest > -math.inf and not fastest * reaction <= perception:
            return KEEP
    s_p = max(protective, rest + v_h * t_s)
    if c > 0:
        tied = np.empty(c, dtype=np.int64)
        nt = tied_dampers(distance, s_p, tie, tied)
        rates = np.empty(count)
        opens = _opens(a, tied, nt, qd, opening, cones, active, n_points, theta, points, segments, skeleton,
                       jacobians, count, max_angle, rates)
        if opens < 0:
            return CONES_NEEDED
        if opens > 0 and has_arm:
            opens = _opens(a, tied, nt, arm, opening, cones, active, n_points, theta, points, segments, skeleton,
                           jacobians, count, max_angle, rates)
            if opens < 0:
                return CONES_NEEDED
        if opens > 0:
            return KEEP
    else:
        return KEEP  # no damper: opens_separation holds
    for i in range(nq):
        cap = deceleration[i] * t_max
        box[0, i] = max(lo[i], min(-cap, hi[i]))
        box[1, i] = min(hi[i], max(cap, lo[i]))
    return CAPPED


@njit(cache=True, nogil=True)
def _first_bounds(a, distance, protective, band, gain, tie, weight, rows, bounds, scratch):
    """``closing_rows_into``'s first rows of (c,) ``distance``, as (c,) per-damper bounds in
    ``bounds`` (-inf: no row) and (c, nq) weighted rows in ``rows`` (a damper without a row:
    unset); scratch: (2 c,) for the second rows it also writes."""
    c = distance.shape[0]
    closing_rows_into(a, distance, protective, band, gain, 0.0, tie, weight, 1.0, rows, scratch)
    low = protective
    k = 0
    for j in range(c):
        low = min(low, distance[j])
    for j in range(c):
        k += distance[j] - low < band
    for j in range(c - 1, -1, -1):  # the first rows are the dampers within the band, in order
        if distance[j] - low < band:
            k -= 1
            bounds[j] = scratch[k]
            if k != j:
                rows[j] = rows[k]  # (k <= j, from the last: row k is not needed again)
        else:
            bounds[j] = -math.inf


@njit(cache=True, nogil=True)
def _relative_bounds(distance, approach, protective, weight, bounds):
    """Count in (c,) ``bounds`` (``_first_bounds``' weighted first rows of (c,) ``distance``,
    -inf: no row) how much faster each damper's obstacle approaches than the closest's (the
    rows' d_0): b_j = -w max(gain s_j - max(v_j - v_0, 0), 0), with (c,) ``approach`` v_j >= 0
    (m/s) and v_0 the closest damper's, 0 where S_p (``protective``, m) is below every
    distance (S_p does not move with the obstacles); w: ``weight``."""
    c = distance.shape[0]
    low, v_0 = protective, 0.0
    for j in range(c):
        if distance[j] < low:
            low, v_0 = distance[j], approach[j]
    for j in range(c):
        if bounds[j] > -math.inf:
            bounds[j] = min(bounds[j] + weight * max(approach[j] - v_0, 0.0), 0.0)


@njit(cache=True, nogil=True)
def predicted_rows_into(a, distance, active, damper_speeds, payload_segments, speeds, horizon, protective, band, gain,
                        tie, weight, qd, rows, bounds, scratch_rows, scratch_bounds):
    """The body of ``mjca.control.ssm.predicted_closing_rows`` into (k, nq) ``rows`` and (k,)
    ``bounds``: (k, whether qd (nq,) breaks one of them by more than 1e-9 m/s x weight).
    a: (c, nq); distance: (c,) the dampers' distances, m; active: (c,) their indices into the
    damper points (P of them, each with its obstacle's approach speed in (P,) ``damper_speeds``,
    m/s, NaN: none), then the payloads' (their segments ``payload_segments``, whose approach
    speeds are (n,) ``speeds``'); rows, scratch_rows: (2 c, nq); bounds: (4 c,);
    scratch_bounds: (3 c,)."""
    c, nq = a.shape
    if c == 0:
        return 0, False
    predicted = np.empty(c)
    approach = np.empty(c)
    moving = False
    n_points = damper_speeds.shape[0]
    for j in range(c):
        i = active[j]
        if i < n_points:
            v = damper_speeds[i]
        elif speeds.shape[0] > 0:
            v = speeds[payload_segments[i - n_points]]
        else:
            v = math.nan
        v = max(v, 0.0) if math.isfinite(v) else 0.0
        moving = moving or v > 0.0
        approach[j] = v
        predicted[j] = distance[j] - v * horizon
    if not moving:
        return 0, False
    # the rows as they are and on the predicted distances, each with its obstacle's approach
    # relative to the closest's (``_relative_bounds``): kept where tighter than the step's own
    now = scratch_bounds[:c]
    _first_bounds(a, distance, protective, band, gain, tie, weight, scratch_rows, now, scratch_bounds[c:])
    ahead = bounds[c:2 * c]
    _first_bounds(a, predicted, protective, band, gain, tie, weight, rows, ahead, bounds[2 * c:])
    _relative_bounds(predicted, approach, protective, weight, ahead)
    relative = bounds[2 * c:3 * c]
    for j in range(c):
        relative[j] = now[j]
    _relative_bounds(distance, approach, protective, weight, relative)
    k = 0
    broken = False
    for j in range(c):
        bound = max(ahead[j], relative[j])
        if bound > now[j]:  # tighter than the step's row as it is (or the only one)
            rate = 0.0
            for i in range(nq):
                rows[k, i] = rows[j, i] if ahead[j] >= relative[j] else scratch_rows[j, i]
                rate += rows[k, i] * qd[i]
            bounds[k] = bound
            broken = broken or rate < bound - 1e-9 * weight
            k += 1
    return k, broken
