"""What a recorded session (``mjca.session.FilterSession``) read and wrote, for its caller and
its output's metadata: ``SessionSummary``, and how the reader's statistics and the session's
own skips become it (``collect``), its warnings and its final metadata (``final_metadata``).
``mjca.session`` re-exports ``SessionSummary``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

__all__ = ["SessionSummary", "collect", "final_metadata", "nothing_processed"]


@dataclass
class SessionSummary:
    """What a ``FilterSession`` read and wrote (so far, while it runs or after an interrupt).

    Attributes:
        input, output: the recording and the output file.
        robot: the robot's name. topics: role -> the topic used (depth, camera_info, joints).
        depth_messages: messages on the depth topic (readable ones, for a truncated file).
        frames_read: depth messages read. frames: frames processed and written.
        frames_skipped: reason -> count (the reader's ``zero_stamp``, ``no_joint_state``,
            ``bad_image``, ``bad_encoding``, ``empty_depth``, and ``stamp_out_of_order``,
            ``size_mismatch``, ``joint_limits``).
        frames_skipped_first: reason -> the first frame skipped for it, ``{"stamp": s or
            None, "detail": one line}``.
        commands: joint velocity commands written. passthrough: ``/sim/...`` messages copied.
        stamps_backwards: topic -> header stamps earlier than the topic's previous one.
        joint_states_ignored: joint-state messages without the robot's joints, malformed or
            stamped 0. depth_mm_converted: 32FC1 frames found in mm and converted.
        truncated: the recording did not read to its end (salvaged). messages_recovered:
            messages readable in it. damaged_chunks: damaged chunks skipped (a warning each,
            naming its offset and the messages lost; the frames of every other chunk are read).
        min_distance_m: the smallest per-frame minimum distance (None: no obstacle point).
        latency_s: the frames' latency to the controller, s (given, or estimated: one camera
            period; None before it is known).
        frames_outside_workspace: frames processed without a single point inside the
            workspace crop box, the robot's own included: a camera pose that is wrong (not in
            metres, another camera's) or a camera that looks away.
        complete: the output holds the whole session (False after an interrupt or error;
            None before ``run`` ends).
        elapsed_s: wall time of ``run``. processing_s: time in the pipeline, s.
        warnings: one line each (truncation, skips, stamps out of order, ...).
    """

    input: str
    output: str
    robot: str
    topics: dict[str, str | None] = field(default_factory=dict)
    depth_messages: int = 0
    frames_read: int = 0
    frames: int = 0
    frames_skipped: dict[str, int] = field(default_factory=dict)
    frames_skipped_first: dict[str, dict[str, Any]] = field(default_factory=dict)
    commands: int = 0
    passthrough: int = 0
    stamps_backwards: dict[str, int] = field(default_factory=dict)
    joint_states_ignored: int = 0
    depth_mm_converted: int = 0
    truncated: bool = False
    messages_recovered: int = 0
    damaged_chunks: int = 0
    min_distance_m: float | None = None
    frames_outside_workspace: int = 0
    latency_s: float | None = None
    complete: bool | None = None
    elapsed_s: float = 0.0
    processing_s: float = 0.0
    warnings: list[str] = field(default_factory=list)

    @property
    def skipped(self) -> int:
        return sum(self.frames_skipped.values())

    @property
    def first_skip(self) -> str:
        """The first skipped frame of the most frequent reason, on one line ("" when none)."""
        if not self.frames_skipped:
            return ""
        reason = max(sorted(self.frames_skipped), key=lambda r: self.frames_skipped[r])
        first = self.frames_skipped_first.get(reason, {})
        at = "" if first.get("stamp") is None else f" at {first['stamp']:.3f} s"
        return f"{reason}{at}" + (f": {first['detail']}" if first.get("detail") else "")

    @property
    def skipped_text(self) -> str:
        """``"N skipped"``, with the first example where there are any."""
        return f"{self.skipped} skipped" + (f", first {self.first_skip}" if self.skipped else "")

    @property
    def frames_per_second(self) -> float | None:
        """Frames written per second of ``run``'s wall time."""
        return self.frames / self.elapsed_s if self.elapsed_s > 0 else None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _counts(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


def nothing_processed(summary: SessionSummary, recording_path) -> str:
    """The error of a session that processed no frame (its summary collected), naming the
    recording, the frames read and why they were skipped."""
    s = summary
    why = f" (skipped: {_counts(s.frames_skipped)}; first {s.first_skip})" if s.frames_skipped else ""
    return f"{recording_path}: no frame could be processed of {s.frames_read} read{why}"

def collect(summary: SessionSummary, stats, skipped_here: Mapping[str, int],
            first_here: Mapping[str, dict] | None = None, *, recording_path, params, control_params,
            camera_pose_source: str) -> None:
    """Fill ``summary`` from the reader's ``stats`` (``mjca.io.records.RecordingStats``) and the
    session's own skips (reason -> count, reason -> first), and set its warnings: one line each
    for truncation, damaged chunks, skips, stamps going backwards, log-time disorder, mm depth,
    ignored joint states, frames outside the workspace and a controller's rho not the pipeline's
    (``params`` the ``PipelineParams``, ``control_params`` the ``ControlParams``,
    ``camera_pose_source`` "tf" or "given")."""
    s = summary
    skipped = dict(stats.skipped)
    for reason, count in skipped_here.items():
        skipped[reason] = skipped.get(reason, 0) + count
    s.frames_skipped = skipped
    s.frames_skipped_first = {**stats.skipped_first, **(first_here or {})}
    s.frames_read = stats.frames_read
    s.stamps_backwards = dict(stats.stamps_backwards)
    s.joint_states_ignored = stats.joint_states_ignored
    s.depth_mm_converted = stats.depth_mm_converted
    s.truncated = bool(stats.truncated or s.truncated)
    s.messages_recovered = stats.messages_recovered or s.messages_recovered
    warnings: list[str] = []
    if s.truncated:
        warnings.append(
            f"{recording_path}: truncated recording salvaged: {s.messages_recovered} messages "
            "were readable; frames after the cut are lost"
        )
        warnings.extend(w for w in stats.warnings if w not in warnings)
    if stats.damaged_chunks:
        s.damaged_chunks = stats.damaged_chunks
        warnings.extend(w for w in stats.warnings if w not in warnings and "damaged chunk" in w)
    if skipped:
        warnings.append(f"{s.skipped} of {s.frames_read} frames skipped ({_counts(skipped)}); first {s.first_skip}")
    if s.stamps_backwards:
        warnings.append(f"header stamps going backwards: {_counts(s.stamps_backwards)}")
    if stats.log_time_disorder:
        warnings.append(f"{stats.log_time_disorder} messages too far out of log-time order in an unindexed file")
    if s.depth_mm_converted:
        warnings.append(f"{s.depth_mm_converted} 32FC1 depth frames were in mm and were converted to m")
    if s.joint_states_ignored:
        warnings.append(
            f"{s.joint_states_ignored} joint-state messages ignored (without all of the robot's joints, "
            "malformed or stamped 0)"
        )
    if s.frames_outside_workspace:
        box = f"{list(params.crop_lower)} to {list(params.crop_upper)} m"
        where = "from the recording's TF" if camera_pose_source == "tf" else "given"
        which = "no frame" if s.frames_outside_workspace == s.frames else (
            f"{s.frames_outside_workspace} of {s.frames} frames")
        warnings.append(
            f"{which} had a point inside the workspace crop box ({box}, base frame), not even the "
            f"robot's own: check the camera pose (T_base_camera, {where}; in metres) "
            "and the crop box"
        )
    if control_params.rho != params.rho:
        warnings.append(
            f"the controller's rho ({control_params.rho} m) differs from the pipeline's "
            f"({params.rho} m)"
        )
    s.warnings = warnings


def final_metadata(summary: SessionSummary) -> dict[str, str]:
    """The metadata a session adds at its end: what it read, skipped and copied (strings)."""
    s = summary
    return {
        "frames_skipped": json.dumps(s.frames_skipped, sort_keys=True),
        "frames_skipped_first": json.dumps(s.frames_skipped_first, sort_keys=True),
        "frames_read": str(s.frames_read),
        "stamps_backwards": json.dumps(s.stamps_backwards, sort_keys=True),
        "truncated_input": "true" if s.truncated else "false",
        "damaged_chunks": str(s.damaged_chunks),
        "messages_recovered": str(s.messages_recovered),
        "passthrough_messages": str(s.passthrough),
        "latency_s": "" if s.latency_s is None else repr(s.latency_s),
        "warnings": json.dumps(s.warnings),
    }
