"""Recorded sessions: a recording in, the pipeline's and controller's results out (``mjca filter``).

``FilterSession`` reads a ROS 2 or Foxglove recording (``mjca.io.recording``) frame by frame,
runs the ``Pipeline`` on every depth frame at its joint state, runs the ``Controller``
open-loop over the frames, and writes the results with a ``SessionWriter``
(``mjca.io.writer``): the Foxglove topics, the JSON channels, and every ``/sim/...`` topic of
the recording copied through byte for byte. ``filter_recording`` is the one-call form. The
output path and parameters are ``mjca.session_config``'s (``default_output_path``,
``load_config``, ``session_params``), the summary and warnings ``mjca.session_report``'s
(``SessionSummary``); all are importable from here.

Choices:
- **Open loop**: the recorded joint states are the truth; the commands are what the controller
  would have sent, not what moved the arm. The task is to hold the end-effector point of the
  first processed frame (``HoldTask.from_configuration``); a recording carries no task.
- **Latency**: each frame's result reaches the controller ``latency`` s after its stamp (t_k),
  at d_k = t_k + latency, as in the simulator (acquisition plus processing). Default: one
  camera period, the median spacing of the first frames' stamps (``LATENCY_FRAMES``); 0 gives
  the frame's result to the step at its own stamp (optimistic: no camera is that fast).
- **Control steps**: the controller runs on a grid at its ``control_rate`` anchored at the
  first frame's arrival d_0. For each frame k, first the grid steps strictly between the
  previous step and d_k, at least half a period from both (at most the last
  ``watchdog_timeout / dt + 2`` of them, so that a long gap costs no more; the first then sees
  the gap and stops, as a live controller would) run with what a live controller knows then:
  the forces of the frames arrived before (held) and the newest joint state stamped at or
  before the step (a frame's q, stamped t_j). Then ``update`` with frame k's result and one
  step at exactly d_k. No step uses a frame before its arrival or a joint state before its
  stamp. ``commands="step"`` (default) writes every step's command to
  ``/mjca/joint_command``, ``"frame"`` only the step at each arrival.
  The frame's ``/mjca/distance`` state is the state of the first step that uses the frame
  (the step at d_k), as in ``mjca simulate``.
- **Stamps**: frames are put in header-stamp order within ``reorder_window`` (s, default
  0.5; ``mjca.io.sync.reorder_by_stamp``), so that frames logged out of order are all taken. A
  frame whose stamp is still not after the previous processed frame's (out of order by more
  than the window, or repeated) is skipped and counted (``stamp_out_of_order``): the
  controller's time cannot go back. The reader's own count of backwards header stamps per topic is reported too.
- **Per-frame defects skip, never abort**: a frame whose size differs from the intrinsics'
  (``size_mismatch``), whose joint state is outside the URDF's position limits by more than
  ``joint_limit_tolerance`` (``joint_limits``; NaN never reaches here), or that the reader
  skips (``bad_image``, ``bad_encoding``, ...) is counted per reason (``frames_skipped``) and
  the first of each reason kept with its stamp and a one-line detail (``frames_skipped_first``).
- **No empty output**: where no frame could be processed, ``run`` writes nothing (a file
  already at the output path is left as it was) and raises ``RecordingError`` naming the
  reasons and the first skipped frame.
- **Streaming**: frames and passthrough messages are read in two concurrent passes and
  interleaved by log time; nothing is kept per frame, so memory stays bounded.

Bad input (a recording that cannot be read, a missing topic or calibration, unknown joint
names, an output path that cannot be written) raises a ``ValueError`` naming the file, topic
or field (``RecordingError``, ``OutputPathError``) from the constructor, before anything is
written. Once ``run`` writes, an exception (``KeyboardInterrupt`` included) closes the frames
done so far (each processed frame still arrives at the controller) into a valid MCAP whose metadata says ``complete = "false"``, and propagates;
``FilterSession.summary`` then says what was kept.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .camera import CameraIntrinsics
from .control import ControlParams, Controller, HoldTask
from .errors import InputError, OutputPathError
from .io import RecordingError, SessionWriter, check_output_path, load_camera_pose, load_intrinsics, open_recording
from .io.records import RawMessage, note_skip
from .io.schemas import PASSTHROUGH_PREFIX
from .io.sync import reorder_by_stamp
from .params import PipelineParams
from .pipeline import Pipeline
from .robot import Robot
from .session_config import OUTPUT_SUFFIX, default_output_path, load_config, session_params
from .session_report import SessionSummary, collect, final_metadata, nothing_processed

__all__ = [
    "COMMAND_MODES",
    "OUTPUT_SUFFIX",
    "PASSTHROUGH_PREFIX",
    "FilterSession",
    "SessionSummary",
    "default_output_path",
    "filter_recording",
    "load_config",
    "session_params",
]

PASSTHROUGH_WAITING = 4096
"""Copied messages held back at most, waiting for the frame they were logged before."""
#: ``commands``: every control step's command, or the one at each frame.
COMMAND_MODES = ("step", "frame")
#: The skip reason of a frame whose stamp is not after the previous frame's.
OUT_OF_ORDER = "stamp_out_of_order"
#: Frames whose stamps estimate the camera period, the default latency (the median of their
#: spacings: one dropped frame among them does not double it).
LATENCY_FRAMES = 5
#: The skip reason of a frame whose size is not the intrinsics'.
SIZE_MISMATCH = "size_mismatch"
#: The skip reason of a frame whose joint state is outside the URDF's limits (+ the tolerance).
JOINT_LIMITS = "joint_limits"
#: Default ``reorder_window``: s of header stamps within which frames are put in stamp order.
REORDER_WINDOW = 0.5
#: Default ``joint_limit_tolerance``: rad (m for a prismatic joint) beyond the URDF's limits
#: that a recorded joint state may be (encoder noise, a joint resting on its stop).
JOINT_LIMIT_TOLERANCE = 0.1

Progress = Callable[[int, int], None]


# ----------------------------------------------------------------------------- the session


class FilterSession:
    """One recording through the pipeline and the controller into an output MCAP.

    Build it (everything is checked, nothing written), then ``run()`` it once.

    Args:
        recording: an ``.mcap`` file or a rosbag2 folder.
        output: the output MCAP (default ``default_output_path(recording)``); it must not be
            the recording, and its folder must exist and be writable.
        robot: a ``Robot``, or a bundled name or robot TOML path (default "panda").
        params: ``PipelineParams`` (``params.max_state_age`` is the joint-state
            synchronisation's limit). control_params: ``ControlParams`` (default: the
            defaults with the pipeline's rho).
        depth_topic, camera_info_topic, joints_topic: topic overrides (None: found by type).
        intrinsics: ``CameraIntrinsics``, or a TOML path (``load_intrinsics``); None: from
            the CameraInfo topic.
        camera_pose: (4, 4) T_base_camera, or a TOML path (``load_camera_pose``); None: from
            TF.
        commands: "step" (every control step's command) or "frame" (one per frame).
        robot_meshes: the robot's models in the output: "visual", "collision" or "none".
        passthrough_prefix: topics copied through unchanged (default "/sim/").
        latency: s from a frame's stamp to its result's arrival at the controller (>= 0;
            None: one camera period, estimated from the frame stamps).
        reorder_window: s (>= 0); frames out of header-stamp order by up to this much are put
            back in order (0: taken as they come).
        joint_limit_tolerance: rad (m for a prismatic joint, >= 0) a joint state may be beyond
            the URDF's position limits; a frame farther out is skipped (``joint_limits``).
            ``math.inf`` checks nothing.
        live: a ``mjca.io.live.LiveServer`` that serves the output's messages as they are
            written (paced at its ``speed``); None: the file only.
    """

    def __init__(
        self,
        recording: str | os.PathLike,
        output: str | os.PathLike | None = None,
        *,
        robot: Robot | str | os.PathLike = "panda",
        params: PipelineParams | None = None,
        control_params: ControlParams | None = None,
        depth_topic: str | None = None,
        camera_info_topic: str | None = None,
        joints_topic: str | None = None,
        intrinsics: CameraIntrinsics | str | os.PathLike | None = None,
        camera_pose: np.ndarray | str | os.PathLike | None = None,
        commands: str = "step",
        robot_meshes: str = "visual",
        passthrough_prefix: str = PASSTHROUGH_PREFIX,
        latency: float | None = None,
        joint_limit_tolerance: float = JOINT_LIMIT_TOLERANCE,
        reorder_window: float = REORDER_WINDOW,
        live=None,
    ):
        self.live = live
        if latency is not None:
            if isinstance(latency, bool) or not isinstance(latency, (int, float)) or not (
                math.isfinite(latency) and latency >= 0
            ):
                raise InputError(f"latency must be a finite number of seconds >= 0, got {latency!r}")
            latency = float(latency)
        self.latency = latency
        if commands not in COMMAND_MODES:
            raise InputError(f"commands must be one of {', '.join(COMMAND_MODES)}, got {commands!r}")
        if robot_meshes not in ("visual", "collision", "none"):
            raise InputError(f"robot_meshes must be 'visual', 'collision' or 'none', got {robot_meshes!r}")
        self.params = params if params is not None else PipelineParams()
        if not isinstance(self.params, PipelineParams):
            raise InputError(f"params must be a PipelineParams, got {type(self.params).__name__}")
        if control_params is None:
            control_params = ControlParams(rho=self.params.rho)
        if not isinstance(control_params, ControlParams):
            raise InputError(f"control_params must be a ControlParams, got {type(control_params).__name__}")
        self.control_params = control_params
        self.commands = commands
        self.robot_meshes = robot_meshes
        self.passthrough_prefix = str(passthrough_prefix)
        tol = joint_limit_tolerance
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or math.isnan(tol) or tol < 0:
            raise InputError(f"joint_limit_tolerance must be a number >= 0 (inf: no check), got {tol!r}")
        self.joint_limit_tolerance = float(tol)
        window = reorder_window
        if isinstance(window, bool) or not isinstance(window, (int, float)) or not math.isfinite(window) or window < 0:
            raise InputError(f"reorder_window must be a finite number of seconds >= 0, got {window!r}")
        self.reorder_window = float(window)

        self.recording_path = Path(os.fspath(recording))
        self.output_path = check_output_path(default_output_path(recording) if output is None else output)
        self.robot = robot if isinstance(robot, Robot) else Robot.load(robot)
        self._check_not_input()

        if intrinsics is not None and not isinstance(intrinsics, CameraIntrinsics):
            intrinsics = load_intrinsics(intrinsics)
        if camera_pose is not None and isinstance(camera_pose, (str, os.PathLike)):
            camera_pose = load_camera_pose(camera_pose)
        self.recording = open_recording(
            self.recording_path, depth_topic=depth_topic, camera_info_topic=camera_info_topic,
            joints_topic=joints_topic,
        )
        rec = self.recording
        self.intrinsics = rec.intrinsics(intrinsics)
        self.intrinsics_source = (
            "given" if intrinsics is not None else f"camera info topic {rec.roles['camera_info']}"
        )
        self.T_base_camera = rec.camera_pose(self.robot.urdf.base_link, camera_pose)
        self.camera_pose_source = "given" if camera_pose is not None else "tf"
        self.camera_frame = rec.camera_frame or "camera"
        self.passthrough_topics = sorted(
            t.name for t in rec.topics if t.name.startswith(self.passthrough_prefix) and t.count > 0
        )
        # Passthrough messages come in the frames' reading pass and wait here until the
        # frame before which they were logged is written (at most PASSTHROUGH_WAITING of them:
        # where no frame comes, e.g. all skipped, the oldest are written at once).
        self._passthrough: deque[RawMessage] = deque()
        self._writer: SessionWriter | None = None
        # Checks the joint-state topic and the robot's joint names now; reads nothing yet.
        self._frames = reorder_by_stamp(rec.frames(
            self.robot.joint_names,
            self.params.max_state_age,
            passthrough=self.passthrough_topics,
            on_passthrough=self._hold_passthrough,
        ), round(self.reorder_window * 1e9))
        self.pipeline = Pipeline(self.robot, self.intrinsics, self.T_base_camera, self.params)
        depth = rec.roles["depth"]
        self.summary = SessionSummary(
            input=str(self.recording_path),
            output=str(self.output_path),
            robot=self.robot.name,
            topics={
                "depth": depth,
                "camera_info": None if intrinsics is not None else rec.roles["camera_info"],
                "joints": rec.roles["joints"],
            },
            depth_messages=rec.topic(depth).count,
            truncated=rec.truncated,
            messages_recovered=rec.messages_recovered,
            latency_s=latency,
        )
        self._ran = False

    def _hold_passthrough(self, message: RawMessage) -> None:
        waiting = self._passthrough
        waiting.append(message)
        if len(waiting) > PASSTHROUGH_WAITING and self._writer is not None:
            self._writer.write_raw_message(waiting.popleft())
            self.summary.passthrough += 1

    def _check_not_input(self) -> None:
        out = self.output_path
        candidates = [self.recording_path]
        if self.recording_path.is_dir():
            candidates += list(self.recording_path.glob("*"))
        for path in candidates:
            try:
                same = out.exists() and path.exists() and os.path.samefile(out, path)
            except OSError:
                same = False
            if same or out == path.expanduser().absolute():
                raise OutputPathError(f"output {str(out)!r} is the input recording {str(path)!r}: choose another")

    # -- running ------------------------------------------------------------------------------

    def run(self, progress: Progress | None = None) -> SessionSummary:
        """Process every frame and write the output; returns the summary.

        Args:
            progress: called as ``progress(done, total)`` after each frame: depth messages
                read so far and on the depth topic. An exception it raises (e.g.
                ``KeyboardInterrupt``) stops the session like any other: the output keeps the
                frames written so far (``complete = "false"``).
        """
        if self._ran:
            raise RuntimeError("a FilterSession runs once")
        self._ran = True
        rec, robot, summary = self.recording, self.robot, self.summary
        stats = rec.stats
        total = summary.depth_messages
        names = robot.joint_names
        every_step = self.commands == "step"
        dt_ns = max(1, round(1e9 / self.control_params.control_rate))
        max_gap_steps = math.ceil(self.control_params.watchdog_timeout * 1e9 / dt_ns) + 2
        started = time.perf_counter()

        waiting = self._passthrough

        def copy_through(writer: SessionWriter, until_ns: int | None) -> None:
            while waiting and (until_ns is None or waiting[0].log_time <= until_ns):
                writer.write_raw_message(waiting.popleft())
                summary.passthrough += 1

        controller: Controller | None = None
        grid0_ns: int | None = None
        last_step_ns: int | None = None
        last_frame_ns: int | None = None
        last_stamp: float | None = None
        latency_ns = None if self.latency is None else round(self.latency * 1e9)
        arriving: deque = deque()  # (stamp_ns, result) of frames processed, not yet arrived
        known_q: deque = deque()  # (stamp_ns, q) of the frames read, oldest first
        skipped_here: dict[str, int] = {}
        first_here: dict[str, dict[str, Any]] = {}
        min_distance = math.inf
        lower = robot.lower - self.joint_limit_tolerance
        upper = robot.upper + self.joint_limit_tolerance
        size = (self.intrinsics.height, self.intrinsics.width)

        def defect(frame) -> tuple[str, str] | None:
            """(reason, detail) of a frame that cannot be processed, or None."""
            if frame.depth.shape != size:
                return SIZE_MISMATCH, (
                    f"depth topic {summary.topics['depth']!r}: frame {frame.index} is "
                    f"{frame.depth.shape[1]}x{frame.depth.shape[0]}, the intrinsics ({self.intrinsics_source}) "
                    f"are for {size[1]}x{size[0]}"
                )
            bad = np.flatnonzero((frame.q < lower) | (frame.q > upper))
            if bad.size:
                j = int(bad[0])
                return JOINT_LIMITS, (
                    f"joint-state topic {summary.topics['joints']!r}: frame {frame.index}: "
                    f"{names[j]} = {frame.q[j]:.6g}, outside its URDF limits [{robot.lower[j]:.6g}, "
                    f"{robot.upper[j]:.6g}] by more than joint_limit_tolerance {self.joint_limit_tolerance:g}"
                    + (f" ({bad.size} joints out)" if bad.size > 1 else "")
                )
            return None

        def newest_q(t_ns: int) -> tuple[np.ndarray, float]:
            """The newest joint state stamped at or before t_ns (the oldest known if none is)."""
            while len(known_q) > 1 and known_q[1][0] <= t_ns:
                known_q.popleft()
            stamp_ns, q = known_q[0]
            return q, stamp_ns / 1e9

        def step(t_ns: int):
            q, q_stamp = newest_q(t_ns)
            return controller.step(t_ns / 1e9, q, q_stamp)

        def arrive(until_ns: float) -> None:
            """Deliver every frame whose arrival is at or before until_ns, stepping up to it."""
            nonlocal controller, grid0_ns, last_step_ns, min_distance
            while arriving and arriving[0][0] + latency_ns <= until_ns:
                stamp_ns, result = arriving.popleft()
                arrival_ns = stamp_ns + latency_ns
                if controller is None:
                    controller = Controller(robot, HoldTask.from_configuration(robot, result.q), self.control_params,
                                            voxel_size=self.params.voxel_size)
                    grid0_ns = arrival_ns
                else:
                    # grid steps strictly before this arrival, with what was known then
                    first = (last_step_ns + dt_ns // 2 - grid0_ns) // dt_ns + 1
                    last = (arrival_ns - dt_ns // 2 - grid0_ns) // dt_ns
                    first = max(first, last - max_gap_steps + 1)
                    for i in range(first, last + 1):
                        t_ns = grid0_ns + i * dt_ns
                        command = step(t_ns)
                        last_step_ns = t_ns
                        if every_step:
                            writer.write_command(t_ns / 1e9, names, command.qd, command.state)
                            summary.commands += 1
                controller.update(result)
                command = step(arrival_ns)  # the first step that uses the frame: its state
                last_step_ns = arrival_ns
                writer.write_frame(result, command.state, approach=controller.approach, command=command)
                writer.write_command(arrival_ns / 1e9, names, command.qd, command.state)
                summary.commands += 1
                summary.frames += 1
                if math.isfinite(result.distance.distance):
                    min_distance = min(min_distance, float(result.distance.distance))
                    summary.min_distance_m = min_distance

        def estimate_latency(final: bool) -> None:
            """One camera period, the median stamp spacing of the first frames (0 for one frame)."""
            nonlocal latency_ns
            if latency_ns is None and (final or len(arriving) >= LATENCY_FRAMES):
                stamps = np.array([a[0] for a in arriving], dtype=np.int64)
                latency_ns = int(np.median(np.diff(stamps))) if len(stamps) > 1 else 0
                summary.latency_s = latency_ns / 1e9

        try:
            writer = SessionWriter(
                self.output_path,
                robot,
                camera_frame=self.camera_frame,
                T_base_camera=self.T_base_camera,
                params=self.params,
                control_params=self.control_params,
                input_file=str(self.recording_path.expanduser().absolute()),
                metadata=self._static_metadata(),
                robot_meshes=self.robot_meshes,
                live=self.live,
            )
        except BaseException:
            self._frames.close()
            summary.complete = False
            summary.elapsed_s = time.perf_counter() - started
            raise
        self._writer = writer
        try:
            with writer:
                try:
                    for frame in self._frames:
                        stamp_ns, stamp = frame.stamp_ns, frame.stamp
                        problem = None
                        if last_frame_ns is not None and (stamp_ns <= last_frame_ns or stamp <= last_stamp):
                            problem = OUT_OF_ORDER, (
                                f"frame {frame.index}: stamp {stamp:.6f} s, not after the previous frame's "
                                f"{last_stamp:.6f} s")
                        else:
                            problem = defect(frame)
                        if problem is not None:
                            note_skip(skipped_here, first_here, problem[0], stamp_ns, problem[1])
                        else:
                            copy_through(writer, frame.log_time_ns)
                            tick = time.perf_counter()
                            result = self.pipeline.process(frame.depth, frame.q, stamp)
                            summary.processing_s += time.perf_counter() - tick
                            last_frame_ns, last_stamp = stamp_ns, stamp
                            arriving.append((stamp_ns, result))
                            known_q.append((stamp_ns, frame.q))
                            if result.counts.get("crop", 1) == 0:
                                summary.frames_outside_workspace += 1
                            estimate_latency(final=False)
                            if latency_ns is not None:
                                arrive(stamp_ns)  # every joint state up to this stamp is known
                        summary.frames_read = stats.frames_read
                        if progress is not None:  # the frames held back for their order are still to do
                            progress(stats.frames_read - getattr(self._frames, "held", 0), total)
                    estimate_latency(final=True)
                    arrive(math.inf)
                    copy_through(writer, None)
                    summary.frames_read = stats.frames_read
                    if progress is not None:
                        progress(stats.frames_read, max(total, stats.frames_read))
                    if summary.frames == 0:
                        raise RecordingError(self._nothing_processed(stats, skipped_here, first_here))
                except BaseException:
                    try:  # the frames processed so far still arrive: the frames done are kept
                        estimate_latency(final=True)
                        arrive(math.inf)
                    except Exception:  # noqa: BLE001 -- the first error is the one to report
                        pass
                    raise
                finally:
                    self._frames.close()
                    self._collect(stats, skipped_here, first_here)
                    if not writer.closed:
                        writer.update_metadata(self._final_metadata())
            summary.complete = writer.complete
        except BaseException:
            summary.complete = False
            raise
        finally:
            summary.elapsed_s = time.perf_counter() - started
        return summary

    # -- internals ----------------------------------------------------------------------------

    def _nothing_processed(self, stats, skipped_here: Mapping[str, int], first_here: Mapping[str, dict]) -> str:
        self._collect(stats, skipped_here, first_here)
        return nothing_processed(self.summary, self.recording_path)

    def _collect(self, stats, skipped_here: Mapping[str, int], first_here: Mapping[str, dict] | None = None) -> None:
        collect(self.summary, stats, skipped_here, first_here, recording_path=self.recording_path, params=self.params,
                control_params=self.control_params, camera_pose_source=self.camera_pose_source)

    def _static_metadata(self) -> dict[str, str]:
        t = self.summary.topics
        return {
            "rho": repr(self.params.rho),
            "max_state_age": repr(self.params.max_state_age),
            "joint_limit_tolerance": repr(self.joint_limit_tolerance),
            "reorder_window": repr(self.reorder_window),
            "depth_topic": t["depth"] or "",
            "camera_info_topic": t["camera_info"] or "",
            "joints_topic": t["joints"] or "",
            "intrinsics": json.dumps(
                {f.name: getattr(self.intrinsics, f.name) for f in dataclasses.fields(self.intrinsics)}
            ),
            "intrinsics_source": self.intrinsics_source,
            "T_base_camera": json.dumps(np.asarray(self.T_base_camera).tolist()),
            "camera_pose_source": self.camera_pose_source,
            "command_output": self.commands,
            "task": "hold (the end-effector point of the first frame)",
            "open_loop": "true",
        }

    def _final_metadata(self) -> dict[str, str]:
        return final_metadata(self.summary)


def filter_recording(
    recording: str | os.PathLike,
    output: str | os.PathLike | None = None,
    *,
    progress: Progress | None = None,
    **options: Any,
) -> SessionSummary:
    """``FilterSession(recording, output, **options).run(progress)``: a recording through the
    pipeline and the controller into an MCAP; returns the ``SessionSummary``."""
    return FilterSession(recording, output, **options).run(progress)
