"""A frame's intake by the controller (``Controller.update``): the held forces and distance,
the approach speeds (SPEC 10.4) and the QP's damper points (SPEC 10.5), once a frame.

``FrameIntake`` is one of ``mjca.control.Controller``'s base classes (as ``QPEscape`` and
``ProtectiveStop`` are): its methods use the state the controller's ``__init__`` sets up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .approach import frame_minima
from .command import _check_forces
from .escape import obstacle_damper_points
from .params import _number
from .payload_dampers import payload_damper_points

__all__ = ["FrameIntake"]


class FrameIntake:
    """``Controller.update`` and what it computes once a frame (see the module docstring)."""

    def update(self, frame_result, stamp: float | None = None) -> None:
        """Take a frame's result; its forces and distance are held until the next one.

        Args:
            frame_result: any object with ``forces`` (a ``JointForces``, or an (n+1, 3)
                array: force per skeleton joint, base frame, N) and ``distance`` (a
                ``DistanceResult``, or a float: minimum envelope distance, m, inf without
                obstacles). Optional: ``obstacles`` ((M, 3) obstacle points, base frame, m)
                for the way-back check; else ``distance.obstacle_point`` is used.
            stamp: the frame's time, s (the image's stamp; default ``frame_result.stamp``).

        A frame whose ``counts`` (a ``FrameResult``'s) say it had no valid depth pixel
        (``counts["valid"] == 0``: the camera blocked or blind, or float depth not in metres)
        is no sensor data, and its "no obstacle" is not believed: it is not taken, the held
        frame keeps ageing, and a camera that stays blind stops the arm after
        ``watchdog_timeout``, as a silent one does; the stop's reason says so.

        Raises:
            ValueError: wrong shapes, non-finite forces, a NaN distance or stamp. The held
                frame is discarded first, so the next ``step`` stops (safety first).
        """
        counts = getattr(frame_result, "counts", None)
        if isinstance(counts, Mapping) and counts.get("valid", 1) == 0:
            self._blind_frames += 1
            return
        self._frame_stamp = None  # until this frame is known good
        self.states.new_frame()
        if not hasattr(frame_result, "forces") or not hasattr(frame_result, "distance"):
            raise ValueError(f"frame_result must have 'forces' and 'distance', got {type(frame_result).__name__}")
        if stamp is None:
            stamp = getattr(frame_result, "stamp", None)
            if stamp is None:
                raise ValueError("stamp must be given (frame_result has no stamp)")
        stamp = _number("stamp", stamp)
        forces = _check_forces(self.robot, frame_result.forces)
        dist_obj = frame_result.distance
        try:
            distance = float(getattr(dist_obj, "distance", dist_obj))
        except (TypeError, ValueError):
            raise ValueError(f"frame_result.distance must be a DistanceResult or a number, got {dist_obj!r}") from None
        if math.isnan(distance) or distance == -math.inf:
            raise ValueError(f"frame_result.distance must not be NaN or -inf, got {distance!r}")
        # the points the pipeline's distance is of (its held points too: a vanished obstacle)
        points = getattr(frame_result, "distance_points", None)
        if points is None:
            points = getattr(frame_result, "obstacles", None)
        if points is None:
            nearest = getattr(dist_obj, "obstacle_point", None)
            points = None if nearest is None else np.asarray(nearest, dtype=np.float64).reshape(1, 3)
        else:
            points = np.asarray(points, dtype=np.float64)
            if points.size == 0:
                points = np.empty((0, 3))
            elif points.ndim != 2 or points.shape[1] != 3:
                raise ValueError(f"frame_result.obstacles must have shape (M, 3), got {points.shape}")
        if points is not None and not np.isfinite(points).all():
            raise ValueError("frame_result.obstacles must be finite")
        previous_stamp = self._frame_stamp_seen
        self._monitor.take(dist_obj, distance)
        self._forces = forces.copy()
        self._distance = distance
        self._obstacles = points
        # the pipeline's own distance function (held points, occlusion), for the way-back check
        self._distance_at = getattr(frame_result, "distance_at", None)
        self._minima = frame_minima(frame_result, points)  # the same, per segment, for many skeletons at once
        self._frame_stamp = stamp
        self._frame_stamp_seen = stamp
        self._blind_frames = 0
        self._take_geometry(frame_result, points, stamp, previous_stamp)

    @property
    def reaction_time(self) -> float:
        """T_r of the prediction, s: ``params.reaction_time``, or measured (the last frame
        interval plus the age of the held frame at its first step; 0 until measured)."""
        if self.params.reaction_time is not None:
            return self.params.reaction_time
        return (self._frame_interval or 0.0) + (self._frame_age or 0.0)

    def _take_geometry(self, frame_result, points, stamp: float, previous_stamp: float | None) -> None:
        """The frame's approach speeds and, in the QP mode, its damper points."""
        skeleton = getattr(frame_result, "skeleton", None)
        if skeleton is None:  # a result without its skeleton: at its q, else at the last step's
            q_frame = getattr(frame_result, "q", None)
            q_frame = self._q_last if q_frame is None else self.robot.check_q(q_frame, "frame_result.q")
            skeleton = None if q_frame is None else self.robot.skeleton_points(q_frame)
        if previous_stamp is not None and stamp > previous_stamp:
            self._frame_interval = stamp - previous_stamp
        self._aged = False
        if skeleton is None or points is None:
            self.approach = None
            self._frame_speeds()
            self._approach_filter.reset()
            self._dampers = (np.empty((0, 3)), np.empty((0, 3)))
            self._damper_frame = None
            self._damper_points = np.empty((0, 3))
            self._damper_segments = np.empty(0, dtype=np.int64)
            self._payload_points = np.empty((0, 3))
            self._payload_owners = np.empty(0, dtype=np.int64)
            self._payload_segments = np.empty(0, dtype=np.int64)
            return
        skeleton = np.asarray(skeleton, dtype=np.float64)
        estimator = self._approach_filter
        estimator.reaction_time = self.reaction_time
        self.approach = estimator.update(points, skeleton, stamp, self._minima)
        self._frame_speeds()
        if self._qp is not None:
            p = self.params
            # reach: the arm and the obstacle may both move until the next frame; with the braking
            # damper, an obstacle may also come within d_i in one reaction time at its speed
            reach = p.influence_distance + 0.1
            if self._closing_on and p.ssm_beyond_dampers:  # the closing rows' reach too (S_p + band)
                reach = max(reach, float(self._monitor.out[4]) + float(self._closing_vector[1]) + 0.1)
            if p.braking_damper and self.approach is not None:
                speeds = self.approach.speeds[np.isfinite(self.approach.speeds)]
                reach += max(float(speeds.max(initial=0.0)), 0.0) * self.reaction_time
            # the pipeline's obstacle segments (shadows, reaches): the dampers' distance is its own
            starts, offsets = points, None
            segments = getattr(frame_result, "segments", None)
            if segments is not None and p.damper_distance != "seen":
                starts, offsets = segments
            # each damper stands for its point's segment: its point, the segment's nearest to the
            # skeleton segment, is found again at every step (``step_geometry``) as the arm moves
            self._damper_points, self._damper_segments, index = obstacle_damper_points(
                starts, skeleton, self.robot.radii, reach, p.damper_points, p.damper_separation, offsets,
                return_index=True,
            )
            starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
            # the frame's segments and each damper's among them, for its normal cone (ssm.normal_cones)
            self._damper_frame = (starts, offsets, index)
            if offsets is not None and p.damper_distance == "step":  # each point moves along its segment
                self._dampers = (np.ascontiguousarray(starts[index]),
                                 np.ascontiguousarray(np.asarray(offsets, dtype=np.float64).reshape(-1, 3)[index]))
            else:  # the frame's points, held (a zero offset: ``damper_points_at`` copies them)
                self._dampers = (self._damper_points.copy(), np.zeros((len(index), 3)))
            if self.robot.payloads:
                payloads = getattr(frame_result, "payloads", None)
                q_frame = getattr(frame_result, "q", None)
                if payloads is None and q_frame is not None:
                    payloads = self.robot.posed_payloads(self.robot.check_q(q_frame, "frame_result.q"))
                self._payload_points, self._payload_owners = payload_damper_points(
                    points, payloads, p.influence_distance + 0.1, p.damper_points, p.damper_separation
                )
                # each payload's damper counts the approach speed of the segment ending at its joint
                self._payload_segments = np.maximum(
                    self.robot.payload_joints[self._payload_owners] - 1, 0).astype(np.int64)

    def _frame_speeds(self) -> None:
        """The held frame's approach speeds as the step's kernels take them (once a frame)."""
        approach = self.approach
        speeds = None if approach is None else np.ascontiguousarray(approach.speeds, dtype=np.float64)
        self._ssm_speeds = self._no_speeds if speeds is None else speeds
        self._escape_speeds = speeds if speeds is not None and self.params.approach_prediction else self._no_speeds
