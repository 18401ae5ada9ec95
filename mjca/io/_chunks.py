"""MCAP records read one by one so that one damaged chunk costs only its own messages.

mcap's readers stop at the first bad record (``SeekingReader`` on a chunk that does not
decompress, ``StreamReader`` on anything) and neither checks chunk CRCs by default. Here the
records are read with mcap's own pieces (``mcap.records`` record classes, ``ReadDataStream``,
``breakup_chunk`` with ``validate_crc=True``), one record at a time:

- **indexed file** (a summary with chunk indexes): chunk by chunk from the chunk index, in
  log-time order (a chunk's messages wait in a heap until no later chunk can start before
  them). A chunk that does not read (bad opcode or length, decompression error, CRC mismatch)
  is a ``Damage`` naming its offset and, from its message index records, the messages lost;
  reading goes on with the next chunk of the index.
- **unindexed file** (no summary, e.g. truncated): front to back. A chunk that does not read
  is skipped by its length; a record whose length cannot be right (past the end of the file,
  over the size limit) starts a scan for the next intact chunk record (opcode 0x06, a length
  that fits, a header that parses, its CRC right). Where none follows, the file is truncated
  there.

Messages come as mcap ``Message`` records; channels and schemas as mcap records.
"""

from __future__ import annotations

import heapq
import io
import struct
from dataclasses import dataclass
from typing import BinaryIO, Callable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Message, MessageIndex, Schema
from mcap.stream_reader import breakup_chunk

__all__ = ["RECORD_SIZE_LIMIT", "ChunkDamaged", "Damage", "index_counts", "indexed_messages", "load_chunk", "stream_records"]

RECORD_SIZE_LIMIT = 2**31
_PREFIX = 9  # opcode (1 byte) + length (8 bytes)
_SCAN_BLOCK = 1 << 20
_COMPRESSIONS = ("", "zstd", "lz4")


@dataclass
class Damage:
    """One unreadable stretch of a file.

    Attributes:
        offset: file offset of the damaged record, bytes.
        reason: what is wrong with it (one line).
        lost: channel id -> messages lost, from the chunk's message index (None: unknown).
        resumed_at: offset where reading went on (None: it did not, the file ends there).
    """

    offset: int
    reason: str
    lost: dict[int, int] | None = None
    resumed_at: int | None = None

    @property
    def messages_lost(self) -> int | None:
        return None if self.lost is None else sum(self.lost.values())


class ChunkDamaged(Exception):
    """A chunk record that does not read (the message says why)."""


def _describe(exc: BaseException) -> str:
    name = type(exc).__name__
    if name == "CRCValidationError":
        return f"incorrect chunk CRC ({exc})"
    text = " ".join(str(exc).split())
    if name == "EndOfFile":
        return "the chunk ends past the end of the file"
    return f"{name}: {text}" if text else name


def read_chunk_bytes(data: bytes) -> list:
    """The records of a chunk record's body (``data`` without the 9-byte prefix), with its CRC
    checked; ``ChunkDamaged`` when it does not read."""
    try:
        stream = ReadDataStream(io.BytesIO(data))
        chunk = Chunk.read(stream)
        if stream.count != len(data):
            raise ValueError(f"the chunk's fields take {stream.count} of its {len(data)} bytes")
        if chunk.compression not in _COMPRESSIONS:
            raise ValueError(f"unknown compression {chunk.compression[:20]!r}")
        return breakup_chunk(chunk, validate_crc=True)
    except Exception as exc:  # any decoding error of the chunk: decompression, CRC, fields
        raise ChunkDamaged(_describe(exc)) from None


def _read_at(stream: BinaryIO, offset: int, size: int) -> bytes:
    stream.seek(offset)
    data = stream.read(size)
    if len(data) != size:
        raise ChunkDamaged("the record ends past the end of the file")
    return data


def index_counts(stream: BinaryIO, index: ChunkIndex, file_size: int) -> dict[int, int] | None:
    """channel id -> messages in the chunk, from its message index records (None: unreadable)."""
    counts: dict[int, int] = {}
    if not index.message_index_offsets:  # a file written without message indexes
        return None
    try:
        for channel_id, offset in index.message_index_offsets.items():
            head = _read_at(stream, offset, _PREFIX)
            opcode, length = struct.unpack("<BQ", head)
            if opcode != Opcode.MESSAGE_INDEX or offset + _PREFIX + length > file_size:
                return None
            record = MessageIndex.read(ReadDataStream(io.BytesIO(_read_at(stream, offset + _PREFIX, length))))
            counts[channel_id] = counts.get(channel_id, 0) + len(record.records)
    except Exception:  # the index is damaged too: the loss is unknown
        return None
    return counts


def load_chunk(stream: BinaryIO, index: ChunkIndex, file_size: int) -> list:
    """The records of the chunk that ``index`` points at; ``ChunkDamaged`` when it does not read."""
    offset, length = index.chunk_start_offset, index.chunk_length
    if length < _PREFIX or offset + length > file_size:
        raise ChunkDamaged(f"the chunk index gives a length of {length} bytes past the end of the file")
    head = _read_at(stream, offset, _PREFIX)
    opcode, body = struct.unpack("<BQ", head)
    if opcode != Opcode.CHUNK:
        raise ChunkDamaged(f"no chunk record there (opcode 0x{opcode:02x})")
    if body != length - _PREFIX:
        raise ChunkDamaged(f"its length field says {body} bytes, the chunk index {length - _PREFIX}")
    return read_chunk_bytes(_read_at(stream, offset + _PREFIX, body))


def indexed_messages(
    stream: BinaryIO,
    chunk_indexes: list[ChunkIndex],
    channel_ids: set[int] | None,
    file_size: int,
    on_damage: Callable[[Damage], None],
) -> Iterator[Message]:
    """Messages of ``channel_ids`` (None: all) in log-time order, chunk by chunk from the
    chunk index; a damaged chunk is handed to ``on_damage`` and skipped."""
    order = sorted(chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset))
    heap: list[tuple[int, int, int, Message]] = []
    for k, index in enumerate(order):
        if channel_ids is not None and index.message_index_offsets and not (
            channel_ids & set(index.message_index_offsets)
        ):
            continue
        while heap and heap[0][0] < index.message_start_time:
            yield heapq.heappop(heap)[3]
        try:
            records = load_chunk(stream, index, file_size)
        except ChunkDamaged as exc:
            on_damage(Damage(index.chunk_start_offset, str(exc), index_counts(stream, index, file_size),
                             resumed_at=None))
            continue
        for i, record in enumerate(records):
            if isinstance(record, Message) and (channel_ids is None or record.channel_id in channel_ids):
                heapq.heappush(heap, (record.log_time, k, i, record))
    while heap:
        yield heapq.heappop(heap)[3]


_READERS = {
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
}


def _find_chunk(stream: BinaryIO, start: int, file_size: int, limit: int) -> int | None:
    """The offset of the first intact chunk record at or after ``start`` (None: none)."""
    pos = start
    while pos < file_size:
        stream.seek(pos)
        block = stream.read(_SCAN_BLOCK + _PREFIX)
        if len(block) < _PREFIX:
            return None
        i = block.find(bytes([Opcode.CHUNK]))
        while i != -1 and i < _SCAN_BLOCK:
            candidate = pos + i
            if i + _PREFIX <= len(block):
                (length,) = struct.unpack_from("<Q", block, i + 1)
                if 36 <= length <= limit and candidate + _PREFIX + length <= file_size:
                    stream.seek(candidate + _PREFIX)
                    try:
                        read_chunk_bytes(stream.read(length))
                        return candidate
                    except ChunkDamaged:
                        pass
            i = block.find(bytes([Opcode.CHUNK]), i + 1)
        pos += _SCAN_BLOCK
    return None


def _settled(damage: Damage | None) -> None:
    """A damaged chunk's loss is final once a record other than a message index follows it:
    none followed, it is unknown."""
    if damage is not None and damage.lost == {}:
        damage.lost = None
    return None


def stream_records(
    stream: BinaryIO,
    file_size: int,
    on_damage: Callable[[Damage], None],
    limit: int = RECORD_SIZE_LIMIT,
) -> Iterator[Schema | Channel | Message]:
    """Schema, Channel and Message records front to back from just after the magic, skipping
    damaged chunks (``on_damage``; the messages lost counted from the message index records
    that follow them). Ends at the footer, at the end of the file, or where the file is cut
    (``on_damage`` with ``resumed_at=None``)."""
    pos = 8
    damage: Damage | None = None  # the last damaged chunk, while its message indexes follow
    while True:
        stream.seek(pos)
        head = stream.read(_PREFIX)
        if len(head) < _PREFIX:
            _settled(damage)
        if len(head) == 0 and pos == file_size:
            return  # no footer: cut exactly between records
        if len(head) < _PREFIX:
            on_damage(Damage(pos, "the file ends inside a record"))
            return
        opcode, length = struct.unpack("<BQ", head)
        end = pos + _PREFIX + length
        if length > limit or end > file_size:
            found = _find_chunk(stream, pos + 1, file_size, limit)
            reason = (f"a record (opcode 0x{opcode:02x}) of {length} bytes, past the end of the file"
                      if end > file_size else f"a record of {length} bytes, over the size limit")
            _settled(damage)
            on_damage(Damage(pos, reason, None, found))
            if found is None:
                return
            pos, damage = found, None
            continue
        if opcode == Opcode.FOOTER:
            _settled(damage)
            return
        body = stream.read(length)
        if opcode == Opcode.CHUNK:
            try:
                records = read_chunk_bytes(body)
            except ChunkDamaged as exc:
                _settled(damage)
                damage = Damage(pos, str(exc), {}, end)
                on_damage(damage)
                pos = end
                continue
            damage = _settled(damage)
            yield from (r for r in records if isinstance(r, (Schema, Channel, Message)))
        else:
            reader = _READERS.get(opcode)
            if opcode == Opcode.MESSAGE:
                record = Message.read(ReadDataStream(io.BytesIO(body)), length)
            elif reader is not None:
                try:
                    record = reader(ReadDataStream(io.BytesIO(body)))
                except Exception as exc:  # a damaged schema/channel/index record
                    on_damage(Damage(pos, f"record (opcode 0x{opcode:02x}) does not read ({_describe(exc)})",
                                     None, end))
                    pos = end
                    continue
            else:
                record = None
            if isinstance(record, MessageIndex):
                if damage is not None and damage.lost is not None:
                    damage.lost[record.channel_id] = damage.lost.get(record.channel_id, 0) + len(record.records)
            else:
                damage = _settled(damage)
                if record is not None:
                    yield record
        pos = end
