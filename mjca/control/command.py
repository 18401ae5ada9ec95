"""A control step's output (``Command``) and the repulsive torque of held forces (SPEC 7).

``Command`` is what ``Controller.step`` returns; ``repulsive_torque`` is tau = sum_j J_j^T F_j
as a function of a robot, a configuration and the frame's forces (the step computes it in its
compiled kernel, ``mjca._control_kernels.control_core``).
"""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np

__all__ = ["Command", "repulsive_torque"]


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



@dataclass(slots=True)
class Command:
    """One control step's output. Every array is finite; ``qd`` is what to send. Read-only by
    convention (a slots dataclass, not frozen: a step builds one in about a microsecond,
    a frozen one took six); its arrays are this step's own (the controller keeps none of them).

    Attributes:
        qd: (n_q,) joint velocity command, rad/s. "stopped" by the watchdog or an error inside:
            exactly zero; stopped because the escape has no answer (no escape, or the solver
            failed): braking from the last command within the limits (the protective stop's ramp).
        state: "task", "avoid", "return", "protective_stop" or "stopped".
        t: the step's time, s.
        task_time: the task's time, s (frozen outside the task state).
        min_distance: the held minimum obstacle distance d_e, m; None when no obstacle point
            (or no frame) was seen.
        target: (3,) the attractive target (task or return state), base frame, m; else None. In
            return it is the return's reference (``mjca.control.return_path``) on its straight
            line to the paused point (the paused point itself with ``return_speed = 0``).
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
