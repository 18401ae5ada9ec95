"""A session served live to Foxglove as it is made: a Foxglove WebSocket server (``foxglove-sdk``)
with the very channels, schemas, encodings and log times of the output file.

- ``LiveServer``: the server (``start``, ``port``, ``url``, ``close``; a context manager). Give
  it to a ``SessionWriter`` (``live=``), ``FilterSession`` or ``simulate`` and everything they
  write to the file is also logged on it (``LiveTee``); ``channel`` and ``log`` publish
  anything else.
- ``replay_live``: a file's messages played back on a server at their own rate.
- ``parse_address``: ``"HOST:PORT"`` -> (host, port).

Choices:
- **Own context**: each server has its own ``foxglove.Context``, so that nothing is global: two
  servers (or a server and the SDK's default one of another library) never share channels.
- **Protocol**: the SDK's Foxglove WebSocket protocol (JSON ``serverInfo``, ``advertise``,
  ``subscribe``; binary message data: opcode 0x01, subscription id u32 LE, log time u64 LE ns,
  the payload). foxglove-sdk 0.30 negotiates the subprotocol ``foxglove.sdk.v1``, the same
  messages as ``foxglove.websocket.v1`` under a new name (the Foxglove app offers both).
- **Pacing** (``speed`` > 0): a message of log time t goes out no earlier than the wall time of
  the first message plus (t - t_first) / speed; pacing only ever waits: a session slower than
  that (a simulation is) goes out as it is made. 0: unpaced.
- **Waiting for a viewer** (``wait_s`` > 0): a writer advertises its fixed channels as it opens,
  then waits up to ``wait_s`` for a client to subscribe before its first message, so that a
  viewer (or a test) misses nothing; 0 starts at once. A client subscribes channel by channel
  (the Foxglove app as its panels ask), so the wait ends once no subscription came for
  ``SETTLE_S`` (at most ``SETTLE_MAX_S`` after the first).
- **Latched topics** (``LATCHED``): ``/mjca/robot`` (the robot's models, sent once with the first
  frame) and ``/tf_static`` are sent again when a client subscribes to them later, so that a
  viewer connecting mid-session still sees the robot.
- **Bursts** (unpaced): a message costs the SDK little to frame and queue, but one logged alone
  wakes the server's sending thread, which writes it to the socket by itself: 88 us of that
  thread's CPU a message with a client (``benchmarks/live.py``; 41 us in bursts), in a session
  that makes a message every few hundred us (a command per control step). So a ``LiveTee`` of an unpaced server holds its
  messages (``LiveServer.log_later``) and logs them in bursts (``flush``): a frame's messages
  with those held since the previous frame, as the ``SessionWriter`` writes the frame, or
  ``BATCH_MESSAGES`` messages, or what is held when a message comes after the oldest waited
  ``BATCH_S``, and what is left at the writer's end: the sending thread wakes once a burst. The
  client gets the very same messages, in the same order, at the same log times, a little later
  (at most until the frame after them is written). A paced server logs each message at once (it
  waits for most of them anyway). ``log`` itself never holds a message back.
- **The end**: ``close`` gives a subscribed client up to ``DRAIN_S`` for the messages still
  queued for it, then stops the server (the SDK drops what is still queued). A server is closed
  by its ``with`` block or ``close``, also on an interrupt.
"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from ..errors import InputError
from .schemas import SIM_TOPICS, TOPICS

__all__ = [
    "BATCH_MESSAGES",
    "BATCH_S",
    "DEFAULT_ADDRESS",
    "DRAIN_S",
    "LATCHED",
    "LiveServer",
    "LiveTee",
    "Pacer",
    "parse_address",
    "replay_live",
]

#: Where ``--live`` serves when given without a value (the Foxglove app's default connection).
DEFAULT_ADDRESS = "127.0.0.1:8765"
#: At close, s a subscribed client gets for the messages still queued for it.
DRAIN_S = 0.25
#: Waiting for a client: once it subscribed, s without another subscription that end the wait ...
SETTLE_S = 0.25
#: ... and the most s the wait goes on after its first subscription.
SETTLE_MAX_S = 2.0
#: An unpaced tee's bursts: at most this many messages held back ...
BATCH_MESSAGES = 128
#: ... and for at most this many s (wall time since the oldest was held).
BATCH_S = 0.05
#: Topics sent once that a client subscribing later gets again (their last message).
LATCHED = frozenset({TOPICS["robot"], SIM_TOPICS["tf_static"]})


def parse_address(text: str, what: str = "--live") -> tuple[str, int]:
    """``"HOST:PORT"`` (``"[::1]:PORT"`` for IPv6) -> (host, port); port 0 picks a free one.

    Raises ``InputError`` naming ``what`` and the text when it is not HOST:PORT with a port in
    0..65535.
    """
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise InputError(f"{what}: {text!r} is not HOST:PORT (e.g. {DEFAULT_ADDRESS}; port 0 picks a free one)")
    return host, int(port)


class Pacer:
    """Holds messages back to ``speed`` times their log-time rate (``speed`` 0: never waits).

    ``clock`` (s, monotonic) and ``sleep`` are ``time.monotonic`` and ``time.sleep`` unless given.
    """

    def __init__(self, speed: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not math.isfinite(speed) or speed < 0:
            raise InputError(f"speed must be a finite number >= 0 (0: unpaced), got {speed!r}")
        self.speed = float(speed)
        self._clock, self._sleep = clock, sleep
        self._first: tuple[int, float] | None = None  # (log time ns, wall s) of the first message

    def wait(self, log_time_ns: int) -> float:
        """Wait until the message of ``log_time_ns`` is due; returns the s waited."""
        if self.speed <= 0.0:
            return 0.0
        if self._first is None:
            self._first = (int(log_time_ns), self._clock())
            return 0.0
        t0, wall0 = self._first
        delay = wall0 + (log_time_ns - t0) / (1e9 * self.speed) - self._clock()
        if delay <= 0.0:
            return 0.0
        self._sleep(delay)
        return delay


class _Listener:
    """The server's callbacks (on the SDK's own thread): counts subscriptions."""

    def __init__(self, server: "LiveServer"):
        self._server = server

    def on_subscribe(self, client, channel) -> None:
        self._server._subscribed(channel.id, +1)

    def on_unsubscribe(self, client, channel) -> None:
        self._server._subscribed(channel.id, -1)


class LiveServer:
    """A Foxglove WebSocket server for one session (or several, one after the other).

    Args:
        host, port: where to listen; port 0 picks a free one (``port`` then says which).
        speed: pacing, times real time (1: real time; 0: unpaced), see ``Pacer``.
        wait_s: s a writer waits before its first message for a client to subscribe (0: none).
        name: the server's name, shown by Foxglove.
        check: called about 20 times a second while waiting (``wait_for_client``): it may raise
            to stop the wait (e.g. the command line's Ctrl-C request).

    Raises ``InputError`` when the address cannot be bound (in use, not an address here).

    Example::

        with LiveServer("127.0.0.1", 8765, speed=1.0) as live, \\
                SessionWriter("out.mcap", robot, live=live) as out:
            for depth, q, stamp in frames:
                out.write_frame(pipeline.process(depth, q, stamp))
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, speed: float = 0.0, wait_s: float = 0.0,
                 name: str = "mjca", check: Callable[[], None] | None = None):
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise InputError(f"port must be an integer in 0..65535, got {port!r}")
        if isinstance(wait_s, bool) or not isinstance(wait_s, (int, float)) or not (
            math.isfinite(wait_s) and wait_s >= 0
        ):
            raise InputError(f"wait_s must be a finite number of seconds >= 0, got {wait_s!r}")
        self.check = check
        self.pacer = Pacer(speed, sleep=self._sleep)
        self.wait_s = float(wait_s)
        import foxglove

        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._lock = threading.Lock()
        self._subscriptions: dict[int, int] = {}  # live channel id -> subscribers
        self._any_subscriber = threading.Event()
        self._last_subscribe = 0.0  # time.monotonic() of the last subscription
        self._channels: dict[str, tuple[tuple, Any]] = {}  # topic -> (key, foxglove.Channel)
        self._latched: dict[int, tuple[Any, bytes, int]] = {}  # channel id -> (channel, data, log time)
        self._resend: set[int] = set()  # latched channel ids subscribed since their last send
        self._latched_objects: dict[int, int] = {}  # id() of a latched channel object -> its channel id
        self._pending: list[tuple[Any, bytes, int]] = []  # (channel, data, log time) held by log_later
        self._pending_since = 0.0  # time.monotonic() when the oldest of them was held
        self._flush_lock = threading.Lock()
        self.messages = 0  # messages logged
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._context, server_listener=_Listener(self),
            )
        except Exception as exc:  # the SDK's error for an address that cannot be bound
            raise InputError(f"live server: cannot listen on {host}:{port}: {exc}") from None
        self.host = host
        #: the port listened on (the one picked for port 0)
        self.port = int(self._server.port)
        self._closed = False

    # -- the server -----------------------------------------------------------------------

    @property
    def url(self) -> str:
        """``ws://HOST:PORT``, what Foxglove's "Open connection" > "Foxglove WebSocket" takes."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def subscribers(self) -> int:
        """Subscriptions now (summed over channels and clients)."""
        with self._lock:
            return sum(self._subscriptions.values())

    def __enter__(self) -> "LiveServer":
        return self

    def __exit__(self, *exc_info) -> bool:
        self.close()
        return False

    def close(self, drain_s: float = DRAIN_S) -> None:
        """Stop the server (a subscribed client first gets up to ``drain_s`` s for what is
        queued for it). Closing twice does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
            if drain_s > 0 and self.subscribers:
                time.sleep(drain_s)
        finally:
            self._server.stop()

    def wait_for_client(self, timeout: float | None = None) -> bool:
        """Wait up to ``timeout`` s (default ``wait_s``) until a client subscribes to a channel
        (and its other subscriptions settle, see ``SETTLE_S``); True if one has. 0 waits not."""
        timeout = self.wait_s if timeout is None else float(timeout)
        if timeout <= 0:
            return self._any_subscriber.is_set()
        deadline = time.monotonic() + timeout
        while not self._any_subscriber.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._any_subscriber.wait(min(left, 0.05))
            if self.check is not None:
                self.check()
        settled = time.monotonic() + SETTLE_MAX_S
        while (now := time.monotonic()) < settled and now - self._last_subscribe < SETTLE_S:
            time.sleep(0.02)
            if self.check is not None:
                self.check()
        return True

    def _sleep(self, seconds: float) -> None:
        """``time.sleep``, in slices of at most 0.05 s with ``check`` between them."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(left, 0.05))
            if self.check is not None:
                self.check()

    def _subscribed(self, channel_id: int, change: int) -> None:  # the SDK's thread
        with self._lock:
            count = self._subscriptions.get(channel_id, 0) + change
            self._subscriptions[channel_id] = max(0, count)
            if change > 0:
                self._last_subscribe = time.monotonic()
                if channel_id in self._latched:
                    self._resend.add(channel_id)
                self._any_subscriber.set()

    # -- channels and messages ------------------------------------------------------------

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                message_encoding: str, metadata: Mapping[str, str] | None = None):
        """The server's channel of ``topic`` (made and advertised on first use). A topic asked
        again with another schema or encoding gets a new channel in place of the old one."""
        key = (schema_name, schema_encoding, bytes(schema_data), message_encoding)
        known = self._channels.get(topic)
        if known is not None:
            if known[0] == key:
                return known[1]
            known[1].close()
        fg = self._foxglove
        # the SDK takes no schema only for JSON; a schemaless channel of another encoding gets
        # an empty one (as MCAP's schema id 0 is)
        schemaless = not (schema_name or schema_encoding or schema_data) and message_encoding == "json"
        schema = None if schemaless else fg.Schema(name=schema_name, encoding=schema_encoding, data=bytes(schema_data))
        channel = fg.Channel(
            topic, schema=schema, message_encoding=message_encoding, context=self._context,
            metadata={str(k): str(v) for k, v in (metadata or {}).items()},
        )
        self._channels[topic] = (key, channel)
        if topic in LATCHED:
            self._latched[channel.id()] = (channel, b"", -1)
            self._latched_objects[id(channel)] = channel.id()
        return channel

    def log(self, channel, data: bytes, log_time_ns: int) -> None:
        """Log ``data`` (bytes) on a ``channel`` of this server at ``log_time_ns``, paced (after
        the messages ``log_later`` still holds)."""
        if self._pending:
            self.flush()
        if self._resend:
            self._send_latched()
        self.pacer.wait(log_time_ns)
        # the SDK's channel under its Python wrapper, which checks the message's type again
        channel.base.log(data, log_time_ns)
        self.messages += 1
        cid = self._latched_objects.get(id(channel))
        if cid is not None:
            self._latched[cid] = (channel, data, log_time_ns)

    def log_later(self, channel, data: bytes, log_time_ns: int) -> None:
        """``log``, in a burst with the messages before and after it (see the module's
        "Bursts"): held until ``BATCH_MESSAGES`` are, or until a message comes when the oldest
        has waited ``BATCH_S``, or ``flush``. A paced server logs it at once. Any thread may
        call it."""
        if self.pacer.speed > 0.0:
            self.log(channel, data, log_time_ns)
            return
        with self._flush_lock:  # the file writer's thread holds its deferred messages here too
            pending = self._pending
            if not pending:
                self._pending_since = time.monotonic()
            pending.append((channel, data, log_time_ns))
            due = len(pending) >= BATCH_MESSAGES or time.monotonic() - self._pending_since >= BATCH_S
        if due:
            self.flush()

    def flush(self) -> None:
        """Log the messages ``log_later`` holds, now, in the order they came."""
        with self._flush_lock:
            batch, self._pending = self._pending, []
            if not batch:
                return
            if self._resend:
                self._send_latched()
            latched = self._latched_objects
            for channel, data, log_time_ns in batch:
                channel.base.log(data, log_time_ns)
                if latched:
                    cid = latched.get(id(channel))
                    if cid is not None:
                        self._latched[cid] = (channel, data, log_time_ns)
            self.messages += len(batch)

    def _send_latched(self) -> None:
        with self._lock:
            ids, self._resend = self._resend, set()
        for cid in ids:
            channel, data, log_time = self._latched[cid]
            if log_time >= 0:
                channel.base.log(data, log_time)


class LiveTee:
    """An ``mcap.writer.Writer`` that also logs every message on a ``LiveServer``: what a
    ``SessionWriter`` given ``live=`` writes through (its file is written as without it). The
    messages go out in bursts (``LiveServer.log_later``); ``finish`` sends the last.

    ``advertise``: (topic, schema name, schema encoding, schema data, message encoding) of
    channels to advertise now, before the file registers them.
    """

    def __init__(self, writer, live: LiveServer, advertise: Iterable[tuple[str, str, str, bytes, str]] = ()):
        self._writer = writer
        self.live = live
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._live_channels: dict[int, Any] = {}  # file channel id -> the server's channel
        for topic, name, schema_encoding, data, message_encoding in advertise:
            live.channel(topic, name, schema_encoding, data, message_encoding)

    def start(self, *args, **kwargs):
        return self._writer.start(*args, **kwargs)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = self._writer.register_schema(name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = (name, encoding, bytes(data))
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: Mapping[str, str] | None = None) -> int:
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=schema_id, metadata=metadata or {}
        )
        name, encoding, data = self._schemas.get(schema_id, ("", "", b""))
        self._live_channels[channel_id] = self.live.channel(topic, name, encoding, data, message_encoding, metadata)
        return channel_id

    def add_message(self, channel_id: int, log_time: int, data, publish_time: int, sequence: int = 0) -> None:
        channel = self._live_channels[channel_id]
        if callable(data):  # a message the background writer makes later (the simulator's depth image)
            made = data

            def data():
                payload = made()
                if payload is not None:
                    self.live.log_later(channel, payload, log_time)
                return payload

            self._writer.add_message(channel_id, log_time, data, publish_time, sequence)
            return
        self._writer.add_message(channel_id, log_time, data, publish_time, sequence)
        self.live.log_later(channel, data, log_time)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def finish(self) -> None:
        """Finish the file (its thread makes its last messages), then send what is held."""
        try:
            self._writer.finish()
        finally:
            self.live.flush()

    def stop(self) -> None:
        """Stop the file writer's thread, where it has one (``BackgroundWriter``), and send
        what is held."""
        stop = getattr(self._writer, "stop", None)
        try:
            if stop is not None:
                stop()
        finally:
            self.live.flush()


def tee_writer(session_writer, writer, live: LiveServer) -> LiveTee:
    """The ``LiveTee`` of a ``SessionWriter`` over its MCAP ``writer``: the session's own
    channels (``/mjca/...``) advertised now, before the first frame, then a wait up to the
    server's ``wait_s`` for a client to subscribe."""
    from ._channels import json_schema_data, proto_schema_data
    from .schemas import DISTANCE_SCHEMA, JOINT_COMMAND_SCHEMA, JOINT_FORCES_SCHEMA

    scenes = session_writer.scenes
    proto = [(TOPICS["tf"], scenes.tf_class), (TOPICS["obstacles"], scenes.cloud_class),
             (TOPICS["skeleton"], scenes.scene_class), (TOPICS["forces"], scenes.scene_class)]
    if session_writer.models:
        proto.insert(0, (TOPICS["robot"], scenes.scene_class))
    json_channels = [(TOPICS["distance"], "mjca.Distance", DISTANCE_SCHEMA),
                     (TOPICS["joint_forces"], "mjca.JointForces", JOINT_FORCES_SCHEMA),
                     (TOPICS["joint_command"], "mjca.JointCommand", JOINT_COMMAND_SCHEMA)]
    advertise = [(topic, cls.DESCRIPTOR.full_name, "protobuf", proto_schema_data(cls), "protobuf")
                 for topic, cls in proto]
    advertise += [(topic, name, "jsonschema", json_schema_data(schema), "json")
                  for topic, name, schema in json_channels]
    tee = LiveTee(writer, live, advertise)
    live.wait_for_client()
    return tee


def replay_live(path: str | os.PathLike, live: LiveServer, *, progress: Callable[[int, int], None] | None = None,
                warn: Callable[[str], None] | None = None) -> int:
    """Play every message of the MCAP file ``path`` on ``live`` in log-time order, at the
    server's ``speed``; returns the number of messages played.

    Waits up to ``live.wait_s`` for a client first (its channels advertised). ``progress(done,
    total)`` is called about every 100 messages; ``warn`` gets a line per problem of a damaged
    or truncated file (its readable part is played). A file that is not an MCAP file is an
    ``InputError`` (``RecordingError``) naming it.
    """
    from ._source import McapFile, ReadLog

    file = McapFile(Path(os.fspath(path)))
    for topic, channel in file.topic_channels.items():
        if file.counts.get(topic):
            live.channel(topic, channel.schema_name, channel.schema_encoding, channel.schema_data,
                         channel.message_encoding, channel.metadata)
    total = file.message_count
    live.wait_for_client()
    log = ReadLog()
    done = 0
    targets: dict[int, Any] = {}  # id of the file's channel -> the server's
    for channel, message in file.messages(None, log):
        target = targets.get(id(channel))
        if target is None:
            target = targets[id(channel)] = live.channel(
                channel.topic, channel.schema_name, channel.schema_encoding, channel.schema_data,
                channel.message_encoding, channel.metadata)
        live.log_later(target, message.data, message.log_time)
        done += 1
        if progress is not None and done % 100 == 0:
            progress(done, total)
    live.flush()
    log.finish()
    if warn is not None:
        for line in [*file.problems, *log.problems]:
            warn(line)
    if progress is not None:
        progress(done, max(done, total))
    return done
