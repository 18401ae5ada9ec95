"""Tasks (SPEC 9): the desired end-effector point over task time, and its velocity."""

from __future__ import annotations

import math
from typing import Any, Callable, Protocol

import numpy as np

from ..errors import InputError
from .params import _integer, _number, _vector3

__all__ = ["Task", "HoldTask", "PolygonTask", "TrajectoryTask"]


def _task_vector(method: str, value: Any) -> np.ndarray:
    """A task's (3,) point or velocity as the step's kernel takes it (a ValueError stops)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"task.{method}() must give 3 values, got shape {arr.shape}")
    if not arr.flags.c_contiguous or not arr.flags.writeable:
        arr = arr.copy()  # one array type for the compiled kernel
    return arr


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
            raise InputError(f"normal must be non-zero, got {normal.tolist()}")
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
            raise InputError(f"fn must be callable, got {fn!r}")
        if velocity is not None and not callable(velocity):
            raise InputError(f"velocity must be callable or None, got {velocity!r}")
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

