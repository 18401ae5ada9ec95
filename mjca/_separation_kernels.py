"""The QP step in one compiled call (SPEC 10.5 and 10.6; numba, cached on disk like
``mjca._escape_kernels``): ``_escape_kernels.control_step`` and, on its answer, the sequence of
``QPEscape._within_separation`` (the closing rows ahead, ``_ssm_kernels.predicted_rows_into``,
and their re-solve; the speed cap's test and box, ``_ssm_kernels.speed_cap_box``, and the
capped solve), each QP through ``_escape_kernels.qp_shortcut`` with its own recent active sets.

Where that sequence needs what only Python has (proxsuite, the frame's damper approach speeds
or normal cones not yet found, a buffer or an active-set store too small), ``qp_step`` stops
before changing anything that the Python sequence would not change the same way, and says so:
``QPEscape._fast_separation`` then runs the whole sequence. The tests hold the two together,
step by step (``tests/test_control_fast_escape.py``).

numba caches a caller's machine code by its own file's stamp only: after an edit of
``_escape_kernels`` or ``_ssm_kernels`` alone, clear this module's ``__pycache__`` entries
(``_separation_kernels*.nbi``, ``*.nbc``) or they may run the old bodies.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numba.core import types
from numba.experimental import structref

from ._escape_kernels import _certified_first, control_step, qp_shortcut
from ._ssm_kernels import CAPPED, CONES_NEEDED, predicted_rows_into, speed_cap_box

__all__ = ["qp_step", "numpy_sum", "PAIRWISE_BLOCK", "SEPARATION_NUMBERS", "ARM_NUMBERS", "DONE", "PYTHON", "NOT_RUN",
           "StepState", "STATE_FIELDS", "make_step_state", "qp_step_state", "control_step_state"]

# The order of ``qp_step``'s ``separation`` numbers (flags 1.0 / 0.0; the Controller fills them
# per step): the sequence on (``QPEscape._separation_on`` and the step may take the kernel's
# answers), the closing rows ahead on, the speed cap on, the frame's damper approach speeds
# found (``QPEscape._damper_speeds``), its normal cones found (``_frame_cones``), the step's t (s).
SEPARATION_NUMBERS = ("on", "ahead", "cap", "speeds_found", "cones_found", "t")
# The order of ``arm`` (``QPEscape._escape_step``'s state): a last escape step exists, its t
# (s), the interval of the arm's measured velocity (s), whether that velocity is valid.
ARM_NUMBERS = ("has_last", "last_t", "dt", "valid")
# ``qp_step``'s separation status: the sequence ran and wrote the command; it needs Python
# (``QPEscape._fast_separation``); it was not asked for.
DONE, PYTHON, NOT_RUN = 1, -1, 0


#: the longest vector ``numpy_sum`` sums (numpy's pairwise sum splits longer ones in halves:
#: a recursion, which numba's cache does not load safely); the kernel leaves longer ones to Python
PAIRWISE_BLOCK = 128


@njit(cache=True, nogil=True)
def numpy_sum(x, n):
    """float(x[:n].sum()) of a float64 vector, bit for bit (numpy's ``pairwise_sum_DOUBLE``
    order of additions, for n <= ``PAIRWISE_BLOCK``; NaN beyond): the Python sequence's slack
    totals, which decide whether the capped answer is taken."""
    if n > PAIRWISE_BLOCK:
        return np.nan
    if n < 8:
        res = 0.0
        for i in range(n):
            res += x[i]
        return 0.0 + res
    r0, r1, r2, r3, r4, r5, r6, r7 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    i = 8
    while i < n - (n % 8):
        r0 += x[i]
        r1 += x[i + 1]
        r2 += x[i + 2]
        r3 += x[i + 3]
        r4 += x[i + 4]
        r5 += x[i + 5]
        r6 += x[i + 6]
        r7 += x[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += x[i]
        i += 1
    return 0.0 + res


@njit(cache=True, nogil=True)
def _escape_step(arm, arm_q, q, t, h):
    """``QPEscape._escape_step`` on its arrays: arm_q (2, nq) this escape step's q, the last
    one's; arm (``ARM_NUMBERS``)."""
    has_last, last = arm[0] > 0.0, arm[1]
    arm[0], arm[1] = 1.0, t
    for i in range(q.shape[0]):
        arm_q[1, i] = arm_q[0, i]
        arm_q[0, i] = q[i]
    valid = has_last and 0.0 < t - last <= 2.0 * h
    arm[3] = 1.0 if valid else 0.0
    if valid:
        arm[2] = t - last


@njit(cache=True, nogil=True)
def _solve(objective, a, b, lo, hi, qp_numbers, codes, filled):
    """``EscapeQP._solve`` before proxsuite (its guesses reordered as it does): (qd, slack, ok);
    not ok: proxsuite's to solve (nothing changed)."""
    m = b.shape[0]
    guesses = codes[m]
    qd, slack, how = qp_shortcut(objective, a, b, lo, hi, qp_numbers[0], qp_numbers[1], qp_numbers[2], guesses,
                                 filled[m], qp_numbers[3], qp_numbers[4])
    if how > 0:
        _certified_first(guesses, how)
    return qd, slack, how != -1


@njit(cache=True, nogil=True)
def _separation(final, r, c, k, need, qd_nominal, qd_first, slack_first, qd_steered, slack_steered, steer,
                steer_numbers, a_out, b_out, distance, active, box, separation, arm, arm_q, damper_speeds,
                payload_segments, speeds, ssm_out, closing, grown_a, grown_b, ahead_rows, ahead_bounds,
                ahead_scratch_rows, ahead_scratch_bounds, ahead_codes, ahead_filled, qp_numbers, points, segments,
                skeleton, jacobians, acceleration, theta, monitor_numbers, cap_numbers, cap_box, capped_codes,
                capped_filled, step_segments, a_step, d_step, qd_out):
    """``QPEscape._fast_separation`` (so ``_within_separation``) on control_step's answer
    (final 1: its first solve, 2: its steered one): (status, slack total over the r dampers'
    and floor's rows); DONE: the command in qd_out. The monitoring reads the c active
    dampers' rows and distances (a_out, distance) and the damper points, or where closing[7] > 0
    (``ssm_points = "step"``) control_step's rows at the points re-found at this step (a_step,
    d_step, step_segments[2])."""
    nq = qd_out.shape[0]
    lo, hi = box[0], box[1]
    m = r + k
    if r > PAIRWISE_BLOCK:
        return PYTHON, 0.0  # (``numpy_sum``)
    if final == 1:
        objective = qd_nominal
        qd = qd_first
        total = numpy_sum(slack_first, r)
    else:
        speed = steer_numbers[1]
        scale = min(1.0, need / speed) if speed > 0.0 else 1.0
        objective = np.empty(nq)
        for i in range(nq):
            objective[i] = steer[i] * scale
        qd = qd_steered
        total = slack_steered  # (the Python sequence's slack: this total at its first row)
    a, b = a_out[:m], b_out[:m]
    if closing[7] > 0.0:  # ``QPEscape._step_monitor_rows``' (control_step wrote them)
        a_monitor, d_monitor, monitor_points = a_step[:c], d_step[:c], step_segments[2]
    else:
        a_monitor, d_monitor, monitor_points = a_out[:c], distance[:c], points
    if separation[1] > 0.0:  # the rows ahead (``QPEscape._predicted_rows``)
        if separation[3] <= 0.0 or ahead_bounds.shape[0] < 4 * c:
            return PYTHON, 0.0  # the frame's damper speeds, or the buffers for this many dampers
        kk, broken = predicted_rows_into(a_monitor, d_monitor, active[:c], damper_speeds, payload_segments,
                                         speeds, ssm_out[11], ssm_out[4], closing[1], closing[2], closing[4],
                                         closing[5], qd, ahead_rows, ahead_bounds, ahead_scratch_rows,
                                         ahead_scratch_bounds)
        if kk > 0:
            if grown_b.shape[0] < m + kk:
                return PYTHON, 0.0
            grown_a[:m] = a
            grown_b[:m] = b
            grown_a[m:m + kk] = ahead_rows[:kk]
            grown_b[m:m + kk] = ahead_bounds[:kk]
            m += kk
            a, b = grown_a[:m], grown_b[:m]
            if broken:
                if m >= ahead_filled.shape[0]:
                    return PYTHON, 0.0  # (``EscapeQP.reserve``)
                qd_a, slack_a, ok = _solve(objective, a, b, lo, hi, qp_numbers, ahead_codes, ahead_filled)
                if not ok:
                    return PYTHON, 0.0  # proxsuite's
                qd = qd_a
                total = numpy_sum(slack_a, r)
    if separation[2] > 0.0:  # the speed cap
        if cap_numbers.shape[0] < 11:
            return PYTHON, 0.0  # (``QPEscape._speed_cap_arrays`` not built yet)
        cap_numbers[0] = monitor_numbers[0]
        cap_numbers[1] = ssm_out[4]
        cap_numbers[2] = ssm_out[1]
        cap_numbers[3] = ssm_out[11]
        cap_numbers[4] = ssm_out[7]
        velocity = np.zeros(nq)
        valid = arm[3] > 0.0
        if valid:
            for i in range(nq):
                velocity[i] = (arm_q[0, i] - arm_q[1, i]) / arm[2]
        code = speed_cap_box(qd, velocity, valid, a_monitor, d_monitor, active[:c], monitor_points, segments, speeds,
                             skeleton, jacobians, acceleration, theta, separation[4] > 0.0, cap_numbers, lo, hi,
                             cap_box)
        if code == CONES_NEEDED:
            return PYTHON, 0.0  # the frame's cones (``QPEscape._frame_cones``)
        if code == CAPPED:
            if m >= capped_filled.shape[0]:
                return PYTHON, 0.0
            qd_c, slack_c, ok = _solve(objective, a, b, cap_box[0], cap_box[1], qp_numbers, capped_codes,
                                       capped_filled)
            if not ok:
                return PYTHON, 0.0
            capped_total = numpy_sum(slack_c, r)
            if capped_total <= total + cap_numbers[8]:  # (numbers[8]: the opening speed)
                qd, total = qd_c, capped_total
    for i in range(nq):
        qd_out[i] = qd[i]
    return DONE, total


@njit(cache=True, nogil=True)
def qp_step(mass, jacobians, forces, skeleton, q, qd_state, qdd_state, qd_previous, q_posture, target, v_des,
            attract, feedforward, gains, sg_row, sg_buffer, sg_slot, bounds, h, out, qp, unbounded, numbers, points,
            segments, radii, extra_a, extra_distance, extra_segments, speeds, bottom_radius, acceleration, box,
            a_out, b_out, b_still_out, active_out, distance_out, closing, ssm_out, qp_numbers, codes, filled,
            qd_first, slack_first, steer, steer_numbers, qd_steered, qd_nominal, step_segments, a_step, d_step,
            separation, arm, arm_q,
            damper_speeds, payload_segments, grown_a, grown_b, ahead_rows, ahead_bounds, ahead_scratch_rows,
            ahead_scratch_bounds, ahead_codes, ahead_filled, theta, monitor_numbers, cap_numbers, cap_box,
            capped_codes, capped_filled):
    """``_escape_kernels.control_step`` (its arguments up to d_step, its 12 answers first),
    then where the step may take its answers (steer_numbers[3] > 0) and there are rows,
    ``QPEscape._escape_step`` (arm, arm_q: ``ARM_NUMBERS``, (2, nq)); and where its answer is
    final with obstacle dampers and ``separation`` (``SEPARATION_NUMBERS``) is on,
    ``QPEscape._within_separation``'s sequence on it (``_separation``): returns (..., status,
    slack): DONE (the command written to out's qd and qdd and to qd_state, qdd_state, slack the
    escape's), PYTHON (``QPEscape._fast_separation``'s to run; the command is the kernel's
    answer, as control_step writes it) or NOT_RUN.

    The sequence's inputs: damper_speeds (P,) the frame's damper approach speeds (read where
    separation[3] > 0), payload_segments (the payloads' dampers' segments), grown_a (G, nq),
    grown_b (G,) room for the rows grown by the rows ahead; ahead_* ``_predicted_rows``'
    buffers and its ``EscapeQP``'s codes and filled; theta (P,) the frame's normal cones (read
    where separation[4] > 0); monitor_numbers: the step's ``SeparationMonitor.numbers`` (the
    held separation first); cap_numbers, cap_box: ``_speed_cap_arrays``'; capped_*: the capped
    ``EscapeQP``'s codes and filled.
    """
    (ok, error, c, n_floor, squeezed, k, how, slack, need, how_steered, slack_steered, final) = control_step(
        mass, jacobians, forces, skeleton, q, qd_state, qdd_state, qd_previous, q_posture, target, v_des, attract,
        feedforward, gains, sg_row, sg_buffer, sg_slot, bounds, h, out, qp, unbounded, numbers, points, segments,
        radii, extra_a, extra_distance, extra_segments, speeds, bottom_radius, acceleration, box, a_out, b_out,
        b_still_out, active_out, distance_out, closing, ssm_out, qp_numbers, codes, filled, qd_first, slack_first,
        steer, steer_numbers, qd_steered, qd_nominal, step_segments, a_step, d_step,
    )
    status, total = NOT_RUN, 0.0
    if ok and qp and steer_numbers[3] > 0.0 and (c > 0 or n_floor > 0):
        _escape_step(arm, arm_q, q, separation[5], h)
    if ok and final > 0 and c > 0 and separation[0] > 0.0:
        nq = q.shape[0]
        qd_out = np.empty(nq)
        status, total = _separation(
            final, c + n_floor, c, k, need, qd_nominal, qd_first, slack_first, qd_steered, slack_steered, steer,
            steer_numbers, a_out, b_out, distance_out, active_out, box, separation, arm, arm_q, damper_speeds,
            payload_segments, speeds, ssm_out, closing, grown_a, grown_b, ahead_rows, ahead_bounds,
            ahead_scratch_rows, ahead_scratch_bounds, ahead_codes, ahead_filled, qp_numbers, points, segments,
            skeleton, jacobians, acceleration, theta, monitor_numbers, cap_numbers, cap_box, capped_codes,
            capped_filled, step_segments, a_step, d_step, qd_out,
        )
        if status == DONE:
            for i in range(nq):
                v = qd_out[i]
                a_i = (v - qd_previous[i]) / h
                out[i] = v
                out[nq + i] = a_i
                qd_state[i] = v
                qdd_state[i] = a_i
    return (ok, error, c, n_floor, squeezed, k, how, slack, need, how_steered, slack_steered, final, status, total)


# -- the step's arguments that live from step to step, in one object -------------------------
#
# A call from Python costs numba a type check and an unboxing per argument: qp_step's 71 took
# 8.7-9.8 us of a step in the benchmark's loop (a one-argument call 1.8 us). ``StepState`` holds
# the 51 that are the controller's own buffers (a numba StructRef: one argument, its fields read
# natively); ``qp_step_state`` and ``control_step_state`` take it and the 20 that change at every
# step or with each frame (the held frame's damper points, their segments and speeds, its
# forces). The controller builds it again only where one of its buffers is replaced (larger row
# buffers or active-set stores, the closing rows ahead's or the cap's buffers built:
# ``Controller._step_state_now``); a build costs 35-55 us in the benchmark's loop, so not once a
# frame.

#: ``StepState``'s fields: qp_step's arguments of these names, in its order.
STATE_FIELDS = (
    "mass", "jacobians", "skeleton", "qd_state", "qdd_state", "qd_previous", "q_posture", "gains", "sg_buffer",
    "bounds", "qp", "unbounded", "numbers", "radii", "bottom_radius", "acceleration", "box", "a_out", "b_out",
    "b_still_out", "active_out", "distance_out", "closing", "ssm_out", "qp_numbers", "codes", "filled", "qd_first",
    "slack_first", "steer", "steer_numbers", "qd_steered", "qd_nominal", "a_step", "d_step", "separation", "arm",
    "arm_q", "grown_a", "grown_b", "ahead_rows", "ahead_bounds", "ahead_scratch_rows", "ahead_scratch_bounds",
    "ahead_codes", "ahead_filled", "monitor_numbers", "cap_numbers", "cap_box", "capped_codes", "capped_filled",
)


@structref.register
class StepStateType(types.StructRef):
    """numba's type of ``StepState``."""


class StepState(structref.StructRefProxy):
    """qp_step's arguments that live from step to step (``STATE_FIELDS``), held by reference:
    the kernels write into its arrays, which are the controller's own."""


structref.define_proxy(StepState, StepStateType, list(STATE_FIELDS))


@njit(cache=True, nogil=True)
def make_step_state(mass, jacobians, skeleton, qd_state, qdd_state, qd_previous, q_posture, gains, sg_buffer, bounds,
                    qp, unbounded, numbers, radii, bottom_radius, acceleration, box, a_out, b_out, b_still_out,
                    active_out, distance_out, closing, ssm_out, qp_numbers, codes, filled, qd_first, slack_first,
                    steer, steer_numbers, qd_steered, qd_nominal, a_step, d_step, separation, arm, arm_q, grown_a,
                    grown_b, ahead_rows, ahead_bounds, ahead_scratch_rows, ahead_scratch_bounds, ahead_codes,
                    ahead_filled, monitor_numbers, cap_numbers, cap_box, capped_codes, capped_filled):
    """A ``StepState`` of these arrays (``STATE_FIELDS``' order; compiled and cached, so that
    building one costs no compilation)."""
    return StepState(mass, jacobians, skeleton, qd_state, qdd_state, qd_previous, q_posture, gains, sg_buffer, bounds,
                     qp, unbounded, numbers, radii, bottom_radius, acceleration, box, a_out, b_out, b_still_out,
                     active_out, distance_out, closing, ssm_out, qp_numbers, codes, filled, qd_first, slack_first,
                     steer, steer_numbers, qd_steered, qd_nominal, a_step, d_step, separation, arm, arm_q, grown_a,
                     grown_b, ahead_rows, ahead_bounds, ahead_scratch_rows, ahead_scratch_bounds, ahead_codes,
                     ahead_filled, monitor_numbers, cap_numbers, cap_box, capped_codes, capped_filled)


@njit(cache=True, nogil=True)
def qp_step_state(s, q, target, v_des, attract, feedforward, sg_row, sg_slot, h, out, forces, points, segments,
                  extra_a, extra_distance, extra_segments, speeds, step_segments, damper_speeds, payload_segments,
                  theta):
    """``qp_step`` with its lasting arguments from ``StepState`` s and these, this step's and
    the held frame's."""
    return qp_step(s.mass, s.jacobians, forces, s.skeleton, q, s.qd_state, s.qdd_state, s.qd_previous, s.q_posture,
                   target, v_des, attract, feedforward, s.gains, sg_row, s.sg_buffer, sg_slot, s.bounds, h, out, s.qp,
                   s.unbounded, s.numbers, points, segments, s.radii, extra_a, extra_distance, extra_segments, speeds,
                   s.bottom_radius, s.acceleration, s.box, s.a_out, s.b_out, s.b_still_out, s.active_out,
                   s.distance_out, s.closing, s.ssm_out, s.qp_numbers, s.codes, s.filled, s.qd_first, s.slack_first,
                   s.steer, s.steer_numbers, s.qd_steered, s.qd_nominal, step_segments, s.a_step, s.d_step,
                   s.separation, s.arm, s.arm_q, damper_speeds, payload_segments, s.grown_a, s.grown_b,
                   s.ahead_rows, s.ahead_bounds, s.ahead_scratch_rows, s.ahead_scratch_bounds, s.ahead_codes,
                   s.ahead_filled, theta, s.monitor_numbers, s.cap_numbers, s.cap_box, s.capped_codes,
                   s.capped_filled)


@njit(cache=True, nogil=True)
def control_step_state(s, q, target, v_des, attract, feedforward, sg_row, sg_slot, h, out, forces, points, segments,
                       extra_a, extra_distance, extra_segments, speeds, step_segments):
    """``_escape_kernels.control_step`` with its lasting arguments from ``StepState`` s and
    these, this step's and the held frame's (the forces mode's step, and the QP mode's with no
    damper point and no floor: ``qp_step``'s answers without its last two)."""
    return control_step(s.mass, s.jacobians, forces, s.skeleton, q, s.qd_state, s.qdd_state, s.qd_previous,
                        s.q_posture, target, v_des, attract, feedforward, s.gains, sg_row, s.sg_buffer, sg_slot,
                        s.bounds, h, out, s.qp, s.unbounded, s.numbers, points, segments, s.radii, extra_a,
                        extra_distance, extra_segments, speeds, s.bottom_radius, s.acceleration, s.box, s.a_out,
                        s.b_out, s.b_still_out, s.active_out, s.distance_out, s.closing, s.ssm_out, s.qp_numbers,
                        s.codes, s.filled, s.qd_first, s.slack_first, s.steer, s.steer_numbers, s.qd_steered,
                        s.qd_nominal, step_segments, s.a_step, s.d_step)
