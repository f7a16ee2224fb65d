"""MCAP records read a few chunks ahead, each chunk decompressed on a worker thread, CRC
checked, and its wanted messages cut out by the chunk's message index.

It opens no file: workbench.logformat, the one package that opens MCAP files, hands it
an open one. A chunk of a uwb-workbench log holds about 1300 messages, nearly all of
them raw-channel chunks that reading the typed tables skips. Walking every record in
Python to skip them cost more than decoding the rest, so :func:`indexed_records` reads
the chunk's MessageIndex records (one per channel, (log_time, offset) pairs into the
uncompressed chunk) in bulk with numpy, checks that the indexed messages and the walked
records between them tile the chunk exactly, and only then builds the wanted messages.
Any index that does not fit (missing, partial, pointing elsewhere) falls back to the walk,
so the records returned are always those the walk returns.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import IO, Any, NamedTuple

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

#: opcode, record length, channel, sequence, log time, publish time: a message's 31-byte head.
MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_HEAD = MESSAGE_HEAD.size
_BODY_MIN = _HEAD - 9  # a message body holds at least channel, sequence and both times
#: What the mcap stream reader raises at a cut or a damaged record (CRC errors are ValueError).
READ_ERRORS = (McapError, struct.error, EOFError, zstandard.ZstdError, ValueError)
#: Chunks read (and decompressing) ahead of the record being handed out.
CHUNKS_AHEAD = 4


class MessageIndexBody(NamedTuple):
    """One MessageIndex record, unparsed: u16 channel, u32 byte count, (u64, u64) pairs."""

    data: bytes


def chunk_data(chunk: Chunk) -> bytes | None:
    """Return the chunk's uncompressed records, CRC checked; None when not zstd or plain.

    Raises zstandard.ZstdError for a damaged frame and ValueError for a CRC mismatch.
    """
    if chunk.compression not in ("zstd", ""):
        return None
    data = (zstandard.decompress(chunk.data, chunk.uncompressed_size)
            if chunk.compression == "zstd" else chunk.data)
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError(f"chunk CRC mismatch at log time {chunk.message_start_time}")
    return data


def chunk_records(chunk: Chunk, skip: set[int] | None = None) -> list[Any]:
    """Return the records of ``chunk``, its CRC checked, like mcap's ``breakup_chunk``;
    messages of the channels in ``skip`` are left out.

    Messages are cut out of the decompressed chunk with one struct call each instead of
    mcap's five stream reads. Other records go through mcap.
    """
    data = chunk_data(chunk)
    if data is None:
        return breakup_chunk(chunk, validate_crc=True)
    return walk_records(data, skip)


def walk_records(data: bytes, skip: set[int] | None = None) -> list[Any]:
    """Return every record of the uncompressed chunk ``data`` in order, but messages of
    ``skip``; raises ValueError when the last record overruns the chunk."""
    out, pos = _walk(data, 0, len(data), skip)
    if pos != len(data):
        raise ValueError("chunk records overrun the chunk")
    return out


def _walk(data: bytes, pos: int, end: int, skip: set[int] | None) -> tuple[list[Any], int]:
    """Return the records from ``pos`` until ``end`` is reached or passed, and where the
    walk stopped (past ``end`` when the last record overruns it)."""
    out: list[Any] = []
    view = memoryview(data)
    while pos < end:
        opcode, length = data[pos], int.from_bytes(view[pos + 1:pos + 9], "little")
        body = pos + 9
        if opcode == Opcode.MESSAGE:
            _, _, channel, sequence, log_time, publish_time = MESSAGE_HEAD.unpack_from(data, pos)
            if skip and channel in skip:
                pos = body + length
                continue
            out.append(Message(channel_id=channel, log_time=log_time,
                               data=data[pos + _HEAD:body + length],
                               publish_time=publish_time, sequence=sequence))
        elif opcode == Opcode.CHANNEL:
            out.append(Channel.read(ReadDataStream(io.BytesIO(data[body:body + length]))))
        elif opcode == Opcode.SCHEMA:
            out.append(Schema.read(ReadDataStream(io.BytesIO(data[body:body + length]))))
        pos = body + length
    return out, pos


def indexed_records(data: bytes, indexes: list[MessageIndexBody],
                    skip: set[int] | None) -> list[Any]:
    """Return what ``walk_records(data, skip)`` returns, using the chunk's message indexes
    to skip the messages of ``skip`` without walking them when the indexes tile the chunk.
    """
    if skip and indexes:
        offsets = _index_offsets(indexes)
        if offsets is not None:
            try:
                cut = _cut(data, offsets, skip)
            except (McapError, struct.error, EOFError, ValueError):
                cut = None  # a damaged record between the messages: the walk says what
            if cut is not None:
                return cut
    return walk_records(data, skip)


def _index_offsets(indexes: list[MessageIndexBody]) -> np.ndarray | None:
    """Return the sorted message offsets the indexes list, or None if one is malformed."""
    parts = []
    for index in indexes:
        body = index.data
        if len(body) < 6 or (len(body) - 6) % 16 or int.from_bytes(body[2:6], "little") \
                != len(body) - 6:
            return None
        parts.append(np.frombuffer(body, dtype="<u8", offset=6)[1::2])
    offsets = np.concatenate(parts) if parts else np.empty(0, dtype=np.uint64)
    if len(offsets) == 0 or int(offsets.max()) >= 1 << 62:
        return None
    return np.sort(offsets.astype(np.int64))


def _fields(data: bytes, dtype: str, at: np.ndarray) -> np.ndarray:
    """Return the little-endian ``dtype`` values starting at byte offsets ``at`` of data."""
    size = np.dtype(dtype).itemsize
    every = np.ndarray((len(data) - size + 1,), dtype=dtype, buffer=data, strides=(1,))
    return every[at]


def _cut(data: bytes, offsets: np.ndarray, skip: set[int]) -> list[Any] | None:
    """Return the chunk's records from its indexed message offsets, or None when the
    messages there and the records walked between them do not tile the chunk exactly."""
    if offsets[0] < 0 or offsets[-1] > len(data) - _HEAD:
        return None
    opcodes = np.frombuffer(data, dtype=np.uint8)[offsets]
    lengths = _fields(data, "<u8", offsets + 1)
    if np.any(opcodes != Opcode.MESSAGE) or np.any(lengths < _BODY_MIN) \
            or np.any(lengths > len(data)):
        return None
    ends = offsets + 9 + lengths.astype(np.int64)
    starts = np.concatenate(([0], ends[:-1]))  # where the record before each message ends
    if np.any(starts > offsets) or ends[-1] > len(data):
        return None
    channels = _fields(data, "<u2", offsets + 9)
    skipped = np.fromiter(skip, dtype=np.uint16, count=len(skip))
    keep = np.flatnonzero(~(channels[:, None] == skipped).any(axis=1))
    placed: list[tuple[int, Any]] = [
        (o, Message(channel_id=c, log_time=lt, data=data[o + _HEAD:e], publish_time=pt,
                    sequence=s))
        for o, e, c, s, lt, pt in zip(
            offsets[keep].tolist(), ends[keep].tolist(), channels[keep].tolist(),
            _fields(data, "<u4", offsets[keep] + 11).tolist(),
            _fields(data, "<u8", offsets[keep] + 15).tolist(),
            _fields(data, "<u8", offsets[keep] + 23).tolist())
    ]
    gaps = np.flatnonzero(starts < offsets).tolist()
    between = list(zip(starts[gaps].tolist(), offsets[gaps].tolist()))
    if ends[-1] < len(data):
        between.append((int(ends[-1]), len(data)))
    for start, stop in between:
        records, pos = _walk(data, start, stop, skip)
        if pos != stop:
            return None
        placed += [(start, r) for r in records]  # a gap's records keep their own order
    if between:
        placed.sort(key=lambda item: item[0])  # stable: a gap's records stay in order
    return [r for _, r in placed]


class _IndexKeepingReader(StreamReader):
    """mcap's stream reader, handing each message index record over unparsed: mcap's own
    parse loops over every entry in Python (a third of the reading time), while
    this module reads them in bulk. mcap is pinned to 1.6, whose ``_read_record`` this
    overrides."""

    def _read_record(self, opcode: int, length: int) -> Any:
        if opcode == Opcode.MESSAGE_INDEX:
            return MessageIndexBody(self._stream.read(length))
        return super()._read_record(opcode, length)


@dataclass(slots=True)
class PendingChunk:
    """A chunk read from the file, its decompression started, with its message indexes."""

    chunk: Chunk
    data: Future[bytes | None]
    indexes: list[MessageIndexBody] = field(default_factory=list)

    def records(self, skip: set[int] | None) -> list[Any]:
        """Return the chunk's records but the messages of ``skip`` (raises what reading does)."""
        data = self.data.result()
        if data is None:
            return breakup_chunk(self.chunk, validate_crc=True)
        return indexed_records(data, self.indexes, skip)


class ReadAhead:
    """The top-level records of a file in order, read a few chunks ahead.

    Each chunk comes with the message index records that follow it and is handed to
    the pool for decompression as soon as it is read. A read error comes out in its
    turn, after every record read before it, so a damaged chunk before a cut still
    ends the pass with its own error, as reading one record at a time does.
    """

    def __init__(self, f: IO[bytes], pool: ThreadPoolExecutor) -> None:
        self._f = f
        self._reader = _IndexKeepingReader(f, emit_chunks=True).records
        self._pool = pool
        self._queue: deque[Any] = deque()
        self._positions: deque[int] = deque()
        self._chunks = 0
        self._error: BaseException | None = None
        self._error_at = 0
        self._done = False
        self.position = 0  #: file offset past the record last handed out (or the error)

    def next(self) -> Any:
        """Return the next record or PendingChunk; raises StopIteration at the end."""
        # The front record is complete once another record (or the end) follows it.
        while not self._done and (len(self._queue) < 2 or self._chunks < CHUNKS_AHEAD):
            self._read_one()
        if not self._queue:
            self.position = self._error_at
            error, self._error = self._error, None
            if error is not None:
                raise error
            raise StopIteration
        item = self._queue.popleft()
        self.position = self._positions.popleft()
        if isinstance(item, PendingChunk):
            self._chunks -= 1
        return item

    def close(self) -> None:
        """Cancel the decompression of chunks read ahead but never handed out."""
        for item in self._queue:
            if isinstance(item, PendingChunk):
                item.data.cancel()
        self._queue.clear()

    def _read_one(self) -> None:
        try:
            record = next(self._reader)
        except StopIteration:
            self._done = True
            return
        except READ_ERRORS as err:
            self._error, self._error_at, self._done = err, self._f.tell(), True
            return
        if isinstance(record, MessageIndexBody):
            if self._queue and isinstance(self._queue[-1], PendingChunk):
                self._queue[-1].indexes.append(record)
            return  # an index after anything but a chunk was never used
        if isinstance(record, Chunk):
            self._chunks += 1
            self._queue.append(PendingChunk(record, self._pool.submit(chunk_data, record)))
        else:
            self._queue.append(record)
        self._positions.append(self._f.tell())
