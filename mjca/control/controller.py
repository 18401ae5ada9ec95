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

The step's parts live in rooms of their own: a frame's intake (``Controller.update``: its
forces, distance, approach speeds and damper points) in ``mjca.control.frames``, ``Command``
and ``repulsive_torque`` in ``mjca.control.command``, the QP escape's step (``QPEscape``) in ``mjca.control.qp_escape``, the
protective stop's command (``ProtectiveStop``) in ``mjca.control.protective``; ``Controller``
holds their methods as base classes.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from ..distance import skeleton_distance
from .approach import ApproachEstimate, ApproachEstimator
from .avoidance import EscapeQP
from .command import Command, repulsive_torque
from .filters import SavitzkyGolay, joint_limits
from .frames import FrameIntake
from .params import ControlParams, _number
from .payload_dampers import payload_damper_rows
from .protective import ProtectiveStop
from .qp_escape import ESCAPE_RATE, QPEscape
from .return_path import ReturnPath
from .ssm import Monitoring, SeparationMonitor
from .states import StateMachine, watchdog_reason
from .step_call import StepCall
from .tasks import _task_vector

__all__ = ["Command", "Controller", "ESCAPE_RATE", "repulsive_torque"]

_FLOAT64 = np.dtype(np.float64)

class Controller(FrameIntake, StepCall, QPEscape, ProtectiveStop):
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
        from .. import _control_kernels, _escape_kernels  # numba: loaded (or compiled, once) with the first Controller

        self._kernels = _control_kernels
        self._escape_kernels = _escape_kernels
        # the step's one compiled call and its lasting arguments (``_step_state_now``)
        from .. import _separation_kernels  # numba

        self._separation_kernels = _separation_kernels
        self._step_state = None
        self._step_state_key: tuple = ()
        self.limits = joint_limits(robot, params)
        self._filter = SavitzkyGolay(params.savgol_window, params.savgol_order, nq)
        limits = self.limits
        # ``BOUNDS``' five rows, then (``qp_jerk``) the QP box's jerk limits, the robot's own
        # (``JointLimits.hardware_jerk``; ``_escape_kernels.escape_rows``)
        rows = [robot.lower, robot.upper, limits.velocity, limits.acceleration, limits.jerk]
        if params.qp_jerk:
            rows.append(limits.hardware_jerk)
        self._bounds = np.ascontiguousarray(np.stack(rows), dtype=np.float64)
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
        self._minima = None  # the same distance, per segment, for many skeletons at once (approach.frame_minima)
        self.states = StateMachine(params)
        self._q_posture: np.ndarray | None = None
        self._return_path: ReturnPath | None = None  # the return state's reference
        self._t_step = 0.0  # the time of the step in progress
        self._t_prev: float | None = None
        self._qd = np.zeros(nq)
        self._qdd = np.zeros(nq)
        self._q_shape = (nq,)
        self._nq = nq
        # Approach speeds (SPEC 10.4) and the QP's dampers (SPEC 10.5), from each frame
        self._approach_filter = ApproachEstimator(robot.radii, params.approach_time_constant, 0.0)
        self.approach: ApproachEstimate | None = None  # the last frame's
        self._frame_interval: float | None = None
        self._frame_age: float | None = None  # the held frame's age at its first step
        self._aged = True
        # the QP dampers' obstacle segments (starts O_j, offsets), held from the frame, and their
        # points at this step (the nearest of each segment: ``_control_kernels.damper_points_at``)
        self._dampers = (np.empty((0, 3)), np.empty((0, 3)))
        self._damper_frame = None  # (the frame's segment starts, offsets or None, each damper's index)
        self._damper_points = np.empty((0, 3))
        self._damper_segments = np.empty(0, dtype=np.int64)
        self._payload_points = np.empty((0, 3))  # the dampers of carried payloads (SPEC 10.3)
        self._payload_owners = np.empty(0, dtype=np.int64)
        self._payload_segments = np.empty(0, dtype=np.int64)
        self._qp = EscapeQP(nq) if params.avoidance == "qp" else None
        self._lookahead: tuple[float | None, np.ndarray | None] = (None, None)  # (frame stamp, direction)
        self._lookahead_jacobian = np.zeros((3, nq))  # its worst damper point's Jacobian
        self._no_forces = np.zeros((self._n_joints, 3))
        self._init_escape()
        # speed and separation monitoring (SPEC 10.6)
        self._monitor = SeparationMonitor(params, self.limits.acceleration, robot.radii,
                                          _number("voxel_size", voxel_size, nonnegative=True),
                                          _control_kernels.damper_rows)
        self._ssm_values: list | None = None  # the last step's SSM numbers (``SSM_OUT``), its separation
        self._ssm_separation = math.inf
        self._monitoring: Monitoring | None = None  # built from them when read
        self._init_buffers()
        self._warm_up()

    def _init_buffers(self) -> None:
        """The arrays a step writes into (preallocated: a step allocates only its command's)."""
        robot, nq, n = self.robot, self.robot.nq, self._n_joints
        self._skeleton = np.zeros((n, 3))
        self._jacobians = np.zeros((n, 3, nq))
        self._mass = np.zeros((nq, nq))
        self._qd_previous = np.zeros(nq)
        self._out_size = 4 * nq + 6  # qd, qdd, f_att, tau_att, tau_rep, end effector
        # a step's out -> its views (qd, qdd, f_att, tau_att, tau_rep, end effector), in one call
        self._out_fields = operator.itemgetter(slice(0, nq), slice(nq, 2 * nq), slice(2 * nq, 2 * nq + 3),
                                               slice(2 * nq + 3, 3 * nq + 3), slice(3 * nq + 3, 4 * nq + 3),
                                               slice(4 * nq + 3, None))
        chain = robot.kinematic_chain
        if chain is None:  # the skeleton from Pinocchio (``Robot.control_pass``)
            chain = (np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64), np.empty((0, 3, 4)),
                     np.empty(0, dtype=np.int64), np.empty((0, 3)))
        # the robot's tables as the step's kernel reads them: writeable copies (numba types a
        # read-only array by a slower path than a writeable one, at every call), never written
        self._chain = tuple(np.array(table) for table in chain)
        self._support = np.array(robot.skeleton_support)
        self._perm = np.array(robot.pinocchio_order)
        self._no_skeleton = np.zeros((n, 3))  # unread where the chain computes the skeleton
        self._ssm_speeds = np.empty(0)  # the frame's approach speeds for S_p ((0,): not measured)
        self._escape_speeds = np.empty(0)  # the QP dampers' ((0,): not counted)
        self._reaction: tuple[float, float] | None = None  # (reaction_time, ssm_reaction_time) of the frame
        self._box = np.zeros((4, nq))
        self._rows_capacity(n + 1)

    def _rows_capacity(self, rows: int) -> None:
        """The escape's row buffers, for at least ``rows`` rows."""
        if getattr(self, "_a_rows", None) is not None and len(self._b_rows) >= rows:
            return
        nq = self.robot.nq
        self._step_state = None  # (it holds the buffers replaced here)
        self._a_rows = np.zeros((rows, nq))
        self._b_rows = np.zeros(rows)
        self._b_still_rows = np.zeros(rows)
        self._active_rows = np.zeros(rows, dtype=np.int64)
        self._distance_rows = np.zeros(rows)
        self._slack_first = np.zeros(rows)
        # the rows of ``_within_separation``'s solves, grown by the closing rows ahead (at most
        # one a damper: ``_separation_kernels.qp_step``)
        self._a_grown = np.zeros((2 * rows, nq))
        self._b_grown = np.zeros(2 * rows)
        if self._qp is not None:
            self._qp.reserve(rows)

    @property
    def monitoring(self) -> Monitoring | None:
        """The last step's speed and separation monitoring (S_p, its terms, the speed scale);
        None before a step formed it (or with ``ssm`` off)."""
        if self._monitoring is None and self._ssm_values is not None:
            self._monitoring = self._monitor.monitoring_of(self._ssm_values, self._ssm_separation)
        return self._monitoring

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
        # the checks of ``Robot.check_q`` and ``_number``, at a float64 vector's and a float's cost
        # (a finite sum of the elements means that each is finite: a NaN or an inf makes it NaN or
        # inf; a sum overflowing finite elements goes to check_q, which passes them)
        if type(q) is not np.ndarray or q.dtype is not _FLOAT64 or q.shape != self._q_shape \
                or not math.isfinite(sum(q.tolist())):
            q = self.robot.check_q(q, "q")  # raises, or (another float64 dtype object) passes q
        if type(t) is not float or not math.isfinite(t):
            t = _number("t", t)
        if q_stamp is None:
            q_stamp = t
        elif type(q_stamp) is not float or not math.isfinite(q_stamp):
            q_stamp = _number("q_stamp", q_stamp)
        if self._t_prev is not None and t <= self._t_prev:
            raise ValueError(f"t must increase from step to step, got {t!r} after {self._t_prev!r}")
        h = self.params.dt if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        timeout, frame_stamp = self.params.watchdog_timeout, self._frame_stamp
        if frame_stamp is None or abs(t - frame_stamp) > timeout or abs(t - q_stamp) > timeout or h > timeout:
            # (``watchdog_reason``'s conditions: the reason only where one holds)
            reason = watchdog_reason(t, frame_stamp, q_stamp, h, timeout, self._blind_frames)
            if reason:
                return self._stop(t, q, reason)
        try:
            # (no np.errstate here: a step's numbers are the kernels', each checked finite
            # there, ``ok``; the rare steps with numpy arithmetic of their own enter one)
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
        self._return_path = None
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
            protective_separation=None if self._ssm_values is None else self._ssm_values[4],
            speed_scale=0.0 if self.params.ssm else 1.0,
        )

    def _brake(self, t: float, q: np.ndarray, h: float, skeleton, jacobians, qd_previous: np.ndarray,
               reason: str) -> Command:
        """The "stopped" command of a step whose escape has no answer (``reason``): the protective
        stop's ramp from the last command (every joint within its deceleration and the position
        limits' box, bent where it must be so that no active damper point is closed on), not a
        zero command at once; the next step goes on from it. The task pauses as at any stop.

        Args: t: the step's time, s. q: (n_q,) configuration, rad. h: the step, s. skeleton:
        (n_s, 3) the step's skeleton points, base frame, m; jacobians: their (n_s, 3, n_q)
        Jacobians. qd_previous: (n_q,) the last command, rad/s. reason: the escape's answer."""
        command = self._stop_protective(t, q, h, skeleton, jacobians, qd_previous)
        self._return_path = None
        self.states.stop()
        command.state, command.reason = "stopped", reason
        command.speed_scale = 0.0 if self.params.ssm else 1.0
        return command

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

    def _ssm_command_fields(self) -> dict:
        """A ``Command``'s speed and separation fields of this step (none: ssm off)."""
        values = self._ssm_values
        if values is None:
            return {}
        return {"protective_separation": values[4], "speed_scale": values[8], "robot_speed": values[0]}

    def _control(self, t: float, q: np.ndarray, h: float) -> Command | None:
        p = self.params
        robot = self.robot
        if self._q_posture is None:
            self._q_posture = q.copy()
        self._q_last = q
        # one Pinocchio pass; the skeleton, its Jacobians, M(q) (= robot.dynamics(q)) and S_p
        # from the last command (SPEC 10.6, mjca.control.ssm) in one compiled call
        skeleton_in, jac_world, mass_upper = robot.control_pass(q)
        skeleton, jacobians = self._skeleton, self._jacobians
        if not self._aged and self._frame_stamp is not None:
            self._frame_age, self._aged = t - self._frame_stamp, True
            self._reaction = None
        if self._reaction is None:  # once a frame: both T_r change only with its interval and age
            self._reaction = (self.reaction_time, self.ssm_reaction_time() if p.ssm else 0.0)
            self._escape_vector[13] = self._reaction[0] if p.braking_damper else -1.0
        monitor = self._monitor
        numbers = monitor.numbers
        numbers[0] = self._distance
        numbers[1] = self._reaction[1]
        self._kernels.step_geometry(
            q, jac_world, mass_upper, self._no_skeleton if skeleton_in is None else skeleton_in, self._chain,
            self._support, self._perm, skeleton, jacobians, self._mass, p.ssm, monitor._point,
            monitor._segment, self._qd, monitor._deceleration, self._radii, self._ssm_speeds, numbers, monitor.out,
            monitor.row, self._dampers, self._damper_segments, self._damper_points,
        )
        # -- state machine
        states = self.states
        distance = self._distance
        if p.approach_prediction and self.approach is not None:
            # the prediction over the reaction time; never above the pipeline's own distance
            predicted = self.approach.predicted_distance
            if predicted < distance:  # (min(distance, predicted), without the builtin's call)
                distance = predicted
        rate, below, clear, robot_speed = 1.0, False, True, 0.0
        if p.ssm:
            values = monitor.out.tolist()
            self._ssm_values, self._ssm_separation, self._monitoring = values, self._distance, None
            if not math.isfinite(values[4]):
                self.monitoring  # noqa: B018 -- raises, naming the value (speed_scale)
            rate, below, clear, robot_speed = values[8], values[9] > 0.0, values[10] > 0.0, values[0]
        self._t_step = t  # (``_at_target``'s time)
        mode = states.step(t, h, distance, q, self._pause_clear, self._at_target, rate, clear)
        if mode != "return":
            self._return_path = None  # a return broken off starts afresh from where the arm is
        if mode == "protective_stop":
            return self._stop_protective(t, q, h, skeleton, jacobians)

        # -- forces, torques, smoothing and limits (SPEC 7; the module docstring's equations), and
        # in the QP mode the escape's geometry, in one compiled call
        attract = mode != "avoid"
        feedforward = mode == "task" and p.feedforward
        target = _task_vector("desired", self.task.desired(states.task_time)) if attract else None
        # the task's time runs at ``rate``: its desired velocity is d desired / dt = rate v(task_time)
        v_des = rate * _task_vector("velocity", self.task.velocity(states.task_time)) if feedforward else self._zero3
        if mode == "return" and p.return_speed > 0.0:
            # the way back as a tracked reference (mjca.control.return_path): its point is the
            # attraction's target and its velocity the feed-forward, as a task's
            target, v_des = self._return_reference(skeleton[-1], target, h, rate)
            feedforward = True
        sg_row, sg_buffer, sg_slot = self._filter.advance()
        qd_previous = self._qd_previous
        qp = self._qp is not None
        forces = self._no_forces if qp else self._forces
        extra, n_payload = self._no_payload_rows, 0
        if qp:
            if len(self._payload_owners) and jac_world is not None:  # carried payloads' dampers (SPEC 10.3)
                a_p, d_p = payload_damper_rows(robot, q, jac_world, self._payload_points, self._payload_owners)
                extra = (a_p, d_p, self._payload_segments)
                n_payload = len(d_p)
            # the dampers, the floor's rows, and up to two closing rows a damper (ssm.closing_rows)
            need = 3 * (len(self._damper_segments) + n_payload) + len(skeleton)
            if len(self._b_rows) < need:
                self._rows_capacity(need)
            age = t - self._frame_stamp
            self._escape_vector[12] = 0.0 if 0.0 > age else age  # (max(age, 0.0), without the call)
            self._steer_on()
        out = np.empty(self._out_size)
        state = self._step_state_now(sg_buffer)
        target_in = self._zero3 if target is None else target
        # the step's command, the escape and ``_within_separation`` in one compiled call; without
        # a damper point or the floor's rows there is no escape: ``control_step``'s fewer answers
        step_args = (state, q, target_in, v_des, attract, feedforward, sg_row, sg_slot, h, out, forces,
                     self._damper_points, self._damper_segments, extra[0], extra[1], extra[2], self._escape_speeds,
                     self._step_monitor_arrays()[0])
        if qp and (len(self._damper_segments) or n_payload or self._escape_numbers[7]):
            damper_speeds, theta = self._separation_now(t)
            (ok, error, n_obstacle, n_floor, squeezed, n_closing, how, slack, need, how_steered, slack_steered,
             final, separated, slack_separated) = self._separation_kernels.qp_step_state(
                *step_args, damper_speeds, self._payload_segments, theta)
        else:  # (the forces mode; the QP mode's steps with no row: the same answers as qp_step's)
            (ok, error, n_obstacle, n_floor, squeezed, n_closing, how, slack, need, how_steered, slack_steered,
             final) = self._separation_kernels.control_step_state(*step_args)
            separated, slack_separated = 0, 0.0
        if not ok or not math.isfinite(states.task_time):
            return None
        qd, qdd, f_att, tau_att, tau_rep, end_effector = self._out_fields(out)
        dampers = 0
        if qp:
            fast = self._fast_escape  # (the kernel noted the escape step, ``_escape_step``, where fast)
            if separated == 1:  # ``_within_separation`` ran in the kernel and wrote the command
                dampers, slack = n_obstacle, slack_separated
            elif final and n_obstacle and self._separation_on:
                # the kernel's answer is the one ``_escape`` hands to ``_within_separation``, which
                # may change it (the speed cap, the closing rows ahead): that last call only, here
                # where it needs Python (proxsuite, the frame's first damper speeds or cones)
                with np.errstate(all="ignore"):
                    qd, dampers, slack = self._fast_separation(final, n_obstacle, n_floor, n_closing,
                                                               slack_steered, need, skeleton, jacobians)
                qdd = (qd - qd_previous) / h
                self._qd[:] = qd
                self._qdd[:] = qdd
            elif final == 1:  # the kernel's first solve is the escape's answer (``QPEscape._escape``
                # would return it: the floor's rows alone, or every damper met, no pincer to
                # steer out of); the kernel wrote the command
                dampers = n_obstacle or n_floor
            elif final == 2:  # its steered solve (in a pincer, along the frame's look-ahead escape)
                dampers, slack = n_obstacle, slack_steered
            elif how == -3:  # no row: the kernel's clip(qd, lo, hi) and its qdd
                slack = 0.0
            else:
                with np.errstate(all="ignore"):
                    escape = self._escape(t, q, h, skeleton, jacobians, qd, qd_previous, n_obstacle, n_floor,
                                          squeezed, n_closing, how if fast else None)
                if isinstance(escape, str):
                    if below and escape.startswith("no escape"):
                        # below S_p and no velocity opens the dampers even in a still world
                        states.protective_stop(q)
                        return self._stop_protective(t, q, h, skeleton, jacobians, qd_previous.copy())
                    # no escape, or the solver failed: the arm stops, braking from the last
                    # command within its limits (a zero command at once broke the acceleration
                    # limit 3x, squeeze at noise seeds 4 and 6)
                    return self._brake(t, q, h, skeleton, jacobians, qd_previous.copy(), escape)
                qd, dampers, slack = escape
                qdd = (qd - qd_previous) / h
                self._qd[:] = qd
                self._qdd[:] = qdd
            if below and n_obstacle == 0 and not (monitor.held and float(monitor.row @ qd) >= -p.opening_speed):
                # below S_p with no obstacle damper active (the obstacle beyond d_i, so no
                # closing row and no speed cap: only the speed scale, which slows the task's or
                # the return's reference but not the attraction's catch-up to it) and the
                # command closes on the held nearest point faster than ``opening_speed`` (the
                # closing rows' "no approach", ssm.closing_rows, to the pace that counts as
                # motion: a hand settling on its stopped reference dithers at 1e-4 m/s): the
                # protective stop (measured on
                # benchmarks/scenario_family.py --seed 1 --bystander 0.4's bystander1_08: the
                # return closed on a person 0.46-0.48 m away at up to 0.19 m/s while below S_p,
                # 0.102 s; with this stop 0.014 s, the braking ramp's)
                states.protective_stop(q)
                return self._stop_protective(t, q, h, skeleton, jacobians, qd_previous.copy())
        elif below and not (monitor.held and self._opens(qd, robot_speed)):
            # the forces law, below S_p, and its command does not open the separation: the
            # protective stop (from the last command; this one is dropped)
            states.protective_stop(q)
            return self._stop_protective(t, q, h, skeleton, jacobians, qd_previous.copy())
        # (with ssm off, rate and robot_speed are still 1.0 and 0.0: ``Command``'s defaults)
        return Command(qd, mode, t, states.task_time, self._min_distance(), target, end_effector, error, qdd, f_att,
                       tau_att, tau_rep, states.avoid_entries, "", dampers, slack,
                       self._ssm_values[4] if p.ssm else None, rate, robot_speed)

    def _at_target(self) -> bool:
        """The state machine's return test at this step (``StateMachine.step``'s ``at_target``):
        the end effector within ``return_tolerance`` of the task's point and slower than
        ``return_speed_tolerance``; where the return tracks a reference, once that has arrived
        and the hand stayed there ``clear_time`` (``ReturnPath.settled``)."""
        p = self.params
        offset = _task_vector("desired", self.task.desired(self.states.task_time)) - self._skeleton[-1]
        v_ee = self._jacobians[-1] @ self._qd
        there = (
            math.sqrt(float(offset @ offset)) <= p.return_tolerance
            and math.sqrt(float(v_ee @ v_ee)) <= p.return_speed_tolerance
        )
        path = self._return_path
        return there if path is None else path.settled(self._t_step, there, p.clear_time)

    def _return_reference(self, ee: np.ndarray, goal: np.ndarray, h: float, rate: float):
        """This step's point (3,) m and velocity (3,) m/s of the return's reference, the path
        begun at the return's first step from the end-effector's point ee towards goal."""
        path = self._return_path
        # (lists' == is 15x faster than np.array_equal on three floats)
        if path is None or goal.tolist() != path.goal.tolist():
            p = self.params
            path = self._return_path = ReturnPath(ee, goal, p.return_speed, p.return_acceleration)
        return path.advance(h, rate)

    def _stop_protective(self, *args) -> Command:
        """``_protective_stop`` (its numpy arithmetic's warnings off, as the escape's)."""
        with np.errstate(all="ignore"):
            return self._protective_stop(*args)

    def _opens(self, qd: np.ndarray, robot_speed: float) -> bool:
        """``SeparationMonitor.opening`` at this step: the held point's row (this step's, from
        the step's kernel) times qd opens at least ``opening_speed``, or faster than the last
        command did."""
        away = float(self._monitor.row @ qd)
        return away >= self.params.opening_speed or away > -robot_speed + 1e-9
