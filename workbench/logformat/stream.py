"""iter_windows: a log's tables in consecutive windows of host time, read chunk by chunk.

A complete log ends with a summary whose chunk indexes give each chunk's file offset
and the range of its messages' log times. :func:`iter_windows` sorts the chunks that
hold a wanted table by their first log time, seeks to each in that order (a few ahead,
decompressed and decoded on worker threads) and hands out the window [start, end) as
soon as every chunk that starts before ``end`` has been read: no chunk read later can
hold a row of it, because every row of a chunk is at or after the chunk's first log time
(a batch's log time is its first, earliest row; checked on every chunk). The rows of a
batch span up to a second and chunks overlap in time, so a window's rows can come from
several chunks, and the rows of a chunk past the window wait for the next ones. Memory
is therefore bounded by the chunks that overlap one window, whatever the log's length.

A file without its summary (a recorder killed, a disk full) is walked once to find its
complete chunks (with the warning ``read_log`` gives), and then read the same way.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import warnings
from collections import deque
from collections.abc import Collection, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message

from workbench.gateway.ingest import ColumnType
from workbench.logformat._jsonitems import Codes
from workbench.logformat._mcapchunk import (
    READ_ERRORS,
    MessageIndexBody,
    PendingChunk,
    ReadAhead,
    chunk_data,
)
from workbench.logformat.reader import _LogScan
from workbench.logformat.schema import _MAGIC, RAW_TOPIC_PREFIX, TABLES
from workbench.logformat.tables import (
    TableDecoder,
    columns_of_groups,
    empty_table,
    table_frame,
    table_specs,
    used_codes,
)
from workbench.model.errors import LogFormatError

log = logging.getLogger(__name__)

#: Jobs (chunks decoded together) read, decompressed and decoded ahead of the window.
_AHEAD = 3
#: Chunks decoded together: the decoder's cost per call is worth a few chunks' messages.
_JOB_CHUNKS = 4
_RECORD_HEAD = 9  # opcode and record length
#: Rows of one table as columns sorted by t_ns: numpy arrays, and Codes for strings.
_Piece = dict[str, Any]


@dataclass(frozen=True)
class Window:
    """The rows of each requested table whose t_ns is in [start_ns, end_ns).

    Each table has the columns and dtypes of ``read_log``'s (those requested), sorted
    stably by t_ns (rows of equal time in file order); a string column's categories are
    the sorted values present in this window, so they differ from window to window.
    """

    start_ns: int
    end_ns: int
    tables: Mapping[str, pd.DataFrame]

    def table(self, name: str) -> pd.DataFrame:
        """Return the rows of table ``name`` in this window."""
        try:
            return self.tables[name]
        except KeyError:
            raise LogFormatError(
                f"table {name!r} was not requested; this window holds {', '.join(self.tables)}"
            ) from None


class _ChunkAt(NamedTuple):
    """Where a chunk is: its record and the message index records after it."""

    offset: int  # of the chunk record, which is also its place in file order
    length: int  # of the chunk record
    index_length: int  # of the message index records that follow it
    start_ns: int  # the chunk's first (smallest) message log time
    channels: frozenset[int] | None  # the channels its message indexes name (None: no index)


#: Chunks decoded together, the first one the earliest.
_Job = tuple[_ChunkAt, ...]


def iter_windows(path: str | Path, window_ns: int, *,
                 tables: set[str] | frozenset[str] | None = None,
                 columns: Mapping[str, Collection[str]] | None = None) -> Iterator[Window]:
    """Return the log at ``path`` as an iterator of consecutive windows of ``window_ns``.

    Windows start at the log's first message time and follow each other without gaps
    (empty ones included) up to the last one holding a row of ``tables`` (default: all).
    ``columns`` names, for some of the tables, the columns to decode (t_ns always); the
    others are not parsed and are not in the windows' tables (a reader of a few columns
    skips the cost of the rest). Concatenated, the windows' tables are ``read_log``'s.
    A log without its summary (cut) is walked once to index it, with read_log's warning;
    a damaged chunk of an indexed log raises LogFormatError. The arguments and the
    file's index are checked at the call, before the first window is asked for.
    """
    wanted = set(TABLES) if tables is None else set(tables)
    unknown = wanted - set(TABLES)
    if unknown:
        raise LogFormatError(f"unknown table(s) {sorted(unknown)}; tables are {', '.join(TABLES)}")
    if isinstance(window_ns, bool) or not isinstance(window_ns, int | np.integer) \
            or window_ns <= 0:
        raise LogFormatError(f"window_ns must be a positive integer of ns, got {window_ns!r}")
    names = _column_names(wanted, columns)
    path = Path(path)
    chunks, topics = _chunk_index(path)
    return _windows(path, chunks, topics, int(window_ns), names)


#: Each wanted table's columns to decode (None: all).
_Names = dict[str, frozenset[str] | None]


def _column_names(wanted: set[str], columns: Mapping[str, Collection[str]] | None) -> _Names:
    """Return each wanted table's column selection, checked (LogFormatError otherwise)."""
    columns = {} if columns is None else columns
    unwanted = set(columns) - wanted
    if unwanted:
        raise LogFormatError(f"columns given for table(s) {sorted(unwanted)} not requested; "
                             f"the tables requested are {', '.join(sorted(wanted))}")
    if any(isinstance(c, str) for c in columns.values()):
        raise LogFormatError("columns: each table's value is a collection of column names, "
                             "not one string")
    names: _Names = {t: frozenset(columns[t]) if t in columns else None for t in wanted}
    for table, selected in names.items():
        table_specs(table, selected)  # raises for a column the table lacks
    return names


def _windows(path: Path, chunks: list[_ChunkAt], topics: dict[int, str], window_ns: int,
             names: _Names) -> Iterator[Window]:
    """Yield the windows, reading each chunk once the window it can reach is next."""
    if not chunks:
        return
    reader = _ChunkReader(path, topics, names)
    try:
        yield from _assemble(chunks, reader, window_ns, names)
    finally:
        reader.close()


def _assemble(chunks: list[_ChunkAt], reader: _ChunkReader, window_ns: int,
              names: _Names) -> Iterator[Window]:
    first_ns = min(c.start_ns for c in chunks)
    todo = deque(_jobs([c for c in chunks if reader.holds_wanted(c)]))
    pending: dict[str, list[tuple[int, _Piece]]] = {t: [] for t in names}
    queued: deque[tuple[_Job, Future[dict[str, _Piece]]]] = deque()
    empty = {t: empty_table(t, selected) for t, selected in names.items()}
    k = 0  # the index of the window being assembled
    while todo or queued or any(pending.values()):
        end = first_ns + (k + 1) * window_ns
        while len(queued) < _AHEAD and todo:
            job = todo.popleft()
            queued.append((job, reader.submit(job)))
        while queued and queued[0][0][0].start_ns < end:
            job, frames = queued.popleft()
            for table, piece in frames.result().items():
                _check_start(reader.path, table, piece, job[0])
                pending[table].append((min(c.offset for c in job), piece))
            if todo:
                nxt = todo.popleft()
                queued.append((nxt, reader.submit(nxt)))
        yield Window(end - window_ns, end,
                     {t: _cut(t, pending[t], end, empty[t], names[t]) for t in sorted(names)})
        k += 1


def _jobs(chunks: list[_ChunkAt]) -> list[_Job]:
    """Return the chunks in order of their first log time, in jobs of up to _JOB_CHUNKS.

    A job's chunks are also neighbours in file order, so that jobs never interleave in
    the file: rows of equal time then keep file order when the jobs are ordered by offset.
    """
    rank = {c: i for i, c in enumerate(sorted(chunks, key=lambda c: c.offset))}
    jobs: list[_Job] = []
    job: list[_ChunkAt] = []
    for chunk in sorted(chunks, key=lambda c: (c.start_ns, c.offset)):
        ranks = [rank[c] for c in (*job, chunk)]
        if job and (len(job) == _JOB_CHUNKS or max(ranks) - min(ranks) + 1 != len(ranks)):
            jobs.append(tuple(job))
            job = []
        job.append(chunk)
    return [*jobs, tuple(job)] if job else jobs


def _check_start(path: Path, table: str, piece: _Piece, chunk: _ChunkAt) -> None:
    """Raise unless the rows are at or after the (first) chunk's first log time."""
    t = piece["t_ns"]
    if len(t) and int(t[0]) < chunk.start_ns:
        raise LogFormatError(
            f"{path}: a {table} row at t_ns {int(t[0])} precedes its chunk's first log time "
            f"{chunk.start_ns} (a batch whose log time is not its earliest row's); "
            "read this log whole with read_log"
        )


def _cut(table: str, pieces: list[tuple[int, _Piece]], end_ns: int,
         empty: pd.DataFrame, names: frozenset[str] | None) -> pd.DataFrame:
    """Return the rows of ``pieces`` before ``end_ns``, leaving the rest in ``pieces``."""
    heads: list[tuple[int, _Piece]] = []
    rest: list[tuple[int, _Piece]] = []
    for order, piece in pieces:
        at = int(np.searchsorted(piece["t_ns"], end_ns, side="left"))
        if at == len(piece["t_ns"]):
            heads.append((order, piece))
            continue
        if at:
            heads.append((order, {k: _rows(v, slice(0, at)) for k, v in piece.items()}))
        rest.append((order, {k: _rows(v, slice(at, None)) for k, v in piece.items()}
                     if at else piece))
    pieces[:] = rest
    if not heads:
        return empty.copy(deep=False)
    heads.sort(key=lambda item: item[0])  # file order, which rows of equal time keep
    cols = columns_of_groups(table, [dict(p) for _, p in heads], names=names)
    for name, ctype in table_specs(table, names):
        if ctype is ColumnType.STR:  # a chunk's categories may be of rows cut away
            cols[name] = used_codes(cols[name])
    return table_frame(table, cols)


def _rows(col: Any, rows: slice) -> Any:
    """Return the rows of one column (a numpy array, or Codes for strings)."""
    return Codes(col.codes[rows], col.categories) if isinstance(col, Codes) else col[rows]


class _ChunkReader:
    """Reads chunks by offset (os.pread, so the worker threads share one descriptor)."""

    def __init__(self, path: Path, topics: dict[int, str], names: _Names) -> None:
        self.path = path
        self._fd = os.open(path, os.O_RDONLY)
        self._topics = topics
        self._wanted = set(names)
        self._names = names
        self._skip = {cid for cid, topic in topics.items() if topic not in self._wanted}
        self._wanted_ids = set(topics) - self._skip
        self._decoders = {t: TableDecoder(t, path, names=selected)  # stateless: shared
                          for t, selected in names.items()}
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="uwb-windows")
        self._futures: list[Future[Any]] = []

    def holds_wanted(self, chunk: _ChunkAt) -> bool:
        """Return whether the chunk may hold a wanted table's message: its message indexes
        name a wanted channel, or it has none (its channels are then unknown)."""
        if not self._wanted_ids and chunk.channels is not None:
            return False
        return chunk.channels is None or not chunk.channels.isdisjoint(self._wanted_ids)

    def submit(self, job: _Job) -> Future[dict[str, _Piece]]:
        """Start reading and decoding ``job``; the future gives its rows per table, sorted."""
        future = self._pool.submit(self._load, job)
        self._futures.append(future)
        if len(self._futures) > 4 * _AHEAD:
            self._futures = [f for f in self._futures if not f.done()]
        return future

    def _load(self, job: _Job) -> dict[str, _Piece]:
        payloads: dict[str, list[bytes]] = {}
        for at in sorted(job, key=lambda c: c.offset):  # file order, which equal times keep
            for record in self._records(at):
                if isinstance(record, Message):
                    topic = self._topics.get(record.channel_id)
                    if topic in self._wanted:
                        payloads.setdefault(topic, []).append(record.data)
        return {table: columns_of_groups(table, [self._decoders[table].decode(group)],
                                         names=self._names[table])
                for table, group in payloads.items()}

    def _records(self, at: _ChunkAt) -> list[Any]:
        """Return the chunk's records but the messages of unwanted channels."""
        blob = os.pread(self._fd, at.length + at.index_length, at.offset)
        if len(blob) != at.length + at.index_length or blob[0] != Opcode.CHUNK:
            raise LogFormatError(f"{self.path}: no chunk at byte {at.offset} where the index "
                                 "says; `uwb-log recover` rewrites the file")
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(blob[_RECORD_HEAD:at.length])))
            done: Future[bytes | None] = Future()
            done.set_result(chunk_data(chunk))
            return PendingChunk(chunk, done, _indexes(blob[at.length:])).records(self._skip)
        except READ_ERRORS as err:
            raise LogFormatError(
                f"{self.path}: the chunk at byte {at.offset} is damaged "
                f"({type(err).__name__} {err}); `uwb-log recover` keeps what precedes it"
            ) from err

    def close(self) -> None:
        """Cancel what was read ahead, wait for the workers and close the file."""
        for future in self._futures:
            future.cancel()
        self._pool.shutdown(wait=True)
        os.close(self._fd)


def _indexes(blob: bytes) -> list[MessageIndexBody]:
    """Return the message index records in ``blob`` (records after a chunk)."""
    out = []
    pos = 0
    while pos + _RECORD_HEAD <= len(blob):
        length = int.from_bytes(blob[pos + 1:pos + _RECORD_HEAD], "little")
        if blob[pos] == Opcode.MESSAGE_INDEX:
            out.append(MessageIndexBody(blob[pos + _RECORD_HEAD:pos + _RECORD_HEAD + length]))
        pos += _RECORD_HEAD + length
    return out


def _chunk_index(path: Path) -> tuple[list[_ChunkAt], dict[int, str]]:
    """Return the log's chunks and its channels' topics, from the summary when it has one."""
    scan = _LogScan(path)
    with scan.stream._open() as f:
        indexed = _summary_index(f)
    if indexed is not None:
        _check_format(scan)
        return indexed
    return _walk_index(scan)


def _check_format(scan: _LogScan) -> None:
    """Raise LogFormatError unless the file starts as a uwb-workbench log."""
    # The format record precedes every message: the scan checks it on the way to the first.
    with contextlib.closing(scan.messages(raw=False)) as messages:
        next(messages, None)
    if scan.metadata is None:
        raise LogFormatError(f"{scan.stream.path} is not a uwb-workbench log (no format record)")


def _summary_index(f: Any) -> tuple[list[_ChunkAt], dict[int, str]] | None:
    """Return the chunks and topics of the summary, or None when the file has none."""
    f.seek(-len(_MAGIC), os.SEEK_END)
    if f.read(len(_MAGIC)) != _MAGIC:
        return None  # cut: no footer
    try:
        f.seek(0)
        summary = SeekingReader(f).get_summary()
    except (McapError, *READ_ERRORS) as err:
        log.debug("%s: no readable summary (%s)", getattr(f, "name", "?"), err)
        return None
    if summary is None:
        return None
    chunks = [_ChunkAt(c.chunk_start_offset, c.chunk_length, c.message_index_length,
                       c.message_start_time, frozenset(c.message_index_offsets) or None)
              for c in summary.chunk_indexes]
    return chunks, {cid: ch.topic for cid, ch in summary.channels.items()}


def _walk_index(scan: _LogScan) -> tuple[list[_ChunkAt], dict[int, str]]:
    """Return the complete chunks and the topics of a file without a summary, walked once."""
    stream = scan.stream
    chunks: list[_ChunkAt] = []
    topics: dict[int, str] = {}
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="uwb-chunks") as pool, \
            stream._open() as f:
        ahead = ReadAhead(f, pool)
        try:
            while True:
                try:
                    item = ahead.next()
                    records = (item.records(_raw_ids(topics)) if isinstance(item, PendingChunk)
                               else [item])
                except StopIteration:
                    break
                except READ_ERRORS as err:
                    stream.cut = f"{type(err).__name__} {err}".strip()
                    break
                for record in records:
                    if isinstance(record, Channel):
                        topics[record.id] = record.topic
                if isinstance(item, PendingChunk):
                    chunks.append(_chunk_at(item, ahead.position))
        finally:
            ahead.close()
    if stream.cut is None:
        stream.cut = "no summary"
    _check_format(scan)
    warnings.warn(
        f"{stream.path} is truncated or damaged ({stream.cut}); read up to the cut, "
        f"walking the file once since it has no index. `uwb-log recover {stream.path} FIXED` "
        "rewrites it as a complete file",
        stacklevel=4,
    )
    return chunks, topics


def _raw_ids(topics: dict[int, str]) -> set[int]:
    return {cid for cid, topic in topics.items() if topic.startswith(RAW_TOPIC_PREFIX)}


def _chunk_at(item: PendingChunk, end: int) -> _ChunkAt:
    """Return where the chunk handed out just before file offset ``end`` is."""
    c = item.chunk
    length = _RECORD_HEAD + 8 + 8 + 8 + 4 + 4 + len(c.compression.encode()) + 8 + len(c.data)
    index_length = sum(_RECORD_HEAD + len(i.data) for i in item.indexes)
    channels = frozenset(int.from_bytes(i.data[:2], "little") for i in item.indexes)
    return _ChunkAt(end - length, length, index_length, c.message_start_time, channels or None)
