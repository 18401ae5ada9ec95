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

from .approach import segment_distances
from .avoidance import SLACK_TOLERANCE, velocity_box
from .escape import LOOKAHEAD_HORIZON, escape_candidates, lookahead_escape
from .payload_dampers import payload_damper_rows

__all__ = ["ESCAPE_RATE", "QPEscape"]

#: m/s: the pace at which an escape must recede from each damper that asks it to, in the
#: still-world test of "no escape" (ten times the slack that counts as a damper met).
ESCAPE_RATE = 10 * SLACK_TOLERANCE


class QPEscape:
    """``Controller``'s QP escape (see the module docstring)."""

    def _escape(self, t, q, h, skeleton, jacobians, qd_nom, qd_previous, jac_world=None):
        """The QP escape (``mjca.control.avoidance``): (qd, active dampers, slack), or the
        reason to stop. The carried payloads' dampers (``payload_dampers``) join the
        skeleton's rows, with the approach speed of the segment that ends at the payload's
        skeleton joint."""
        p, robot, lim = self.params, self.robot, self.limits
        lo, hi = self._kernels.velocity_box(  # = velocity_box(...), compiled, its inputs float64 already
            q, qd_previous, self._bounds[0], self._bounds[1], self._bounds[2], self._bounds[3],
            float(p.position_margin), float(p.watchdog_timeout), h,
        )
        payload_rows = len(self._payload_owners) > 0 and jac_world is not None
        a_floor, b_floor, b_floor_still = self._floor_rows(skeleton, jacobians)
        if len(self._damper_segments) == 0 and not payload_rows:
            if len(b_floor) == 0:
                return np.clip(qd_nom, lo, hi), 0, 0.0
            return self._floor_only(qd_nom, a_floor, b_floor, lo, hi)
        a, geometric = self._kernels.damper_rows(
            self._damper_points, self._damper_segments, skeleton, jacobians, self._radii
        )
        points, segments = self._damper_points, self._damper_segments
        if payload_rows:
            a_p, d_p = payload_damper_rows(robot, q, jac_world, self._payload_points, self._payload_owners)
            a, geometric = np.vstack([a, a_p]), np.concatenate([geometric, d_p])
            points = np.vstack([points, self._payload_points])
            segments = np.concatenate([segments, np.maximum(robot.payload_joints[self._payload_owners] - 1, 0)])
        speed = np.zeros(len(segments))
        if p.approach_prediction and self.approach is not None:
            v = self.approach.speeds[segments]
            speed = np.where(np.isfinite(v), np.maximum(v, 0.0), 0.0)
        distance = geometric - speed * max(t - self._frame_stamp, 0.0)  # the obstacle moved on since
        # a point on the skeleton's axis has no direction to escape in (a zero row): the
        # self-filter keeps none there; one that slipped through constrains nothing
        active = (distance < p.influence_distance) & (np.abs(a).sum(axis=1) > 1e-9)
        if not active.any():
            if len(b_floor) == 0:
                return np.clip(qd_nom, lo, hi), 0, 0.0
            return self._floor_only(qd_nom, a_floor, b_floor, lo, hi)
        a, distance, speed, geometric = a[active], distance[active], speed[active], geometric[active]
        # the look-ahead's worst damper: a payload's row stands on the segment ending at its joint
        self._damper_points_active = points[active]
        self._damper_segments_active = segments[active]
        band = p.influence_distance - p.stop_distance
        rate = p.damper_gain * (distance - p.stop_distance) / band
        b = speed - rate
        n_obstacle = len(b)
        if len(b_floor):  # the floor's dampers join the obstacles' (rows after theirs)
            a, b = np.vstack([a, a_floor]), np.concatenate([b, b_floor])
        solution = self._qp.solve(qd_nom, a, b, lo, hi)
        if not solution.ok:
            return "the escape QP found no solution"
        slack = solution.slack_total
        no_escape = None  # the slack the dampers need in a still world (None: not asked)
        if slack > SLACK_TOLERANCE:
            # within the acceleration's reach the dampers cannot all be met: is there an escape
            # at all, within the velocity and position limits, were the world to freeze as the
            # last frame saw it (no approach speeds, no ageing)?
            lo_v, hi_v = velocity_box(
                q, qd_previous, robot.lower, robot.upper, lim.velocity, np.full(robot.nq, np.inf),
                p.position_margin, p.watchdog_timeout, h,
            )
            # an escape recedes from every damper that asks it to, at any pace (ESCAPE_RATE:
            # just above what counts as met), and approaches none faster than its damper allows:
            # a link too slow to recede at the damper's rate still has an escape (measured on
            # intruder: the upper arm, asked for 1.3 m/s, stopped 1.5 s and kept 7 mm)
            b_still = np.minimum(-p.damper_gain * (geometric - p.stop_distance) / band, ESCAPE_RATE)
            b_still = np.concatenate([b_still, b_floor_still])
            still = self._qp.solve(qd_nom, a, b_still, lo_v, hi_v)
            if not still.ok or still.slack_total > SLACK_TOLERANCE:
                no_escape = still.slack_total
        if self._pincer(skeleton):
            # the dampers can only trade one side of a pincer for the other (their gradients
            # oppose): look ahead along finite moves (mjca.control.escape); steer the QP
            # towards the best, the dampers kept. Not where a single obstacle's damper cannot
            # be met (a link too slow to recede): measured on elbow_behind and intruder, the
            # look-ahead there dived the hand 0.6 m (below the floor the pipeline crops away)
            # and the return overran the scenario
            escape = self._lookahead_direction(q, skeleton, jacobians, a[:n_obstacle], b[:n_obstacle], solution.qd)
            if escape is not None:
                # at the speed the dampers ask for (their largest b, m/s, at the worst damper's
                # point), never above the joints' limits: the look-ahead gives the way, the
                # damper law the pace
                point_speed = float(np.linalg.norm(self._lookahead_jacobian @ escape))
                need = float(b.max())  # <= 0: no damper asks the arm to recede
                escape = escape * (min(1.0, need / point_speed) if point_speed > 0.0 else 1.0)
                steered = self._qp.solve(escape, a, b, lo, hi) if need > 0.0 else None
                if steered is not None and steered.ok:
                    return steered.qd, int(active.sum()), steered.slack_total
        if no_escape is not None and p.no_escape_stop:
            return f"no escape: the velocity dampers need {no_escape:.4f} m/s of slack"
        return solution.qd, int(active.sum()), slack

    def _floor_rows(self, skeleton, jacobians):
        """The floor's velocity dampers (``ControlParams.floor_height``): for each skeleton
        point that moves (all but the first) whose capsule bottom z_k - r_k is within
        ``floor_influence_distance`` of the floor, the row a = J_k's z row (rad -> m/s) and the
        bounds b = -xi (d - d_s) / (d_i - d_s) (as the obstacles' dampers) and, for the
        still-world test, min(b, ESCAPE_RATE). A capsule's lowest point is at one of its two
        ends, so the points' bottoms are the capsules'. Returns (a (m, n_q), b (m,), b_still (m,))."""
        p = self.params
        nq = self.robot.nq
        if p.floor_height is None:
            return np.empty((0, nq)), np.empty(0), np.empty(0)
        radii = self._radii
        r = np.maximum(np.concatenate([radii[:1], radii]), np.concatenate([radii, radii[-1:]]))  # (n+1,)
        d = skeleton[:, 2] - r - p.floor_height
        rows = np.flatnonzero(d < p.floor_influence_distance)
        rows = rows[rows >= 1]  # the first point (the shoulder joint) does not move
        if len(rows) == 0:
            return np.empty((0, nq)), np.empty(0), np.empty(0)
        a = np.ascontiguousarray(jacobians[rows, 2, :])
        band = p.floor_influence_distance - p.floor_stop_distance
        b = -p.damper_gain * (d[rows] - p.floor_stop_distance) / band
        return a, b, np.minimum(b, ESCAPE_RATE)

    def _floor_only(self, qd_nom, a, b, lo, hi):
        """The QP with the floor's dampers alone (no obstacle damper active)."""
        solution = self._qp.solve(qd_nom, a, b, lo, hi)
        if not solution.ok:
            return "the escape QP found no solution"
        return solution.qd, len(b), solution.slack_total

    def _pincer(self, skeleton) -> bool:
        """Whether two damper points of one segment (within the dampers' reach, active or
        about to be) lie on opposite sides of it (their normals' dot product < 0): the
        first-order escape from one is into the other."""
        points, segments = self._damper_points, self._damper_segments
        for k in np.unique(segments):
            rows = np.flatnonzero(segments == k)
            if len(rows) < 2:
                continue
            start, axis = skeleton[k], skeleton[k + 1] - skeleton[k]
            sigma = np.clip((points[rows] - start) @ axis / max(float(axis @ axis), 1e-12), 0.0, 1.0)
            normal = start + sigma[:, None] * axis - points[rows]
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
            if ((normal @ normal.T) < 0.0).any():
                return True
        return False

    def _lookahead_direction(self, q, skeleton, jacobians, a, b, qd):
        """The look-ahead escape (``mjca.control.escape``) for this frame, computed at its
        first step that needs slack and kept for its other steps: (n_q,) rad/s, or None."""
        stamp, direction = self._lookahead
        if stamp == self._frame_stamp:
            return direction
        robot, radii = self.robot, self._radii
        worst = int(np.argmax(b - a @ qd))  # the damper furthest from being met: its point's Jacobian
        k = int(self._damper_segments_active[worst])
        start, end = skeleton[k], skeleton[k + 1]
        axis = end - start
        sigma = float(np.clip((self._damper_points_active[worst] - start) @ axis / max(axis @ axis, 1e-12), 0.0, 1.0))
        jacobian = (1.0 - sigma) * jacobians[k] + sigma * jacobians[k + 1]
        self._lookahead_jacobian = jacobian
        distance_at = self._distance_at
        n = len(radii)

        def distances_of(q_try):  # (n,) per segment: the pipeline's own distance (issue 13)
            return segment_distances(self._obstacles, robot.skeleton_points(q_try), radii,
                                     distance_at if callable(distance_at) else None)

        closing = np.zeros(n)
        if self.params.approach_prediction and self.approach is not None:
            closing = np.where(np.isfinite(self.approach.speeds), np.maximum(self.approach.speeds, 0.0), 0.0)
        direction = lookahead_escape(q, escape_candidates(jacobian, self.limits.velocity), LOOKAHEAD_HORIZON,
                                     robot.lower, robot.upper, distances_of, closing)
        self._lookahead = (self._frame_stamp, direction)
        return direction
