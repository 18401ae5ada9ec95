"""The way back to a paused task: a straight line at a bounded speed (the ``return`` state).

After an avoidance the end-effector may be a metre from where the task paused. The attraction
alone (``F_att = V_att tanh(|e| / rho_att) e/|e| + D_x (v_des - v)``, ``mjca.control``) brings it
back no faster than its saturated force against the dampings: V_att / (D_x + d Lambda), with
Lambda the operational-space inertia (about 0.9-6.7 kg on the Panda), so 0.17-0.19 m/s on the
bundled ``pincer``, whose 1.0 m escape then did not come back within its 9 s (README's Results).
A task is tracked without that lag because its desired velocity is fed forward and the dampings
act on the velocity error only. ``ReturnPath`` gives the return the same: a reference that moves
from the end-effector's point where the return began to the task's paused point along the
straight line, at a trapezoidal speed (accelerates at ``acceleration``, cruises at ``speed``
times the speed and separation monitor's rate, and brakes to stop exactly at the goal), whose
point the attraction tracks and whose velocity is fed forward. With ``speed = 0`` the return is
the paper's: the attraction towards the paused point alone.

Avoidance is unchanged during the return: the repulsion (or the QP's dampers) acts in every
state, and an obstacle within rho sends the controller back to ``avoid``, which discards the
path; the next return starts a new one from where the end-effector is then.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ReturnPath"]


@dataclass
class ReturnPath:
    """A straight-line reference from ``start`` to ``goal`` at a trapezoidal speed.

    Args:
        start: (3,) the end-effector's point where the return began, base frame, m.
        goal: (3,) the task's paused point, base frame, m.
        speed: the cruise speed, m/s (> 0), scaled by ``advance``'s rate.
        acceleration: the reference's acceleration and braking, m/s^2 (> 0).

    Attributes:
        travelled: the arc length covered so far, m, in [0, length].
        velocity: the reference's speed along the line, m/s, >= 0.
    """

    start: np.ndarray
    goal: np.ndarray
    speed: float
    acceleration: float
    travelled: float = 0.0
    velocity: float = 0.0
    length: float = field(init=False)
    _direction: np.ndarray = field(init=False, repr=False)
    _at_target_since: float | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.start = np.array(self.start, dtype=np.float64).reshape(3)
        self.goal = np.array(self.goal, dtype=np.float64).reshape(3)
        if not (np.isfinite(self.start).all() and np.isfinite(self.goal).all()):
            raise ValueError(f"start and goal must be finite, got {self.start} and {self.goal}")
        for name in ("speed", "acceleration"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        offset = self.goal - self.start
        self.length = float(math.sqrt(offset @ offset))
        self._direction = offset / self.length if self.length > 0.0 else np.zeros(3)

    @property
    def done(self) -> bool:
        """The reference stands at the goal."""
        return self.travelled >= self.length

    def settled(self, t: float, at_target: bool, hold: float) -> bool:
        """Whether the task may resume at time t (s): the reference stands at the goal and the
        end-effector has been there (``at_target``: within the return's tolerances) for ``hold``
        s without a break. The hand arrives after the reference, and the braking's lag leaves a
        few millimetres of overshoot whose turning point is slow and near the goal for an
        instant: resuming there would start the task with the rest of the swing (2.4 mm of
        tracking error at a polygon's start where ``hold`` is 0); a path of zero length (the
        end-effector already at the goal) resumes at once."""
        if self.length == 0.0:
            return at_target
        if not (self.done and at_target):
            self._at_target_since = None
            return False
        if self._at_target_since is None:
            self._at_target_since = t
        return t - self._at_target_since >= hold

    def advance(self, h: float, rate: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Move the reference on by one step of h s; returns its (point (3,) m, velocity (3,) m/s).

        Args:
            h: the step, s (>= 0).
            rate: the speed and separation monitor's speed scale in [0, 1]: the cruise speed is
                ``speed * rate`` (the task's time runs at the same rate).

        The speed is the least of the accelerated one (``velocity + acceleration h``), the
        cruise speed, and the speed from which braking at ``acceleration`` stops at the goal
        (about ``sqrt(2 acceleration (length - travelled))``); the point never passes the goal.
        """
        remaining = self.length - self.travelled
        if remaining <= 0.0:
            self.velocity = 0.0
            return self.goal.copy(), np.zeros(3)
        # the speed from which braking by acceleration * h a step stops within the remaining
        # length (v^2 / 2a + v h / 2 <= remaining: the discrete steps' sum, not the integral)
        half_step = 0.5 * self.acceleration * h
        braking = math.sqrt(half_step * half_step + 2.0 * self.acceleration * remaining) - half_step
        cruise = self.speed * min(max(rate, 0.0), 1.0)
        self.velocity = min(self.velocity + self.acceleration * h, cruise, braking)
        self.travelled = min(self.travelled + self.velocity * h, self.length)
        if self.travelled >= self.length:
            self.velocity = 0.0
            return self.goal.copy(), np.zeros(3)
        return self.start + self.travelled * self._direction, self.velocity * self._direction
