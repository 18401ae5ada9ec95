"""The JSON messages a ``SessionWriter`` writes (``/mjca/distance``, ``/mjca/joint_forces``,
``/mjca/joint_command``), the stamps and the metadata's parameter lists: pure functions of a
``FrameResult`` and the robot, so that the writer (``mjca.io.writer``) and a live viewer make the
same text.

JSON text is ``json.dumps`` with compact separators and ``allow_nan=False`` (``dumps``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Mapping

import numpy as np

__all__ = [
    "command_json",
    "distance_message",
    "dumps",
    "flat_params",
    "joint_forces_message",
    "segment_frames",
    "stamp_ns",
    "time_json",
]


def stamp_ns(stamp: float, what: str = "stamp") -> int:
    """``stamp`` s (finite, >= 0) as integer ns; a ``ValueError`` naming ``what`` otherwise."""
    if isinstance(stamp, bool) or not isinstance(stamp, (int, float, np.floating, np.integer)):
        raise ValueError(f"{what} must be a number of seconds, got {stamp!r}")
    value = float(stamp)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{what} must be finite and >= 0 s, got {stamp!r}")
    return int(round(value * 1e9))


def time_json(ns: int) -> dict[str, int]:
    """A JSON message's ``timestamp``: ``{"sec", "nsec"}`` of ``ns``."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def segment_frames(robot, k: int) -> list[str]:
    """``/mjca/distance``'s ``segment_frames``: segment k's two skeleton frames, [link, name]
    of payload k - n (SPEC 10.3), [] for none."""
    frames = robot.skeleton_frames
    if 0 <= k < len(frames) - 1:
        return [frames[k], frames[k + 1]]
    payloads = robot.payloads
    p = k - (len(frames) - 1)
    if 0 <= p < len(payloads):
        return [payloads[p].link, payloads[p].name]
    return []


def _list_or_none(point) -> list[float] | None:
    return None if point is None else [float(v) for v in np.asarray(point, dtype=np.float64)]


def flat_params(prefix: str, params) -> dict[str, str]:
    """A dataclass as ``{prefix: TOML text, prefix.name: JSON value}``."""
    from ..params import to_toml

    out: dict[str, str] = {}
    try:
        out[prefix] = params.to_toml() if hasattr(params, "to_toml") else to_toml(params)
    except (TypeError, ValueError):
        out[prefix] = repr(params)
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, tuple):
            value = list(value)
        try:
            out[f"{prefix}.{f.name}"] = json.dumps(value)
        except (TypeError, ValueError):
            out[f"{prefix}.{f.name}"] = repr(value)
    return out


def dumps(message: Mapping[str, Any]) -> bytes:
    """A JSON message's bytes (compact; NaN and inf refused)."""
    return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()


def distance_message(robot, base_frame: str, result, state: str | None = None, approach=None,
                     command=None) -> dict[str, Any]:
    """The ``/mjca/distance`` JSON message (DISTANCE_SCHEMA) of a ``FrameResult`` of ``robot``
    (and of its ``mjca.control.ApproachEstimate``, None: the approach fields are null; and of
    the ``mjca.control.Command`` of its first step, None: S_p and the speed scale null)."""
    d = result.distance
    k = int(d.segment)
    frames = robot.skeleton_frames
    distance = float(d.distance)
    return {
        "timestamp": time_json(stamp_ns(result.stamp, "result.stamp")),
        "frame_id": base_frame,
        "min_distance_m": distance if math.isfinite(distance) else None,
        "obstacle_point": _list_or_none(d.obstacle_point),
        "surface_point": _list_or_none(d.surface_point),
        "robot_point": _list_or_none(d.robot_point),
        "segment": k,
        "segment_frames": segment_frames(robot, k),
        "obstacle_count": int(len(result.obstacles)),
        "end_effector": _list_or_none(result.skeleton[-1]),
        "state": state,
        "approach_speed_mps": (
            approach.speeds_or_none() if approach is not None else [None] * (len(frames) - 1)
        ),
        "predicted_distance_m": (
            float(approach.predicted_distance)
            if approach is not None and math.isfinite(approach.predicted_distance) else None
        ),
        "separation_m": distance if math.isfinite(distance) else None,
        "protective_separation_m": getattr(command, "protective_separation", None),
        "speed_scale": None if command is None else float(command.speed_scale),
    }


def joint_forces_message(robot, base_frame: str, result) -> dict[str, Any]:
    """The ``/mjca/joint_forces`` JSON message (JOINT_FORCES_SCHEMA) of a ``FrameResult``."""
    forces = np.asarray(result.forces.forces, dtype=np.float64)
    return {
        "timestamp": time_json(stamp_ns(result.stamp, "result.stamp")),
        "frame_id": base_frame,
        "joints": list(robot.skeleton_frames),
        "forces": [{"x": f[0], "y": f[1], "z": f[2]} for f in forces.tolist()],
        "magnitudes": np.linalg.norm(forces, axis=1).tolist(),
    }


def command_json(ns: int, names: list[str], qd: np.ndarray, state: str | None) -> bytes:
    """The ``/mjca/joint_command`` JSON bytes (JOINT_COMMAND_SCHEMA): ``qd`` (n,) rad/s for ``names``."""
    return dumps({"timestamp": time_json(ns), "name": names, "velocity": qd.tolist(), "state": state})
