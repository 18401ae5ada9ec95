"""Figures of a processed session: what ``mjca evaluate`` reports.

Reads an MCAP written by mjca (``mjca filter`` or ``mjca simulate``): the JSON channels
``/mjca/distance`` (per frame: ``min_distance_m``, ``state``), and where the file carries
ground truth (a simulation), ``/sim/clearance`` (per control step: ``clearance_m``,
``collision``, ``static_clearance_m``, ``ee_error_m``, ``task``, ``state``). Times are in
seconds from the file's first message.

``iter_frames`` streams the per-frame records (``mjca replay`` without ``--plot``) with bounded
memory; ``evaluate_file`` holds the JSON channels it reads.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

__all__ = [
    "FrameRecord",
    "SessionFigures",
    "TRUTH_KEYS",
    "evaluate_file",
    "iter_frames",
    "read_json_topic",
    "read_metadata",
]

#: The ground-truth figures (null for a real capture).
TRUTH_KEYS = (
    "min_clearance_m",
    "min_clearance_time_s",
    "collision",
    "static_clearance_m",
    "return_error_m",
    "max_tracking_error_m",
    "perception_error_p95_m",
    "avoid_entries",
)


def _open_reader(path: Path):
    """(file handle, mcap reader); ``ValueError`` naming the file where it is not an MCAP."""
    from mcap.reader import make_reader

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        handle = open(path, "rb")
    except OSError as exc:
        raise ValueError(f"{path}: cannot be opened ({exc.strerror or exc})") from None
    try:
        if handle.read(8) != b"\x89MCAP0\r\n":
            raise ValueError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
        handle.seek(0)
        return handle, make_reader(handle)
    except ValueError:
        handle.close()
        raise
    except Exception as exc:
        handle.close()
        raise ValueError(f"{path}: cannot read MCAP: {exc}") from None


def read_json_topic(path: str | Path, topic: str) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """All messages of a JSON channel: ((K,) log times in s, [K decoded dicts]), log-time order."""
    from mcap.exceptions import McapError

    path = Path(path)
    handle, reader = _open_reader(path)
    times, messages = [], []
    try:
        for _schema, channel, message in reader.iter_messages(topics=[topic], log_time_order=True):
            if channel.message_encoding != "json":
                raise ValueError(f"{path}: topic {topic} is not JSON ({channel.message_encoding})")
            times.append(message.log_time * 1e-9)
            messages.append(json.loads(message.data))
    except McapError as exc:
        raise ValueError(f"{path}: cannot read MCAP: {exc}") from None
    finally:
        handle.close()
    return np.asarray(times, dtype=np.float64), messages


def read_metadata(path: str | Path, name: str = "mjca") -> dict[str, str]:
    """The file's metadata record ``name`` (empty when absent, or unreadable in a cut file)."""
    path = Path(path)
    handle, reader = _open_reader(path)
    try:
        for record in reader.iter_metadata():
            if record.name == name:
                return dict(record.metadata)
    except Exception:  # no summary (a cut file): its metadata, written last, is lost anyway
        return {}
    finally:
        handle.close()
    return {}


def _first_last_log_time(path: Path) -> tuple[float | None, float | None]:
    handle, reader = _open_reader(path)
    try:
        summary = reader.get_summary()
        if summary is not None and summary.statistics is not None and summary.statistics.message_count:
            return summary.statistics.message_start_time * 1e-9, summary.statistics.message_end_time * 1e-9
        first = last = None
        for _s, _c, message in reader.iter_messages(log_time_order=False):
            t = message.log_time * 1e-9
            first = t if first is None else min(first, t)
            last = t if last is None else max(last, t)
        return first, last
    except Exception:
        return None, None
    finally:
        handle.close()


@dataclass(frozen=True)
class FrameRecord:
    """One frame of an mjca output, from ``/mjca/distance`` and ``/mjca/joint_forces``.

    Attributes:
        t: s from the first frame. stamp: the frame's stamp, s.
        min_distance_m: None without obstacle points. segment_frames: the nearest segment's
        two skeleton frames (empty without points). obstacle_count: points in S_all.
        state: the controller's state (None without one). max_force_n: the largest joint
        force, N (None where the file has no joint forces for the frame).
    """

    t: float
    stamp: float
    min_distance_m: float | None
    segment_frames: tuple[str, ...]
    obstacle_count: int
    state: str | None
    max_force_n: float | None


def iter_frames(path: str | Path) -> Iterator[FrameRecord]:
    """The frames of an mjca output in log-time order, streamed (bounded memory)."""
    from mcap.exceptions import McapError

    path = Path(path)
    handle, reader = _open_reader(path)
    topics = ["/mjca/distance", "/mjca/joint_forces"]
    t0: float | None = None
    group_time: int | None = None
    group: dict[str, dict] = {}

    def record(group: dict[str, dict], ns: int) -> FrameRecord | None:
        nonlocal t0
        d = group.get("/mjca/distance")
        if d is None:
            return None
        stamp = ns * 1e-9
        t0 = stamp if t0 is None else t0
        forces = group.get("/mjca/joint_forces")
        magnitudes = None if forces is None else forces.get("magnitudes")
        return FrameRecord(
            t=stamp - t0,
            stamp=stamp,
            min_distance_m=d.get("min_distance_m"),
            segment_frames=tuple(d.get("segment_frames") or ()),
            obstacle_count=int(d.get("obstacle_count") or 0),
            state=d.get("state"),
            max_force_n=float(max(magnitudes)) if magnitudes else (0.0 if forces is not None else None),
        )

    try:
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            if channel.message_encoding != "json":
                raise ValueError(f"{path}: topic {channel.topic} is not JSON ({channel.message_encoding})")
            if group_time is not None and message.log_time != group_time:
                done = record(group, group_time)
                if done is not None:
                    yield done
                group = {}
            group_time = message.log_time
            group[channel.topic] = json.loads(message.data)
        if group_time is not None:
            done = record(group, group_time)
            if done is not None:
                yield done
    except McapError as exc:
        raise ValueError(f"{path}: cannot read MCAP: {exc}") from None
    finally:
        handle.close()


def _none_if_inf(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return float(value)


def _entries(states: list[str], state: str) -> int:
    return sum(1 for prev, cur in zip([None] + states[:-1], states) if cur == state and prev != state)


@dataclass
class SessionFigures:
    """A session's figures (SI units; None where a figure does not apply)."""

    file: str
    frames: int
    frames_skipped: dict[str, int] = field(default_factory=dict)
    complete: bool | None = None
    robot: str | None = None
    duration_s: float | None = None
    min_distance_m: float | None = None
    min_distance_time_s: float | None = None
    min_distance_segment: list[str] | None = None
    time_in_state_s: dict[str, float] = field(default_factory=dict)
    min_clearance_m: float | None = None
    min_clearance_time_s: float | None = None
    collision: bool | None = None
    static_clearance_m: float | None = None
    return_error_m: float | None = None
    max_tracking_error_m: float | None = None
    perception_error_p95_m: float | None = None
    avoid_entries: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _time_in_state(times: np.ndarray, states: list[str | None], end: float | None = None) -> dict[str, float]:
    out: dict[str, float] = {}
    if len(times) == 0:
        return out
    period = float(np.median(np.diff(times))) if len(times) > 1 else 0.0
    stops = np.append(times[1:], times[-1] + period if end is None else end)
    for state, start, stop in zip(states, times, stops):
        if state is None:
            continue
        out[state] = out.get(state, 0.0) + float(stop - start)
    return out


def evaluate_file(path: str | Path, rho: float | None = None) -> SessionFigures:
    """Evaluate one mjca MCAP file.

    Args:
        path: the file. rho: the danger distance (m) for ``perception_error_p95_m``
            (default: the file's metadata ``rho``, else 0.30).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    meta = read_metadata(path)
    start, end = _first_last_log_time(path)
    times, distance = read_json_topic(path, "/mjca/distance")
    try:
        skipped = json.loads(meta.get("frames_skipped", "{}")) if meta else {}
        skipped = {str(k): int(v) for k, v in skipped.items()}
    except (ValueError, TypeError, AttributeError):
        raise ValueError(f"{path}: metadata frames_skipped is not a JSON object of counts") from None
    figures = SessionFigures(
        file=str(path),
        frames=len(distance),
        frames_skipped=skipped,
        complete=None if "complete" not in meta else meta["complete"] == "true",
        robot=meta.get("robot") or None,
        duration_s=None if start is None or end is None else float(end - start),
    )
    if rho is None:
        rho = float(meta.get("rho", 0.30))
    t0 = start if start is not None else 0.0
    if distance:
        d = np.array([np.inf if m.get("min_distance_m") is None else m["min_distance_m"] for m in distance])
        if np.isfinite(d).any():
            i = int(np.argmin(d))
            figures.min_distance_m = float(d[i])
            figures.min_distance_time_s = float(times[i] - t0)
            figures.min_distance_segment = list(distance[i].get("segment_frames") or []) or None
        figures.time_in_state_s = _time_in_state(times, [m.get("state") for m in distance])
    truth_times, truth = read_json_topic(path, "/sim/clearance")
    if not truth:
        return figures
    clearance = np.array([np.inf if m.get("clearance_m") is None else m["clearance_m"] for m in truth])
    if np.isfinite(clearance).any():
        i = int(np.argmin(clearance))
        figures.min_clearance_m = float(clearance[i])
        figures.min_clearance_time_s = float(truth_times[i] - t0)
    figures.collision = bool(any(m.get("collision", False) for m in truth))
    static = [m.get("static_clearance_m") for m in truth if m.get("static_clearance_m") is not None]
    figures.static_clearance_m = _none_if_inf(min(static)) if static else None
    states = [m.get("state") for m in truth]
    figures.avoid_entries = _entries(states, "avoid")
    task = truth[-1].get("task")
    errors = np.array([np.nan if m.get("ee_error_m") is None else m["ee_error_m"] for m in truth])
    if task == "hold":
        figures.return_error_m = _none_if_inf(errors[-1])
    elif task is not None:
        in_task = np.array([s == "task" for s in states]) & np.isfinite(errors)
        figures.max_tracking_error_m = float(errors[in_task].max()) if in_task.any() else None
    # perception: each frame's perceived distance against the true clearance at its stamp
    if distance:
        d = np.array([np.inf if m.get("min_distance_m") is None else m["min_distance_m"] for m in distance])
        stamps = np.array([m["stamp"] if "stamp" in m else t for m, t in zip(distance, times)])
        true_at = np.interp(stamps, truth_times, clearance)
        near = true_at < rho
        if near.any():
            figures.perception_error_p95_m = float(np.percentile(np.abs(d[near] - true_at[near]), 95))
    return figures
