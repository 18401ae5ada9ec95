"""The MCAP files under a recording: finding them, indexing them, streaming their messages.

A recording is one ``.mcap`` file or a rosbag2 folder (``metadata.yaml`` + its ``.mcap``
files). Every file is opened read-only, once per pass, and closed when the pass ends.

An intact, indexed file (a summary with chunk indexes and statistics) is read chunk by chunk
from its chunk index in log-time order; any other file (truncated, no summary, not chunked) is
read front to back, and its messages pass a small reorder buffer (at most ``REORDER_MAX``
messages or ``REORDER_WINDOW_NS`` of log time) so that they still come in log-time order; a
message that the buffer could not put in order is counted (``ReadLog.disorder``). Memory stays
bounded either way.

Damage (``mjca.io._chunks``): every chunk's CRC is checked where the file has one; a chunk that
does not read is skipped, with a line in ``ReadLog.problems`` naming the file, its offset and
the messages lost per topic (from the chunk's message index), and reading goes on with the next
chunk (the chunk index's, or in an unindexed file the next chunk record found).
"""

from __future__ import annotations

import heapq
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

from mcap.reader import SeekingReader
from mcap.records import Channel as McapChannel
from mcap.records import Message, Schema

from ._chunks import RECORD_SIZE_LIMIT, ChunkDamaged, Damage, index_counts, indexed_messages, load_chunk, stream_records

from .errors import RecordingError

MCAP_MAGIC = b"\x89MCAP0\r\n"
REORDER_MAX = 64
REORDER_WINDOW_NS = 1_000_000_000
_RECORD_SIZE_LIMIT = RECORD_SIZE_LIMIT


class BadMessage(Exception):
    """One message that does not decode (the caller counts it and goes on)."""


@dataclass
class ReadLog:
    """What went wrong while reading one pass: truncation, damaged chunks, disorder.

    Attributes:
        truncated: a file did not read to its end.
        damaged: damaged stretches skipped (chunks, records).
        messages_lost: messages known to be lost in them (from the chunk indexes).
        disorder: messages an unindexed file held too far out of log-time order.
        problems: one line each (a property: the damage's lines are complete once the pass ends).
    """

    truncated: bool = False
    disorder: int = 0
    damaged: int = 0
    messages_lost: int = 0
    _notes: list[str] = field(default_factory=list)
    _damage: list[tuple[Path, Damage, Callable[[int], str]]] = field(default_factory=list)

    @property
    def problems(self) -> list[str]:
        out = list(self._notes)
        for path, damage, topic_of in self._damage:
            text = damage_text(path, damage, topic_of)
            if text not in out:
                out.append(text)
        return out

    def note(self, path: Path, exc: BaseException | str) -> None:
        self.truncated = True
        if isinstance(exc, str):
            text = f"{path}: truncated or corrupt after the last readable message ({exc})"
        else:
            detail = str(exc) or ("the file ends inside a record" if type(exc).__name__ == "EndOfFile" else "")
            text = f"{path}: truncated or corrupt after the last readable message ({type(exc).__name__}" + (
                f": {detail})" if detail else ")"
            )
        if text not in self._notes:
            self._notes.append(text)

    def damage(self, path: Path, damage: Damage, topic_of: Callable[[int], str]) -> None:
        """A damaged stretch of ``path``; one where reading did not go on is a truncation."""
        if damage.resumed_at is None and damage.lost is None:
            self.note(path, f"at offset {damage.offset}: {damage.reason}")
            return
        self.damaged += 1
        self._damage.append((path, damage, topic_of))

    def finish(self) -> None:
        """Add up the messages lost (call when the pass is over)."""
        self.messages_lost = sum(d.messages_lost or 0 for _, d, _ in self._damage)


def damage_text(path: Path, damage: Damage, topic_of: Callable[[int], str]) -> str:
    """One line: the file, the damaged chunk's offset, what is wrong and the messages lost."""
    if damage.lost is None:
        lost = "the messages in it are lost (how many is unknown: no message index)"
    else:
        per_topic: dict[str, int] = {}
        for channel_id, count in damage.lost.items():
            topic = topic_of(channel_id)
            per_topic[topic] = per_topic.get(topic, 0) + count
        detail = ", ".join(f"{t} {n}" for t, n in sorted(per_topic.items()) if n)
        lost = f"{damage.messages_lost} messages lost" + (f" ({detail})" if detail else "")
    where = "" if damage.resumed_at is None else f", reading went on at offset {damage.resumed_at}"
    return f"{path}: damaged chunk at offset {damage.offset} skipped ({damage.reason}): {lost}{where}"


@dataclass(eq=False)
class Channel:
    """One channel of one MCAP file (channel ids are per file), with its decoder."""

    topic: str
    message_encoding: str
    schema: Schema | None
    metadata: dict[str, str]
    _decoder: Callable[[bytes], Any] | None = field(default=None, repr=False)

    @property
    def schema_name(self) -> str:
        return self.schema.name if self.schema is not None else ""

    @property
    def schema_encoding(self) -> str:
        return self.schema.encoding if self.schema is not None else ""

    @property
    def schema_data(self) -> bytes:
        return self.schema.data if self.schema is not None else b""

    def decode(self, data: bytes) -> Any:
        """The decoded message; ``RecordingError`` for a channel that cannot be decoded at all,
        ``BadMessage`` for one message that does not decode."""
        if self._decoder is None:
            self._decoder = _make_decoder(self)
        try:
            return self._decoder(data)
        except Exception as exc:  # a malformed message: any decoder error
            problem = f"{type(exc).__name__}: {exc}"
            raise BadMessage(f"topic {self.topic!r}: message does not decode ({problem})") from None


def _make_decoder(channel: Channel) -> Callable[[bytes], Any]:
    encoding = channel.message_encoding
    schema = channel.schema
    where = f"topic {channel.topic!r}"
    if encoding == "json":
        return json.loads
    if encoding == "cdr":
        if schema is None or schema.encoding != "ros2msg":
            raise RecordingError(
                f"{where}: cdr messages need a 'ros2msg' schema, got {channel.schema_encoding or 'none'!r}"
            )
        dedicated = _dedicated_cdr_decoder(channel)
        if dedicated is not None:
            return dedicated
        from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

        factory: Any = Ros2DecoderFactory()
    elif encoding == "protobuf":
        if schema is None or schema.encoding != "protobuf":
            raise RecordingError(
                f"{where}: protobuf messages need a 'protobuf' schema, got {channel.schema_encoding or 'none'!r}"
            )
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

        factory = ProtobufDecoderFactory()
    else:
        raise RecordingError(f"{where}: unsupported message encoding {encoding!r} (cdr, protobuf or json)")
    try:
        decoder = factory.decoder_for(encoding, schema)
    except Exception as exc:
        raise RecordingError(f"{where}: schema {channel.schema_name!r} does not parse ({exc})") from None
    if decoder is None:
        raise RecordingError(f"{where}: no decoder for schema {channel.schema_name!r}")
    return decoder


def _dedicated_cdr_decoder(channel: Channel) -> Callable[[bytes], Any] | None:
    """mjca's own decoder for a cdr channel whose ros2msg schema is the standard
    ``sensor_msgs/msg/JointState`` (several times faster than mcap_ros2's generic one, and joint
    states are the most frequent messages of a recording); None for any other schema.

    A message in an encapsulation it does not read (not CDR_LE / CDR_BE) goes to the generic
    decoder, as every message did before."""
    from ._cdr import NamesMemo, UnsupportedEncapsulation, decode_joint_state, joint_state_sec_unsigned

    schema = channel.schema
    assert schema is not None
    try:
        text = schema.data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    unsigned_sec = joint_state_sec_unsigned(schema.name, text)
    if unsigned_sec is None:
        return None
    memo = NamesMemo()  # one per channel: the names repeat within a stream
    generic: list[Callable[[bytes], Any]] = []

    def decode(data: bytes) -> Any:
        try:
            return decode_joint_state(data, unsigned_sec, memo)
        except UnsupportedEncapsulation:
            if not generic:
                from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

                generic.append(Ros2DecoderFactory().decoder_for(channel.message_encoding, schema))
            return generic[0](data)

    return decode


def find_mcap_files(path: Path) -> list[Path]:
    """The MCAP file(s) of a recording: ``path`` itself, or a rosbag2 folder's files in order
    (the folder or its ``metadata.yaml``)."""
    if path.is_file() and path.name == "metadata.yaml":
        path = path.parent
    elif path.is_file():
        return [path]
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    if not path.is_dir():
        raise RecordingError(f"{path}: not a file or folder")
    meta = path / "metadata.yaml"
    names: list[str] = []
    if meta.is_file():
        storage, names = _parse_bag_metadata(meta.read_text(encoding="utf-8", errors="replace"))
        if storage is not None and storage != "mcap":
            raise RecordingError(
                f"{path}: rosbag2 storage {storage!r} is not supported, only mcap "
                "(convert it with `ros2 bag convert`)"
            )
    if names:
        files = []
        for name in names:
            file = path / name
            if not name.endswith(".mcap"):
                raise RecordingError(
                    f"{meta}: file {name!r} is not an .mcap file (compressed bag files are not supported)"
                )
            if not file.is_file():
                raise RecordingError(f"{meta}: lists {name!r}, which is not in the folder")
            files.append(file)
        return files
    files = sorted(p for p in path.glob("*.mcap") if p.is_file())
    if not files:
        raise RecordingError(
            f"{path}: a folder without .mcap files (a rosbag2 folder holds metadata.yaml and *.mcap)"
        )
    return files


def _parse_bag_metadata(text: str) -> tuple[str | None, list[str]]:
    """(storage_identifier, relative_file_paths) from a rosbag2 metadata.yaml, without a YAML parser."""
    storage = None
    names: list[str] = []
    lines = text.splitlines()
    for i, line in enumerate(lines):
        key, _, value = line.strip().partition(":")
        if key == "storage_identifier" and storage is None:
            storage = value.strip().strip("'\"") or None
        if key == "relative_file_paths" and not names:
            inline = value.strip()
            if inline.startswith("["):
                names = [n.strip().strip("'\"") for n in inline.strip("[]").split(",") if n.strip()]
                continue
            for item in lines[i + 1 :]:
                stripped = item.strip()
                if not stripped.startswith("- "):
                    break
                names.append(stripped[2:].strip().strip("'\""))
    return storage, names


class McapFile:
    """One MCAP file: its channels, message counts and time range, and message passes.

    Attributes:
        path: the file.
        indexed: True when an intact summary with chunk indexes is used.
        truncated: True when the file has no intact end (or did not read to its end).
        problems: what went wrong while indexing it.
        counts: topic -> number of (readable) messages.
        topic_channels: topic -> the first channel seen with that topic.
        start_ns, end_ns: log time of the first and last message (None when empty).
    """

    def __init__(self, path: Path):
        self.path = path
        self.indexed = False
        self.truncated = False
        self.problems: list[str] = []
        self.counts: dict[str, int] = {}
        self.topic_channels: dict[str, Channel] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list = []
        self._size = 0
        self.checked = False
        self._index()

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def _index(self) -> None:
        try:
            stream = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot be opened ({exc.strerror or exc})") from None
        with stream:
            head = stream.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise RecordingError(
                    f"{self.path}: not an MCAP file (it does not start with the MCAP magic bytes)"
                )
            size = self._size = stream.seek(0, 2)
            tail = b""
            if size >= 2 * len(MCAP_MAGIC):
                stream.seek(size - len(MCAP_MAGIC))
                tail = stream.read(len(MCAP_MAGIC))
            if tail == MCAP_MAGIC:
                try:
                    stream.seek(0)
                    summary = SeekingReader(stream, record_size_limit=_RECORD_SIZE_LIMIT).get_summary()
                except Exception:  # an unreadable summary: read the data section instead
                    summary = None
                if summary is not None and summary.chunk_indexes and summary.statistics is not None:
                    self._use_summary(summary)
                    return
            else:
                self.truncated = True
        self._scan()

    def _use_summary(self, summary) -> None:
        self.indexed = True
        self._chunk_indexes = list(summary.chunk_indexes)
        for channel_id, raw in summary.channels.items():
            schema = summary.schemas.get(raw.schema_id) if raw.schema_id else None
            channel = Channel(raw.topic, raw.message_encoding, schema, dict(raw.metadata))
            self._channels[channel_id] = channel
            self.topic_channels.setdefault(raw.topic, channel)
            self.counts.setdefault(raw.topic, 0)
        for channel_id, count in summary.statistics.channel_message_counts.items():
            channel = self._channels.get(channel_id)
            if channel is not None:
                self.counts[channel.topic] += count
        if summary.statistics.message_count:
            self.start_ns = summary.statistics.message_start_time
            self.end_ns = summary.statistics.message_end_time

    def _scan(self) -> None:
        log = ReadLog()
        for channel, message in self._stream(None, log, channels_out=self.topic_channels):
            self.counts[channel.topic] = self.counts.get(channel.topic, 0) + 1
            t = message.log_time
            self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
            self.end_ns = t if self.end_ns is None else max(self.end_ns, t)
        for topic in self.topic_channels:
            self.counts.setdefault(topic, 0)
        if log.truncated:
            self.truncated = True
        self.problems.extend(log.problems)
        self.checked = True

    def _topic_of(self, channel_id: int) -> str:
        channel = self._channels.get(channel_id)
        return channel.topic if channel is not None else f"channel {channel_id}"

    def check_chunks(self) -> None:
        """Read every chunk of an indexed file (its CRC checked) and note the damaged ones in
        ``problems``, their messages taken off ``counts`` (an unindexed file was read through
        when it was opened)."""
        if self.checked:
            return
        self.checked = True
        log = ReadLog()
        with open(self.path, "rb") as stream:
            for index in self._chunk_indexes:
                try:
                    load_chunk(stream, index, self._size)
                except ChunkDamaged as exc:
                    damage = Damage(index.chunk_start_offset, str(exc), index_counts(stream, index, self._size))
                    damage.resumed_at = index.chunk_start_offset + index.chunk_length
                    log.damage(self.path, damage, self._topic_of)
                    for channel_id, count in (damage.lost or {}).items():
                        topic = self._topic_of(channel_id)
                        if topic in self.counts:
                            self.counts[topic] = max(0, self.counts[topic] - count)
        self.problems.extend(p for p in log.problems if p not in self.problems)

    def messages(self, topics: set[str] | None, log: ReadLog) -> Iterator[tuple[Channel, Message]]:
        """(channel, message) of ``topics`` (None: all) in log-time order, until the end or an error."""
        if topics is not None and not topics:
            return iter(())
        if self.indexed:
            return self._indexed(topics, log)
        return _reorder(self._stream(topics, log), log)

    def _indexed(self, topics: set[str] | None, log: ReadLog) -> Iterator[tuple[Channel, Message]]:
        ids = None if topics is None else {i for i, c in self._channels.items() if c.topic in topics}
        ends = {c.chunk_start_offset: c.chunk_start_offset + c.chunk_length for c in self._chunk_indexes}

        def on_damage(damage: Damage) -> None:
            damage.resumed_at = ends.get(damage.offset)
            log.damage(self.path, damage, self._topic_of)

        try:
            with open(self.path, "rb") as stream:
                for message in indexed_messages(stream, self._chunk_indexes, ids, self._size, on_damage):
                    channel = self._channels.get(message.channel_id)
                    if channel is not None:
                        yield channel, message
        finally:
            log.finish()

    def _stream(
        self, topics: set[str] | None, log: ReadLog, channels_out: dict[str, Channel] | None = None
    ) -> Iterator[tuple[Channel, Message]]:
        """Messages in file order, front to back, damaged chunks skipped and the end of what
        is readable noted in ``log``: what a truncated or damaged file still holds."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}

        def topic_of(channel_id: int) -> str:
            channel = channels.get(channel_id) or self._channels.get(channel_id)
            return channel.topic if channel is not None else f"channel {channel_id}"

        try:
            with open(self.path, "rb") as stream:
                size = stream.seek(0, 2)
                on_damage = lambda damage: log.damage(self.path, damage, topic_of)  # noqa: E731
                for record in stream_records(stream, size, on_damage):
                    if isinstance(record, Message):
                        channel = channels.get(record.channel_id)
                        if channel is None or (topics is not None and channel.topic not in topics):
                            continue
                        yield channel, record
                    elif isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, McapChannel):
                        old = channels.get(record.id)
                        if old is not None and old.topic == record.topic:
                            continue
                        schema = schemas.get(record.schema_id) if record.schema_id else None
                        channel = Channel(record.topic, record.message_encoding, schema, dict(record.metadata))
                        channels[record.id] = channel
                        self._channels.setdefault(record.id, channel)
                        if channels_out is not None:
                            channels_out.setdefault(record.topic, channel)
        finally:
            log.finish()


def _reorder(items: Iterable[tuple[Channel, Message]], log: ReadLog) -> Iterator[tuple[Channel, Message]]:
    """Put nearly ordered messages in log-time order with a small bounded buffer."""
    heap: list[tuple[int, int, Channel, Message]] = []
    newest = None
    last = None
    seq = 0
    for channel, message in items:
        heapq.heappush(heap, (message.log_time, seq, channel, message))
        seq += 1
        newest = message.log_time if newest is None else max(newest, message.log_time)
        while heap and (len(heap) > REORDER_MAX or heap[0][0] <= newest - REORDER_WINDOW_NS):
            t, _, c, m = heapq.heappop(heap)
            if last is not None and t < last:
                log.disorder += 1
            last = t if last is None else max(last, t)
            yield c, m
    while heap:
        t, _, c, m = heapq.heappop(heap)
        if last is not None and t < last:
            log.disorder += 1
        last = t if last is None else max(last, t)
        yield c, m


def merged_messages(
    files: list[McapFile], topics: set[str] | None, log: ReadLog
) -> Iterator[tuple[Channel, Message]]:
    """Messages of several files (a split rosbag2), merged in log-time order."""
    if len(files) == 1:
        return files[0].messages(topics, log)
    return heapq.merge(*(f.messages(topics, log) for f in files), key=lambda item: item[1].log_time)
