"""The motion controller of SPEC 7 (the paper's Fig. 7): forces in, joint velocity commands out.

A ``Controller`` runs at the control rate (default 500 Hz). Depth frames arrive at the camera
rate (30 Hz) through ``Controller.update``; their repulsive joint forces and minimum distance
are held until the next frame. Every ``Controller.step`` turns the held forces, the task's
attractive force and the measured joint state into a joint velocity command::

    tau_rep = sum_j J_j(q)^T F_j                           (SPEC 7; J_j LOCAL_WORLD_ALIGNED)
    F_att   = V_att tanh(|e| / rho_att) e / |e|  +  D_x (v_des - J_ee qd)
    tau_att = J_ee(q)^T F_att                              (task and return states only)
    qdd_raw = M(q)^-1 (k tau_rep + tau_att) - d (qd - qd_ff) + N qdd_posture
    qdd     = jerk_limit(acceleration_limit(SavitzkyGolay(qdd_raw)))     (each joint to its own)
    qd     <- velocity_and_position_limits(qd + qdd dt)                 (each joint to its own)

with the virtual inertia M(q) / k against the repulsion, mass-proportional damping d, the
velocity feed-forward qd_ff = J_ee^+ v_des (task state) and a null-space posture spring
N qdd_posture (off in avoid). Why each gain is what it is: ``docs/control.md``. The state
machine is ``mjca.control.states``; the limits ``mjca.control.filters``.

Repulsive torques are applied in every state (they are zero while d >= rho with the pipeline's
rho), so an obstacle is never ignored. The controller's ``rho`` should equal the pipeline's.

Speed and separation monitoring (SPEC 10.6, ``mjca.control.ssm``; ``ssm``): every step forms
the protective separation distance S_p from the last command, runs the task's time at the
speed scale of the separation's margin over S_p, and below S_p, where avoidance cannot open
the separation, makes the ``protective_stop`` (a ramp at the per-joint deceleration limits).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..distance import skeleton_distance
from .approach import ApproachEstimate, ApproachEstimator, segment_distances
from .escape import LOOKAHEAD_HORIZON, escape_candidates, lookahead_escape, obstacle_damper_points
from .avoidance import SLACK_TOLERANCE, EscapeQP, velocity_box

#: m/s: the pace at which an escape must recede from each damper that asks it to, in the
#: still-world test of "no escape" (ten times the slack that counts as a damper met).
ESCAPE_RATE = 10 * SLACK_TOLERANCE
from .filters import SavitzkyGolay, joint_limits
from .payload_dampers import payload_damper_points, payload_damper_rows
from .params import ControlParams, _number
from .ssm import Monitoring, SeparationMonitor, closing_rows, reaction_time, stop_step
from .states import StateMachine, watchdog_reason
from .tasks import _task_vector

__all__ = ["Command", "Controller", "repulsive_torque"]


def repulsive_torque(robot, q, forces) -> np.ndarray:
    """(n_q,) joint torque tau = sum_j J_j(q)^T F_j of forces at the skeleton joints, N m.

    Args:
        robot: a ``mjca.Robot``.
        q: (n_q,) configuration, rad.
        forces: (n+1, 3) force at each skeleton joint J_0 ... J_n, base frame, N (a
            ``JointForces`` is accepted too: its ``.forces``).

    J_j is the joint point's 3 x n_q position Jacobian (``LOCAL_WORLD_ALIGNED``), so tau is
    the generalised force whose virtual work tau . dq equals sum_j F_j . dJ_j.
    """
    q = robot.check_q(q, "q")
    f = _check_forces(robot, forces)
    return np.einsum("jkn,jk->n", robot.skeleton_jacobians(q), f)


def _ssm_fields(ssm: Monitoring | None) -> dict:
    """A ``Command``'s speed and separation fields of a step's ``Monitoring`` (none: ssm off)."""
    if ssm is None:
        return {}
    return {"protective_separation": ssm.terms.protective_separation, "speed_scale": ssm.rate,
            "robot_speed": ssm.robot_speed}


def _check_forces(robot, forces) -> np.ndarray:
    f = np.asarray(getattr(forces, "forces", forces), dtype=np.float64)
    n = len(robot.skeleton_frames)
    if f.shape != (n, 3):
        raise ValueError(f"forces must have shape ({n}, 3) (one per skeleton joint), got {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError("forces must be finite")
    return f



@dataclass(frozen=True)
class Command:
    """One control step's output. Every array is finite; ``qd`` is what to send.

    Attributes:
        qd: (n_q,) joint velocity command, rad/s (exactly zero when ``state`` is "stopped").
        state: "task", "avoid", "return", "protective_stop" or "stopped".
        t: the step's time, s.
        task_time: the task's time, s (frozen outside the task state).
        min_distance: the held minimum obstacle distance d_e, m; None when no obstacle point
            (or no frame) was seen.
        target: (3,) the attractive target (task or return state), base frame, m; else None.
        end_effector: (3,) the measured end-effector point, base frame, m.
        error: |target - end_effector|, m (0 without a target).
        qdd: (n_q,) the smoothed, limited joint acceleration integrated this step, rad/s^2.
        f_att: (3,) the attractive force (with damping), base frame, N.
        tau_att: (n_q,) J_ee^T f_att, N m.
        tau_rep: (n_q,) sum_j J_j^T F_j of the held repulsive forces, N m.
        avoid_entries: how many times avoid has been entered so far.
        reason: why the command is "stopped" ("" otherwise).
        dampers: the velocity dampers active this step (``avoidance = "qp"``; 0 otherwise).
        slack: the dampers' total shortfall at qd, m/s (0 when every damper is met).
        protective_separation: S_p of this step (SPEC 10.6, ``mjca.control.ssm``), m; None
            with ``ssm`` off (or before a step computed it).
        speed_scale: the task's time rate of this step, in [0, 1] (1 with ``ssm`` off).
        robot_speed: v_r, the speed of the closest robot point toward the nearest obstacle
            point at the last command, m/s (negative: away); 0 without an obstacle.
    """

    qd: np.ndarray
    state: str
    t: float
    task_time: float
    min_distance: float | None
    target: np.ndarray | None
    end_effector: np.ndarray
    error: float
    qdd: np.ndarray
    f_att: np.ndarray
    tau_att: np.ndarray
    tau_rep: np.ndarray
    avoid_entries: int
    reason: str = ""
    dampers: int = 0
    slack: float = 0.0
    protective_separation: float | None = None
    speed_scale: float = 1.0
    robot_speed: float = 0.0

    @property
    def separation(self) -> float | None:
        """The separation of SPEC 10.6, m: the held minimum distance (``min_distance``)."""
        return self.min_distance



class Controller:
    """The motion controller of SPEC 7 (see the module docstring for the design).

    Args:
        robot: a ``mjca.Robot``.
        task: a ``HoldTask``, ``PolygonTask``, ``TrajectoryTask`` or anything with
            ``desired(task_time)`` and ``velocity(task_time)`` ((3,), base frame).
        params: ``ControlParams`` (defaults when None).
        voxel_size: the pipeline's voxel size, m: S_p's intrusion distance C where
            ``params.intrusion_distance`` is None.

    Attributes:
        limits: the ``JointLimits`` every joint is held to (``filters.joint_limits``).
        states: the ``StateMachine``.

    Use: call ``update(frame_result, stamp)`` whenever a frame's result arrives (30 Hz) and
    ``step(t, q, q_stamp)`` at the control rate; send ``Command.qd``.

    A step's numbers are computed by compiled kernels (``mjca._control_kernels``, numba,
    held to numpy restatements by the tests). Building a ``Controller`` loads them from
    numba's on-disk cache (about 0.15 s) and runs them once, so the first step is as fast as
    the others; the first ``Controller`` ever built on a machine compiles them into that
    cache (about 7 s).
    """

    def __init__(self, robot, task, params: ControlParams | None = None, *, voxel_size: float = 0.02):
        if params is None:
            params = ControlParams()
        if not isinstance(params, ControlParams):
            raise ValueError(f"params must be a ControlParams, got {type(params).__name__}")
        for method in ("desired", "velocity"):
            if not callable(getattr(task, method, None)):
                raise ValueError(f"task must have a {method}(task_time) method, got {task!r}")
        self.robot = robot
        self.task = task
        self.params = params
        nq = robot.nq
        from .. import _control_kernels  # numba: loaded (or compiled, once) with the first Controller

        self._kernels = _control_kernels
        self.limits = joint_limits(robot, params)
        self._filter = SavitzkyGolay(params.savgol_window, params.savgol_order, nq)
        limits = self.limits
        self._bounds = np.ascontiguousarray(
            np.stack([robot.lower, robot.upper, limits.velocity, limits.acceleration, limits.jerk]), dtype=np.float64
        )
        gains = {
            "inertia_scale": params.inertia_scale, "v_att": params.v_att, "rho_att": params.rho_att,
            "cartesian_damping": params.cartesian_damping, "pinv_damping2": params.pinv_damping**2,
            "posture_gain": params.posture_gain, "joint_damping": params.joint_damping,
            # the command may be held until the watchdog would stop: no joint passes a limit before
            "position_margin": params.position_margin, "hold_time": params.watchdog_timeout,
        }
        self._gains = np.array([float(gains[name]) for name in _control_kernels.GAINS])
        self._zero3 = np.zeros(3)  # never written: keeps the kernel's argument types (writable arrays) fixed
        self._n_joints = len(robot.skeleton_frames)
        self._radii = np.ascontiguousarray(robot.radii, dtype=np.float64)
        # Held frame
        self._forces = np.zeros((self._n_joints, 3))
        self._distance = math.inf
        self._frame_stamp: float | None = None
        self._frame_stamp_seen: float | None = None  # the last taken frame's (kept through stops)
        self._q_last: np.ndarray | None = None  # the last step's configuration
        self._blind_frames = 0  # frames without a valid depth pixel since the held one
        self._obstacles: np.ndarray | None = None
        self._distance_at = None  # a FrameResult's distance_at: the pipeline's distance function
        self.states = StateMachine(params)
        self._q_posture: np.ndarray | None = None
        self._t_prev: float | None = None
        self._qd = np.zeros(nq)
        self._qdd = np.zeros(nq)
        # Approach speeds (SPEC 10.4) and the QP's dampers (SPEC 10.5), from each frame
        self._approach_filter = ApproachEstimator(robot.radii, params.approach_time_constant, 0.0)
        self.approach: ApproachEstimate | None = None  # the last frame's
        self._frame_interval: float | None = None
        self._frame_age: float | None = None  # the held frame's age at its first step
        self._aged = True
        self._damper_points = np.empty((0, 3))
        self._damper_segments = np.empty(0, dtype=np.int64)
        self._payload_points = np.empty((0, 3))  # the dampers of carried payloads (SPEC 10.3)
        self._payload_owners = np.empty(0, dtype=np.int64)
        self._qp = EscapeQP(nq) if params.avoidance == "qp" else None
        self._lookahead: tuple[float | None, np.ndarray | None] = (None, None)  # (frame stamp, direction)
        self._lookahead_jacobian = np.zeros((3, nq))  # its worst damper point's Jacobian
        self._no_forces = np.zeros((self._n_joints, 3))
        # speed and separation monitoring (SPEC 10.6)
        self._monitor = SeparationMonitor(params, self.limits.acceleration, robot.radii,
                                          _number("voxel_size", voxel_size, nonnegative=True),
                                          _control_kernels.damper_rows)
        self.monitoring: Monitoring | None = None  # the last step's S_p, its terms and the speed scale
        self._warm_up()

    def _warm_up(self) -> None:
        """Load (or, the first time on a machine, compile) the step's kernels now, on scratch
        state, so that the first real step is as fast as the others."""
        robot, kernels, nq = self.robot, self._kernels, self.robot.nq
        q = 0.5 * (robot.lower + robot.upper)
        skeleton, jac_world, mass_upper = robot.pinocchio_pass(q)
        jacobians, mass = kernels.skeleton_dynamics(
            jac_world, skeleton, robot.skeleton_support, robot.pinocchio_order, mass_upper
        )
        w = self._filter.window
        kernels.control_core(
            mass, jacobians, np.zeros((self._n_joints, 3)), skeleton[-1].copy(), q, np.zeros(nq), np.zeros(nq),
            q.copy(), skeleton[-1].copy(), np.zeros(3), True, True, self._gains, np.zeros(w),
            np.zeros((w, nq)), 0, self._bounds, self.params.dt,
        )
        kernels.damper_rows(
            skeleton[:1].copy(), np.zeros(1, dtype=np.int64), skeleton, jacobians,
            np.ascontiguousarray(robot.radii, dtype=np.float64),
        )
        if self._qp is not None:
            kernels.velocity_box(q, np.zeros(nq), self._bounds[0], self._bounds[1], self._bounds[2], self._bounds[3],
                                 0.1, 0.1, self.params.dt)
            self._qp.solve(np.zeros(nq), np.ones((1, nq)), np.ones(1), -np.ones(nq), np.ones(nq))
            if robot.payloads:
                payload_damper_rows(robot, q, jac_world, skeleton[-1:].copy(), np.zeros(1, dtype=np.int64))

    # -- read-only views ------------------------------------------------------------------

    @property
    def mode(self) -> str:
        """The state machine's state ("task", "avoid", "return" or "protective_stop"; the
        watchdog's "stopped" is reported in ``Command.state`` only)."""
        return self.states.mode

    @property
    def task_time(self) -> float:
        return self.states.task_time

    @property
    def avoid_entries(self) -> int:
        return self.states.avoid_entries

    # -- inputs ---------------------------------------------------------------------------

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
            self._approach_filter.reset()
            self._damper_points = np.empty((0, 3))
            self._damper_segments = np.empty(0, dtype=np.int64)
            self._payload_points = np.empty((0, 3))
            self._payload_owners = np.empty(0, dtype=np.int64)
            return
        skeleton = np.asarray(skeleton, dtype=np.float64)
        estimator = self._approach_filter
        estimator.reaction_time = self.reaction_time
        self.approach = estimator.update(points, skeleton, stamp, getattr(frame_result, "distance_at", None))
        if self._qp is not None:
            p = self.params
            # reach: the arm and the obstacle may both move until the next frame
            self._damper_points, self._damper_segments = obstacle_damper_points(
                points, skeleton, self.robot.radii, p.influence_distance + 0.1, p.damper_points, p.damper_separation
            )
            if self.robot.payloads:
                payloads = getattr(frame_result, "payloads", None)
                q_frame = getattr(frame_result, "q", None)
                if payloads is None and q_frame is not None:
                    payloads = self.robot.posed_payloads(self.robot.check_q(q_frame, "frame_result.q"))
                self._payload_points, self._payload_owners = payload_damper_points(
                    points, payloads, p.influence_distance + 0.1, p.damper_points, p.damper_separation
                )

    def step(self, t: float, q, q_stamp: float | None = None) -> Command:
        """One control step: the joint velocity command for the measured configuration q.

        Args:
            t: now, s (strictly increasing from call to call).
            q: (n_q,) measured joint positions, rad.
            q_stamp: the time q was measured, s (default t).

        Returns:
            A ``Command``. Watchdog (SPEC 7): when no frame has arrived yet, or the held
            frame's stamp or q_stamp is more than ``watchdog_timeout`` away from t, or the
            controller was not stepped for longer than that, the command is exactly zero at
            this very step and the state "stopped" (the robot's own controller brakes); the
            integrator and filter memory is reset so that the restart is smooth. Stale or
            absent sensing means stop, so the controller is stopped until the first frame.
            A non-finite value anywhere inside (e.g. from the task) also gives a zero,
            "stopped" command.

        Raises:
            ValueError: q not (n_q,) or not finite, t or q_stamp not finite, t not
                increasing.
        """
        q = self.robot.check_q(q, "q")
        t = _number("t", t)
        q_stamp = t if q_stamp is None else _number("q_stamp", q_stamp)
        if self._t_prev is not None and t <= self._t_prev:
            raise ValueError(f"t must increase from step to step, got {t!r} after {self._t_prev!r}")
        h = self.params.dt if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        reason = watchdog_reason(t, self._frame_stamp, q_stamp, h, self.params.watchdog_timeout, self._blind_frames)
        if reason:
            return self._stop(t, q, reason)
        try:
            with np.errstate(all="ignore"):
                command = self._control(t, q, h)
        except (np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError, OverflowError):
            return self._stop(t, q, "numerical failure")
        except (ValueError, TypeError) as exc:  # a task giving a non-finite or malformed point, among others
            return self._stop(t, q, f"invalid value inside the controller: {exc}")
        except Exception as exc:  # noqa: BLE001 -- whatever fails inside (a task's bug), the arm stops
            return self._stop(t, q, f"error inside the controller: {type(exc).__name__}: {exc}")
        if command is None:
            return self._stop(t, q, "non-finite value inside the controller")
        return command

    # -- internals ------------------------------------------------------------------------

    def _reset_motion(self) -> None:
        self._qd[:] = 0.0
        self._qdd[:] = 0.0
        self._filter.reset(0.0)

    def _stop(self, t: float, q: np.ndarray, reason: str) -> Command:
        self._reset_motion()
        self.states.stop()
        nq = self.robot.nq
        try:
            ee = self.robot.end_effector(q)
        except ValueError:  # pragma: no cover - q was validated
            ee = np.zeros(3)
        if not np.isfinite(ee).all():  # pragma: no cover
            ee = np.zeros(3)
        return Command(
            qd=np.zeros(nq),
            state="stopped",
            t=t,
            task_time=self.states.task_time,
            min_distance=self._min_distance(),
            target=None,
            end_effector=ee,
            error=0.0,
            qdd=np.zeros(nq),
            f_att=np.zeros(3),
            tau_att=np.zeros(nq),
            tau_rep=np.zeros(nq),
            avoid_entries=self.states.avoid_entries,
            reason=reason,
            protective_separation=None if self.monitoring is None else self.monitoring.terms.protective_separation,
            speed_scale=0.0 if self.params.ssm else 1.0,
        )

    def _min_distance(self) -> float | None:
        return self._distance if math.isfinite(self._distance) else None

    def _pause_clear(self, q_pause: np.ndarray | None) -> bool:
        """The held frame's obstacle points are rho + hysteresis clear of the skeleton at q_pause."""
        if q_pause is None:
            return True
        if not callable(self._distance_at) and (self._obstacles is None or len(self._obstacles) == 0):
            return True
        p = self.params
        skeleton = self.robot.skeleton_points(q_pause)
        payloads = self.robot.posed_payloads(q_pause)  # carried payloads count (SPEC 10.3)
        extra = {} if payloads is None else {"payloads": payloads}
        if callable(self._distance_at):  # a FrameResult: the pipeline's distance, held points included
            return bool(self._distance_at(skeleton, self.robot.radii, **extra).distance >= p.rho + p.hysteresis)
        return bool(skeleton_distance(self._obstacles, skeleton, self.robot.radii, **extra).distance
                    >= p.rho + p.hysteresis)

    def _control(self, t: float, q: np.ndarray, h: float) -> Command | None:
        p = self.params
        robot = self.robot
        kernels = self._kernels
        if self._q_posture is None:
            self._q_posture = q.copy()
        self._q_last = q
        skeleton, jac_world, mass_upper = robot.pinocchio_pass(q)
        # (n+1, 3, nq) LOCAL_WORLD_ALIGNED Jacobians and M(q): = robot.dynamics(q), compiled
        jacobians, mass = kernels.skeleton_dynamics(
            jac_world, skeleton, robot.skeleton_support, robot.pinocchio_order, mass_upper
        )
        ee = skeleton[-1]

        # -- state machine
        states = self.states

        def at_target() -> bool:
            offset = _task_vector("desired", self.task.desired(states.task_time)) - ee
            v_ee = jacobians[-1] @ self._qd
            return (
                math.sqrt(float(offset @ offset)) <= p.return_tolerance
                and math.sqrt(float(v_ee @ v_ee)) <= p.return_speed_tolerance
            )

        if not self._aged and self._frame_stamp is not None:
            self._frame_age, self._aged = t - self._frame_stamp, True
        distance = self._distance
        if p.approach_prediction and self.approach is not None:
            # the prediction over the reaction time; never above the pipeline's own distance
            distance = min(distance, self.approach.predicted_distance)
        ssm = None
        if p.ssm:  # S_p from the last command (SPEC 10.6, mjca.control.ssm)
            speeds = None if self.approach is None else self.approach.speeds
            ssm = self._monitor.step(self._distance, skeleton, jacobians, self._qd, self.ssm_reaction_time(), speeds)
            self.monitoring = ssm
        rate = 1.0 if ssm is None else ssm.rate
        mode = states.step(t, h, distance, q, self._pause_clear, at_target, rate, ssm is None or ssm.clear)
        if mode == "protective_stop":
            return self._protective_stop(t, q, h, skeleton, jacobians)

        # -- forces, torques, smoothing and limits (SPEC 7; the module docstring's equations)
        attract = mode != "avoid"
        feedforward = mode == "task" and p.feedforward
        target = _task_vector("desired", self.task.desired(states.task_time)) if attract else None
        # the task's time runs at ``rate``: its desired velocity is d desired / dt = rate v(task_time)
        v_des = rate * _task_vector("velocity", self.task.velocity(states.task_time)) if feedforward else self._zero3
        sg_row, sg_buffer, sg_slot = self._filter.advance()
        qd_previous = self._qd.copy()
        forces = self._forces if self._qp is None else self._no_forces
        ok, qd, qdd, f_att, tau_att, tau_rep, error = kernels.control_core(
            mass, jacobians, forces, ee, q, self._qd, self._qdd, self._q_posture,
            self._zero3 if target is None else target, v_des, attract, feedforward, self._gains,
            sg_row, sg_buffer, sg_slot, self._bounds, h,
        )
        if not ok or not math.isfinite(states.task_time):
            return None
        dampers, slack = 0, 0.0
        if self._qp is not None:
            escape = self._escape(t, q, h, skeleton, jacobians, qd, qd_previous, jac_world)
            if isinstance(escape, str):
                if ssm is not None and ssm.below and escape.startswith("no escape"):
                    # below S_p and no velocity opens the dampers even in a still world
                    states.protective_stop(q)
                    return self._protective_stop(t, q, h, skeleton, jacobians, qd_previous)
                return self._stop(t, q, escape)
            qd, dampers, slack = escape
            qdd = (qd - qd_previous) / h
        forces_stop = self._qp is None and ssm is not None and ssm.below
        if forces_stop and not self._monitor.opening(skeleton, jacobians, qd, ssm):
            # the forces law, below S_p, and its command does not open the separation: the
            # protective stop (from the last command; this one is dropped)
            states.protective_stop(q)
            return self._protective_stop(t, q, h, skeleton, jacobians, qd_previous)
        if self._qp is not None:
            self._qd[:] = qd
            self._qdd[:] = qdd
        return Command(
            qd=qd,
            state=mode,
            t=t,
            task_time=self.states.task_time,
            min_distance=self._min_distance(),
            target=target,
            end_effector=ee,
            error=error,
            qdd=qdd,
            f_att=f_att,
            tau_att=tau_att,
            tau_rep=tau_rep,
            avoid_entries=self.states.avoid_entries,
            dampers=dampers,
            slack=slack,
            **_ssm_fields(ssm),
        )

    # -- speed and separation monitoring (SPEC 10.6) ----------------------------------------

    def ssm_reaction_time(self) -> float:
        """T_r of S_p, s: the camera period plus the frame's latency and processing (the
        measured ``reaction_time``: the last frame interval plus the held frame's age at its
        first step; each still unmeasured term counts as ``watchdog_timeout``, the most the
        watchdog lets either be) plus ``command_latency``; ``params.reaction_time`` where
        given, plus ``command_latency``."""
        p = self.params
        if p.reaction_time is not None:
            seen = p.reaction_time
        else:
            interval = p.watchdog_timeout if self._frame_interval is None else self._frame_interval
            age = p.watchdog_timeout if self._frame_age is None else self._frame_age
            seen = max(interval, 0.0) + max(age, 0.0)
        return reaction_time(seen, 0.0, 0.0, p.command_latency)

    def _protective_stop(self, t: float, q: np.ndarray, h: float, skeleton, jacobians,
                         qd_previous: np.ndarray | None = None) -> Command:
        """The protective stop's command: every joint decelerates along its own velocity within
        its own limit (``ssm.stop_step``: all end together), then holds still; the position
        limits' box applies on top (it only slows a joint nearing a limit). With the QP escape
        the ramp is bent, where it must be, so that no damper point is closed on: the command
        nearest the ramp with d_dot >= 0 at every active damper, within the same box (each
        joint still within its deceleration limit; qd = 0 meets the dampers, so the stop ends)."""
        p, robot, lim = self.params, self.robot, self.limits
        # the last command (the kernel of a dropped command has written over self._qd)
        qd_previous = self._qd.copy() if qd_previous is None else qd_previous
        ramp = stop_step(qd_previous, lim.acceleration, h)
        lo, hi = velocity_box(q, qd_previous, robot.lower, robot.upper, lim.velocity, lim.acceleration,
                              p.position_margin, p.watchdog_timeout, h)
        qd = np.clip(ramp, lo, hi)  # the ramp is within the acceleration part of the box
        if self._qp is not None and len(self._damper_segments) and ramp.any():
            a, geometric = self._kernels.damper_rows(
                self._damper_points, self._damper_segments, skeleton, jacobians, self._radii
            )
            active = (geometric < p.influence_distance) & (np.abs(a).sum(axis=1) > 1e-9)
            if active.any() and (a[active] @ qd < 0.0).any():
                bent = self._qp.solve(ramp, a[active], np.zeros(int(active.sum())), lo, hi)
                if bent.ok and np.isfinite(bent.qd).all():
                    qd = bent.qd
        qdd = (qd - qd_previous) / h
        self._qd[:] = qd
        self._qdd[:] = qdd
        self._filter.reset(0.0)  # the smoothing restarts from rest when the stop is left
        nq = robot.nq
        return Command(
            qd=qd.copy(), state="protective_stop", t=t, task_time=self.states.task_time,
            min_distance=self._min_distance(), target=None, end_effector=skeleton[-1].copy(), error=0.0, qdd=qdd,
            f_att=np.zeros(3), tau_att=np.zeros(nq), tau_rep=np.zeros(nq),
            avoid_entries=self.states.avoid_entries, **_ssm_fields(self.monitoring),
        )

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
        # below S_p no obstacle point is closed on (SPEC 10.6; ssm.closing_rows): rows after all
        # the dampers, in the escape's solves only (slack and the still-world test: dampers')
        ssm = self.monitoring if p.ssm else None
        tie = 2.0 * p.perception_uncertainty  # two perceived distances, each Z_d off the truth
        a_close, b_close = closing_rows(a[:n_obstacle], distance, None if ssm is None else
                                        ssm.terms.protective_separation, tie + p.hysteresis, p.damper_gain,
                                        p.opening_speed, tie)
        a_all, b_all = (a, b) if len(b_close) == 0 else (np.vstack([a, a_close]), np.concatenate([b, b_close]))
        m = len(b)
        solution = self._qp.solve(qd_nom, a_all, b_all, lo, hi)
        if not solution.ok and len(b_close):  # the weighted rows' scale: the dampers' QP alone
            a_all, b_all = a, b
            solution = self._qp.solve(qd_nom, a, b, lo, hi)
        if not solution.ok:
            return "the escape QP found no solution"
        slack = float(solution.slack[:m].sum())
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
                steered = self._qp.solve(escape, a_all, b_all, lo, hi) if need > 0.0 else None
                if steered is not None and not steered.ok and len(b_all) > m:  # as the first solve
                    steered = self._qp.solve(escape, a, b, lo, hi)
                if steered is not None and steered.ok:
                    return steered.qd, int(active.sum()), float(steered.slack[:m].sum())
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
