"""Compiled pieces of the QP escape's step (SPEC 10.5; numba, cached on disk like
``mjca._control_kernels``, whose ``velocity_box``, ``damper_rows`` and ``box_projection`` they
build on): ``EscapeQP.solve``'s active-set certificate (``certified_qp``, ``active_set``,
``qp_shortcut``) and the controller's escape geometry in one call (``escape_rows``, of
``escape_dampers``, ``floor_rows`` and ``pincer``). Each equals a numpy expression of
``mjca.control`` (the tests hold them together).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._control_kernels import (box_projection, control_core, damper_rows, fastest_approach, jerk_velocity_box,
                               monitor_rows_at, velocity_box)

__all__ = ["certified_qp", "active_set", "escape_dampers", "floor_rows", "pincer", "escape_rows", "qp_shortcut",
           "closing_rows_into", "control_step", "axis_tie_rows", "ESCAPE_NUMBERS", "CLOSING_NUMBERS"]

# The order of ``control_step``'s ``numbers`` (``Controller`` fills the constants once, the
# frame's age and the braking damper's T_r per step).
ESCAPE_NUMBERS = ("margin", "hold_time", "influence", "stop", "band", "gain", "escape_rate", "floor_on",
                  "floor_height", "floor_influence", "floor_stop", "floor_band", "age", "brake_time")
# The order of ``control_step``'s ``closing`` (``closing_rows_into``'s numbers; on: 1.0 where
# the compiled rows are used, S_p is the step's ``monitor_numbers``' out[4]; step_points: 1.0
# where they are the rows of each damper's point re-found at the step, ``ssm_points = "step"``;
# axis_tie: 1.0 where the opening rows are also written at the axis points tied with each tied
# damper's nearest one, ``ssm_axis_tie``: ``axis_tie_rows``; beyond_dampers: 1.0 where every
# damper point within S_p + band is active for them, ``ssm_beyond_dampers``: ``escape_dampers``).
CLOSING_NUMBERS = ("on", "band", "gain", "opening", "tie", "weight", "opening_weight", "step_points", "axis_tie",
                   "beyond_dampers")


@njit(cache=True, nogil=True)
def _solve_pivoted(mat, rhs):
    """x with mat x = rhs, (k, k) by Gaussian elimination with partial pivoting (mat, rhs are
    overwritten); (x, False) where a pivot is below 1e-12 of the largest entry (singular)."""
    k = mat.shape[0]
    scale = 0.0
    for i in range(k):
        for j in range(k):
            scale = max(scale, abs(mat[i, j]))
    x = np.empty(k)
    if k == 0:
        return x, True
    for c in range(k):
        p = c
        for r in range(c + 1, k):
            if abs(mat[r, c]) > abs(mat[p, c]):
                p = r
        if not abs(mat[p, c]) > 1e-12 * scale:
            return x, False
        if p != c:
            for j in range(k):
                mat[c, j], mat[p, j] = mat[p, j], mat[c, j]
            rhs[c], rhs[p] = rhs[p], rhs[c]
        for r in range(c + 1, k):
            f = mat[r, c] / mat[c, c]
            if f != 0.0:
                for j in range(c, k):
                    mat[r, j] -= f * mat[c, j]
                rhs[r] -= f * rhs[c]
    for i in range(k - 1, -1, -1):
        s = rhs[i]
        for j in range(i + 1, k):
            s -= mat[i, j] * x[j]
        x[i] = s / mat[i, i]
    return x, True


@njit(cache=True, nogil=True)
def _certify(qd_nom, a, b, lo, hi, eps, w1, w2, code, tol, tol_dual):
    """The dampers' QP (``mjca.control.avoidance``) solved on one guessed active set, and
    whether its KKT conditions hold: (qd (n,), ok).

    ``code`` (n + m,) int64: per joint -1 at lo, +1 at hi, 0 free; per damper 0 inactive (its
    multiplier and slack 0), 1 met with equality and no slack (multiplier in [0, w1]), 2 with
    slack (s_j = b_j - a_j qd > 0, multiplier w1 + w2 s_j). The stationarity of the free joints
    and the equalities of the code-1 dampers are solved exactly; ``ok`` where every condition
    the guess did not impose holds: to ``tol`` (m/s, rad/s) free joints within [lo, hi],
    code-2 slacks >= 0 and code-0 dampers met; to ``tol_dual`` the bounds' multipliers >= 0
    and code-1 multipliers in [0, w1].
    The cost being strictly convex, a qd that meets them is the QP's one minimiser."""
    n = qd_nom.shape[0]
    m = b.shape[0]
    qd = np.empty(n)
    free = np.empty(n, dtype=np.int64)
    nf = 0
    for i in range(n):
        if code[i] < 0:
            qd[i] = lo[i]
        elif code[i] > 0:
            qd[i] = hi[i]
        else:
            qd[i] = 0.0
            free[nf] = i
            nf += 1
    tight = np.empty(m, dtype=np.int64)
    nt = 0
    for j in range(m):
        if code[n + j] == 1:
            tight[nt] = j
            nt += 1
    k = nf + nt
    mat = np.zeros((k, k))
    rhs = np.zeros(k)
    # stationarity of free joint i: (1 + eps) qd_i + w2 sum_{slack j} a_ji a_j qd - sum_{tight j} a_ji lam_j
    #                               = qd_nom_i + sum_{slack j} a_ji (w1 + w2 b_j)
    for r in range(nf):
        i = free[r]
        mat[r, r] = 1.0 + eps
        rhs[r] = qd_nom[i]
        for j in range(m):
            if code[n + j] == 2:
                fixed = 0.0
                for c in range(n):
                    if code[c] != 0:
                        fixed += a[j, c] * qd[c]
                rhs[r] += a[j, i] * (w1 + w2 * b[j] - w2 * fixed)
                for c2 in range(nf):
                    mat[r, c2] += w2 * a[j, i] * a[j, free[c2]]
        for t in range(nt):
            mat[r, nf + t] = -a[tight[t], i]
    for t in range(nt):  # a_j qd = b_j
        j = tight[t]
        rhs[nf + t] = b[j]
        for c in range(n):
            if code[c] != 0:
                rhs[nf + t] -= a[j, c] * qd[c]
        for c2 in range(nf):
            mat[nf + t, c2] = a[j, free[c2]]
    x, solved = _solve_pivoted(mat, rhs)
    if not solved:
        return qd, False
    for r in range(nf):
        qd[free[r]] = x[r]
    lam = np.zeros(m)
    for t in range(nt):
        lam[tight[t]] = x[nf + t]
    for j in range(m):
        s = 0.0
        for c in range(n):
            s += a[j, c] * qd[c]
        c = code[n + j]
        if c == 0:
            if not s - b[j] >= -tol:
                return qd, False
        elif c == 1:
            if not (lam[j] >= -tol_dual and lam[j] <= w1 + tol_dual):
                return qd, False
        else:
            slack = b[j] - s
            if not slack >= -tol:
                return qd, False
            lam[j] = w1 + w2 * slack
    for i in range(n):
        if not math.isfinite(qd[i]):
            return qd, False
        if code[i] == 0:
            if not (qd[i] >= lo[i] - tol and qd[i] <= hi[i] + tol):
                return qd, False
        else:
            g = (1.0 + eps) * qd[i] - qd_nom[i]
            for j in range(m):
                g -= a[j, i] * lam[j]
            # at lo the bound pushes up (g >= 0), at hi down (g <= 0); a bound lo = hi holds either way
            if lo[i] < hi[i] and not (g * code[i] <= tol_dual):
                return qd, False
    return qd, True


@njit(cache=True, nogil=True)
def certified_qp(qd_nom, a, b, lo, hi, eps, w1, w2, codes, count, tol, tol_dual):
    """The first of ``count`` guessed active sets (rows of (K, n + m) ``codes``, ``_certify``'s
    encoding) whose KKT conditions hold: (qd (n,) clipped to [lo, hi], its row), or row -1."""
    for r in range(count):
        qd, ok = _certify(qd_nom, a, b, lo, hi, eps, w1, w2, codes[r], tol, tol_dual)
        if ok:
            for i in range(qd.shape[0]):
                qd[i] = min(max(qd[i], lo[i]), hi[i])
            return qd, r
    return np.zeros(qd_nom.shape[0]), -1


@njit(cache=True, nogil=True)
def active_set(qd, a, b, lo, hi, delta):
    """The active set of a QP solution qd (n,) (``_certify``'s (n + m,) encoding): joints within
    ``delta`` of a bound at it, dampers with more slack than ``delta`` code 2, met within
    ``delta`` code 1, else 0."""
    n = qd.shape[0]
    m = b.shape[0]
    code = np.zeros(n + m, dtype=np.int64)
    for i in range(n):
        if qd[i] <= lo[i] + delta:
            code[i] = -1
        elif qd[i] >= hi[i] - delta:
            code[i] = 1
    for j in range(m):
        s = 0.0
        for c in range(n):
            s += a[j, c] * qd[c]
        if b[j] - s > delta:
            code[n + j] = 2
        elif abs(s - b[j]) <= delta:
            code[n + j] = 1
    return code


@njit(cache=True, nogil=True)
def escape_dampers(a, geometric, segments, speeds, age, influence, stop, band, gain, escape_rate,
                   a_floor, b_floor, b_floor_still, qd_nom, acceleration, brake_time, ssm_reach):
    """The QP escape's active velocity dampers at this step (``mjca.control.avoidance``'s
    module docstring; ``Controller._escape``), the floor's after the obstacles'.

    Args:
        a: (m, nq) the dampers' rows, m/rad; geometric: (m,) their distances, m; segments:
            (m,) the segment of each (``damper_rows``, payloads' rows stacked after).
        speeds: (n,) each segment's approach speed, m/s (NaN: none), or (0,): not counted.
        age: t - t_frame, s (>= 0). influence, stop, band = influence - stop: d_i, d_s, m;
            gain: xi, m/s; escape_rate: the still world's pace (``qp_escape.ESCAPE_RATE``), m/s.
        a_floor, b_floor, b_floor_still: the floor's rows (``floor_rows``).
        qd_nom: (nq,) the task's command, rad/s; acceleration: (nq,) a_max, rad/s^2;
            brake_time: T_r of the braking damper, s (< 0: no braking damper).

    A damper is active where d_j = geometric_j - max(0, v_k) age < d_i and its row is not zero
    (sum |a_j| > 1e-9). Returns (a (r, nq), b (r,) = max(0, v_k) - xi (d_j - d_s) / band,
    b_still (r,) = min(-xi (geometric_j - d_s) / band, escape_rate), active (c,) the active
    dampers' indices, their distances d_j (c,), m), r = c + the floor's rows.

    The braking damper (``brake_time`` >= 0, ``ControlParams.braking_damper``): w_j =
    sqrt(2 (|a_j| . a_max) max(d_j - d_s, 0)) is the approach speed the point can still shed
    before d_s at the joints' acceleration limits. A row beyond d_i is active where d_j - v_k
    T_r < d_i (its obstacle can be within d_i by the next reaction) and the task's command
    breaks that law (v_k - a_j qd_nom > w_j), and allows the rate min(xi (d_j - d_s) / band,
    w_j); within d_i the linear law alone (tightening it there, measured on ``squeeze``, made
    both sides' rows infeasible together and their slack closed on one: 0.38 s of SSM
    violation against 0.10).

    ``ssm_reach`` (m; -inf: none, ``ControlParams.ssm_beyond_dampers``): a row with d_j below
    it (S_p + the closing rows' band) is active beyond d_i too, for speed and separation
    monitoring's closing rows, which are written for the active dampers: its own bound is then
    the linear law's without the approach speed, b = -xi (d_j - d_s) / band (or the braking
    damper's rate), which lets the point approach faster than xi: the closing rows decide.
    """
    m, nq = a.shape
    nf = b_floor.shape[0]
    use_speed = speeds.shape[0] > 0
    keep = np.empty(m, dtype=np.int64)
    speed = np.empty(m)
    distance = np.empty(m)
    braking = np.empty(m)
    monitored = np.empty(m, dtype=np.bool_)  # active for the closing rows alone (``ssm_reach``)
    c = 0
    for j in range(m):
        v = 0.0
        if use_speed:
            v = speeds[segments[j]]
            v = max(v, 0.0) if math.isfinite(v) else 0.0
        d = geometric[j] - v * age
        row = 0.0
        a_normal = 0.0  # |a_j| . a_max: the most the joints' accelerations recede the point, m/s^2
        command = 0.0
        for i in range(nq):
            row += abs(a[j, i])
            a_normal += abs(a[j, i]) * acceleration[i]
            command += a[j, i] * qd_nom[i]
        w = math.inf
        if brake_time >= 0.0:
            w = math.sqrt(2.0 * a_normal * max(d - stop, 0.0))
        on = d < influence or (brake_time >= 0.0 and d - v * brake_time < influence and v - command > w)
        if (on or d < ssm_reach) and row > 1e-9:
            keep[c] = j
            speed[c] = v
            distance[c] = d
            braking[c] = w
            monitored[c] = not on
            c += 1
    out_a = np.empty((c + nf, nq))
    b = np.empty(c + nf)
    b_still = np.empty(c + nf)
    for r in range(c):
        j = keep[r]
        out_a[r] = a[j]
        rate = gain * (distance[r] - stop) / band
        if distance[r] >= influence:  # beyond d_i: the braking damper's law alone acts
            rate = min(rate, braking[r])
        b[r] = -rate if monitored[r] else speed[r] - rate
        b_still[r] = min(-gain * (geometric[j] - stop) / band, escape_rate)
    for r in range(nf):
        out_a[c + r] = a_floor[r]
        b[c + r] = b_floor[r]
        b_still[c + r] = b_floor_still[r]
    return out_a, b, b_still, keep[:c].copy(), distance[:c].copy()


@njit(cache=True, nogil=True)
def floor_rows(skeleton, jacobians, bottom_radius, floor_height, influence, stop, band, gain, escape_rate):
    """The floor's velocity dampers (``ControlParams.floor_height``; ``Controller._escape``):
    for each skeleton point k >= 1 with d_k = z_k - r_k - floor_height < ``influence`` (r_k:
    (n+1,) ``bottom_radius``, the larger radius of the segments meeting at k), the row J_k's z
    row, b = -xi (d_k - stop) / band and min(b, escape_rate). Returns (a (m, nq), b, b_still)."""
    nq = jacobians.shape[2]
    rows = np.empty(skeleton.shape[0], dtype=np.int64)
    d = np.empty(skeleton.shape[0])
    m = 0
    for k in range(1, skeleton.shape[0]):
        dk = skeleton[k, 2] - bottom_radius[k] - floor_height
        if dk < influence:
            rows[m] = k
            d[m] = dk
            m += 1
    a = np.empty((m, nq))
    b = np.empty(m)
    b_still = np.empty(m)
    for r in range(m):
        a[r] = jacobians[rows[r], 2]
        b[r] = -gain * (d[r] - stop) / band
        b_still[r] = min(b[r], escape_rate)
    return a, b, b_still


@njit(cache=True, nogil=True)
def pincer(points, segments, skeleton):
    """Whether two (m, 3) damper ``points`` of one segment (``segments`` (m,)) lie on opposite
    sides of it on (n+1, 3) ``skeleton``: the normals from each to its nearest axis point have
    a negative dot product: the first-order escape from one is into the other."""
    m = points.shape[0]
    normals = np.empty((m, 3))
    for j in range(m):
        k = segments[j]
        sx, sy, sz = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
        ex, ey, ez = skeleton[k + 1, 0] - sx, skeleton[k + 1, 1] - sy, skeleton[k + 1, 2] - sz
        length2 = max(ex * ex + ey * ey + ez * ez, 1e-12)
        sigma = ((points[j, 0] - sx) * ex + (points[j, 1] - sy) * ey + (points[j, 2] - sz) * ez) / length2
        sigma = min(max(sigma, 0.0), 1.0)
        nx = sx + sigma * ex - points[j, 0]
        ny = sy + sigma * ey - points[j, 1]
        nz = sz + sigma * ez - points[j, 2]
        norm = max(math.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
        normals[j, 0], normals[j, 1], normals[j, 2] = nx / norm, ny / norm, nz / norm
    for j in range(m):
        for l in range(j + 1, m):
            if segments[l] == segments[j]:
                dot = normals[j, 0] * normals[l, 0] + normals[j, 1] * normals[l, 1] + normals[j, 2] * normals[l, 2]
                if dot < 0.0:
                    return True
    return False


@njit(cache=True, nogil=True)
def escape_rows(q, qd_previous, bounds, unbounded, margin, hold_time, h, points, segments, skeleton, jacobians,
                radii, extra_a, extra_distance, extra_segments, speeds, age, influence, stop, band, gain,
                escape_rate, floor_on, bottom_radius, floor_height, floor_influence, floor_stop, floor_band,
                qd_nom, acceleration, brake_time, ssm_reach, qdd_previous):
    """A QP step's geometry in one call (``Controller._escape``): the velocity box, the still
    world's box, the active dampers and the pincer test, each as its own kernel above.

    Args:
        q, qd_previous: (nq,) rad, rad/s. bounds: (5, nq) ``control_core``'s bounds (``BOUNDS``),
            or (6, nq) with the QP's jerk limits last (rad/s^3: the box then also holds each
            joint's acceleration within them of qdd_previous (nq,) rad/s^2, the last command's:
            ``jerk_velocity_box``; (0,) otherwise); unbounded: (nq,) inf (the still world's
            acceleration); margin rad, hold_time, h s.
        points, segments: (m, 3) the held damper points and (m,) their segments; skeleton,
            jacobians, radii: this step's (``damper_rows``). extra_a, extra_distance,
            extra_segments: rows stacked after (the payloads': (p, nq), (p,), (p,)).
        speeds, age, influence, stop, band, gain, escape_rate: ``escape_dampers``'.
        floor_on: whether the floor has dampers; bottom_radius, floor_height, floor_influence,
            floor_stop, floor_band: ``floor_rows``' (the gain is ``gain``).
        qd_nom, acceleration, brake_time: ``escape_dampers``' braking damper; ssm_reach: its
            reach of the closing rows beyond d_i (m; -inf: none).

    Returns (lo, hi, lo_still, hi_still (nq,) rad/s; a (r, nq), b (r,), b_still (r,), active
    (c,) of ``escape_dampers``; the floor's row count; the pincer test of ``points``; the
    active dampers' distances (c,), m).
    """
    if bounds.shape[0] > 5:
        lo, hi = jerk_velocity_box(q, qd_previous, qdd_previous, bounds[0], bounds[1], bounds[2], bounds[3],
                                   bounds[5], margin, hold_time, h)
    else:
        lo, hi = velocity_box(q, qd_previous, bounds[0], bounds[1], bounds[2], bounds[3], margin, hold_time, h)
    lo_still, hi_still = velocity_box(q, qd_previous, bounds[0], bounds[1], bounds[2], unbounded, margin,
                                      hold_time, h)
    nq = q.shape[0]
    if floor_on:
        a_floor, b_floor, b_floor_still = floor_rows(skeleton, jacobians, bottom_radius, floor_height,
                                                     floor_influence, floor_stop, floor_band, gain, escape_rate)
    else:
        a_floor, b_floor, b_floor_still = np.empty((0, nq)), np.empty(0), np.empty(0)
    a, geometric = damper_rows(points, segments, skeleton, jacobians, radii)
    m, p = a.shape[0], extra_a.shape[0]
    if p:
        a_all = np.empty((m + p, nq))
        geometric_all = np.empty(m + p)
        segments_all = np.empty(m + p, dtype=np.int64)
        a_all[:m] = a
        a_all[m:] = extra_a
        geometric_all[:m] = geometric
        geometric_all[m:] = extra_distance
        segments_all[:m] = segments
        segments_all[m:] = extra_segments
        a, geometric, segments_used = a_all, geometric_all, segments_all
    else:
        segments_used = segments
    a, b, b_still, active, distance = escape_dampers(a, geometric, segments_used, speeds, age, influence, stop, band, gain,
                                           escape_rate, a_floor, b_floor, b_floor_still, qd_nom, acceleration,
                                           brake_time, ssm_reach)
    squeezed = m >= 2 and pincer(points, segments, skeleton)
    return lo, hi, lo_still, hi_still, a, b, b_still, active, b_floor.shape[0], squeezed, distance


@njit(cache=True, nogil=True)
def qp_shortcut(qd_nom, a, b, lo, hi, eps, w1, w2, codes, count, tol, tol_dual):
    """``EscapeQP.solve`` before proxsuite: (qd (n,), slack (m,) = max(b - a qd, 0), how):
    how -2 where the box projection meets every damper (``box_projection``; slack 0), the row
    of ``codes`` whose active set is certified (``certified_qp``), or -1: neither (proxsuite)."""
    nominal, met = box_projection(qd_nom, a, b, lo, hi, eps)
    m = b.shape[0]
    if met:
        return nominal, np.zeros(m), -2
    if count == 0:
        return nominal, np.zeros(m), -1
    qd, row = certified_qp(qd_nom, a, b, lo, hi, eps, w1, w2, codes, count, tol, tol_dual)
    slack = np.zeros(m)
    if row >= 0:
        for j in range(m):
            s = 0.0
            for i in range(qd.shape[0]):
                s += a[j, i] * qd[i]
            slack[j] = max(b[j] - s, 0.0)
    return qd, slack, row


@njit(cache=True, nogil=True)
def closing_rows_into(a, distance, protective, band, gain, opening, tie, weight, opening_weight, rows, bounds):
    """The body of ``mjca.control.ssm.closing_rows`` (the law and its reasons are written
    there; this is its one definition, which ``closing_rows`` and the QP step's
    ``control_step`` both call), into (k, nq) ``rows`` and (k,) ``bounds``: returns k.
    a: (m, nq); distance: (m,); protective: S_p, m; rows and bounds at least 2 m long."""
    m, nq = a.shape
    if m == 0:
        return 0
    low = distance[0]
    for j in range(1, m):
        low = min(low, distance[j])
    low = min(low, protective)
    scale = -weight * gain
    k = 0
    for j in range(m):
        r = distance[j] - low
        if r < band:
            for i in range(nq):
                rows[k, i] = weight * a[j, i]
            bounds[k] = scale * (max(r - tie, 0.0) / (band - tie))
            k += 1
    for j in range(m):
        if distance[j] - low <= tie:
            for i in range(nq):
                rows[k, i] = opening_weight * a[j, i]
            bounds[k] = opening_weight * opening
            k += 1
    return k


@njit(cache=True, nogil=True)
def axis_tie_rows(points, segments, active, distance, skeleton, jacobians, radii, protective, tie, opening,
                  opening_weight, qd_last, at_rest, speeds, reaction, rows, bounds, room):
    """``ControlParams.ssm_axis_tie``: the opening rows of ``closing_rows_into`` at the robot's
    axis points tied with each tied damper's nearest one.

    A damper's obstacle point O (``points`` (m, 3), of segment ``segments`` (m,)) is nearest
    the capsule of its skeleton segment at the axis point A(s0); its distance d = ``distance``
    (of the c ``active`` dampers, indices into points; the payloads' from m on are skipped) is
    a perceived one, within the tie of the truth, so where d - low <= tie (low = min(min d, S_p),
    ``closing_rows_into``'s) the true nearest axis point may be any A(s) whose distance to O is
    within low + tie: |A(s) - O| <= g0 + (tie - (d - low)), g0 = |A(s0) - O|. At each end of
    that stretch of the axis 5 mm or more from A(s0) where the link, turning, closes on O
    faster under the last command ``qd_last`` (nq,) than the nearest point does (n(s)^T J(s)
    qd_last below n(s0)^T J(s0) qd_last; n(s) the unit vector from O to A(s), J(s) the axis
    point's Jacobian), the row ``opening_weight`` n(s)^T J(s) with the bound
    ``opening_weight`` ``opening``: the nearest point may recede while the link closes on the
    obstacle at another point of the stretch (measured on ``squeeze``: the forearm's true
    nearest point to the sphere 0.19 of its length from the damper's, closing at 0.04 m/s
    while the damper's receded at 0.07).

    Only where no speed cap may act instead (``_ssm_kernels.speed_cap_box``): the smallest d
    below ``at_rest`` (S_p of a still arm, m), or the active dampers' obstacles still (their
    segments' largest finite approach speed of (n,) ``speeds`` times ``reaction`` T_r, s, at
    most half the tie; (0,) speeds: still): an escape from an approaching obstacle is the
    dampers' (measured on ``pincer_board`` with the rows there too: 164 -> 80 mm, the board's
    rows pressing the forearm onto the falling sphere). Into (room, nq) ``rows``, (room,)
    ``bounds``: returns the count."""
    c = active.shape[0]
    m = points.shape[0]
    nq = jacobians.shape[2]
    if c == 0 or room <= 0:
        return 0
    low = distance[0]
    for r in range(1, c):
        low = min(low, distance[r])
    if not low < at_rest and speeds.shape[0] > 0:  # a cap may exist: only where the obstacles are still
        fastest = fastest_approach(active[:c], segments, speeds, m)
        if fastest > -math.inf and not fastest * reaction <= 0.5 * tie:
            return 0
    low = min(low, protective)
    n = 0
    for r in range(c):
        j = active[r]
        if j >= m:
            continue
        spare = tie - (distance[r] - low)
        if spare < 0.0:
            continue
        k = segments[j]
        ax, ay, az = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
        ex, ey, ez = skeleton[k + 1, 0] - ax, skeleton[k + 1, 1] - ay, skeleton[k + 1, 2] - az
        length2 = ex * ex + ey * ey + ez * ez
        if not length2 > 0.0:
            continue
        length = math.sqrt(length2)
        ox, oy, oz = points[j, 0] - ax, points[j, 1] - ay, points[j, 2] - az
        s0 = min(max((ox * ex + oy * ey + oz * ez) / length2, 0.0), 1.0)
        gx, gy, gz = s0 * ex - ox, s0 * ey - oy, s0 * ez - oz
        g0 = math.sqrt(gx * gx + gy * gy + gz * gz)
        # the stretch: |s e - o|^2 = L^2 s^2 - 2 s (o . e) + |o|^2 <= (g0 + spare)^2 (its roots; s0 an
        # end where the foot is clipped, the stretch then on one side of it)
        along = ox * ex + oy * ey + oz * ez
        disc = along * along - length2 * (ox * ox + oy * oy + oz * oz - (g0 + spare) ** 2)
        root = math.sqrt(max(disc, 0.0))
        # the nearest point's rate under the last command
        base = 0.0
        if g0 >= 1e-12:
            for i in range(nq):
                ja = (gx * jacobians[k, 0, i] + gy * jacobians[k, 1, i] + gz * jacobians[k, 2, i]) / g0
                jb = (gx * jacobians[k + 1, 0, i] + gy * jacobians[k + 1, 1, i] + gz * jacobians[k + 1, 2, i]) / g0
                base += ((1.0 - s0) * ja + s0 * jb) * qd_last[i]
        for side in range(2):
            s = (along - root) / length2 if side == 0 else (along + root) / length2
            s = min(max(s, 0.0), 1.0)
            if abs(s - s0) * length < 0.005 or n >= room:
                continue
            rx, ry, rz = s * ex - ox, s * ey - oy, s * ez - oz
            norm = math.sqrt(rx * rx + ry * ry + rz * rz)
            if not norm >= 1e-12:
                continue
            nx, ny, nz = rx / norm, ry / norm, rz / norm
            rate = 0.0
            for i in range(nq):
                ja = nx * jacobians[k, 0, i] + ny * jacobians[k, 1, i] + nz * jacobians[k, 2, i]
                jb = nx * jacobians[k + 1, 0, i] + ny * jacobians[k + 1, 1, i] + nz * jacobians[k + 1, 2, i]
                rows[n, i] = opening_weight * ((1.0 - s) * ja + s * jb)
                rate += ((1.0 - s) * ja + s * jb) * qd_last[i]
            if rate >= base:  # the link's turning under the last command opens this end no slower
                continue
            bounds[n] = opening_weight * opening
            n += 1
    return n


@njit(cache=True, nogil=True)
def _certified_first(guesses, how):
    """Swap recent active set ``how`` of (S, n_q) int64 ``guesses`` into row 0, as
    ``EscapeQP._solve`` reorders its guesses after a certified one."""
    for i in range(guesses.shape[1]):
        swap = guesses[0, i]
        guesses[0, i] = guesses[how, i]
        guesses[how, i] = swap


@njit(cache=True, nogil=True)
def control_step(mass, jacobians, forces, skeleton, q, qd_state, qdd_state, qd_previous, q_posture, target, v_des,
                 attract, feedforward, gains, sg_row, sg_buffer, sg_slot, bounds, h, out, qp, unbounded, numbers,
                 points, segments, radii, extra_a, extra_distance, extra_segments, speeds, bottom_radius,
                 acceleration, box, a_out, b_out, b_still_out, active_out, distance_out, closing, ssm_out, qp_numbers,
                 codes, filled, qd_first, slack_first, steer, steer_numbers, qd_steered, qd_nominal, step_segments,
                 a_step, d_step):
    """A control step's command in one call (``Controller._control``): ``control_core`` and,
    where ``qp``, the escape's geometry (``escape_rows``) for its command.

    Args:
        mass ... h: ``control_core``'s, the end effector the last of (n+1, 3) ``skeleton``;
            qd_previous: (nq,) overwritten with the last command (qd_state before the step).
        out: (4 nq + 6,) this step's qd, qdd, f_att (3,), tau_att, tau_rep and end effector (3,).
        qp: the QP mode. unbounded, points, segments, radii, extra_*, speeds, bottom_radius,
            acceleration: ``escape_rows``'; numbers: its scalars in the order of ``ESCAPE_NUMBERS``.
        box: (4, nq) escape_rows' lo, hi, lo_still, hi_still; a_out (r_max, nq), b_out,
            b_still_out, distance_out (r_max,), active_out (r_max,) int64: its rows (r_max at
            least three times the damper points and extra rows, plus the skeleton's points).
        closing: ``CLOSING_NUMBERS``' values; ssm_out: the step's ``monitor_numbers`` out.
        qp_numbers: ``EscapeQP.numbers`` (eps, w1, w2, the certificate's tolerances); codes,
            filled: ``EscapeQP.codes`` and ``filled`` (the recent active sets per row count,
            reordered as ``EscapeQP._solve`` does); qd_first (nq,), slack_first (r_max,): the
            escape's first solve's answer.
        steer (nq,), steer_numbers (on, the point's speed along steer, m/s per unit, the slack
            that counts as none: ``SLACK_TOLERANCE``, then four flags, see final), qd_steered
            (nq,): in a pincer, the frame's look-ahead escape and its steered solve's answer.
        qd_nominal (nq,): where final > 0, this step's qd before the escape (the objective of
            the first solve: ``QPEscape._fast_separation`` solves again from it where SSM may
            cap the escape's speed).
        step_segments (3, m, 3), a_step (r_max, nq), d_step (r_max,): where closing[7] > 0
            (``ssm_points = "step"``), the m damper points' obstacle segments (starts, offsets)
            and the points re-found on them at this step (written), and the monitoring's rows
            and distances of the c active dampers at those points (``monitor_rows_at``,
            written): the closing rows are theirs.

    Returns (ok, error m, the active obstacle dampers c, the floor's rows, the pincer test, the
    closing rows k, how, slack, need, how_steered, slack_steered, final): ``control_core``'s ok and error; the escape's rows are the
    first c + floor rows of the buffers, then (where closing[0] > 0) k rows of
    ``closing_rows_into`` of the c obstacle dampers and, where closing[8] > 0
    (``ssm_axis_tie``), ``axis_tie_rows``' after them (b_still_out not set for them); its active
    dampers' indices and distances the first c. Where ``qp``, there are no rows at all and
    ``ok``, out's qd is clip(qd, lo, hi) and its qdd (qd - qd_previous) / h. Where there are
    rows, the escape's first QP (``QPEscape._escape``: this step's qd as the objective, every
    row, the acceleration's box) through ``qp_shortcut``: how is its answer's (-2 the box
    projection, >= 0 a certified active set, -1 none: proxsuite's to solve; -3 no rows), in
    qd_first and the first c + floor + k of slack_first, slack the sum of the first c + floor
    (the dampers' and the floor's, not the closing rows'), need the largest b of those (-inf:
    no row). Where steer_numbers[0] > 0 (the frame's look-ahead found an escape), the pincer
    test holds, a damper asks the arm to recede (need > 0) and the first answer needs no slack
    (slack <= steer_numbers[2]: no still-world solve), the escape's steered QP
    (``QPEscape._escape``: the objective steer scaled to need at the worst damper's point, every
    row) through ``qp_shortcut`` as well: how_steered as how (-3: not tried), its answer in
    qd_steered, slack_steered its sum over the first c + floor rows. final: 1 where the first
    answer is the escape's command, 2 the steered one (``QPEscape._escape``'s conditions, with
    steer_numbers[3:7]'s flags), then written to out's qd and qdd and to qd_state, qdd_state as
    where there are no rows; 0: the escape is the caller's to solve.
    """
    nq = q.shape[0]
    nf = skeleton.shape[0]
    # the last command's acceleration, for the QP's jerk box (control_core writes this step's)
    qdd_previous = np.empty(nq if qp and bounds.shape[0] > 5 else 0)
    for i in range(nq):
        qd_previous[i] = qd_state[i]
    for i in range(qdd_previous.shape[0]):
        qdd_previous[i] = qdd_state[i]
    ok, qd, qdd, f_att, tau_att, tau_rep, error = control_core(
        mass, jacobians, forces, skeleton[nf - 1], q, qd_state, qdd_state, q_posture, target, v_des, attract,
        feedforward, gains, sg_row, sg_buffer, sg_slot, bounds, h,
    )
    for i in range(nq):
        out[i] = qd[i]
        out[nq + i] = qdd[i]
        out[2 * nq + 3 + i] = tau_att[i]
        out[3 * nq + 3 + i] = tau_rep[i]
    for k in range(3):
        out[2 * nq + k] = f_att[k]
        out[4 * nq + 3 + k] = skeleton[nf - 1, k]
    if not ok or not qp:
        return ok, error, 0, 0, False, 0, -3, 0.0, -np.inf, -3, 0.0, 0
    # ``ssm_beyond_dampers``: every damper point within S_p + the closing band is active
    ssm_reach = ssm_out[4] + closing[1] if closing[0] > 0.0 and closing[9] > 0.0 else -np.inf
    lo, hi, lo_v, hi_v, a, b, b_still, active, n_floor, squeezed, distance = escape_rows(
        q, qd_previous, bounds, unbounded, numbers[0], numbers[1], h, points, segments, skeleton, jacobians, radii,
        extra_a, extra_distance, extra_segments, speeds, numbers[12], numbers[2], numbers[3], numbers[4],
        numbers[5], numbers[6], numbers[7] > 0.0, bottom_radius, numbers[8], numbers[9], numbers[10], numbers[11],
        qd, acceleration, numbers[13], ssm_reach, qdd_previous,
    )
    box[0] = lo
    box[1] = hi
    box[2] = lo_v
    box[3] = hi_v
    r = b.shape[0]
    c = active.shape[0]
    a_out[:r] = a
    b_out[:r] = b
    b_still_out[:r] = b_still
    active_out[:c] = active
    distance_out[:c] = distance
    if r == 0:
        for i in range(nq):
            v = min(max(qd[i], lo[i]), hi[i])
            a_i = (v - qd_previous[i]) / h
            out[i] = v
            out[nq + i] = a_i
            qd_state[i] = v
            qdd_state[i] = a_i
    k = 0
    if closing[0] > 0.0 and c > 0:
        # S_p of a still arm (T_s = 0): S_p less the person's travel in T_s, the arm's and B
        at_rest = ssm_out[4] - ssm_out[1] * ssm_out[2] - ssm_out[6] - ssm_out[3]
        if closing[7] > 0.0:  # the monitoring's rows at each damper's point re-found at this step
            monitor_rows_at(step_segments[0], step_segments[1], segments, points, active, a[:c], distance, skeleton,
                            jacobians, radii, step_segments[2], a_step[:c], d_step[:c])
            k = closing_rows_into(a_step[:c], d_step[:c], ssm_out[4], closing[1], closing[2], closing[3],
                                  closing[4], closing[5], closing[6], a_out[r:], b_out[r:])
            if closing[8] > 0.0:  # ``ssm_axis_tie``: the tied axis points' opening rows after them
                k += axis_tie_rows(step_segments[2], segments, active, d_step[:c], skeleton, jacobians, radii,
                                   ssm_out[4], closing[4], closing[3], closing[6], qd_previous, at_rest, speeds,
                                   ssm_out[11], a_out[r + k:], b_out[r + k:], a_out.shape[0] - r - k)
        else:
            k = closing_rows_into(a[:c], distance, ssm_out[4], closing[1], closing[2], closing[3], closing[4],
                                  closing[5], closing[6], a_out[r:], b_out[r:])
            if closing[8] > 0.0:
                k += axis_tie_rows(points, segments, active, distance, skeleton, jacobians, radii, ssm_out[4],
                                   closing[4], closing[3], closing[6], qd_previous, at_rest, speeds, ssm_out[11],
                                   a_out[r + k:], b_out[r + k:], a_out.shape[0] - r - k)
    how, slack, need = -3, 0.0, -np.inf
    for j in range(r):
        need = max(need, b_out[j])
    if r > 0:
        rows = r + k
        guesses = codes[rows]
        qd_s, slack_s, how = qp_shortcut(qd, a_out[:rows], b_out[:rows], lo, hi, qp_numbers[0], qp_numbers[1],
                                         qp_numbers[2], guesses, filled[rows], qp_numbers[3], qp_numbers[4])
        if how > 0:  # the certified set first (``EscapeQP._solve``)
            _certified_first(guesses, how)
        if how != -1:
            for i in range(nq):
                qd_first[i] = qd_s[i]
            for j in range(rows):
                slack_first[j] = slack_s[j]
            for j in range(r):
                slack += slack_s[j]
    how_steered, slack_steered = -3, 0.0
    if steer_numbers[0] > 0.0 and squeezed and c > 0 and need > 0.0 and how != -1 and slack <= steer_numbers[2]:
        rows = r + k
        guesses = codes[rows]
        speed = steer_numbers[1]
        scale = min(1.0, need / speed) if speed > 0.0 else 1.0
        objective = np.empty(nq)
        for i in range(nq):
            objective[i] = steer[i] * scale
        qd_s, slack_s, how_steered = qp_shortcut(objective, a_out[:rows], b_out[:rows], lo, hi, qp_numbers[0],
                                                 qp_numbers[1], qp_numbers[2], guesses, filled[rows], qp_numbers[3],
                                                 qp_numbers[4])
        if how_steered > 0:
            _certified_first(guesses, how_steered)
        if how_steered != -1:
            for i in range(nq):
                qd_steered[i] = qd_s[i]
            for j in range(r):
                slack_steered += slack_s[j]
    # the command, where one of these answers is the escape's (``QPEscape._escape`` would return
    # it: steer_numbers[3] > 0 where the step may take them, [4] the frame's look-ahead is
    # computed, [5] it found no escape, [6] its inputs are held)
    final = 0
    if r > 0 and steer_numbers[3] > 0.0:
        if how != -1:
            if c == 0:  # the floor's rows alone
                final = 1
            elif slack <= steer_numbers[2]:
                if not squeezed:
                    final = 1
                elif need > 0.0:  # a pincer with nothing to steer along
                    if steer_numbers[4] > 0.0 and steer_numbers[5] > 0.0:
                        final = 1
                elif steer_numbers[4] > 0.0 or steer_numbers[6] > 0.0:  # nothing asks to recede
                    final = 1
        if final == 0 and (how_steered == -2 or how_steered >= 0):
            final = 2
    if final > 0:
        for i in range(nq):
            qd_nominal[i] = qd[i]
            v = qd_first[i] if final == 1 else qd_steered[i]
            a_i = (v - qd_previous[i]) / h
            out[i] = v
            out[nq + i] = a_i
            qd_state[i] = v
            qdd_state[i] = a_i
    return ok, error, c, n_floor, squeezed, k, how, slack, need, how_steered, slack_steered, final
