# mjca/control.py of commit d6f42e1 verbatim below this note: the controller of before the
# per-joint limits and the package split (one module; the limits scale the whole joint vector).
# benchmarks/run.py loads it as mjca._baseline_control, with its kernel module
# baseline_control_kernels.py as mjca._baseline_control_kernels, and times it beside the
# current Controller in one run. Not imported by mjca.
"""Motion control, SPEC section 7 (the paper's Fig. 7): forces in, joint velocity commands out.

A ``Controller`` runs at the control rate (default 500 Hz). Depth frames arrive at the camera
rate (30 Hz) through ``Controller.update``; their repulsive joint forces and minimum distance
are held until the next frame. Every ``Controller.step`` turns the held forces, the task's
attractive force and the measured joint state into a joint velocity command::

    tau_rep = sum_j J_j(q)^T F_j                           (SPEC 7; J_j LOCAL_WORLD_ALIGNED)
    F_att   = V_att tanh(|e| / rho_att) e / |e|  +  D_x (v_des - J_ee qd)
    tau_att = J_ee(q)^T F_att                              (task and return states only)
    qdd_raw = M(q)^-1 (k tau_rep + tau_att) - d (qd - qd_ff) + N qdd_posture
    qdd     = jerk_limit(acceleration_limit(SavitzkyGolay(qdd_raw)))
    qd     <- velocity_and_position_limits(qd + qdd dt)

The admittance design (SPEC 7 leaves k and D to the implementer):

- Virtual inertia M_v = M(q) / k with k = ``inertia_scale`` = 8, chosen by the experiments
  (SPEC 8). The end-effector's inverse operational-space inertia J_ee M^-1 J_ee^T of the Panda
  has eigenvalues between about 0.15 and 1.1 kg^-1 near its home posture; with the Panda's own
  inertia (k = 1) the paper's V_max = 60 N, tuned on the lighter TCR-7, pushed the arm away from
  a hand approaching at 0.32 m/s too slowly: the closest true clearance in ``exp1`` was 0.099 m
  at k = 1, 0.143 m at k = 3, 0.157 m at k = 5 and 0.169 m at k = 8 (first hand; the
  acceleration, jerk and velocity limits did not bind). k scales the repulsion only (the
  virtual inertia the obstacles push against): applied to the attraction as well, the return
  from a 0.4 m avoidance swung through the target for seconds (error 350 -> 115 -> 325 -> 40
  mm), the loop's gain too high for the limits and the arm's 20 ms lag; with the arm's own
  inertia the attraction loop below stays well damped.
- Damping D = d M_v(q) (mass-proportional), d = ``joint_damping`` = 30 1/s. With a constant
  D the Panda's wrist (inertia about 0.006 kg m^2) would decay 400 times faster than the
  shoulder (2.4 kg m^2), and no constant D damps both without making the explicit 2 ms
  integration unstable; mass-proportional damping makes every joint-space mode decay at the
  same rate d (time constant 33 ms, one camera frame; d dt = 0.06).
- Attraction V_att = 30 N, rho_att = 0.03 m (stiffness V_att / rho_att = 1000 N/m near the
  target), Cartesian damping D_x = 30 N s/m. Along an eigen-direction of J_ee M^-1 J_ee^T
  (eigenvalue lam, about 0.15-1.1 1/kg for the Panda) the end-effector's loop near the target
  is s^2 + (d + lam D_x) s + lam V_att / rho_att: natural frequency 12-33 rad/s, damping
  ratio 1.4-0.95, well damped in every direction. Far from the target the force saturates at
  V_att (the approach speed is then bounded by the velocity limit).
- Velocity feed-forward (task state): qd_ff = J_ee^+ v_des (damped pseudo-inverse), and both
  dampings act on the velocity error, so a target moving at constant speed is followed with no
  steady-state lag; only a polygon's corners (steps of the desired velocity, taken at the
  bounded acceleration and jerk) leave a transient error: about 1.2 mm at 0.06 m/s and
  2.5 mm at 0.1 m/s on the Panda in simulation with perfect velocity tracking.
- Null-space posture (SPEC is silent): qdd_posture = w_p^2 (q_posture - q), w_p^2 =
  ``posture_gain`` = 100 1/s^2, projected by N = I - J_ee^+ J_ee into the end-effector's null
  space (it moves no end-effector point to first order), q_posture the configuration of the
  first step. With d = 30 1/s it is overdamped (ratio 1.5). It keeps the redundant 7-DOF arm
  from drifting during a hold or a polygon and brings the elbow back after an avoidance. It is
  off in the avoid state, where the arm should hold still once pushed clear.
- Smoothing and limits: the Savitzky-Golay filter (W = 9, order 2), then the acceleration
  limit (7.5 rad/s^2, the Panda's smallest joint limit) and the jerk limit (1000 rad/s^3: a
  switch from 0 to full acceleration takes 7.5 ms, so the filter's 21 % overshoot on a step
  is ironed out while the arm still reacts within a camera frame).

State machine (SPEC 7), ``Command.state``:

- ``task``: the target is ``task.desired(task_time)``; task time runs.
- ``avoid``: entered from ``task`` or ``return`` as soon as the held minimum distance
  d < ``rho``. Only the repulsive forces act (zero once d >= rho), so the arm is pushed clear
  and then holds still (damping only); the task time is frozen. It is left for ``return`` only
  once the way back is clear: d >= rho + ``hysteresis`` for ``clear_time`` without a break
  and, where the frame gives obstacle points (``frame_result.obstacles``, else the nearest
  point ``distance.obstacle_point``), those points are also at least rho + hysteresis from the
  skeleton at the configuration where the task paused. Returning into an obstacle that is
  still there would cost a second entry; holding still instead costs none.
- ``return``: the target is the task's desired point at the frozen task time (for a hold task
  the target itself; it differs from the end-effector's point at the pause only by the
  tracking error, and returning to it makes the resumed task continuous). The task resumes
  once the end-effector is within ``return_tolerance`` of it and slower than
  ``return_speed_tolerance``. The controller also starts in ``return``: where the task's first
  point (e.g. a polygon's vertex 0) is not where the end-effector is, it goes there first and
  task time starts when it arrives (immediately when it is already there).
- ``stopped`` (watchdog): see ``Controller.step``. It freezes the task time; afterwards the
  controller goes on in ``avoid`` if it was avoiding, else in ``return`` (the arm may have
  moved while it braked).

Repulsive torques are applied in every state (they are zero while d >= rho with the pipeline's
rho), so an obstacle is never ignored. The controller's ``rho`` should equal the pipeline's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np

from .distance import skeleton_distance
from .params import TomlParams

__all__ = [
    "STATES",
    "ControlParams",
    "savgol_coefficients",
    "SavitzkyGolay",
    "Task",
    "HoldTask",
    "PolygonTask",
    "TrajectoryTask",
    "Command",
    "Controller",
    "repulsive_torque",
    "limit_joint_velocity",
]

STATES = ("task", "avoid", "return", "stopped")
"""The values of ``Command.state``."""


def _number(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and f <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    if nonnegative and f < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return f


def _task_vector(method: str, value: Any) -> np.ndarray:
    """A task's (3,) point or velocity as the step's kernel takes it (a ValueError stops)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"task.{method}() must give 3 values, got shape {arr.shape}")
    if not arr.flags.c_contiguous or not arr.flags.writeable:
        arr = arr.copy()  # one array type for the compiled kernel
    return arr


def _integer(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _vector3(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ControlParams(TomlParams):
    """Every tunable number of the motion controller, SPEC 7 (SI units: s, m, N, rad).

    Rates and watchdog:
        control_rate: command rate, Hz (500: dt = 0.002 s).
        watchdog_timeout: the oldest frame (forces) or joint state a command may come from, s.
    State machine:
        rho: safe distance, m: avoid is entered when the minimum distance d < rho (the
            pipeline's rho of eq. (6)).
        hysteresis: avoid is left only when d >= rho + hysteresis, m.
        clear_time: ... without a break for this long, s.
        return_tolerance: the task resumes when the end-effector is this near the pause
            point, m (1 mm).
        return_speed_tolerance: ... and slower than this, m/s.
    Admittance (see the module docstring for why these values):
        inertia_scale: k, the virtual inertia is M(q) / k (dimensionless).
        joint_damping: d, 1/s; D = d M(q) / k (mass-proportional damping).
        v_att: V_att, the attractive force's saturation, N.
        rho_att: the attractive force's distance scale, m (stiffness v_att / rho_att near 0).
        cartesian_damping: D_x, end-effector damping in the attractive force, N s/m.
        feedforward: add the task's desired velocity as feed-forward (task state).
        posture_gain: w_p^2 of the null-space posture spring, 1/s^2 (0 switches it off).
        pinv_damping: damping mu of the pseudo-inverse J^T (J J^T + mu^2 I)^-1, m/rad.
    Smoothing and limits:
        savgol_window, savgol_order: causal Savitzky-Golay filter over qdd (W = 9, order 2).
        jerk_limit: the largest rate of change of any joint's qdd, rad/s^3 (a step of length
            h changes qdd by at most jerk_limit * h). 1000 rad/s^3 is below the Panda's own
            limits (3750-10000 rad/s^3) and takes qdd from 0 to the acceleration limit in
            7.5 ms. The whole change vector is scaled, keeping its direction.
        acceleration_limit: the largest |qdd| of any joint, rad/s^2 (7.5: the Panda's
            smallest joint limit). The whole vector is scaled, keeping its direction.
        velocity_scale: fraction of the URDF velocity limits allowed (the whole vector is
            scaled, keeping its direction). 0.9, by ``exp2``: whole-body avoidance of an
            obstacle at the forearm saturated joint 3 at 0.5 (closest clearance 0.103 m at
            k = 8); at 0.9 it reached 0.155 m.
        position_margin: within this distance of a position limit, rad, the velocity towards
            the limit is scaled down linearly, to zero at the limit.
    """

    TOML_TABLE = "control"

    control_rate: float = 500.0
    watchdog_timeout: float = 0.1
    rho: float = 0.30
    hysteresis: float = 0.05
    clear_time: float = 0.1
    return_tolerance: float = 0.001
    return_speed_tolerance: float = 0.01
    inertia_scale: float = 8.0
    joint_damping: float = 30.0
    v_att: float = 30.0
    rho_att: float = 0.03
    cartesian_damping: float = 30.0
    feedforward: bool = True
    posture_gain: float = 100.0
    pinv_damping: float = 0.01
    savgol_window: int = 9
    savgol_order: int = 2
    jerk_limit: float = 1000.0
    acceleration_limit: float = 7.5
    velocity_scale: float = 0.9
    position_margin: float = 0.1

    def __post_init__(self) -> None:
        positive = (
            "control_rate", "watchdog_timeout", "rho", "return_tolerance", "return_speed_tolerance",
            "inertia_scale", "rho_att", "jerk_limit", "acceleration_limit", "velocity_scale",
            "position_margin",
        )  # fmt: skip
        nonnegative = (
            "hysteresis", "clear_time", "joint_damping", "v_att", "cartesian_damping", "posture_gain",
            "pinv_damping",
        )  # fmt: skip
        for name in positive:
            object.__setattr__(self, name, _number(name, getattr(self, name), positive=True))
        for name in nonnegative:
            object.__setattr__(self, name, _number(name, getattr(self, name), nonnegative=True))
        if self.velocity_scale > 1.0:
            raise ValueError(f"velocity_scale must be in (0, 1], got {self.velocity_scale!r}")
        if not isinstance(self.feedforward, bool):
            raise ValueError(f"feedforward must be true or false, got {self.feedforward!r}")
        _integer("savgol_order", self.savgol_order, 0)
        _integer("savgol_window", self.savgol_window, 1)
        if self.savgol_window < self.savgol_order + 1:
            raise ValueError(
                f"savgol_window must be >= savgol_order + 1 = {self.savgol_order + 1}, got {self.savgol_window!r}"
            )
        if self.watchdog_timeout < self.dt:
            raise ValueError(
                f"watchdog_timeout must be at least one control period ({self.dt} s), got {self.watchdog_timeout!r}"
            )

    @property
    def dt(self) -> float:
        """The control period 1 / control_rate, s."""
        return 1.0 / self.control_rate



# --------------------------------------------------------------------------- smoothing


def savgol_coefficients(window: int, order: int) -> np.ndarray:
    """(window,) coefficients of the causal Savitzky-Golay filter, oldest sample first.

    The least-squares polynomial of degree ``order`` through the last ``window`` samples
    (at times -(window-1) ... 0, in samples), evaluated at the newest (time 0): the first row
    of the pseudo-inverse of the Vandermonde matrix. y = coefficients @ x with x the window
    oldest-first; equal to ``scipy.signal.savgol_coeffs(window, order, pos=window-1,
    use="dot")``. They sum to 1 and pass every polynomial of degree <= order unchanged.

    Raises:
        ValueError: order < 0, or window < order + 1.
    """
    order = _integer("order", order, 0)
    window = _integer("window", window, 1)
    if window < order + 1:
        raise ValueError(f"window must be >= order + 1 = {order + 1}, got {window}")
    # Scaled times keep the Vandermonde matrix well conditioned for long windows.
    scale = max(window - 1, 1)
    times = (np.arange(window, dtype=np.float64) - (window - 1)) / scale
    vander = np.vander(times, order + 1, increasing=True)  # (window, order + 1)
    # Evaluating at time 0 picks the constant term: the first row of pinv(vander).
    return np.linalg.pinv(vander)[0].copy()


class SavitzkyGolay:
    """Causal Savitzky-Golay filter over (dim,) vectors, one sample per ``push``.

    A ring buffer of the last ``window`` samples; no allocation per sample. Before ``window``
    samples have arrived, the missing older ones are the value given to ``reset`` (zero by
    default: a controller at rest).

    Args:
        window: W, the number of samples fitted (odd, > order). order: the polynomial's
            degree. dim: the length of each sample vector (the controller: n_q joint
            accelerations, rad/s^2; the filter is unit-agnostic).
    """

    def __init__(self, window: int, order: int, dim: int):
        self.coefficients = savgol_coefficients(window, order)
        self.window = len(self.coefficients)
        self.dim = _integer("dim", dim, 1)
        # Row p: the coefficients in ring order when the newest sample sits at index p.
        w = self.window
        self._table = np.empty((w, w))
        for p in range(w):
            # ring index (p - (w-1) + j) mod w holds the j-th oldest sample
            self._table[p, (p + 1 + np.arange(w)) % w] = self.coefficients
        self._buffer = np.zeros((w, self.dim))
        self._out = np.zeros(self.dim)
        self._newest = w - 1

    def reset(self, value: np.ndarray | float = 0.0) -> None:
        """Forget the history: every past sample becomes ``value`` ((dim,) or a scalar)."""
        self._buffer[:] = value
        self._newest = self.window - 1

    def advance(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Make room for the newest sample, for a caller that writes it and filters itself
        (the compiled control step): (coefficient row (window,) in ring order, the ring
        buffer (window, dim), the slot to write); the filtered value is then
        ``row @ buffer`` once ``buffer[slot]`` holds the sample, which is what ``push`` does."""
        self._newest = (self._newest + 1) % self.window
        return self._table[self._newest], self._buffer, self._newest

    def push(self, sample: np.ndarray) -> np.ndarray:
        """Add the newest (dim,) sample and return the filtered value at it, (dim,).

        The returned array is reused by the next call: copy it to keep it. Raises
        ``ValueError`` for a wrong shape or a non-finite value (the history is unchanged).
        """
        value = np.asarray(sample, dtype=np.float64)
        if value.shape not in ((self.dim,), ()) or not np.isfinite(value).all():
            raise ValueError(f"sample must be ({self.dim},) finite values, got {value.tolist()}")
        self._newest = (self._newest + 1) % self.window
        self._buffer[self._newest] = value
        np.dot(self._table[self._newest], self._buffer, out=self._out)
        return self._out


# --------------------------------------------------------------------------- tasks


class Task(Protocol):
    """What the controller needs of a task: the desired end-effector point over task time."""

    def desired(self, task_time: float) -> np.ndarray:
        """(3,) desired end-effector point at task time ``task_time`` (s), base frame, m."""

    def velocity(self, task_time: float) -> np.ndarray:
        """(3,) its time derivative, base frame, m/s."""


def _task_time(task_time: Any) -> float:
    return _number("task_time", task_time)


class HoldTask:
    """Hold the end-effector at ``target`` ((3,), base frame, m)."""

    def __init__(self, target):
        self.target = _vector3("target", target)
        self.target.setflags(write=False)

    @classmethod
    def from_configuration(cls, robot, q) -> "HoldTask":
        """SPEC 9's ``hold`` task: hold the end-effector point that configuration q gives."""
        return cls(robot.end_effector(robot.check_q(q, "q")))

    def desired(self, task_time: float) -> np.ndarray:
        """(3,) the target, base frame, m, at any task time (s)."""
        _task_time(task_time)
        return self.target.copy()

    def velocity(self, task_time: float) -> np.ndarray:
        """(3,) zeros, m/s: the target does not move."""
        _task_time(task_time)
        return np.zeros(3)

    def __repr__(self) -> str:
        return f"HoldTask({self.target.tolist()})"


class PolygonTask:
    """A regular polygon drawn at constant speed, SPEC 9.

    Vertices c + r (cos(2 pi k / n) a + sin(2 pi k / n) b), k = 0 ... n-1, with
    nn = normal / |normal|, a = normalise(nn x z_base) (nn x x_base where nn is along z_base),
    b = nn x a. The desired point runs from vertex k to k + 1 along straight edges at constant
    speed (perimeter / period), once round in ``period`` seconds, at vertex 0 at task time 0,
    and round again (task time is taken modulo the period; negative times count backwards).

    Args:
        center: (3,) c, base frame, m.
        radius: r > 0, the circumradius, m.
        sides: n >= 3 vertices.
        normal: (3,) the plane's normal, base frame (any non-zero length).
        period: time once round, s (> 0).
    """

    #: |nn x z_base| below this counts as "nn along z_base".
    PARALLEL_TOLERANCE = 1e-9

    def __init__(self, center, radius: float, sides: int, normal, period: float):
        self.center = _vector3("center", center)
        self.radius = _number("radius", radius, positive=True)
        self.sides = _integer("sides", sides, 3)
        normal = _vector3("normal", normal)
        length = float(np.linalg.norm(normal))
        if length < 1e-12:
            raise ValueError(f"normal must be non-zero, got {normal.tolist()}")
        self.period = _number("period", period, positive=True)
        n = normal / length
        a = np.cross(n, [0.0, 0.0, 1.0])
        if np.linalg.norm(a) < self.PARALLEL_TOLERANCE:
            a = np.cross(n, [1.0, 0.0, 0.0])
        a = a / np.linalg.norm(a)
        b = np.cross(n, a)
        self.normal, self.a, self.b = n, a, b
        angles = 2.0 * np.pi * np.arange(self.sides) / self.sides
        self.vertices = self.center + self.radius * (np.cos(angles)[:, None] * a + np.sin(angles)[:, None] * b)
        for arr in (self.center, self.normal, self.a, self.b, self.vertices):
            arr.setflags(write=False)
        self.edge_time = self.period / self.sides

    @property
    def speed(self) -> float:
        """Speed along the edges, m/s (perimeter / period)."""
        return 2.0 * self.radius * math.sin(math.pi / self.sides) * self.sides / self.period

    def _edge(self, task_time: float) -> tuple[int, float]:
        phase = (_task_time(task_time) % self.period) / self.edge_time
        k = min(int(math.floor(phase)), self.sides - 1)
        return k, min(max(phase - k, 0.0), 1.0)

    def desired(self, task_time: float) -> np.ndarray:
        """(3,) the point on the polygon at task time (s), base frame, m."""
        k, frac = self._edge(task_time)
        start, end = self.vertices[k], self.vertices[(k + 1) % self.sides]
        return start + frac * (end - start)

    def velocity(self, task_time: float) -> np.ndarray:
        """(3,) edge velocity at task time, m/s (at a vertex: the edge that starts there)."""
        k, _ = self._edge(task_time)
        return (self.vertices[(k + 1) % self.sides] - self.vertices[k]) / self.edge_time

    def __repr__(self) -> str:
        return (
            f"PolygonTask(center={self.center.tolist()}, radius={self.radius}, sides={self.sides}, "
            f"normal={self.normal.tolist()}, period={self.period})"
        )


class TrajectoryTask:
    """A desired point given by a function of task time.

    Args:
        fn: task time (s) -> (3,) desired end-effector point, base frame, m.
        velocity: optional task time -> (3,) its derivative, m/s; by default a central
            difference of ``fn`` with step ``step``.
        step: the central difference's step, s (> 0).
    """

    def __init__(self, fn: Callable[[float], Any], velocity: Callable[[float], Any] | None = None, step: float = 1e-3):
        if not callable(fn):
            raise ValueError(f"fn must be callable, got {fn!r}")
        if velocity is not None and not callable(velocity):
            raise ValueError(f"velocity must be callable or None, got {velocity!r}")
        self.fn = fn
        self._velocity = velocity
        self.step = _number("step", step, positive=True)

    def desired(self, task_time: float) -> np.ndarray:
        """(3,) ``fn(task_time)``, base frame, m (checked: a ``ValueError`` names a bad one)."""
        return _vector3("fn(task_time)", self.fn(_task_time(task_time)))

    def velocity(self, task_time: float) -> np.ndarray:
        """(3,) the given ``velocity(task_time)``, else a central difference of ``fn``, m/s."""
        t = _task_time(task_time)
        if self._velocity is not None:
            return _vector3("velocity(task_time)", self._velocity(t))
        return (self.desired(t + self.step) - self.desired(t - self.step)) / (2.0 * self.step)


# --------------------------------------------------------------------------- torques and limits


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


def _check_forces(robot, forces) -> np.ndarray:
    f = np.asarray(getattr(forces, "forces", forces), dtype=np.float64)
    n = len(robot.skeleton_frames)
    if f.shape != (n, 3):
        raise ValueError(f"forces must have shape ({n}, 3) (one per skeleton joint), got {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError("forces must be finite")
    return f


def limit_joint_velocity(qd, q, lower, upper, velocity_limits, margin: float, hold_time: float) -> np.ndarray:
    """Velocity and position limits on a joint velocity command, (n_q,) rad/s.

    1. The whole vector is scaled down (direction kept) so that |qd_i| <= velocity_limits_i.
    2. Per joint, the velocity towards a position limit is at most
       velocity_limits_i * clip(s / margin, 0, 1) and s / hold_time, s being the distance to
       that limit (rad): full speed outside the margin, linear braking inside it, zero at (or
       past) the limit. So q + qd t never passes a limit for any t <= hold_time, and a joint at
       a limit is never pushed further; motion away from a limit is not restricted.

    Args:
        qd, q, lower, upper: (n_q,) the command (rad/s), the joint positions and their limits
            (rad); finite, lower <= upper.
        velocity_limits: (n_q,) rad/s, > 0.
        margin: the braking zone before each limit, rad, > 0.
        hold_time: the longest the command may be held, s, > 0. ``Controller`` uses its
            ``watchdog_timeout``: a command held until the watchdog would stop never takes a
            joint past a limit, even when the next step comes late.

    Raises:
        ValueError: a shape, a non-finite value, lower > upper, or a limit, margin or
            hold_time not > 0, naming it.
    """
    qd = np.asarray(qd, dtype=np.float64)
    arrays = {"qd": qd, "q": q, "lower": lower, "upper": upper, "velocity_limits": velocity_limits}
    arrays = {name: np.asarray(value, dtype=np.float64) for name, value in arrays.items()}
    for name, value in arrays.items():
        if value.ndim != 1 or value.shape != qd.shape:
            raise ValueError(f"{name} must have shape {qd.shape} like qd, got {value.shape}")
        if not np.isfinite(value).all():
            raise ValueError(f"{name} must be finite, got {value.tolist()}")
    qd, q, lower, upper, vmax = arrays.values()
    if (vmax <= 0).any():
        raise ValueError(f"velocity_limits must be > 0, got {vmax.tolist()}")
    if (lower > upper).any():
        raise ValueError(f"lower must be <= upper, got lower {lower.tolist()} and upper {upper.tolist()}")
    for name, value in (("margin", margin), ("hold_time", hold_time)):
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    ratio = float((np.abs(qd) / vmax).max()) if qd.size else 0.0
    out = qd / ratio if ratio > 1.0 else qd.copy()
    up = np.maximum(upper - q, 0.0)
    down = np.maximum(q - lower, 0.0)
    cap_up = np.minimum(vmax * np.minimum(up / margin, 1.0), up / hold_time)
    cap_down = np.minimum(vmax * np.minimum(down / margin, 1.0), down / hold_time)
    np.minimum(out, cap_up, out=out)
    np.maximum(out, -cap_down, out=out)
    return out


# --------------------------------------------------------------------------- the controller


@dataclass(frozen=True)
class Command:
    """One control step's output. Every array is finite; ``qd`` is what to send.

    Attributes:
        qd: (n_q,) joint velocity command, rad/s (exactly zero when ``state`` is "stopped").
        state: "task", "avoid", "return" or "stopped".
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


class Controller:
    """The motion controller of SPEC 7 (see the module docstring for the design).

    Args:
        robot: a ``mjca.Robot``.
        task: a ``HoldTask``, ``PolygonTask``, ``TrajectoryTask`` or anything with
            ``desired(task_time)`` and ``velocity(task_time)`` ((3,), base frame).
        params: ``ControlParams`` (defaults when None).

    Use: call ``update(frame_result, stamp)`` whenever a frame's result arrives (30 Hz) and
    ``step(t, q, q_stamp)`` at the control rate; send ``Command.qd``.

    A step's numbers are computed by compiled kernels (``mjca._control_kernels``, numba,
    held to numpy restatements by the tests). Building a ``Controller`` loads them from
    numba's on-disk cache (about 0.15 s) and runs them once, so the first step is as fast as
    the others; the first ``Controller`` ever built on a machine compiles them into that
    cache (about 7 s).
    """

    def __init__(self, robot, task, params: ControlParams | None = None):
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
        from . import _control_kernels  # numba: loaded (or compiled, once) with the first Controller

        self._kernels = _control_kernels
        self._vmax = params.velocity_scale * np.asarray(robot.velocity_limits, dtype=np.float64)
        if self._vmax.shape != (nq,) or not np.isfinite(self._vmax).all() or (self._vmax <= 0).any():
            raise ValueError(f"robot.velocity_limits must be {nq} finite values > 0, got {robot.velocity_limits}")
        self._filter = SavitzkyGolay(params.savgol_window, params.savgol_order, nq)
        self._bounds = np.ascontiguousarray(np.stack([robot.lower, robot.upper, self._vmax]), dtype=np.float64)
        gains = {
            "inertia_scale": params.inertia_scale, "v_att": params.v_att, "rho_att": params.rho_att,
            "cartesian_damping": params.cartesian_damping, "pinv_damping2": params.pinv_damping**2,
            "posture_gain": params.posture_gain, "joint_damping": params.joint_damping,
            "acceleration_limit": params.acceleration_limit, "jerk_limit": params.jerk_limit,
            # the command may be held until the watchdog would stop: no joint passes a limit before
            "position_margin": params.position_margin, "hold_time": params.watchdog_timeout,
        }
        self._gains = np.array([float(gains[name]) for name in _control_kernels.GAINS])
        self._zero3 = np.zeros(3)  # never written: keeps the kernel's argument types (writable arrays) fixed
        self._n_joints = len(robot.skeleton_frames)
        # Held frame
        self._forces = np.zeros((self._n_joints, 3))
        self._distance = math.inf
        self._frame_stamp: float | None = None
        self._blind_frames = 0  # frames without a valid depth pixel since the held one
        self._obstacles: np.ndarray | None = None
        self._pause_clear: bool | None = None  # cached per frame
        # State
        self._mode = "return"
        self._task_time = 0.0
        self._avoid_entries = 0
        self._clear_since: float | None = None
        self._q_pause: np.ndarray | None = None
        self._q_posture: np.ndarray | None = None
        self._t_prev: float | None = None
        self._qd = np.zeros(nq)
        self._qdd = np.zeros(nq)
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

    # -- read-only views ------------------------------------------------------------------

    @property
    def mode(self) -> str:
        """The state machine's state ("task", "avoid" or "return"; the watchdog's "stopped"
        is reported in ``Command.state`` only)."""
        return self._mode

    @property
    def task_time(self) -> float:
        return self._task_time

    @property
    def avoid_entries(self) -> int:
        return self._avoid_entries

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
        self._pause_clear = None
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
        self._forces = forces.copy()
        self._distance = distance
        self._obstacles = points
        self._frame_stamp = stamp
        self._blind_frames = 0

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
        timeout = self.params.watchdog_timeout
        reason = ""
        if self._frame_stamp is None:
            reason = "no valid frame yet"
        elif abs(t - self._frame_stamp) > timeout:
            reason = f"frame is {t - self._frame_stamp:.3f} s old (timeout {timeout} s)"
        if reason and self._blind_frames:
            since = "since" if self._frame_stamp is not None else "so far"
            reason += f"; {self._blind_frames} frame(s) {since} had no valid depth pixel (camera blind?)"
        elif abs(t - q_stamp) > timeout:
            reason = f"joint state is {t - q_stamp:.3f} s old (timeout {timeout} s)"
        elif h > timeout:
            reason = f"controller not stepped for {h:.3f} s (timeout {timeout} s)"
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
        self._clear_since = None

    def _stop(self, t: float, q: np.ndarray, reason: str) -> Command:
        self._reset_motion()
        if self._mode == "task":
            self._mode = "return"  # the arm may move while it brakes: go back before resuming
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
            task_time=self._task_time,
            min_distance=self._min_distance(),
            target=None,
            end_effector=ee,
            error=0.0,
            qdd=np.zeros(nq),
            f_att=np.zeros(3),
            tau_att=np.zeros(nq),
            tau_rep=np.zeros(nq),
            avoid_entries=self._avoid_entries,
            reason=reason,
        )

    def _min_distance(self) -> float | None:
        return self._distance if math.isfinite(self._distance) else None

    def _way_back_clear(self, t: float) -> bool:
        p = self.params
        if self._distance < p.rho + p.hysteresis:
            self._clear_since = None
            return False
        if self._pause_clear is None:
            if self._q_pause is None or self._obstacles is None or len(self._obstacles) == 0:
                self._pause_clear = True
            else:
                skeleton = self.robot.skeleton_points(self._q_pause)
                d = skeleton_distance(self._obstacles, skeleton, self.robot.radii).distance
                self._pause_clear = bool(d >= p.rho + p.hysteresis)
        if not self._pause_clear:
            self._clear_since = None
            return False
        if self._clear_since is None:
            self._clear_since = t
        return t - self._clear_since >= p.clear_time

    def _control(self, t: float, q: np.ndarray, h: float) -> Command | None:
        p = self.params
        robot = self.robot
        kernels = self._kernels
        if self._q_posture is None:
            self._q_posture = q.copy()
        skeleton, jac_world, mass_upper = robot.pinocchio_pass(q)
        # (n+1, 3, nq) LOCAL_WORLD_ALIGNED Jacobians and M(q): = robot.dynamics(q), compiled
        jacobians, mass = kernels.skeleton_dynamics(
            jac_world, skeleton, robot.skeleton_support, robot.pinocchio_order, mass_upper
        )
        ee = skeleton[-1]

        # -- state machine
        previous = self._mode
        d = self._distance
        if self._mode in ("task", "return") and d < p.rho:
            if self._mode == "task":
                self._q_pause = q.copy()
            self._mode = "avoid"
            self._avoid_entries += 1
            self._clear_since = None
            self._pause_clear = None  # judged afresh against this pause
        elif self._mode == "avoid" and self._way_back_clear(t):
            self._mode = "return"
        if self._mode == "task" and previous == "task":
            self._task_time += h
        mode = self._mode
        if mode == "return" and previous == "return":  # at least one step in return
            offset = _task_vector("desired", self.task.desired(self._task_time)) - ee
            v_ee = jacobians[-1] @ self._qd
            if (
                math.sqrt(float(offset @ offset)) <= p.return_tolerance
                and math.sqrt(float(v_ee @ v_ee)) <= p.return_speed_tolerance
            ):
                self._mode = mode = "task"

        # -- forces, torques, smoothing and limits (SPEC 7; the module docstring's equations)
        attract = mode != "avoid"
        feedforward = mode == "task" and p.feedforward
        target = _task_vector("desired", self.task.desired(self._task_time)) if attract else None
        v_des = _task_vector("velocity", self.task.velocity(self._task_time)) if feedforward else self._zero3
        sg_row, sg_buffer, sg_slot = self._filter.advance()
        ok, qd, qdd, f_att, tau_att, tau_rep, error = kernels.control_core(
            mass, jacobians, self._forces, ee, q, self._qd, self._qdd, self._q_posture,
            self._zero3 if target is None else target, v_des, attract, feedforward, self._gains,
            sg_row, sg_buffer, sg_slot, self._bounds, h,
        )
        if not ok or not math.isfinite(self._task_time):
            return None
        return Command(
            qd=qd,
            state=mode,
            t=t,
            task_time=self._task_time,
            min_distance=self._min_distance(),
            target=target,
            end_effector=ee,
            error=error,
            qdd=qdd,
            f_att=f_att,
            tau_att=tau_att,
            tau_rep=tau_rep,
            avoid_entries=self._avoid_entries,
        )
