"""Smoothing and limits of the joint motion (SPEC 7): the causal Savitzky-Golay filter over qdd,
and the velocity and position limits on a command (numpy; ``mjca._control_kernels`` holds the
compiled twins that ``Controller`` runs)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .params import ControlParams, _integer

__all__ = [
    "savgol_coefficients", "SavitzkyGolay", "JointLimits", "joint_limits", "limit_joint_acceleration",
    "limit_joint_velocity", "DEFAULT_ACCELERATION_LIMIT",
]

#: rad/s^2, every joint, for a robot whose configuration gives no acceleration limits (the
#: Panda's smallest, mjca's single bound before the limits became per joint).
DEFAULT_ACCELERATION_LIMIT = 7.5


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



def limit_joint_velocity(qd, q, lower, upper, velocity_limits, margin: float, hold_time: float,
                         acceleration=None) -> np.ndarray:
    """Velocity and position limits on a joint velocity command, (n_q,) rad/s.

    1. Each joint is clipped to its own bound, |qd_i| <= velocity_limits_i (the others are
       not slowed).
    2. Per joint, the velocity towards a position limit is at most
       velocity_limits_i * clip(s / margin, 0, 1) and the speed v that, held for hold_time
       and then braked at the joint's acceleration limit a, stops short of the limit:
       v hold_time + v^2 / (2 a) <= s, so v <= 2 s / (sqrt(hold_time^2 + 2 s / a) + hold_time),
       s being the distance to that limit (rad); s / hold_time without an acceleration limit.
       Full speed outside the margin, braking inside it, zero at (or past) the limit. So a
       command held until the watchdog would stop, then braked, never takes a joint past a
       limit; a joint at a limit is never pushed further; motion away from a limit is not
       restricted. Along that bound a joint nearing its limit brakes at a (1 - hold_time /
       sqrt(hold_time^2 + 2 s / a)), within its acceleration limit (with s / hold_time alone a
       joint at speed v must brake at v / hold_time: 19.6 rad/s^2 for the Panda's joint 4 at
       1.96 rad/s, its limit 12.5).

    Args:
        qd, q, lower, upper: (n_q,) the command (rad/s), the joint positions and their limits
            (rad); finite, lower <= upper.
        velocity_limits: (n_q,) rad/s, > 0.
        margin: the braking zone before each limit, rad, > 0.
        hold_time: the longest the command may be held, s, > 0. ``Controller`` uses its
            ``watchdog_timeout``: a command held until the watchdog would stop never takes a
            joint past a limit, even when the next step comes late.
        acceleration: (n_q,) each joint's acceleration limit, rad/s^2, > 0 (inf allowed), or
            None (inf: the hold alone, as before session 13). ``Controller`` passes its limits'.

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
    if acceleration is None:
        acceleration = np.full(qd.shape, math.inf)
    acceleration = np.asarray(acceleration, dtype=np.float64)
    if acceleration.shape != qd.shape or np.isnan(acceleration).any() or (acceleration <= 0).any():
        raise ValueError(f"acceleration must be {qd.shape} values > 0 (inf allowed), got {acceleration.tolist()}")
    out = np.clip(qd, -vmax, vmax)
    up = np.maximum(upper - q, 0.0)
    down = np.maximum(q - lower, 0.0)
    cap_up = np.minimum(vmax * np.minimum(up / margin, 1.0),
                        2.0 * up / (np.sqrt(hold_time * hold_time + 2.0 * up / acceleration) + hold_time))
    cap_down = np.minimum(vmax * np.minimum(down / margin, 1.0),
                          2.0 * down / (np.sqrt(hold_time * hold_time + 2.0 * down / acceleration) + hold_time))
    np.minimum(out, cap_up, out=out)
    np.maximum(out, -cap_down, out=out)
    return out



@dataclass(frozen=True)
class JointLimits:
    """The per-joint bounds the controller holds every joint to, (n_q,) each.

    Attributes:
        velocity: rad/s (``velocity_scale`` times the robot's).
        acceleration: rad/s^2. jerk: rad/s^3 (inf where nothing bounds it).
        hardware_jerk: rad/s^3, the robot's own jerk limits alone (inf where it gives none):
            the QP escape's box holds these (``ControlParams.qp_jerk``; the Panda's controller
            rejects a command beyond them). ``jerk`` (the smaller ``jerk_limit`` too) smooths
            the nominal command only: the escape keeps the hardware's reach (the Panda's joint
            2 reverses its full acceleration in 2 steps of 2 ms at 3750 rad/s^3).
    """

    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    hardware_jerk: np.ndarray


def joint_limits(robot, params: ControlParams) -> JointLimits:
    """The per-joint limits of ``robot`` under ``params``: one formula for the controller, the
    tests and the tools.

    velocity = velocity_scale * robot.velocity_limits; acceleration = min(acceleration_limit,
    robot.acceleration_limits) joint by joint (either alone where the other is None; neither:
    ``DEFAULT_ACCELERATION_LIMIT``); jerk = min(jerk_limit, robot.jerk_limits) likewise
    (neither: unbounded).

    Raises:
        ValueError: a robot limit that is not (n_q,) finite values > 0.
    """
    nq = robot.nq

    def vector(name: str, value) -> np.ndarray | None:
        if value is None:
            return None
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != (nq,) or not np.isfinite(arr).all() or (arr <= 0).any():
            raise InputError(f"robot.{name} must be {nq} finite values > 0, got {value!r}")
        return arr

    def capped(own, cap, default: float) -> np.ndarray:
        if own is None:
            return np.full(nq, default if cap is None else cap)
        return own.copy() if cap is None else np.minimum(own, cap)

    velocity = params.velocity_scale * vector("velocity_limits", robot.velocity_limits)
    acceleration = capped(
        vector("acceleration_limits", getattr(robot, "acceleration_limits", None)),
        params.acceleration_limit, DEFAULT_ACCELERATION_LIMIT,
    )
    own_jerk = vector("jerk_limits", getattr(robot, "jerk_limits", None))
    jerk = capped(own_jerk, params.jerk_limit, math.inf)
    return JointLimits(velocity, acceleration, jerk, capped(own_jerk, None, math.inf))


def limit_joint_acceleration(qdd, qdd_previous, acceleration, jerk, h: float) -> np.ndarray:
    """The acceleration and jerk limits on a joint acceleration, (n_q,) rad/s^2, per joint.

    First |qdd_i| <= acceleration_i, then |qdd_i - qdd_previous_i| <= jerk_i * h (h the step,
    s). With qdd_previous within the acceleration bounds the result is too (it lies between
    the two). No joint's clipping changes another's. ``mjca._control_kernels.control_core``
    does the same, compiled.
    """
    qdd = np.clip(np.asarray(qdd, dtype=np.float64), -acceleration, acceleration)
    step = np.asarray(jerk, dtype=np.float64) * h
    return np.clip(qdd, qdd_previous - step, qdd_previous + step)
