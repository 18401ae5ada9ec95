"""Compiled pieces of one control step (numba, cached on disk like ``mjca._kernels``).

Each equals a numpy expression of ``mjca.control`` (tests hold them together); compiled, a
step's small-matrix work costs about a microsecond apiece instead of numpy's per-call
overhead of several. The QP escape's own (its certificate and its step's geometry) are in
``mjca._escape_kernels``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ._kernels import _payload_closest, _payload_sd
from ._kernels.skeleton import _segment_segment

__all__ = [
    "solve_spd", "damped_pinv", "limit_velocity", "skeleton_dynamics", "control_core", "damper_rows",
    "damper_points_at", "monitor_rows_at", "fastest_approach",
    "segment_damper_rows", "payload_damper_rows", "velocity_box", "jerk_velocity_box", "box_projection", "chain_points", "monitor_numbers", "step_geometry",
    "GAINS", "BOUNDS", "SSM_NUMBERS", "SSM_OUT",
]

# The order of ``control_core``'s ``gains`` vector (``Controller`` fills it once).
GAINS = (
    "inertia_scale", "v_att", "rho_att", "cartesian_damping", "pinv_damping2", "posture_gain",
    "joint_damping", "position_margin", "hold_time",
)
# The rows of ``control_core``'s ``bounds``: per joint (``mjca.control.filters.joint_limits``).
BOUNDS = ("lower", "upper", "velocity", "acceleration", "jerk")
# The order of ``monitor_numbers``' ``numbers`` (the step's separation and T_r, then
# ``SeparationMonitor``'s constants) and of its output ``out``.
SSM_NUMBERS = ("separation", "reaction", "human_speed", "intrusion", "perception", "position", "margin",
               "hysteresis")
SSM_OUT = ("robot_speed", "human_speed", "stopping_time", "stopping_distance", "protective_separation", "human",
           "robot", "intrusion", "rate", "below", "clear", "reaction")


@njit(cache=True, nogil=True)
def all_finite(x):
    """Whether every value of the 1-D float array x is finite (``Controller.step``'s check of
    q at a call's cost: numpy's reductions cost several times more)."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    return True


@njit(cache=True, nogil=True)
def solve_spd(a, b):
    """x with a x = b, a (n, n) symmetric positive definite (Cholesky, no pivoting)."""
    n = a.shape[0]
    low = np.zeros((n, n))
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if s <= 0.0:
            return np.full(n, np.nan)  # not positive definite: the caller stops
        low[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            low[i, j] = s / low[j, j]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= low[i, k] * y[k]
        y[i] = s / low[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= low[k, i] * x[k]
        x[i] = s / low[i, i]
    return x


@njit(cache=True, nogil=True)
def damped_pinv(jac, mu2):
    """(n, 3) J^T (J J^T + mu2 I)^-1 of a (3, n) Jacobian, by the 3 x 3 adjugate."""
    a = jac @ jac.T
    for i in range(3):
        a[i, i] += mu2
    inv = np.empty((3, 3))
    inv[0, 0] = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    inv[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    inv[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    inv[1, 0] = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    inv[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    inv[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    inv[2, 0] = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    inv[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    inv[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    det = a[0, 0] * inv[0, 0] + a[0, 1] * inv[1, 0] + a[0, 2] * inv[2, 0]
    return jac.T @ (inv / det)


@njit(cache=True, nogil=True)
def limit_velocity(qd, q, lower, upper, vmax, acceleration, margin, hold_time):
    """``mjca.control.filters.limit_joint_velocity``, compiled: (n,) rad/s (inputs checked by
    the caller; acceleration (n,) rad/s^2, inf: the hold alone)."""
    n = qd.shape[0]
    out = np.empty(n)
    for i in range(n):
        v = min(max(qd[i], -vmax[i]), vmax[i])  # each joint to its own bound
        cap_down = _limit_speed(max(q[i] - lower[i], 0.0), vmax[i], acceleration[i], margin, hold_time)
        cap_up = _limit_speed(max(upper[i] - q[i], 0.0), vmax[i], acceleration[i], margin, hold_time)
        out[i] = max(min(v, cap_up), -cap_down)
    return out


@njit(cache=True, nogil=True, inline="always")
def _limit_speed(s, vmax, acceleration, margin, hold_time):
    """A joint's fastest speed toward a position limit s rad away (>= 0), rad/s: within the
    ramp vmax min(s / margin, 1) (vmax rad/s, margin rad), and held for hold_time s, then
    braked at its acceleration limit a (rad/s^2), still short of the limit: v T + v^2 / (2 a)
    <= s, so v <= 2 s / (sqrt(T^2 + 2 s / a) + T) (s / T where a is inf; the same bits). Along
    that bound the braking it asks for is a (1 - T / sqrt(T^2 + 2 s / a)) < a. The position
    limits of ``limit_velocity`` and of both boxes (``_joint_box``)."""
    return min(vmax * min(s / margin, 1.0), 2.0 * s / (math.sqrt(hold_time * hold_time + 2.0 * s / acceleration)
                                                        + hold_time))


@njit(cache=True, nogil=True)
def skeleton_dynamics(jac_world, points, support, perm, mass_upper):
    """``Robot.dynamics``' Jacobians and M(q), assembled from one Pinocchio pass.

    Args:
        jac_world: (6, nv) Pinocchio's ``data.J`` after ``computeJointJacobians`` (WORLD:
            each column the joint's twist at the base origin, linear part first).
        points: (nf, 3) the skeleton points, base frame, m.
        support: (nf, nv) True where Pinocchio joint column v moves point f.
        perm: (nq,) the Pinocchio column of each joint in the configuration's order.
        mass_upper: (nv, nv) CRBA's M(q) (its upper triangle is used).

    Returns (jacobians (nf, 3, nq), LOCAL_WORLD_ALIGNED, m/rad; mass (nq, nq), symmetric):
    a point's velocity is v + w x p, so its column is J_lin + J_ang x p.
    """
    nf = points.shape[0]
    nq = perm.shape[0]
    jac = np.zeros((nf, 3, nq))
    for f in range(nf):
        px, py, pz = points[f, 0], points[f, 1], points[f, 2]
        for i in range(nq):
            v = perm[i]
            if support[f, v]:
                wx, wy, wz = jac_world[3, v], jac_world[4, v], jac_world[5, v]
                jac[f, 0, i] = jac_world[0, v] + wy * pz - wz * py
                jac[f, 1, i] = jac_world[1, v] + wz * px - wx * pz
                jac[f, 2, i] = jac_world[2, v] + wx * py - wy * px
    mass = np.empty((nq, nq))
    for i in range(nq):
        for k in range(nq):
            a, b = perm[i], perm[k]
            mass[i, k] = mass_upper[a, b] if a <= b else mass_upper[b, a]
    return jac, mass


@njit(cache=True, nogil=True)
def chain_points(q, joint_q, parents, placements, frame_parents, frame_points, out):
    """The skeleton points (n+1, 3) m into ``out``: Pinocchio's forward kinematics of a chain
    of revolute-z joints (``Robot.kinematic_chain``' tables; q (nq,) rad in the configuration's
    order), with Pinocchio's own operations in its own order, so the points are Pinocchio's to
    the bit (Eigen's 3 x 3 products sum rows 0-1 left to right and row 2 right first):

        liMi_j = placement_j [Rz(q_j) | 0],  oMi_j = oMi_parent(j) liMi_j,  p_f = oMi R t_f + oMi p
    """
    nj = parents.shape[0]
    om = np.empty((nj, 3, 4))
    for i in range(3):
        for k in range(4):
            om[0, i, k] = 1.0 if i == k else 0.0
    li = np.empty((3, 4))
    for j in range(1, nj):
        angle = q[joint_q[j]]
        sn, cs = math.sin(angle), math.cos(angle)
        pl = placements[j]
        for i in range(3):
            li[i, 0] = pl[i, 0] * cs + pl[i, 1] * sn
            li[i, 1] = pl[i, 1] * cs - pl[i, 0] * sn
            li[i, 2] = pl[i, 2]
            li[i, 3] = pl[i, 3]
        a = om[parents[j]]
        for i in range(2):
            for k in range(3):
                om[j, i, k] = (a[i, 0] * li[0, k] + a[i, 1] * li[1, k]) + a[i, 2] * li[2, k]
        for k in range(3):
            om[j, 2, k] = a[2, 0] * li[0, k] + (a[2, 1] * li[1, k] + a[2, 2] * li[2, k])
        for i in range(3):
            om[j, i, 3] = ((a[i, 0] * li[0, 3] + a[i, 1] * li[1, 3]) + a[i, 2] * li[2, 3]) + a[i, 3]
    for f in range(frame_parents.shape[0]):
        a = om[frame_parents[f]]
        for i in range(3):
            out[f, i] = ((a[i, 0] * frame_points[f, 0] + a[i, 1] * frame_points[f, 1])
                         + a[i, 2] * frame_points[f, 2]) + a[i, 3]


@njit(cache=True, nogil=True)
def chain_points_many(qs, joint_q, parents, placements, frame_parents, frame_points, out):
    """``chain_points`` of each of the (m, nq) configurations ``qs`` (rad) into (m, n+1, 3)
    ``out``, m: Pinocchio's points to the bit, without m calls' argument boundaries."""
    for j in range(qs.shape[0]):
        chain_points(qs[j], joint_q, parents, placements, frame_parents, frame_points, out[j])


@njit(cache=True, nogil=True)
def monitor_numbers(point, segment, skeleton, jacobians, radii, qd, deceleration, speeds, numbers, out, row):
    """One step of ``mjca.control.ssm.SeparationMonitor`` (S_p of ``protective_separation``
    from ``stopping``'s T_s and B, the rate of ``speed_scale``), compiled: into ``out`` in the
    order of ``SSM_OUT`` (below and clear 1.0 or 0.0) and, into (nq,) ``row``, the held
    point's damper row (zero without one).

    Args:
        point: (1, 3) or (0, 3) the held nearest obstacle point, m; segment: (1,) or (0,) its
            segment. skeleton, jacobians, radii: this step's (``damper_rows``). qd: (nq,) the
            last command, rad/s; deceleration (nq,) rad/s^2. speeds: (n,) the frame's approach
            speeds, m/s (NaN: none), or (0,): not measured. numbers: ``SSM_NUMBERS``' values.

    Returns False where S_p is not finite (``speed_scale`` then names it)."""
    separation, reaction, v_h = numbers[0], numbers[1], numbers[2]
    nq = qd.shape[0]
    v_r = 0.0
    row[:] = 0.0
    if segment.shape[0] > 0:
        rows, _ = damper_rows(point, segment, skeleton, jacobians, radii)
        row[:] = rows[0]
        v_r = -np.dot(rows[0], qd)
        if speeds.shape[0] > 0:
            v = speeds[segment[0]]
            if math.isfinite(v):
                v_h = max(v_h, v)
    t_s = abs(qd[0]) / deceleration[0] if nq else 0.0
    for i in range(1, nq):
        t_s = max(t_s, abs(qd[i]) / deceleration[i])
    b = max(v_r, 0.0) * t_s / 2.0
    human = v_h * (reaction + t_s)
    robot = max(v_r, 0.0) * reaction
    s_p = human + robot + b + numbers[3] + numbers[4] + numbers[5]
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = v_r, v_h, t_s, b, s_p, human, robot, numbers[3]
    out[8] = min(max((separation - s_p) / numbers[6], 0.0), 1.0)
    out[9] = 1.0 if separation < s_p else 0.0
    out[10] = 1.0 if separation >= s_p + numbers[7] else 0.0
    out[11] = reaction
    return math.isfinite(s_p)


@njit(cache=True, nogil=True)
def step_geometry(q, jac_world, mass_upper, skeleton_in, chain, support, perm, skeleton, jacobians, mass,
                  ssm_on, point, segment, qd, deceleration, radii, speeds, numbers, ssm_out, row, dampers,
                  damper_segments, damper_points):
    """A control step's geometry in one call: the skeleton points (``chain_points`` with
    ``chain``, ``Robot.kinematic_chain``' tables; else copied from (n+1, 3) ``skeleton_in``),
    the Jacobians and M(q) (``skeleton_dynamics``) into ``skeleton``, ``jacobians`` and
    ``mass``, the QP dampers' points of this step (``damper_points_at`` of ``dampers`` = (the
    held obstacle segments' starts (m, 3), their offsets (m, 3)) and (m,) ``damper_segments``,
    into (m, 3) ``damper_points``), and, where ``ssm_on``, S_p's numbers (``monitor_numbers``,
    its arguments). Returns False where ``monitor_numbers`` does."""
    joint_q, parents, placements, frame_parents, frame_points = chain
    if joint_q.shape[0] > 0:
        chain_points(q, joint_q, parents, placements, frame_parents, frame_points, skeleton)
    else:
        skeleton[:] = skeleton_in
    damper_points_at(dampers[0], dampers[1], damper_segments, skeleton, damper_points)
    jac, m = skeleton_dynamics(jac_world, skeleton, support, perm, mass_upper)
    jacobians[:] = jac
    mass[:] = m
    if ssm_on:
        return monitor_numbers(point, segment, skeleton, jacobians, radii, qd, deceleration, speeds, numbers,
                               ssm_out, row)
    return True


@njit(cache=True, nogil=True)
def control_core(
    mass, jacobians, forces, ee, q, qd_state, qdd_state, q_posture, target, v_des,
    attract, feedforward, gains, sg_row, sg_buffer, sg_slot, bounds, h,
):
    """One control step's numbers: ``Controller``'s equations (module ``mjca.control``), compiled.

    Args:
        mass: (nq, nq) M(q). jacobians: (nf, 3, nq) skeleton Jacobians, the last the end
            effector's, m/rad. forces: (nf, 3) held repulsive forces, N. ee: (3,) the end
            effector's point, m. q: (nq,) rad.
        qd_state, qdd_state: (nq,) the last command (rad/s) and acceleration (rad/s^2);
            overwritten with this step's when it succeeds.
        q_posture: (nq,) null-space posture, rad. target: (3,) attractive target, m (used
            when ``attract``). v_des: (3,) its velocity, m/s (used when ``feedforward``).
        attract: the task or return state. feedforward: the task state, feed-forward on.
        gains: (9,) in the order of ``GAINS``.
        sg_row: (W,) Savitzky-Golay coefficients in ring order; sg_buffer: (W, nq) the ring,
            whose slot ``sg_slot`` takes this step's raw acceleration.
        bounds: (5, nq) in the order of ``BOUNDS``: lower and upper position limits (rad),
            velocity (rad/s), acceleration (rad/s^2) and jerk (rad/s^3) limits, per joint.
        h: the time since the last step, s.

    Returns (ok, qd, qdd, f_att (3,) N, tau_att (nq,) N m, tau_rep (nq,) N m, error m): ok is
    False, and no state is touched, when a value is not finite; qd and qdd are new arrays.
    """
    k_scale, v_att, rho_att, c_damp, mu2, w_posture = gains[0], gains[1], gains[2], gains[3], gains[4], gains[5]
    d_joint, margin, hold_time = gains[6], gains[7], gains[8]
    nf, nq = jacobians.shape[0], jacobians.shape[2]
    j_ee = jacobians[nf - 1]
    tau_rep = np.zeros(nq)
    for f in range(nf):
        for r in range(3):
            fr = forces[f, r]
            for i in range(nq):
                tau_rep[i] += jacobians[f, r, i] * fr
    f_att = np.zeros(3)
    qd_ff = np.zeros(nq)
    qdd_posture = np.zeros(nq)
    error = 0.0
    if attract:
        v_ee = j_ee @ qd_state
        e = target - ee
        error = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        s = error / rho_att
        # tanh(s) / s, continuous at 0: F = V_att tanh(|e|/rho_att) e/|e| without 0/0.
        gain = math.tanh(s) / s if s > 1e-6 else 1.0 - s * s / 3.0
        v_ref = v_des if feedforward else np.zeros(3)
        f_att = (v_att / rho_att) * gain * e + c_damp * (v_ref - v_ee)
        j_pinv = damped_pinv(j_ee, mu2)
        if feedforward:
            qd_ff = j_pinv @ v_des
        if w_posture > 0.0:
            null = np.eye(nq) - j_pinv @ j_ee
            qdd_posture = null @ (w_posture * (q_posture - q))
    tau_att = j_ee.T @ f_att
    qdd_raw = solve_spd(mass, k_scale * tau_rep + tau_att)
    qdd_raw += qdd_posture - d_joint * (qd_state - qd_ff)
    if not math.isfinite(qdd_raw.sum()):
        return False, qd_state, qdd_state, f_att, tau_att, tau_rep, error

    # Savitzky-Golay, then the acceleration and jerk limits, then velocity and positions;
    # every limit clips each joint to its own bound (a saturated joint slows no other).
    sg_buffer[sg_slot] = qdd_raw
    qdd = sg_row @ sg_buffer
    for i in range(nq):
        a_max = bounds[3, i]
        a = min(max(qdd[i], -a_max), a_max)
        step = bounds[4, i] * h
        qdd[i] = min(max(a, qdd_state[i] - step), qdd_state[i] + step)
    qd = limit_velocity(qd_state + qdd * h, q, bounds[0], bounds[1], bounds[2], bounds[3], margin, hold_time)
    # One float check: a NaN or inf anywhere survives the sum (inf - inf is NaN).
    total = qd.sum() + qdd.sum() + f_att.sum() + tau_att.sum() + tau_rep.sum() + ee.sum()
    if not math.isfinite(total):
        return False, qd_state, qdd_state, f_att, tau_att, tau_rep, error
    qd_state[:] = qd
    qdd_state[:] = qdd
    return True, qd, qdd, f_att, tau_att, tau_rep, error


@njit(cache=True, nogil=True)
def damper_rows(points, segments, skeleton, jacobians, radii):
    """The dampers' geometry at this step (``mjca.control.avoidance``' module docstring).

    Args:
        points: (m, 3) held obstacle points O_j, base frame, m. segments: (m,) segment k of each.
        skeleton: (n+1, 3) the current skeleton, m. jacobians: (n+1, 3, nq) its Jacobians,
            m/rad. radii: (n,) m.

    Returns (a (m, nq) n_j^T J_j, m/rad; distance (m,) |P_j - O_j| - R_k, m). A point on the
    axis (|P - O| < 1e-12) takes the normal of no direction: a zero row (it constrains nothing
    and the distance says it is inside).
    """
    m = points.shape[0]
    nq = jacobians.shape[2]
    a = np.zeros((m, nq))
    distance = np.empty(m)
    for j in range(m):  # (one point's row and distance: ``_point_row``, the one formula)
        distance[j] = _point_row(points[j], segments[j], skeleton, jacobians, radii, a[j])
    return a, distance


@njit(cache=True, nogil=True)
def damper_points_at(starts, offsets, segments, skeleton, points):
    """Each damper's point at this step, into (m, 3) ``points``: the nearest point of its
    obstacle segment O_j -> O_j + offsets[j] (its shadow or its reach through the padding,
    ``FrameResult.segments``) to the current skeleton segment k_j, the closest pair of the two
    segments (``mjca._kernels.skeleton._segment_segment``, the pipeline's own formula:
    parallel segments, a zero-length skeleton segment). A zero offset is O_j itself, copied
    (the seen point: bit for bit ``damper_distance = "seen"``).

    Args:
        starts: (m, 3) O_j, base frame, m. offsets: (m, 3), m. segments: (m,) k_j.
        skeleton: (n+1, 3) this step's skeleton, m.

    At that pair the skeleton point is the one nearest the obstacle point, so ``damper_rows``
    of these points gives the pair's distance and its normal (the distance's gradient)."""
    for j in range(starts.shape[0]):
        e0, e1, e2 = offsets[j, 0], offsets[j, 1], offsets[j, 2]
        e = e0 * e0 + e1 * e1 + e2 * e2
        if e == 0.0:
            points[j, 0], points[j, 1], points[j, 2] = starts[j, 0], starts[j, 1], starts[j, 2]
            continue
        k = segments[j]
        a0, a1, a2 = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
        out = _segment_segment(starts[j, 0], starts[j, 1], starts[j, 2], e0, e1, e2, e, a0, a1, a2,
                               skeleton[k + 1, 0] - a0, skeleton[k + 1, 1] - a1, skeleton[k + 1, 2] - a2)
        points[j, 0], points[j, 1], points[j, 2] = out[4], out[5], out[6]


@njit(cache=True, nogil=True)
def _point_row(point, k, skeleton, jacobians, radii, row):
    """``damper_rows`` of one obstacle point (3,) of segment k, its operations in their order:
    the row n^T J_P into (nq,) ``row`` (zero on the axis); returns |P - O| - R_k."""
    ax, ay, az = skeleton[k, 0], skeleton[k, 1], skeleton[k, 2]
    ex, ey, ez = skeleton[k + 1, 0] - ax, skeleton[k + 1, 1] - ay, skeleton[k + 1, 2] - az
    ox, oy, oz = point[0] - ax, point[1] - ay, point[2] - az
    length2 = ex * ex + ey * ey + ez * ez
    sigma = 0.0
    if length2 > 0.0:
        sigma = min(max((ox * ex + oy * ey + oz * ez) / length2, 0.0), 1.0)
    rx, ry, rz = sigma * ex - ox, sigma * ey - oy, sigma * ez - oz  # P - O
    norm = math.sqrt(rx * rx + ry * ry + rz * rz)
    row[:] = 0.0
    if norm >= 1e-12:
        nx, ny, nz = rx / norm, ry / norm, rz / norm
        for i in range(row.shape[0]):
            ja = nx * jacobians[k, 0, i] + ny * jacobians[k, 1, i] + nz * jacobians[k, 2, i]
            jb = nx * jacobians[k + 1, 0, i] + ny * jacobians[k + 1, 1, i] + nz * jacobians[k + 1, 2, i]
            row[i] = (1.0 - sigma) * ja + sigma * jb
    return norm - radii[k]


@njit(cache=True, nogil=True)
def monitor_rows_at(starts, offsets, segments, held, active, a, distance, skeleton, jacobians, radii, points, a_out,
                    d_out):
    """``ControlParams.ssm_points = "step"``: the monitoring's rows of this step's active dampers.

    Each damper's point re-found on its obstacle segment at this step's skeleton
    (``damper_points_at`` of (m, 3) ``starts``, ``offsets``, (m,) ``segments``, into (m, 3)
    ``points``); for each of the c active dampers (``active`` (c,), indices into the m points,
    the payloads' from m on), into (c, nq) ``a_out`` and (c,) ``d_out``: its row at its
    re-found point (``damper_rows``' law) and its distance, the QP's (c,) ``distance`` (aged by
    the segment's approach speed) less its held point's (m, 3) ``held`` gap plus the re-found
    point's; a payload's damper keeps its row of (c, nq) ``a`` and its distance."""
    damper_points_at(starts, offsets, segments, skeleton, points)
    m = held.shape[0]
    scratch = np.empty(a.shape[1])
    for r in range(active.shape[0]):
        j = active[r]
        if j >= m:
            a_out[r] = a[r]
            d_out[r] = distance[r]
            continue
        k = segments[j]
        gap_held = _point_row(held[j], k, skeleton, jacobians, radii, scratch)
        gap = _point_row(points[j], k, skeleton, jacobians, radii, a_out[r])
        d_out[r] = distance[r] - gap_held + gap


@njit(cache=True, nogil=True)
def fastest_approach(active, segments, speeds, n_points):
    """m/s: the largest finite approach speed of the segments of the c active dampers
    (``active`` (c,), indices into the n_points obstacle damper points, whose ``segments``
    index (n,) ``speeds``; payloads' dampers, from n_points on, not counted), or -inf (none):
    the test "the active dampers' obstacles are still" of the speed cap
    (``_ssm_kernels.speed_cap_box``) and of the axis rows (``_escape_kernels.axis_tie_rows``)."""
    fastest = -math.inf
    for r in range(active.shape[0]):
        j = active[r]
        if j < n_points:
            v = speeds[segments[j]]
            if math.isfinite(v):
                fastest = max(fastest, v)
    return fastest


@njit(cache=True, nogil=True)
def segment_damper_rows(starts, offsets, segments, skeleton, jacobians, radii):
    """``damper_rows`` of obstacle segments (``damper_points_at``'s points): (a (m, nq),
    distance (m,), the points (m, 3)), the rows and distances of each segment's closest pair
    with its skeleton segment at this step."""
    points = np.empty((starts.shape[0], 3))
    damper_points_at(starts, offsets, segments, skeleton, points)
    a, distance = damper_rows(points, segments, skeleton, jacobians, radii)
    return a, distance, points


@njit(cache=True, nogil=True)
def payload_damper_rows(points, payload, T_base_shape, kinds, dims, jac_world, support, perm):
    """``damper_rows`` for obstacle points held against carried payloads (SPEC 10.3).

    Args:
        points: (m, 3) held obstacle points O_j, base frame, m. payload: (m,) payload p of each.
        T_base_shape, kinds, dims: the payloads posed at this step (``mjca.distance.PosedPayloads``).
        jac_world: (6, nv) Pinocchio's WORLD joint Jacobians of this step (``Robot.pinocchio_pass``).
        support: (P, nv) True where column v moves payload p (``Robot.payload_support``).
        perm: (nq,) the Pinocchio column of each joint (``Robot.pinocchio_order``).

    Returns (a (m, nq) n_j^T J_p(P_j), m/rad; distance (m,) the signed distance to the
    payload's surface, m): P_j is the surface point nearest O_j (``mjca._kernels.project_payloads``'
    formulas, mirrored through O_j inside), n_j = (P_j - O_j) / |P_j - O_j|, and J_p(P_j) the
    carrying link's Jacobian at P_j (v + w x P_j of each column that moves the link). A point
    on the surface has no direction: a zero row.
    """
    m = points.shape[0]
    nq = perm.shape[0]
    a = np.zeros((m, nq))
    distance = np.empty(m)
    local = np.empty(3)
    for j in range(m):
        p = payload[j]
        kind = kinds[p]
        h0, h1, h2 = dims[p, 0], dims[p, 1], dims[p, 2]
        d0 = points[j, 0] - T_base_shape[p, 0, 3]
        d1 = points[j, 1] - T_base_shape[p, 1, 3]
        d2 = points[j, 2] - T_base_shape[p, 2, 3]
        x = T_base_shape[p, 0, 0] * d0 + T_base_shape[p, 1, 0] * d1 + T_base_shape[p, 2, 0] * d2
        y = T_base_shape[p, 0, 1] * d0 + T_base_shape[p, 1, 1] * d1 + T_base_shape[p, 2, 1] * d2
        z = T_base_shape[p, 0, 2] * d0 + T_base_shape[p, 1, 2] * d1 + T_base_shape[p, 2, 2] * d2
        sd = _payload_sd(kind, h0, h1, h2, x, y, z)
        _payload_closest(kind, h0, h1, h2, x, y, z, local)
        if sd < 0.0:
            local[0], local[1], local[2] = 2.0 * x - local[0], 2.0 * y - local[1], 2.0 * z - local[2]
        distance[j] = sd
        px = T_base_shape[p, 0, 0] * local[0] + T_base_shape[p, 0, 1] * local[1] + T_base_shape[p, 0, 2] * local[2]
        py = T_base_shape[p, 1, 0] * local[0] + T_base_shape[p, 1, 1] * local[1] + T_base_shape[p, 1, 2] * local[2]
        pz = T_base_shape[p, 2, 0] * local[0] + T_base_shape[p, 2, 1] * local[1] + T_base_shape[p, 2, 2] * local[2]
        px += T_base_shape[p, 0, 3]
        py += T_base_shape[p, 1, 3]
        pz += T_base_shape[p, 2, 3]
        rx, ry, rz = px - points[j, 0], py - points[j, 1], pz - points[j, 2]
        norm = math.sqrt(rx * rx + ry * ry + rz * rz)
        if norm < 1e-12:
            continue
        nx, ny, nz = rx / norm, ry / norm, rz / norm
        for i in range(nq):
            v = perm[i]
            if support[p, v]:
                wx, wy, wz = jac_world[3, v], jac_world[4, v], jac_world[5, v]
                vx = jac_world[0, v] + wy * pz - wz * py
                vy = jac_world[1, v] + wz * px - wx * pz
                vz = jac_world[2, v] + wx * py - wy * px
                a[j, i] = nx * vx + ny * vy + nz * vz
    return a, distance


@njit(cache=True, nogil=True)
def velocity_box(q, qd_previous, lower, upper, vmax, acceleration, margin, hold_time, h):
    """``mjca.control.avoidance.velocity_box``'s per-joint bounds (lo, hi), (n,) rad/s each:
    the velocity and position limits of ``limit_velocity`` intersected with qd_previous +-
    acceleration h; where the two do not meet, the nearest point of the limits' interval."""
    n = q.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    for i in range(n):
        lo[i], hi[i] = _joint_box(q[i], qd_previous[i], -acceleration[i], acceleration[i], lower[i], upper[i],
                                  vmax[i], acceleration[i], margin, hold_time, h, math.inf)
    return lo, hi


@njit(cache=True, nogil=True)
def jerk_velocity_box(q, qd_previous, qdd_previous, lower, upper, vmax, acceleration, jerk, margin, hold_time, h):
    """``velocity_box`` with each joint's acceleration also within its jerk limit of the last
    command's, (lo, hi) (n,) rad/s each: qd_previous + h [max(-a, qdd_previous - jerk h),
    min(a, qdd_previous + jerk h)] intersected with the velocity and position limits (the
    limits win where they do not meet, as there). jerk may be inf (``velocity_box``'s bounds,
    to the bit); qdd_previous (n,) rad/s^2, jerk (n,) rad/s^3."""
    n = q.shape[0]
    lo = np.empty(n)
    hi = np.empty(n)
    for i in range(n):
        change = jerk[i] * h
        acc_lo = max(-acceleration[i], qdd_previous[i] - change)
        acc_hi = min(acceleration[i], qdd_previous[i] + change)
        if acc_lo > acc_hi:  # the last acceleration beyond the limit (not a command of this box's)
            acc_lo, acc_hi = -acceleration[i], acceleration[i]
        lo[i], hi[i] = _joint_box(q[i], qd_previous[i], acc_lo, acc_hi, lower[i], upper[i], vmax[i],
                                  acceleration[i], margin, hold_time, h, change * h)
    return lo, hi


@njit(cache=True, nogil=True, inline="always")
def _joint_box(q, qd_previous, acc_lo, acc_hi, lower, upper, vmax, acceleration, margin, hold_time, h, turn):
    """One joint's (low, high) rad/s: qd_previous + h [acc_lo, acc_hi] (rad/s^2) within its
    velocity and position limits (``_limit_speed``, braking at its acceleration limit,
    rad/s^2); where the two do not meet (moving fast towards a position limit), the reach's
    nearest speed if from it the joint can still stop short of the limit braking at once, else
    the nearest point of the limits' interval: the limits win.

    turn = j h^2, rad/s (inf: none): with a jerk limit j the next step's acceleration is
    within j h of this one's, so this step may approach a position limit only as fast as lets
    the next step still come back within that limit's speed there: qd_next's fastest opening,
    2 qd - qd_previous + turn, at least -B(s + h qd) (B: the limit's speed s rad away), so
    qd >= (qd_previous - turn - B(s + h qd)) / 2 (four fixed-point passes: B's slope is at
    most max(1 / hold_time, vmax / margin), so each pass shrinks the error by h / 2 times
    that, 0.026 for the Panda's defaults: 1e-10 rad/s after four). Without it
    the QP's answer could speed a joint up to that speed and leave the next box empty (a
    wrist joint 0.25 rad from its limit: 13.5e3 rad/s^3 against its 10e3)."""
    s_down, s_up = max(q - lower, 0.0), max(upper - q, 0.0)
    hi_v = min(_limit_speed(s_up, vmax, acceleration, margin, hold_time), vmax)
    lo_v = -min(_limit_speed(s_down, vmax, acceleration, margin, hold_time), vmax)
    if turn < math.inf:
        v_down, v_up = lo_v, hi_v
        for _ in range(4):
            v_down = 0.5 * (qd_previous - turn - min(_limit_speed(max(s_down + h * v_down, 0.0), vmax, acceleration,
                                                                   margin, hold_time), vmax))
            v_up = 0.5 * (qd_previous + turn + min(_limit_speed(max(s_up - h * v_up, 0.0), vmax, acceleration, margin,
                                                                hold_time), vmax))
        lo_v = max(lo_v, min(v_down, 0.0))
        hi_v = min(hi_v, max(v_up, 0.0))
    reach_lo = qd_previous + acc_lo * h
    reach_hi = qd_previous + acc_hi * h
    low = max(lo_v, reach_lo)
    high = min(hi_v, reach_hi)
    if low > high:
        # the acceleration's reach and the limits' speeds do not meet: the reach's nearest point
        # where the joint, braked at its acceleration limit, still stops short of the position
        # limit without the hold (v^2 <= 2 a s: the hold is the margin for a late command, the
        # braking the hardware's; the measured q runs ahead of the model's when the arm lags
        # a braking command); else the limits' nearest speed: the limits win
        near = reach_hi if reach_hi < lo_v else reach_lo
        hard_down = min(math.sqrt(2.0 * acceleration * s_down), vmax)
        hard_up = min(math.sqrt(2.0 * acceleration * s_up), vmax)
        if -hard_down <= near <= hard_up:
            low = near
        else:
            low = min(max(qd_previous, lo_v), hi_v)
        high = low
    return low, high


@njit(cache=True, nogil=True)
def box_projection(qd_nom, a, b, lo, hi, regularisation):
    """(nominal (n,) rad/s, met): the dampers' QP's minimiser without the dampers,
    clip(qd_nom / (1 + eps), lo, hi), and whether it meets every damper a_j nominal >= b_j
    (``mjca.control.avoidance.EscapeQP.solve``). a: (m, n) m/rad; b: (m,) m/s."""
    n = qd_nom.shape[0]
    nominal = np.empty(n)
    finite = True
    for i in range(n):
        v = qd_nom[i] / (1.0 + regularisation)
        finite = finite and math.isfinite(v)
        nominal[i] = min(max(v, lo[i]), hi[i])
    if not finite:  # never a finite answer from a non-finite command: proxsuite then fails
        return nominal, False
    for j in range(a.shape[0]):
        s = 0.0
        for i in range(n):
            s += a[j, i] * nominal[i]
        if not s >= b[j]:  # a NaN fails too: proxsuite then decides
            return nominal, False
    return nominal, True

