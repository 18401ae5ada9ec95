"""The motion controller's parameters, ``ControlParams`` (SPEC 7), and the checks of numbers
that the package's other rooms share.

Why each default is what it is (the admittance design and the experiments that chose it):
``docs/control.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InputError
from ..params import TomlParams
from .ssm import SSMParams

__all__ = ["AVOIDANCE_MODES", "ControlParams"]

#: The values of ``ControlParams.avoidance``.
AVOIDANCE_MODES = ("qp", "forces")
#: The values of ``ControlParams.damper_distance``: the pipeline's own distance (each point's
#: shadow and reach, ``FrameResult.segments``) at the frame's skeleton, or found again at every
#: control step on each damper's segment, or the seen points' (before session 7).
DAMPER_DISTANCES = ("pipeline", "step", "seen")
#: The values of ``ControlParams.ssm_points``: the speed and separation monitoring's damper
#: points are the QP dampers' own (``damper_distance``), or re-found on their obstacle
#: segments at every control step (``_control_kernels.damper_points_at``).
SSM_POINTS = ("dampers", "step")


def _number(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise InputError(f"{name} must be a number, got {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise InputError(f"{name} must be finite, got {value!r}")
    if positive and f <= 0.0:
        raise InputError(f"{name} must be > 0, got {value!r}")
    if nonnegative and f < 0.0:
        raise InputError(f"{name} must be >= 0, got {value!r}")
    return f


def _integer(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _vector3(name: str, value: Any) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be 3 finite numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise InputError(f"{name} must have shape (3,), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise InputError(f"{name} must be finite, got {arr.tolist()}")
    return arr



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
        return_speed: the return's cruise speed, m/s: the attraction tracks a reference that
            moves along the straight line to the paused point at this speed (times the SSM
            speed scale), its velocity fed forward (``mjca.control.return_path``); 0: the
            paper's return, the attraction towards the paused point alone (why 0.5 m/s:
            ``docs/control.md``, "The way back").
        return_acceleration: the return reference's acceleration and braking, m/s^2.
    Admittance (why these values: ``docs/control.md``):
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
        Every limit clips each joint to its own bound; none scales the whole vector (a
        saturated wrist joint does not slow the shoulder). ``filters.joint_limits`` forms the
        per-joint bounds from these and the robot's (``Robot.acceleration_limits``,
        ``jerk_limits``, ``velocity_limits``: its TOML's ``[limits]``, the URDF's velocities).
        jerk_limit: caps every joint's rate of change of qdd, rad/s^3 (a step of length h
            changes a joint's qdd by at most its bound times h); None: the robot's own per-joint
            jerk limits alone. 1000 rad/s^3, below the Panda's own (3750-10000), smooths a
            state switch: the filter's 21 % overshoot on a step is ironed out.
        acceleration_limit: caps every joint's |qdd|, rad/s^2; None (default): the robot's own
            per-joint limits (the Panda's data sheet: 7.5-20 rad/s^2; 7.5 for every joint of a
            robot whose configuration gives none).
        velocity_scale: fraction of the robot's per-joint velocity limits allowed (0.9).
        position_margin: within this distance of a position limit, rad, the velocity towards
            the limit is scaled down linearly, to zero at the limit.
    Escape (SPEC 10.5, ``mjca.control.avoidance``) and approach speed (SPEC 10.4,
    ``mjca.control.approach``); why these defaults: ``docs/control.md``:
        avoidance: "qp" (velocity dampers in a QP over joint velocities, the repulsive forces
            unused) or "forces" (the paper's law, SPEC 5-7).
        influence_distance: d_i, a damper acts on an obstacle-segment pair nearer than this, m.
        stop_distance: d_s, the distance a damper holds (its approach rate is 0 there), m.
        damper_gain: xi, the approach rate a damper allows at d_i, m/s.
        qp_jerk: with the QP escape, its box also holds each joint's acceleration within the
            robot's own jerk limits (``Robot.jerk_limits``, rad/s^3: the Panda's controller
            rejects a command beyond them) of the last command's: qd in qd_prev + h [qdd_prev -
            j h, qdd_prev + j h] within the acceleration limits (``_control_kernels.
            jerk_velocity_box``). False: velocity, position and acceleration limits only (the
            escape's answers may then reverse a joint's full acceleration in one step: up to 2x
            the Panda's jerk limits, measured; ``docs/control.md``, "Bounds").
        braking_damper: beyond d_i, where an obstacle can be within d_i in one reaction time,
            a damper already acts if the point could not shed the approach before d_s at the
            joints' acceleration limits: it allows no more than sqrt(2 |n^T J| a_max (d - d_s))
            (``mjca._escape_kernels.escape_dampers``; why: ``docs/control.md``).
        damper_points: dampers per segment (one per obstacle: the nearest points at least
            ``damper_separation`` apart, m).
        damper_distance: "pipeline" (a damper's point is the nearest point of its obstacle
            point's shadow or reach, ``FrameResult.segments``, at the frame's skeleton, held for
            the frame: its distance is the pipeline's at the frame), "step" (that segment's
            nearest point to the skeleton segment found again at every control step, so its
            distance is the pipeline's as the arm moves; ``_control_kernels.damper_points_at``)
            or "seen" (the seen point itself; ``escape.obstacle_damper_points``).
        ssm_points: the damper points the QP escape's speed and separation monitoring reads
            (the speed cap's test and its normal-uncertainty cones, the closing rows ahead):
            "step" (each damper's point re-found on its obstacle segment at every control
            step, as ``damper_distance = "step"`` finds it, while the QP's damper rows keep
            ``damper_distance``'s points; the same as "dampers" where that is "step" or
            "seen") or "dampers" (the QP dampers' own, ``damper_distance``; the default before
            session 10). Why: ``docs/control.md``.
        no_escape_stop: stop where the dampers cannot be met even in a still world (False: keep
            the QP's least-violating command, its shortfall in ``Command.slack``).
        floor_height: z of the surface the robot stands on, base frame, m (None: none). The
            pipeline crops it away, so no obstacle point guards it: in the QP mode each
            skeleton point's capsule bottom gets a velocity damper against it, with
            ``floor_stop_distance`` d_s and ``floor_influence_distance`` d_i (m) and the same
            xi (``docs/control.md``: without it an escape from a hand dived 0.28 m below it).
        approach_prediction: use the obstacles' approach speeds: the state machine enters
            avoid on the predicted distance min_k(d_k - max(0, v_k) T_r) and the dampers count
            the obstacles' speeds; with ``ssm`` and the QP, its closing rows also hold on the
            distances predicted over S_p's T_r at each damper's own obstacle's approach speed
            (``ssm.predicted_closing_rows``) (False: the paper's, distances as seen).
        approach_time_constant: tau of the approach speeds' filter, s.
        reaction_time: T_r of the prediction, s; None: measured, the last frame interval plus
            the age of a frame at its first step (the camera period and its latency).
    Speed and separation monitoring (SPEC 10.6, ISO/TS 15066 5.5.4; ``mjca.control.ssm``;
    why these defaults: ``docs/control.md``):
        ssm: monitor the protective separation distance S_p: the task slows as the separation
            nears S_p and the arm makes a protective stop below it where avoidance does not
            open it (False: the paper's, neither).
        human_speed: v_h, the person's speed toward the robot, m/s (ISO 13855's 1.6; a larger
            measured approach speed replaces it).
        command_latency: from a command leaving mjca to the arm acting on it, s (added to the
            measured or given reaction time).
        intrusion_distance: C, m; None: the pipeline's voxel size.
        perception_uncertainty: Z_d, how much farther the perceived distance may read than the
            truth, m.
        position_uncertainty: Z_r, the arm's position error, m.
        slowdown_margin: the task's time rate falls linearly from 1 at S_p + slowdown_margin
            to 0 at S_p, m.
        opening_speed: with ``avoidance = "forces"``, below S_p the command must move the
            closest robot point away from the obstacle at least this fast (or faster than the
            last command) to count as opening the separation; else the protective stop, m/s
            (with the QP, the stop is where its dampers cannot be met even in a still world).
            It is left once the separation is >= S_p + ``hysteresis`` for ``clear_time``.
        ssm_speed_cap: with the QP escape, where the command's own speed puts the arm below S_p
            and it does not open the separation (the command or the arm's measured velocity
            approaches a point near the closest, along its normal-uncertainty cone), cap the
            joint speeds at those whose S_p the separation allows (``ssm.separation_speed_cap``),
            where that costs the dampers at most ``opening_speed`` of slack and the obstacles
            near are still (each segment's approach speed v_k T_r <= Z_d). On by default: it
            takes ``squeeze``'s SSM violation to 0 at the same clearance and leaves the other
            bundled scenarios as they were; its test and capped box are one compiled call and
            the capped QP is certified on its own recent active sets, so that where every step
            is capped the step's median is 1.17 times the uncapped one's (1.07-1.08 elsewhere)
            (``benchmarks/speed_cap_cost.py``, the ``inside`` case; ``docs/control.md``).
        ssm_axis_tie: with the QP escape, the closing rows' opening rows (a damper within the
            tie of the closest must open at ``opening_speed``) also at the ends of the stretch
            of its segment's axis whose distance to the damper's point is within that tie,
            where the link's turning under the last command closes on the point there faster
            than at the nearest axis point; only where no speed cap may act (the separation
            below S_p of a still arm, or the obstacles near still; ``_escape_kernels.
            axis_tie_rows``). On by default since session 10 (issue 17: ``squeeze``'s last
            0.020 s of SSM violation to 0, every other bundled scenario and seeds 1 and 2's
            families as without it; ``benchmarks/RESULTS.md``).
        ssm_beyond_dampers: with the QP escape, every damper point within S_p + the closing
            rows' band is active for the closing rows (``ssm.closing_rows``: no approach below
            S_p, a slowed one above it), beyond ``influence_distance`` too; its own damper bound
            there is the linear law's without the approach speed, which lets the point approach
            faster than ``damper_gain``: the closing rows decide (``_escape_kernels.
            escape_dampers``). Why: a person standing beyond d_i but within S_p had no closing
            row, and a return lagging its reference closed on them at 0.22-0.24 m/s
            (``scenario_family.py --bystander 0.4``'s bystander1_08: 0.102 s below S_p
            closing); the protective stop of a command closing below S_p came after the true
            separation had met S_p. On by default since session 11, judged on 54 runs (the 14
            bundled scenarios, seed 1's family and its bystander family): bystander1_08 0.102 ->
            0 s (no protective stop, back in task); ``squeeze`` 142.4 -> 135.6 mm and 0 ->
            0.004 s (2 steps 0.4 mm below S_p closing at 10.2-10.3 mm/s, where the threshold is
            10 mm/s: its perceived distance more than the tie above the true one); every other
            run as without it (``benchmarks/RESULTS.md``).
    """

    TOML_TABLE = "control"

    control_rate: float = 500.0
    watchdog_timeout: float = 0.1
    rho: float = 0.30
    hysteresis: float = 0.05
    clear_time: float = 0.1
    return_tolerance: float = 0.001
    return_speed_tolerance: float = 0.01
    return_speed: float = 0.5
    return_acceleration: float = 1.0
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
    jerk_limit: float | None = 1000.0
    acceleration_limit: float | None = None
    velocity_scale: float = 0.9
    position_margin: float = 0.1
    avoidance: str = "qp"
    influence_distance: float = 0.35
    stop_distance: float = 0.20
    damper_gain: float = 1.0
    qp_jerk: bool = True
    braking_damper: bool = True
    damper_points: int = 4
    damper_separation: float = 0.10
    damper_distance: str = "pipeline"
    no_escape_stop: bool = True
    floor_height: float | None = 0.0
    floor_stop_distance: float = 0.05
    floor_influence_distance: float = 0.15
    approach_prediction: bool = True
    approach_time_constant: float = 0.05
    reaction_time: float | None = None
    ssm: bool = True
    human_speed: float = 1.6
    command_latency: float = 0.002
    intrusion_distance: float | None = None
    perception_uncertainty: float = 0.01
    position_uncertainty: float = 0.001
    slowdown_margin: float = 0.5
    opening_speed: float = 0.01
    ssm_speed_cap: bool = True
    ssm_points: str = "step"
    ssm_axis_tie: bool = True
    ssm_beyond_dampers: bool = True

    def __post_init__(self) -> None:
        positive = (
            "control_rate", "watchdog_timeout", "rho", "return_tolerance", "return_speed_tolerance",
            "inertia_scale", "rho_att", "velocity_scale", "position_margin", "influence_distance",
            "damper_gain", "damper_separation", "approach_time_constant", "slowdown_margin",
            "floor_influence_distance", "return_acceleration",
        )  # fmt: skip
        nonnegative = (
            "hysteresis", "clear_time", "joint_damping", "v_att", "cartesian_damping", "posture_gain",
            "pinv_damping", "stop_distance", "human_speed", "command_latency", "perception_uncertainty",
            "position_uncertainty", "opening_speed", "floor_stop_distance", "return_speed",
        )  # fmt: skip
        for name in positive:
            object.__setattr__(self, name, _number(name, getattr(self, name), positive=True))
        for name in ("jerk_limit", "acceleration_limit"):  # None: the robot's own limits
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _number(name, getattr(self, name), positive=True))
        if self.reaction_time is not None:  # None: measured
            object.__setattr__(self, "reaction_time", _number("reaction_time", self.reaction_time, nonnegative=True))
        if self.floor_height is not None:  # None: no floor damper
            object.__setattr__(self, "floor_height", _number("floor_height", self.floor_height))
        if self.intrusion_distance is not None:  # None: the pipeline's voxel size
            object.__setattr__(self, "intrusion_distance",
                               _number("intrusion_distance", self.intrusion_distance, nonnegative=True))
        for name in nonnegative:
            object.__setattr__(self, name, _number(name, getattr(self, name), nonnegative=True))
        if self.velocity_scale > 1.0:
            raise InputError(f"velocity_scale must be in (0, 1], got {self.velocity_scale!r}")
        for name in ("feedforward", "approach_prediction", "no_escape_stop", "ssm", "ssm_speed_cap", "ssm_axis_tie",
                     "ssm_beyond_dampers", "qp_jerk"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.damper_distance not in DAMPER_DISTANCES:
            raise InputError(f"damper_distance must be one of {', '.join(DAMPER_DISTANCES)}, "
                             f"got {self.damper_distance!r}")
        if self.ssm_points not in SSM_POINTS:
            raise InputError(f"ssm_points must be one of {', '.join(SSM_POINTS)}, got {self.ssm_points!r}")
        if self.avoidance not in AVOIDANCE_MODES:
            raise InputError(f"avoidance must be one of {', '.join(AVOIDANCE_MODES)}, got {self.avoidance!r}")
        _integer("damper_points", self.damper_points, 1)
        if self.stop_distance >= self.influence_distance:
            raise InputError(
                f"stop_distance ({self.stop_distance!r}) must be < influence_distance ({self.influence_distance!r})"
            )
        if self.floor_stop_distance >= self.floor_influence_distance:
            raise InputError(
                f"floor_stop_distance ({self.floor_stop_distance!r}) must be < "
                f"floor_influence_distance ({self.floor_influence_distance!r})"
            )
        _integer("savgol_order", self.savgol_order, 0)
        _integer("savgol_window", self.savgol_window, 1)
        if self.savgol_window < self.savgol_order + 1:
            raise InputError(
                f"savgol_window must be >= savgol_order + 1 = {self.savgol_order + 1}, got {self.savgol_window!r}"
            )
        if self.watchdog_timeout < self.dt:
            raise InputError(
                f"watchdog_timeout must be at least one control period ({self.dt} s), got {self.watchdog_timeout!r}"
            )

    @property
    def dt(self) -> float:
        """The control period 1 / control_rate, s."""
        return 1.0 / self.control_rate

    def ssm_params(self):
        """The parameter terms of S_p as a ``mjca.control.ssm.SSMParams``."""
        return SSMParams(self.human_speed, self.command_latency, self.intrusion_distance,
                         self.perception_uncertainty, self.position_uncertainty)


