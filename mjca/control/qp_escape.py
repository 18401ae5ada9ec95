"""The QP escape's step of ``Controller`` (``ControlParams.avoidance = "qp"``, SPEC 10.5).

At every control step the held frame's damper points (``escape.obstacle_damper_points``, the
payloads' ``payload_dampers``) become velocity dampers on the current skeleton, aged by each
segment's approach speed (SPEC 10.4), the floor's dampers join them, and ``avoidance.EscapeQP``
turns the task's nominal command into the command sent. Where the dampers need slack, a
still-world solve tells whether any escape exists; in a pincer, the look-ahead
(``escape.lookahead_escape``) steers the QP out past the obstacles' edges.

``QPEscape`` is a part of ``mjca.control.controller.Controller`` (a base class holding these
methods; they read the controller's state).
"""

from __future__ import annotations

import numpy as np

from .avoidance import SLACK_TOLERANCE, EscapeQP, QPSolution
from .escape import LOOKAHEAD_HORIZON, escape_candidates, lookahead_escape
from .ssm import CLOSING_WEIGHT, CONE_ROWS, MAX_CONE_ANGLE, OPENING_WEIGHT, damper_approach_speeds, normal_cones

__all__ = ["ESCAPE_RATE", "QPEscape"]

#: m/s: the pace at which an escape must recede from each damper that asks it to, in the
#: still-world test of "no escape" (ten times the slack that counts as a damper met).
ESCAPE_RATE = 10 * SLACK_TOLERANCE


class QPEscape:
    """``Controller``'s QP escape (see the module docstring)."""

    def _init_escape(self) -> None:
        """The escape's fixed arrays and numbers (built once: a step only reads them)."""
        p, radii, nq = self.params, self._radii, self.robot.nq
        # each skeleton point's capsule bottom: the larger radius of the segments meeting there
        self._floor_radius = np.ascontiguousarray(
            np.maximum(np.concatenate([radii[:1], radii]), np.concatenate([radii, radii[-1:]])))
        self._no_floor = (np.empty((0, nq)), np.empty(0), np.empty(0))
        self._no_payload_rows = (np.empty((0, nq)), np.empty(0), np.empty(0, dtype=np.int64))
        self._no_speeds = np.empty(0)
        self._unbounded = np.full(nq, np.inf)  # the still world's box: no acceleration bound
        self._acceleration = np.ascontiguousarray(self.limits.acceleration, dtype=np.float64)  # the braking damper's
        self._lookahead_pending = None  # (stamp, the inputs of its first pincer step) until needed
        self._cones = (None, np.empty(0))  # (frame stamp, each damper's normal cone, rad: ssm.normal_cones)
        # the last two escape steps' (t, q), for the arm's measured velocity (``_arm_velocity``)
        # (``_separation_kernels.ARM_NUMBERS``: a last escape step, its t, the velocity's
        # interval, valid; the step's kernel updates them where it takes the escape's answers)
        self._arm = np.zeros(4)
        self._arm_q = np.zeros((2, nq))  # (this escape step's q, the last one's)
        # ``_within_separation`` may change the escape's answer: the speed cap, the closing rows
        # ahead (``_predicted_rows``); then the kernel's answers go through it
        # (``_fast_separation``), else the step takes them as they are
        self._separation_on = bool(p.ssm and p.ssm_speed_cap) or bool(
            p.ssm and p.avoidance == "qp" and p.approach_prediction)
        # the monitoring on the dampers' points re-found at every step (``ControlParams.ssm_points``),
        # where the QP's dampers hold theirs for the frame
        self._ssm_step_points = p.ssm_points == "step" and p.damper_distance == "pipeline" and p.avoidance == "qp"
        # the step takes the kernel's answers where ``_escape`` would return them (False: every
        # escape step solved here, ``_escape``'s own sequence: the tests' reference)
        self._fast_escape = True
        self._no_step_monitor = (np.zeros((3, 0, 3)), np.zeros((0, nq)), np.zeros(0))
        self._qd_first = np.zeros(nq)  # the step kernel's first solve (``_escape_kernels.control_step``)
        self._qd_nominal = np.zeros(nq)  # its objective, where the kernel's answer is final
        self._slack_first = np.zeros(0)
        self._no_codes = np.zeros((1, 1, nq), dtype=np.int64)  # the forces mode's (no QP): unread
        self._no_filled = np.zeros(1, dtype=np.int64)
        self._no_qp_numbers = np.zeros(5)
        # the frame's look-ahead escape for the step kernel's steered solve (``_lookahead_direction``)
        self._steer = np.zeros(nq)
        # on, point speed, tolerance; the step may take the kernel's answers, the frame's
        # look-ahead computed, found none, its inputs held (``_steer_on``)
        self._steer_numbers = np.array([0.0, 0.0, SLACK_TOLERANCE, 0.0, 0.0, 0.0, 0.0])
        self._steer_flags = (0.0, 0.0, 0.0, 0.0, 0.0)  # (its [0], [3:7], as last written: ``_steer_on``)
        self._qd_steered = np.zeros(nq)
        floor = p.floor_height is not None
        # the kernel's numbers (ControlParams is frozen): margin, hold, d_i, d_s, d_i - d_s, xi,
        # ESCAPE_RATE, the floor's on, height, d_i, d_s, d_i - d_s
        self._escape_numbers = (
            float(p.position_margin), float(p.watchdog_timeout), float(p.influence_distance),
            float(p.stop_distance), float(p.influence_distance - p.stop_distance), float(p.damper_gain),
            ESCAPE_RATE, floor, float(p.floor_height) if floor else 0.0, float(p.floor_influence_distance),
            float(p.floor_stop_distance), float(p.floor_influence_distance - p.floor_stop_distance),
        )
        # ``_escape_kernels.control_step``'s numbers (``ESCAPE_NUMBERS``): these, the frame's age
        # (per step) and the braking damper's T_r (per frame; -1: none)
        self._escape_vector = np.array([*map(float, self._escape_numbers), 0.0, -1.0])
        # ssm.closing_rows' numbers (``_escape_kernels.CLOSING_NUMBERS``): its rows are written by
        # the step's kernel (the same compiled body, ``closing_rows_into``) where SSM is on
        tie = 2.0 * p.perception_uncertainty  # two perceived distances, each Z_d off the truth
        closing = (tie + p.hysteresis, p.damper_gain, p.opening_speed, tie, CLOSING_WEIGHT, OPENING_WEIGHT)
        on = p.ssm and p.avoidance == "qp"
        # (``ssm_axis_tie``: the opening rows also at the axis points tied with each tied damper's
        # nearest one, ``_escape_kernels.axis_tie_rows``)
        self._closing_vector = np.array([float(on), *map(float, closing), float(self._ssm_step_points),
                                         float(p.ssm_axis_tie), float(p.ssm_beyond_dampers)])
        self._closing_on = bool(on)
        # ``_separation_kernels.qp_step``'s flags and t (``SEPARATION_NUMBERS``; ``_separation_inputs``)
        self._separation = np.zeros(6)
        self._separation_flags = (0.0, 0.0, 0.0)  # (its [0], [3], [4], as last written: ``_separation_inputs``)
        self._separation[1] = float(self._closing_on and p.approach_prediction)
        self._separation[2] = float(bool(p.ssm and p.ssm_speed_cap))
        self._no_ahead = (np.zeros((0, nq)), np.zeros(0), np.zeros((0, nq)), np.zeros(0),
                          np.zeros((1, 1, nq), dtype=np.int64), np.zeros(0, dtype=np.int64))

    def _escape_step(self, t: float, q: np.ndarray, h: float) -> None:
        """Note an escape step at (t, q), h s after the last step: the arm's own velocity over
        the last step (it follows the commands with a lag; SSM counts the arm's motion, not the
        command's), ``_arm_velocity``, is of the last two escape steps where they are at most
        2 h apart (``_separation_kernels._escape_step`` is this, compiled)."""
        arm, arm_q = self._arm, self._arm_q
        has_last, last = arm[0] > 0.0, float(arm[1])
        arm[0], arm[1] = 1.0, t
        arm_q[1] = arm_q[0]
        arm_q[0] = q
        valid = has_last and 0.0 < t - last <= 2.0 * h
        arm[3] = 1.0 if valid else 0.0
        if valid:
            arm[2] = t - last

    @property
    def _arm_velocity(self) -> np.ndarray | None:
        """(n_q,) rad/s: the arm's measured velocity at this escape step (``_escape_step``), or
        None (no escape step just before it)."""
        if not self._arm[3] > 0.0:
            return None
        return (self._arm_q[0] - self._arm_q[1]) / self._arm[2]

    def _separation_now(self, t: float) -> tuple:
        """(the frame's damper approach speeds (P,) or (0,), its normal cones (P,) or (0,)):
        ``_separation_kernels.qp_step``'s per-step inputs of the sequence, with its flags and t
        written into ``_separation`` (on where the step takes the kernel's answers and
        ``_within_separation`` may change them; the frame's damper speeds and cones found)."""
        numbers = self._separation
        stamp = self._frame_stamp
        track = getattr(self, "_damper_track", None)
        found = track is not None and track[0] == stamp
        cone_stamp, theta = self._cones
        cones = cone_stamp == stamp and len(theta) == len(self._damper_points)
        flags = (1.0 if self._separation_on and self._fast_escape else 0.0,
                 1.0 if found else 0.0, 1.0 if cones else 0.0)
        if flags != self._separation_flags:  # (numpy item writes cost; the flags change once a frame at most)
            self._separation_flags = flags
            numbers[0], numbers[3], numbers[4] = flags
        numbers[5] = t
        return track[1] if found else self._no_speeds, theta if cones else self._no_speeds

    def _separation_inputs(self, t: float) -> tuple:
        """``_separation_kernels.qp_step``'s arguments after ``control_step``'s: its flags and
        per-step inputs (``_separation_now``), the arm's state, and the buffers and recent
        active sets of ``_predicted_rows`` and of the capped solve (dummies until their first
        Python call builds them: the kernel then leaves the step to Python)."""
        numbers = self._separation
        speeds, theta = self._separation_now(t)
        ahead = getattr(self, "_ahead", None)
        if ahead is None:
            rows, bounds, scratch_rows, scratch_bounds, codes, filled = self._no_ahead
        else:
            rows, bounds, scratch_rows, scratch_bounds, _, qp = ahead
            codes, filled = qp.codes, qp.filled
        if getattr(self, "_speed_cap", None) is None:
            cap_numbers, cap_box, capped_codes, capped_filled = self._no_qp_numbers, self._box[:2], *self._no_ahead[4:]
        else:
            _, cap_numbers, cap_box = self._speed_cap
            capped = self._capped_qp
            capped_codes, capped_filled = capped.codes, capped.filled
        return (numbers, self._arm, self._arm_q, speeds, self._payload_segments, self._a_grown, self._b_grown, rows,
                bounds, scratch_rows, scratch_bounds, codes, filled, theta, self._monitor.numbers, cap_numbers,
                cap_box, capped_codes, capped_filled)

    def _first_solution(self, how: int, qd_nom, a, b, lo, hi):
        """The escape's first QP (qd_nom, rows a and b, the box lo, hi): the step kernel's answer
        where its shortcut found one (``how`` != -1; ``_escape_kernels.control_step``), else
        proxsuite's (the kernel tried the shortcut); ``how`` None: solved here."""
        if how is None:
            return self._qp._solve(qd_nom, a, b, lo, hi)
        if how == -1:
            return self._qp._solve_proxsuite(qd_nom, a, b, lo, hi)
        return QPSolution(self._qd_first.copy(), self._slack_first[:len(b)].copy(), True)

    def _escape(self, t, q, h, skeleton, jacobians, qd_nom, qd_previous, n_obstacle, n_floor, squeezed,
                n_closing=0, how=None):
        """The QP escape (``mjca.control.avoidance``): (qd, active dampers, slack), or the
        reason to stop. The carried payloads' dampers (``payload_dampers``) join the
        skeleton's rows, with the approach speed of the segment that ends at the payload's
        skeleton joint. The step's geometry (the velocity boxes, the damper rows, their ageing,
        the active set, the floor's rows, the pincer test) came with the step's command from
        one compiled call (``mjca._escape_kernels.control_step``, of ``escape_rows``; each part
        held to numpy by the tests): its buffers hold n_obstacle active dampers' rows, then
        n_floor floor rows, then n_closing rows of ``ssm.closing_rows`` (where SSM is on). A damper of a point on the skeleton's axis has no direction to
        escape in (a zero row): the self-filter keeps none there; one that slipped through
        constrains nothing. Each obstacle moved on since the frame at its segment's approach
        speed. ``how``: the step kernel's first solve (``_first_solution``; None: none, this
        step is noted here, ``_escape_step``, else the caller noted it)."""
        p = self.params
        if how is None:
            self._escape_step(t, q, h)
        box, r = self._box, n_obstacle + n_floor
        lo, hi = box[0], box[1]
        a, b = self._a_rows[:r], self._b_rows[:r]
        if n_obstacle == 0:
            if n_floor == 0:
                return np.clip(qd_nom, lo, hi), 0, 0.0
            return self._floor_only(qd_nom, a, b, lo, hi, how)  # the floor's rows alone
        solve = self._qp._solve  # the kernel's arrays: float64, contiguous, of the right shapes
        # below S_p no obstacle point is closed on (SPEC 10.6; ssm.closing_rows): rows after all
        # the dampers, in the escape's solves only (slack and the still-world test: dampers')
        m = len(b)
        if self._closing_on:  # the step's kernel wrote them after the dampers (``ssm_points =
            # "step"``: from each damper's point re-found at this step, ``_step_monitor_rows``)
            a_all, b_all = self._a_rows[:m + n_closing], self._b_rows[:m + n_closing]
            b_close = b_all[m:]
        else:  # SSM off: no S_p, no closing rows
            a_all, b_all, b_close = a, b, b[:0]
        solution = self._first_solution(how, qd_nom, a_all, b_all, lo, hi)
        if not solution.ok and len(b_close):  # the weighted rows' scale: the dampers' QP alone
            a_all, b_all = a, b
            solution = solve(qd_nom, a, b, lo, hi)
        if not solution.ok:
            return "the escape QP found no solution"
        slack = float(solution.slack[:m].sum())
        no_escape = None  # the slack the dampers need in a still world (None: not asked)
        if slack > SLACK_TOLERANCE:
            # within the acceleration's reach the dampers cannot all be met: is there an escape
            # at all, within the velocity and position limits (lo_v, hi_v), were the world to
            # freeze as the last frame saw it (no approach speeds, no ageing)? An escape
            # recedes from every damper that asks it to, at any pace (b_still: ESCAPE_RATE, just
            # above what counts as met), and approaches none faster than its damper allows: a
            # link too slow to recede at the damper's rate still has an escape (measured on
            # intruder: the upper arm, asked for 1.3 m/s, stopped 1.5 s and kept 7 mm)
            still = solve(qd_nom, a, self._b_still_rows[:r], self._box[2], self._box[3])
            if not still.ok or still.slack_total > SLACK_TOLERANCE:
                no_escape = still.slack_total
        if squeezed:  # two damper points of one segment on opposite sides of it (normals' dot < 0)
            # the dampers can only trade one side of a pincer for the other (their gradients
            # oppose): look ahead along finite moves (mjca.control.escape); steer the QP
            # towards the best, the dampers kept. Not where a single obstacle's damper cannot
            # be met (a link too slow to recede): measured on elbow_behind and intruder, the
            # look-ahead there dived the hand 0.6 m (below the floor the pipeline crops away)
            # and the return overran the scenario
            need = float(b.max())  # <= 0: no damper asks the arm to recede
            escape = self._lookahead_direction(q, skeleton, jacobians, a[:n_obstacle], b[:n_obstacle], solution.qd,
                                               *self._lookahead_points(n_obstacle), need > 0.0)
            if escape is not None and need > 0.0:  # (need <= 0: nothing to steer towards)
                # at the speed the dampers ask for (their largest b, m/s, at the worst damper's
                # point), never above the joints' limits: the look-ahead gives the way, the
                # damper law the pace
                point_speed = float(np.linalg.norm(self._lookahead_jacobian @ escape))
                escape = escape * (min(1.0, need / point_speed) if point_speed > 0.0 else 1.0)
                steered = solve(escape, a_all, b_all, lo, hi)
                if not steered.ok and len(b_all) > m:  # as the first solve
                    steered = solve(escape, a, b, lo, hi)
                if steered.ok:
                    return self._within_separation(steered, escape, a_all, b_all, lo, hi, m, a[:n_obstacle],
                                                   skeleton, jacobians, n_obstacle)
        if no_escape is not None and p.no_escape_stop:
            return f"no escape: the velocity dampers need {no_escape:.4f} m/s of slack"
        return self._within_separation(solution, qd_nom, a_all, b_all, lo, hi, m, a[:n_obstacle], skeleton,
                                       jacobians, n_obstacle)

    def _fast_separation(self, final, n_obstacle, n_floor, n_closing, slack_steered, need, skeleton, jacobians):
        """(qd, active dampers, slack): ``_escape``'s last call, ``_within_separation``, on the
        step kernel's answer (``_escape_kernels.control_step``'s final: 1 its first solve, from
        this step's nominal qd; 2 its steered one, from the frame's look-ahead escape scaled as
        ``_escape`` scales it), with the rows ``_escape`` would hand it."""
        r = n_obstacle + n_floor
        box = self._box
        a = self._a_rows[:r]
        if self._closing_on:
            a_all, b_all = self._a_rows[:r + n_closing], self._b_rows[:r + n_closing]
        else:
            a_all, b_all = a, self._b_rows[:r]
        if final == 1:
            solution = QPSolution(self._qd_first.copy(), self._slack_first[:len(b_all)].copy(), True)
            objective = self._qd_nominal.copy()
        else:
            speed = self._steer_numbers[1]
            objective = self._steer * (min(1.0, need / speed) if speed > 0.0 else 1.0)
            slack = np.zeros(len(b_all))
            slack[0] = slack_steered  # (only its sum over the dampers' and floor's rows is read)
            solution = QPSolution(self._qd_steered.copy(), slack, True)
        return self._within_separation(solution, objective, a_all, b_all, box[0], box[1], r, a[:n_obstacle], skeleton,
                                       jacobians, n_obstacle)

    def _within_separation(self, solution, objective, a, b, lo, hi, m, a_dampers, skeleton, jacobians, n_obstacle):
        """(qd, active dampers, slack): the escape's answer, or where its own speed puts the arm
        below S_p (``ssm.separation_speed_cap``) and it does not open the separation there
        (``ssm.opens_separation`` against that S_p, along every normal of each tied damper's
        normal-uncertainty cone; the command and the arm's measured velocity both), the same QP (the same ``objective``) with
        the joint speeds capped: SPEC 10.6's speed scaling, below S_p the arm either moves away
        or slows until it is not below. The test and the capped box are one compiled call
        (``mjca._ssm_kernels.speed_cap_box``, held to those numpy functions by the tests; it
        caps only where the active dampers' obstacles are still); the capped QP is solved as
        the first (the active-set certificate, proxsuite where none holds), with its own
        recent active sets."""
        p = self.params
        # the monitoring's rows, distances and points: the QP dampers' own, or (``ssm_points =
        # "step"``) those of each damper's point re-found on its segment at this step
        if self._ssm_step_points:
            a_monitor, d_monitor, points = self._step_monitor_rows(a_dampers, n_obstacle, skeleton, jacobians)
        else:
            a_monitor, d_monitor, points = a_dampers, self._distance_rows[:n_obstacle], self._damper_points
        if self._closing_on and p.approach_prediction:  # the rows ahead (ssm.predicted_closing_rows)
            solution, a, b = self._predicted_rows(solution, objective, a, b, lo, hi, a_monitor, n_obstacle, skeleton,
                                                  d_monitor)
        qd = solution.qd
        if not (p.ssm and p.ssm_speed_cap):
            return qd, n_obstacle, float(solution.slack[:m].sum())
        kernels, numbers, box = self._speed_cap_arrays()
        kernel = kernels.speed_cap_box
        values = self._ssm_values  # this step's ``monitor_numbers`` (``SSM_OUT``)
        numbers[0], numbers[1], numbers[2], numbers[3], numbers[4] = (
            self._ssm_separation, values[4], values[1], values[11], values[7])
        arm = self._arm_velocity
        stamp_theta = self._cones
        theta = stamp_theta[1] if stamp_theta[0] == self._frame_stamp and len(stamp_theta[1]) == len(points) \
            else self._no_theta
        args = (qd, self._no_arm if arm is None else arm, arm is not None, a_monitor, d_monitor,
                self._active_rows[:n_obstacle], points, self._damper_segments, self._escape_speeds, skeleton,
                jacobians, self._acceleration)
        code = kernel(*args, theta, theta is not self._no_theta, numbers, lo, hi, box)
        if code == kernels.CONES_NEEDED:  # the frame's cones, once (ssm.normal_cones)
            code = kernel(*args, self._frame_cones(skeleton, points), True, numbers, lo, hi, box)
        if code == kernels.CAPPED:
            capped = self._capped_qp._solve(objective, a, b, box[0], box[1])
            # only where the speed does not keep the dampers: an escape from an approaching
            # obstacle needs it (measured on pincer_board: capped regardless, its clearance
            # fell from 102 to 14 mm)
            if capped.ok and float(capped.slack[:m].sum()) <= float(solution.slack[:m].sum()) + p.opening_speed:
                solution = capped
        return solution.qd, n_obstacle, float(solution.slack[:m].sum())

    def _step_monitor_rows(self, a_dampers, n_obstacle, skeleton, jacobians):
        """(a (c, nq), distance (c,), points (P, 3)) of ``ssm_points = "step"``: the rows and
        distances of this step's c active dampers with each obstacle damper's point re-found on
        its obstacle segment at this step's skeleton (``_control_kernels.damper_points_at``, as
        ``damper_distance = "step"`` finds it; a distance aged as the QP's, by its segment's
        approach speed over the frame's age: the QP's distance less its held point's geometric
        one plus the step point's), and all P damper points so re-found; a payload's damper
        keeps its row. One compiled call (``_control_kernels.monitor_rows_at``)."""
        segments = self._step_monitor_arrays()[0]
        c = n_obstacle
        a_out, d_out = np.empty((c, a_dampers.shape[1])), np.empty(c)
        self._kernels.monitor_rows_at(segments[0], segments[1], self._damper_segments, self._damper_points,
                                      self._active_rows[:c], a_dampers, self._distance_rows[:c], skeleton, jacobians,
                                      self._radii, segments[2], a_out, d_out)
        return a_out, d_out, segments[2]

    def _step_monitor_arrays(self) -> tuple:
        """``control_step``'s step_segments (3, m, 3), a_step (r_max, nq) and d_step (r_max,)
        (``ssm_points = "step"``; otherwise empty ones, unread): the held frame's m damper
        points' obstacle segments (starts, offsets: the frame's, or where it has none, the seen
        points themselves with a zero offset), built once a frame, with room for the points
        re-found on them at each step, and the buffers of the monitoring's rows."""
        if not self._ssm_step_points:
            return self._no_step_monitor
        held = self._damper_points
        stamp = self._frame_stamp
        cached = getattr(self, "_step_segments", None)
        if cached is None or cached[0] != stamp or cached[1].shape[1] != len(held):
            segments = np.zeros((3, len(held), 3))
            frame = self._damper_frame
            if frame is not None and frame[1] is not None and len(held):
                starts, offsets, index = frame
                segments[0] = np.asarray(starts, dtype=np.float64)[index]
                segments[1] = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)[index]
            else:  # no segments (the seen points): the held points themselves, a zero offset
                segments[0] = held
            cached = (stamp, segments)
            self._step_segments = cached
        rows = getattr(self, "_step_rows", None)
        if rows is None or len(rows[1]) < len(self._b_rows):
            rows = (np.zeros((len(self._b_rows), self.robot.nq)), np.zeros(len(self._b_rows)))
            self._step_rows = rows
        return cached[1], rows[0], rows[1]

    def _predicted_rows(self, solution, objective, a, b, lo, hi, a_dampers, n_obstacle, skeleton, distance=None):
        """(solution, a, b): ``ssm.predicted_closing_rows`` of this step's active dampers over
        the reaction time T_r of S_p (each obstacle damper at its own obstacle's approach speed,
        ``_damper_speeds``; a payload's at its segment's), with the QP's rows and bounds (a, b) grown by them where
        there are any; the QP solved again with them where the answer breaks one (its own
        ``EscapeQP``: its recent active sets are the re-solve's). The closing rows' numbers
        (band, gain, tie, weight) are the step's kernel's (``_closing_vector``)."""
        c = n_obstacle
        buffers = getattr(self, "_ahead", None)
        if buffers is None or len(buffers[1]) < 4 * c:
            from .. import _ssm_kernels  # numba, loaded with the first step that needs it

            size = max(c, 8)
            nq = self.robot.nq
            q = self._qp
            buffers = (np.empty((2 * size, nq)), np.empty(4 * size), np.empty((2 * size, nq)), np.empty(3 * size),
                       _ssm_kernels.predicted_rows_into,
                       EscapeQP(q.nq, q.regularisation, q.slack_linear, q.slack_quadratic, q.eps_abs))
            self._ahead = buffers
        rows, bounds, scratch_rows, scratch_bounds, kernel, qp = buffers
        values, closing = self._ssm_values, self._closing_vector  # (on, band, gain, opening, tie, weight, ...)
        distance = self._distance_rows[:c] if distance is None else distance
        k, broken = kernel(a_dampers, distance, self._active_rows[:c], self._damper_speeds(skeleton),
                           self._payload_segments, self._escape_speeds, values[11], values[4], closing[1], closing[2],
                           closing[4], closing[5], solution.qd, rows, bounds, scratch_rows, scratch_bounds)
        if k == 0:
            return solution, a, b
        a, b = np.vstack([a, rows[:k]]), np.concatenate([b, bounds[:k]])
        if broken:
            ahead = qp._solve(objective, a, b, lo, hi)
            if ahead.ok:
                solution = ahead
        return solution, a, b

    def _damper_speeds(self, skeleton):
        """(P,) m/s: the held frame's damper points' obstacles' approach speeds
        (``ssm.damper_approach_speeds``), found at the first step of each frame that needs them,
        on the skeleton of that step (the previous frame's: the one of its own first such step)."""
        track = getattr(self, "_damper_track", None)
        stamp = self._frame_stamp
        if track is not None and track[0] == stamp:
            return track[1]
        previous, dt = None, 0.0
        if track is not None and stamp is not None and track[0] is not None and stamp > track[0]:
            previous, dt = track[2], stamp - track[0]
        points, segments = self._damper_points, self._damper_segments
        speeds, distances = damper_approach_speeds(points, segments, skeleton, self._radii, previous, dt,
                                                   self.params.damper_separation, self.params.approach_time_constant)
        self._damper_track = (stamp, speeds, (points.copy(), segments, skeleton.copy(), distances, speeds))
        return speeds

    def warm_up_ssm(self) -> None:
        """Load (or, the first time on a machine, compile) ``mjca._ssm_kernels`` now, on scratch
        arrays, so that the first step near an obstacle is as fast as the others (for
        ``Controller._warm_up``; otherwise they load at that step)."""
        if self._qp is None or not self._closing_on:
            return
        kernels, numbers, box = self._speed_cap_arrays()
        nq, n = self.robot.nq, len(self._radii)
        one, rows = np.zeros(nq), np.zeros((1, nq))
        index, skeleton, jacobians = np.zeros(1, dtype=np.int64), np.zeros((n + 1, 3)), np.zeros((n + 1, 3, nq))
        points = np.ones((1, 3))
        kernels.speed_cap_box(one, one, False, rows, np.ones(1), index, points, index, np.zeros(n), skeleton,
                              jacobians, np.ones(nq), np.zeros(1), True, numbers, one, one, box)
        kernels.predicted_rows_into(rows, np.ones(1), index, np.zeros(1), index, np.zeros(n), 0.1, 0.2, 0.07, 1.0,
                                    0.02, 100.0, one, np.zeros((2, nq)), np.zeros(4), np.zeros((2, nq)), np.zeros(3))

    def _speed_cap_arrays(self):
        """(``mjca._ssm_kernels``, its ``CAP_NUMBERS`` numbers, the (2, n_q) capped box), built
        at the first step that asks (the constants filled once: ControlParams is frozen)."""
        arrays = getattr(self, "_speed_cap", None)
        if arrays is None:
            from .. import _ssm_kernels  # numba, loaded with the first step that needs it

            p, terms = self.params, self._monitor._terms
            numbers = np.zeros(len(_ssm_kernels.CAP_NUMBERS))
            numbers[5], numbers[6] = terms.perception_uncertainty, terms.position_uncertainty
            numbers[7], numbers[8] = 2.0 * p.perception_uncertainty, p.opening_speed  # the tie: closing_rows'
            numbers[9], numbers[10] = CONE_ROWS, MAX_CONE_ANGLE
            arrays = (_ssm_kernels, numbers, np.zeros((2, self.robot.nq)))
            self._speed_cap = arrays
            self._no_theta = np.zeros(0)
            self._no_arm = np.zeros(self.robot.nq)
            # the capped QP's own recent active sets (``EscapeQP.solve``'s guesses): shared with
            # the first solve's, each would push the other's out and fail its certificate first
            q = self._qp
            self._capped_qp = EscapeQP(q.nq, q.regularisation, q.slack_linear, q.slack_quadratic, q.eps_abs)
        return arrays

    def _frame_cones(self, skeleton, points=None):
        """(P,) rad: the held frame's normal-uncertainty cone of each obstacle damper
        (``ssm.normal_cones``: the obstacle's points within the tie of each damper's distance),
        found at its first step that needs them and kept for its other steps; ``points``: the
        dampers' points that step (default the QP dampers' own)."""
        points = self._damper_points if points is None else points
        segments = self._damper_segments
        stamp, theta = self._cones
        if stamp != self._frame_stamp or len(theta) != len(points):
            theta = np.zeros(len(points))
            frame = self._damper_frame
            if frame is not None and frame[1] is not None and len(points):
                # the dampers' segments (shadows, reaches): each cone of its obstacle's segments
                starts, offsets, index = frame
                theta = normal_cones(starts, points, segments, skeleton, self._radii,
                                     2.0 * self.params.perception_uncertainty, self.params.damper_separation,
                                     offsets, index)
            elif self._obstacles is not None and len(points):
                theta = normal_cones(self._obstacles, points, segments, skeleton, self._radii,
                                     2.0 * self.params.perception_uncertainty, self.params.damper_separation)
            self._cones = (self._frame_stamp, theta)
        return theta

    def _lookahead_points(self, n_obstacle: int):
        """(points, segments, active) of the look-ahead: the damper points (the payloads' after
        them, as the step's rows) and the indices of this step's n_obstacle active dampers."""
        points, segments = self._damper_points, self._damper_segments
        if len(self._payload_owners):
            points = np.vstack([points, self._payload_points])
            segments = np.concatenate([segments, self._payload_segments])
        return points, segments, self._active_rows[:n_obstacle]

    def _floor_only(self, qd_nom, a, b, lo, hi, how=None):
        """The QP with the floor's dampers alone (no obstacle damper active; ``how``: the step
        kernel's solve of it, ``_first_solution``)."""
        solution = self._first_solution(how, qd_nom, a, b, lo, hi)
        if not solution.ok:
            return "the escape QP found no solution"
        return solution.qd, len(b), solution.slack_total

    def _lookahead_direction(self, q, skeleton, jacobians, a, b, qd, points, segments, active, needed=True):
        """The look-ahead escape (``mjca.control.escape``) for this frame, from its first step
        in a pincer and kept for its other steps: (n_q,) rad/s, or None. Computed only once a
        step needs it (``needed``: a damper asks the arm to recede), from that first step's
        inputs (held until then), so that a frame whose dampers are all met costs none."""
        stamp, direction = self._lookahead
        if stamp == self._frame_stamp:
            return direction
        pending = self._lookahead_pending
        if pending is None or pending[0] != self._frame_stamp:
            # this frame's first pincer step: its inputs (copies: the caller's arrays are reused)
            pending = (self._frame_stamp, q.copy(), skeleton.copy(), jacobians.copy(), a.copy(), b.copy(),
                       np.array(qd, dtype=np.float64), points[active], segments[active], self._minima, self.approach)
            self._lookahead_pending = pending
        if not needed:
            return None
        self._lookahead_pending = None
        _, q, skeleton, jacobians, a, b, qd, points_active, segments_active, minima, approach = pending
        robot, radii = self.robot, self._radii
        worst = int(np.argmax(b - a @ qd))  # the damper furthest from being met: its point's Jacobian
        k = int(segments_active[worst])
        start, end = skeleton[k], skeleton[k + 1]
        axis = end - start
        sigma = float(np.clip((points_active[worst] - start) @ axis / max(axis @ axis, 1e-12), 0.0, 1.0))
        jacobian = (1.0 - sigma) * jacobians[k] + sigma * jacobians[k + 1]
        self._lookahead_jacobian = jacobian
        n = len(radii)

        def distances_of(qs):  # (m, n) per segment: the pipeline's own distance (issue 13)
            return minima(robot.skeleton_points_many(qs), radii, skeleton)

        closing = np.zeros(n)
        if self.params.approach_prediction and approach is not None:
            closing = np.where(np.isfinite(approach.speeds), np.maximum(approach.speeds, 0.0), 0.0)
        direction = lookahead_escape(q, escape_candidates(jacobian, self.limits.velocity), LOOKAHEAD_HORIZON,
                                     robot.lower, robot.upper, distances_of, closing)
        self._lookahead = (self._frame_stamp, direction)
        if direction is not None:  # the step kernel's steered solve (``_escape``'s, compiled)
            self._steer[:] = direction
            self._steer_numbers[1] = float(np.linalg.norm(jacobian @ direction))
        return direction

    def _steer_on(self) -> None:
        """The step kernel's flags (``_steer_numbers``): whether this frame's look-ahead found an
        escape (the kernel steers with it), and ``_escape``'s conditions for taking the kernel's
        answers (``_escape_kernels.control_step``'s final): no speed cap (``_within_separation``
        returns the answer as it is), the frame's look-ahead computed, found none, its inputs
        held (``_lookahead_direction``: a pincer step that would neither steer nor note one)."""
        stamp, direction = self._lookahead
        frame = self._frame_stamp
        decided = stamp == frame
        take = self._fast_escape
        pending = self._lookahead_pending
        numbers = self._steer_numbers
        flags = (1.0 if take and decided and direction is not None else 0.0, 1.0 if take else 0.0,
                 1.0 if decided else 0.0, 1.0 if direction is None else 0.0,
                 1.0 if pending is not None and pending[0] == frame else 0.0)
        if flags != self._steer_flags:  # (numpy item writes cost; the flags change once a frame at most)
            self._steer_flags = flags
            numbers[0], numbers[3], numbers[4], numbers[5], numbers[6] = flags
