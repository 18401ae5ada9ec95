"""Write a session's results to an MCAP file in Foxglove's schemas, atomically.

A ``SessionWriter`` turns the pipeline's ``FrameResult`` objects (and the controller's joint
velocity commands) into an MCAP file that Foxglove opens with no set-up: the obstacle cloud, the
robot's meshes posed by ``/tf``, the skeleton's envelopes, the nearest-distance segment and the
joint forces as arrows, plus JSON channels to plot. The topics and schemas are in
``mjca.io.schemas``, the Foxglove messages are made by ``mjca.io.foxglove``, the JSON messages
by ``mjca.io._messages``, the robot's glTF models by ``mjca.io.robot_models``; the file's
schemas and channels are registered by ``mjca.io._channels``; this module holds the file, its
writing and metadata.

Choices:
- **JSON** messages are ``json.dumps`` text (compact separators, ``allow_nan=False``).
- **Metadata**: one record named ``"mjca"``, written at close: ``mjca_version``, ``robot``,
  ``input``, ``base_frame``, ``camera_frame``, ``force_scale``, ``robot_meshes``, the pipeline
  parameters (``pipeline`` as TOML text and ``pipeline.<name>`` one by one, values as JSON),
  the controller parameters likewise (``control``), any extra ``metadata`` given, and
  ``complete`` ("true"/"false"), ``frames`` and ``commands`` (counts).
- **Compression in a thread**: the messages go to mcap's writer through
  ``mjca.io._writer_thread.BackgroundWriter``, which adds them and compresses the chunks in a
  thread of its own, in the order written (the same bytes as the plain writer's).
- **Atomic writing**: the file is written as ``.NAME.partial-XXXXXXXX`` in the output folder and
  renamed to the output name by ``close()``. On an exception inside ``with SessionWriter(...)``
  (KeyboardInterrupt included) or ``close(complete=False)``, the frames written so far are
  closed into a valid, indexed MCAP under the output name with ``complete = "false"``, and the
  exception goes on; an exception before any frame or command was written leaves no output (a
  file already there keeps its content). A process killed outright leaves the ``.partial``
  file behind. An output path that cannot be written is an ``OutputPathError`` before anything
  is written.
- **Live** (``live=``, a ``mjca.io.live.LiveServer``): every message written to the file is also
  logged on the server, on a channel of the same topic, schema and encoding, at the same log
  time (``mjca.io.live.LiveTee``); the session's own channels are advertised as the writer
  opens, before the first frame, and the writer waits there up to the server's ``wait_s`` for a
  client to subscribe. Unpaced, the messages go out in bursts, a frame's together as it is
  written (``mjca.io.live``'s "Bursts"). The file is written as without it.
"""

from __future__ import annotations

import dataclasses
import math
import os
import secrets
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import OutputPathError
from ._channels import ChannelRegistry
from ._messages import command_json, distance_message, dumps, flat_params, joint_forces_message, stamp_ns, time_json
from .foxglove import DANGER_DISTANCE, DEFAULT_FORCE_SCALE, WARNING_DISTANCE, FoxgloveScenes
from .robot_models import robot_models
from .schemas import DISTANCE_SCHEMA, JOINT_COMMAND_SCHEMA, JOINT_FORCES_SCHEMA, METADATA_NAME, TOPICS

__all__ = ["OutputPathError", "SessionWriter", "check_output_path"]


def check_output_path(path: str | os.PathLike) -> Path:
    """Check that ``path`` can become an output file; returns it as an absolute ``Path``.

    Raises ``OutputPathError`` (a ``ValueError``) naming the path when its folder does not
    exist, is not a folder, is not writable, or when the path is an existing folder.
    """
    path = Path(os.fspath(path)).expanduser().absolute()
    folder = path.parent
    if not folder.exists():
        raise OutputPathError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    if not folder.is_dir():
        raise OutputPathError(f"output {str(path)!r}: {str(folder)!r} is not a folder")
    if path.is_dir():
        raise OutputPathError(f"output {str(path)!r} is a folder, not a file name")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputPathError(f"output {str(path)!r}: folder {str(folder)!r} is not writable")
    return path


#: ``SessionWriter``'s chunk compressions (mcap's ``CompressionType`` of the same name)
COMPRESSIONS = ("zstd", "lz4")

# the stamps' and messages' names as the writer had them
_stamp_ns = stamp_ns
_time_json = time_json


def _scenes_setting(name: str, doc: str) -> property:
    """A ``SessionWriter`` attribute that is its ``FoxgloveScenes``' (read and set there)."""
    return property(lambda self: getattr(self.scenes, name), lambda self, value: setattr(self.scenes, name, value),
                    doc=doc)


class SessionWriter:
    """Writes one session's results to ``path`` as an MCAP file in Foxglove's schemas, atomically.

    Use it as a context manager::

        with SessionWriter("out.mcap", robot, T_base_camera=T, params=pipeline.params) as out:
            for depth, q, stamp in frames:
                result = pipeline.process(depth, q, stamp)
                out.write_frame(result, state=command.state)
                out.write_command(stamp, robot.joint_names, command.qd, command.state)

    The output appears under ``path`` only at ``close()``; until then it is
    ``.NAME.partial-XXXXXXXX`` beside it. See the module's docstring for the topics.

    Args:
        path: the output file (an existing one is replaced at close). Its folder must exist
            and be writable: ``OutputPathError`` (a ``ValueError``) otherwise, before anything
            is written.
        robot: the ``Robot`` of the frames.
        base_frame: the name of the base frame (default: the URDF root link).
        camera_frame: the name of the camera's optical frame.
        T_base_camera: (4, 4) the camera pose in the base frame, published on ``/tf`` with each
            frame; None publishes no camera transform.
        params: the ``PipelineParams`` used, for the metadata.
        control_params: the controller's parameters (a dataclass), for the metadata.
        input_file: the recording or scenario the session read, for the metadata.
        metadata: extra metadata key/values (strings).
        force_scale: arrow length per newton, m/N (> 0).
        robot_meshes: ``"visual"``, ``"collision"`` or ``"none"`` (see ``robot_models``).
        danger_distance, warning_distance: the nearest-distance line's colour thresholds, m.
        live: a ``LiveServer`` (``mjca.io.live``) that serves everything written, as it is
            written; None: the file only.
        compression: the chunks' compression, ``"zstd"`` (the smaller file) or ``"lz4"``
            (about 2.4x less CPU for a file about 1.6x larger: ``mjca simulate``'s scratch
            recordings); every MCAP reader, mjca's included, reads both.
    """

    base_frame = _scenes_setting("base_frame", "The base frame's name (geometry is in it).")
    camera_frame = _scenes_setting("camera_frame", "The camera's optical frame's name.")
    T_base_camera = _scenes_setting("T_base_camera", "(4, 4) the camera pose published on /tf, or None.")
    force_scale = _scenes_setting("force_scale", "Arrow length per newton, m/N.")
    danger_distance = _scenes_setting("danger_distance", "Below it the nearest-distance line is red, m.")
    warning_distance = _scenes_setting("warning_distance", "Below it the nearest-distance line is amber, m.")

    def __init__(
        self,
        path: str | os.PathLike,
        robot,
        *,
        base_frame: str | None = None,
        camera_frame: str = "camera",
        T_base_camera: np.ndarray | None = None,
        params=None,
        control_params=None,
        input_file: str | os.PathLike | None = None,
        metadata: Mapping[str, str] | None = None,
        force_scale: float = DEFAULT_FORCE_SCALE,
        robot_meshes: str = "visual",
        danger_distance: float = DANGER_DISTANCE,
        warning_distance: float = WARNING_DISTANCE,
        live=None,
        compression: str = "zstd",
    ):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        self.path = check_output_path(path)
        for name, value in (("force_scale", force_scale), ("danger_distance", danger_distance),
                            ("warning_distance", warning_distance)):
            number = not isinstance(value, bool) and isinstance(value, (int, float))
            if not (number and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if danger_distance > warning_distance:
            raise ValueError(
                f"danger_distance ({danger_distance}) must be <= warning_distance ({warning_distance})"
            )
        if T_base_camera is not None:
            from ..transforms import check_transform

            T_base_camera = check_transform(T_base_camera, "T_base_camera")
        extra = dict(metadata or {})
        for key, value in extra.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata must map strings to strings, got {key!r}: {value!r}")
        for name, obj in (("params", params), ("control_params", control_params)):
            if obj is not None and not dataclasses.is_dataclass(obj):
                raise ValueError(f"{name} must be a dataclass instance, got {type(obj).__name__}")

        self.robot = robot
        self.models = robot_models(robot, robot_meshes)
        #: the Foxglove messages; the writer's base_frame, camera_frame, T_base_camera,
        #: force_scale, danger_distance and warning_distance are its settings
        self.scenes = FoxgloveScenes(
            robot, base_frame=base_frame or robot.urdf.base_link, camera_frame=str(camera_frame),
            T_base_camera=T_base_camera, models=self.models, force_scale=float(force_scale),
            danger_distance=float(danger_distance), warning_distance=float(warning_distance),
        )

        from .. import __version__

        self._metadata: dict[str, str] = {
            "mjca_version": __version__,
            "robot": robot.name,
            "urdf": str(robot.config.urdf_path),
            "input": "" if input_file is None else os.fspath(input_file),
            "base_frame": self.base_frame,
            "camera_frame": self.camera_frame,
            "force_scale": repr(self.force_scale),
            "robot_meshes": self._mesh_summary(robot_meshes),
        }
        if params is not None:
            self._metadata.update(flat_params("pipeline", params))
        if control_params is not None:
            self._metadata.update(flat_params("control", control_params))
        self._metadata.update(extra)

        self.frames_written = 0
        self.commands_written = 0
        self.complete: bool | None = None  # set by close()
        self._robot_sent = False
        self._closed = False
        self._raw_channels: dict[str, tuple] = {}  # topic -> (schema data, names, channel) of write_raw_message

        from mcap.writer import CompressionType, Writer

        from ._writer_thread import BackgroundWriter

        self._live = live
        self._temp, self._file = self._open_temp()
        self._writer = None
        try:
            # the chunks' compression in a thread of its own, beside the caller (same bytes)
            self._writer = BackgroundWriter(Writer(self._file, compression=CompressionType[compression.upper()]))
            self._writer.start(profile="", library=f"mjca {__version__}")
            if live is not None:
                self._serve_live(live)
            #: the file's schemas and channels (registered through the tee where live)
            self._registry = ChannelRegistry(self._writer)
        except BaseException:
            self._discard()
            raise

    # -- context manager -------------------------------------------------------------------

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._closed:
            return False
        if exc_type is None:
            self.close(complete=True)
            return False
        if self.frames_written == 0 and self.commands_written == 0:
            # nothing worth keeping: an existing file of the output's name stays as it was
            self._closed = True
            self.complete = False
            self._discard()
            return False
        try:
            self.close(complete=False)
        except Exception as close_error:  # keep the original exception; say what else failed
            if hasattr(exc, "add_note"):
                exc.add_note(f"mjca: the partial output could not be saved: {close_error!r}")
        return False

    @property
    def closed(self) -> bool:
        return self._closed

    # -- frames ----------------------------------------------------------------------------

    def update_metadata(self, values: Mapping[str, str]) -> None:
        """Add or replace metadata key/values (strings) of the record written at ``close()``,
        e.g. counts known only at the end. ``complete``, ``frames`` and ``commands`` are the
        writer's own and cannot be set."""
        self._check_open()
        for key, value in dict(values).items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata must map strings to strings, got {key!r}: {value!r}")
            if key in ("complete", "frames", "commands"):
                raise ValueError(f"metadata key {key!r} is set by the writer at close")
        self._metadata.update(values)

    def write_frame(self, result, state: str | None = None, approach=None, command=None) -> None:
        """Write one ``FrameResult`` (and the controller's state at its stamp, if any; and
        the controller's ``ApproachEstimate`` of the frame, if any: SPEC 10.4's approach
        speeds and predicted distance in ``/mjca/distance``; and the ``Command`` of the
        frame's first control step, if any: SPEC 10.6's S_p and speed scale there).

        Writes ``/tf``, ``/mjca/obstacles``, ``/mjca/skeleton``, ``/mjca/forces``,
        ``/mjca/distance`` and ``/mjca/joint_forces`` at the result's stamp, plus
        ``/mjca/robot`` before the first frame.
        """
        self._check_open()
        if state is not None and not isinstance(state, str):
            raise ValueError(f"state must be a string or None, got {state!r}")
        ns = _stamp_ns(result.stamp, "result.stamp")
        # Serialise everything first, then write in one short loop: an interrupt rarely lands
        # in the middle of a frame.
        scenes = self.scenes
        batch: list[tuple[int, bytes]] = []
        if not self._robot_sent and self.models:
            batch.append((self._proto_channel(TOPICS["robot"], scenes.scene_class), scenes.robot_scene(ns)))
        batch.append((self._proto_channel(TOPICS["tf"], scenes.tf_class), scenes.transforms(result.q, ns)))
        batch.append((self._proto_channel(TOPICS["obstacles"], scenes.cloud_class), scenes.cloud(result.obstacles, ns)))
        batch.append((self._proto_channel(TOPICS["skeleton"], scenes.scene_class), scenes.skeleton(result, ns)))
        batch.append((self._proto_channel(TOPICS["forces"], scenes.scene_class), scenes.arrows(result, ns)))
        batch.append((self._json_channel(TOPICS["distance"], "mjca.Distance", DISTANCE_SCHEMA),
                      self._distance_json(result, state, ns, approach, command)))
        batch.append((self._json_channel(TOPICS["joint_forces"], "mjca.JointForces", JOINT_FORCES_SCHEMA),
                      self._joint_forces_json(result, ns)))
        add = self._writer.add_message
        for channel, data in batch:
            add(channel, ns, data, ns)
        if self._live is not None:  # the frame's messages (and those held since the last) go out now
            self._live.flush()
        self._robot_sent = True
        self.frames_written += 1

    def write_command(self, stamp: float, names: Sequence[str], qd, state: str | None = None) -> None:
        """Write a joint velocity command (``/mjca/joint_command``): ``qd`` (n,) rad/s for ``names``."""
        self._check_open()
        ns = _stamp_ns(stamp)
        names = [str(n) for n in names]
        qd = np.asarray(qd, dtype=np.float64)
        if qd.shape != (len(names),):
            raise ValueError(f"qd must have one value per joint name ({len(names)}), got shape {qd.shape}")
        if not np.isfinite(qd).all():
            raise ValueError(f"qd must be finite, got {qd.tolist()}")
        if state is not None and not isinstance(state, str):
            raise ValueError(f"state must be a string or None, got {state!r}")
        channel = self._json_channel(TOPICS["joint_command"], "mjca.JointCommand", JOINT_COMMAND_SCHEMA)
        self._writer.add_message(channel, ns, self._command_json(ns, names, qd, state), ns)
        self.commands_written += 1

    def write_json(self, topic: str, schema_name: str, schema: Mapping[str, Any], message: Mapping[str, Any],
                   stamp: float) -> None:
        """Write ``message`` as JSON on ``topic`` (schema encoding jsonschema) at ``stamp`` s."""
        self._check_open()
        ns = _stamp_ns(stamp)
        channel = self._json_channel(topic, schema_name, schema)
        self._writer.add_message(channel_id=channel, log_time=ns, data=self._dumps(message), publish_time=ns)

    def write_proto(self, topic: str, message, stamp: float) -> None:
        """Write a protobuf message (e.g. a ``foxglove.SceneUpdate``) on ``topic`` at ``stamp`` s."""
        self._check_open()
        ns = _stamp_ns(stamp)
        channel = self._proto_channel(topic, type(message))
        self._writer.add_message(channel_id=channel, log_time=ns, data=message.SerializeToString(), publish_time=ns)

    def write_raw(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Copy a message through unchanged (e.g. a recording's ground truth).

        The topic's schema and channel (with ``channel_metadata``) are registered on first use;
        a topic already written with another schema or encoding is a ``ValueError``. ``data``
        may also be a callable that returns the bytes (or None: no message), called when the
        message's turn to be written comes, in the writer's thread: a message still being made
        keeps its place in the file (see ``mjca.io._writer_thread``).
        """
        self._check_open()
        for name, value in (("log_time_ns", log_time_ns), ("publish_time_ns", publish_time_ns)):
            if value is None or (type(value) is int and value >= 0):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        channel = self._channel(
            topic, schema_name, schema_encoding, bytes(schema_data), message_encoding, channel_metadata
        )
        self._writer.add_message(
            channel,
            int(log_time_ns),
            data if callable(data) else bytes(data),
            int(log_time_ns if publish_time_ns is None else publish_time_ns),
            int(sequence),
        )

    def write_raw_message(self, message) -> None:
        """``write_raw`` of a recorded message: any object with ``topic``, ``schema_name``,
        ``schema_encoding``, ``schema_data``, ``message_encoding``, ``data``, ``log_time`` and
        ``publish_time`` (ns), and optionally ``channel_metadata`` (as ``mjca.io.RawMessage``)."""
        # Hot path (a recording's messages copied through): a topic's later messages with the very
        # schema object and names of its first go straight to the channel write_raw registered.
        topic = message.topic
        known = self._raw_channels.get(topic)
        if known is not None and not self._closed:
            schema_data, schema_name, schema_encoding, message_encoding, channel = known
            log_time, publish_time = message.log_time, message.publish_time
            if (
                message.schema_data is schema_data
                and message.schema_name == schema_name
                and message.schema_encoding == schema_encoding
                and message.message_encoding == message_encoding
                and type(log_time) is int
                and log_time >= 0
                and type(publish_time) is int
                and publish_time >= 0
            ):
                data = message.data
                self._writer.add_message(channel, log_time, data if type(data) is bytes else bytes(data), publish_time, 0)
                return
        self.write_raw(
            topic,
            message.schema_name,
            message.schema_encoding,
            message.schema_data,
            message.message_encoding,
            message.data,
            message.log_time,
            message.publish_time,
            channel_metadata=getattr(message, "channel_metadata", None),
        )
        if known is None:
            self._raw_channels[topic] = (
                message.schema_data,
                message.schema_name,
                message.schema_encoding,
                message.message_encoding,
                self._registry.channels[topic][0],
            )

    def close(self, complete: bool = True) -> Path:
        """Finish the file (index, summary, metadata) and rename it to the output path.

        ``complete=False`` marks a session cut short (metadata ``complete = "false"``); the file
        is kept all the same. Closing twice does nothing. Returns the output path.
        """
        if self._closed:
            return self.path
        self._closed = True
        self.complete = bool(complete)
        try:
            metadata = dict(self._metadata)
            metadata.update(
                complete="true" if complete else "false",
                frames=str(self.frames_written),
                commands=str(self.commands_written),
            )
            self._writer.add_metadata(METADATA_NAME, metadata)
            self._writer.finish()
            self._writer.stop()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._temp, self.path)
        except BaseException:
            self._discard()
            raise
        return self.path

    # -- messages (public so that a live viewer can reuse them) ----------------------------

    def distance_message(self, result, state: str | None = None, approach=None, command=None) -> dict[str, Any]:
        """The ``/mjca/distance`` JSON message (DISTANCE_SCHEMA) of a ``FrameResult`` (and
        of its ``mjca.control.ApproachEstimate``, None: the approach fields are null; and of
        the ``mjca.control.Command`` of its first step, None: S_p and the speed scale null)."""
        return distance_message(self.robot, self.base_frame, result, state, approach, command)

    def joint_forces_message(self, result) -> dict[str, Any]:
        """The ``/mjca/joint_forces`` JSON message (JOINT_FORCES_SCHEMA) of a ``FrameResult``."""
        return joint_forces_message(self.robot, self.base_frame, result)

    # -- internals -------------------------------------------------------------------------

    def _serve_live(self, live) -> None:
        """Write through a ``LiveTee`` to ``live`` (its channels advertised, a client waited for)."""
        from .live import tee_writer

        self._writer = tee_writer(self, self._writer, live)

    def _mesh_summary(self, source: str) -> str:
        if source == "none" or not self.models:
            return "none"
        fallback = [f"{m.link} ({m.note})" for m in self.models.values() if m.source != source]
        text = f"{source}, binary glTF"
        return text + ("; collision geometry for " + ", ".join(fallback) if fallback else "")

    def _open_temp(self):
        for _ in range(100):
            temp = self.path.with_name(f".{self.path.name}.partial-{secrets.token_hex(4)}")
            try:
                return temp, open(temp, "xb")
            except FileExistsError:
                continue
            except OSError as exc:
                raise OutputPathError(f"output {str(self.path)!r}: cannot write in its folder: {exc}") from exc
        raise OutputPathError(f"output {str(self.path)!r}: no free temporary name beside it")

    def _discard(self) -> None:
        if self._writer is not None:
            self._writer.stop()
        try:
            self._file.close()
        except Exception:
            pass
        try:
            os.unlink(self._temp)
        except OSError:
            pass

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"SessionWriter for {str(self.path)!r} is closed")

    _dumps = staticmethod(dumps)

    # The JSON text of the per-frame and per-step messages (benchmarks/json_text.py times a
    # hand-built form of the same text against these).

    def _distance_json(self, result, state: str | None, ns: int, approach=None, command=None) -> bytes:
        return self._dumps(self.distance_message(result, state, approach, command))

    def _joint_forces_json(self, result, ns: int) -> bytes:
        return self._dumps(self.joint_forces_message(result))

    def _command_json(self, ns: int, names: list[str], qd: np.ndarray, state: str | None) -> bytes:
        return command_json(ns, names, qd, state)

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str, channel_metadata: Mapping[str, str] | None = None) -> int:
        return self._registry.channel(topic, schema_name, schema_encoding, schema_data, message_encoding,
                                      channel_metadata)

    def _proto_channel(self, topic: str, cls) -> int:
        return self._registry.proto_channel(topic, cls)

    def _json_channel(self, topic: str, name: str, schema: Mapping[str, Any]) -> int:
        return self._registry.json_channel(topic, name, schema)
