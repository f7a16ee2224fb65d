"""Chunk records cut out by message index equal those a walk of every record finds, and
files without indexes, summary or an intact chunk read as they did record by record."""

from __future__ import annotations

import glob
import struct
import threading
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from tests.support.events import random_events
from tests.support.paths import SAMPLES
from workbench.gateway.codec import format_line
from workbench.logformat import _mcapchunk as mcapchunk
from workbench.logformat._mcapchunk import (
    MessageIndexBody,
    chunk_data,
    indexed_records,
    walk_records,
)
from workbench.logformat.reader import iter_raw, read_log
from workbench.logformat.schema import TABLES
from workbench.logformat.writer import LogWriter

T0_NS = 1_700_000_000_000_000_000
SAMPLES = sorted(glob.glob(str(SAMPLES / "*.mcap")))


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return a seeded three-gateway log with small chunks (so that it has many)."""
    rng = np.random.default_rng(4)
    path = tmp_path_factory.mktemp("chunks") / "log.mcap"
    with LogWriter(path, source="test", batch_events=64) as w:
        streams = {}
        for g, node in (("gw1", "A1"), ("gw2", "A2"), ("gw3", "S0")):
            w.add_gateway(g, f"socket://h:{g}")
            streams[g] = [format_line(e) for e in random_events(rng, node, 1500)]
        for i in range(0, 1500, 10):
            for k, (g, lines) in enumerate(streams.items()):
                w.write_raw(g, T0_NS + i * 2_000_000 + k, b"".join(lines[i:i + 10]))
            if i % 300 == 0:
                w.flush()  # a chunk boundary, as the recorder's once-a-second flush makes
    return path


def chunks_with_indexes(path: str | Path) -> list[tuple[Chunk, list[MessageIndexBody]]]:
    """Return every chunk of the file with the message index records that follow it."""
    out: list[tuple[Chunk, list[MessageIndexBody]]] = []
    with open(path, "rb") as f:
        for record in mcapchunk._IndexKeepingReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                out.append((record, []))
            elif isinstance(record, MessageIndexBody) and out:
                out[-1][1].append(record)
    return out


def raw_channels(path: str | Path) -> set[int]:
    with open(path, "rb") as f:
        return {r.id for r in StreamReader(f).records
                if type(r).__name__ == "Channel" and r.topic.startswith("raw/")}


@pytest.mark.parametrize("which", ["log", *SAMPLES])
def test_index_cut_equals_walking_every_record(which: str, log_path: Path) -> None:
    path = log_path if which == "log" else Path(which)
    raw = raw_channels(path)
    chunks = chunks_with_indexes(path)
    assert len(chunks) > 1 and all(ix for _, ix in chunks)
    kinds = set()
    for chunk, indexes in chunks:
        data = chunk_data(chunk)
        assert data is not None
        offsets = mcapchunk._index_offsets(indexes)
        for skip in (raw, {min(raw)}, raw | {1, 2, 3}):
            got = indexed_records(data, indexes, skip)
            assert got == walk_records(data, skip)
            assert offsets is not None and mcapchunk._cut(data, offsets, skip) == got  # no walk
            kinds |= {type(r).__name__ for r in got}
    # Schemas and channels sit between the messages of the first chunk: walked, kept in place.
    assert {"Schema", "Channel", "Message"} <= kinds


def _entries(index: MessageIndexBody) -> tuple[int, np.ndarray]:
    body = index.data
    return int.from_bytes(body[:2], "little"), np.frombuffer(body, "<u8", offset=6).reshape(-1, 2)


def _index(channel: int, entries: np.ndarray) -> MessageIndexBody:
    data = entries.astype("<u8").tobytes()
    return MessageIndexBody(struct.pack("<HI", channel, len(data)) + data)


def test_indexes_that_do_not_fit_the_chunk_fall_back_to_walking(log_path: Path) -> None:
    raw = raw_channels(log_path)
    chunk, indexes = max(chunks_with_indexes(log_path), key=lambda c: len(c[1]))
    data = chunk_data(chunk)
    assert data is not None
    want = walk_records(data, raw)
    channel, entries = _entries(indexes[0])
    shifted = entries.copy()
    shifted[len(shifted) // 2, 1] += 1
    doubled = np.concatenate([entries, entries[:1]])
    beyond = entries.copy()
    beyond[-1, 1] = len(data) + 5
    cases: dict[str, list[MessageIndexBody]] = {
        "an offset into a record": [_index(channel, shifted), *indexes[1:]],
        "a message listed twice": [_index(channel, doubled), *indexes[1:]],
        "an offset past the chunk": [_index(channel, beyond), *indexes[1:]],
        "a channel's index missing": indexes[1:],
        "a cut index body": [MessageIndexBody(indexes[0].data[:-5]), *indexes[1:]],
        "an index of nothing": [_index(channel, entries[:0])],
    }
    for case, bad in cases.items():
        assert indexed_records(data, bad, raw) == want, case


def _rewrite(src: Path, dst: Path, **writer: Any) -> Path:
    """Copy every record of ``src`` into ``dst`` with a differently configured mcap writer."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out, **writer)
        schemas: dict[int, int] = {0: 0}
        channels: dict[int, int] = {}
        for r in StreamReader(f).records:
            kind = type(r).__name__
            if kind == "Header":
                w.start(profile=r.profile, library=r.library)
            elif kind == "Schema":
                schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif kind == "Channel":
                channels[r.id] = w.register_channel(r.topic, r.message_encoding,
                                                    schemas[r.schema_id], r.metadata)
            elif kind == "Message":
                w.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time,
                              r.sequence)
            elif kind == "Metadata":
                w.add_metadata(r.name, r.metadata)
            elif kind == "Attachment":
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        w.finish()
    return dst


def assert_same_log(a: Any, b: Any) -> None:
    for table in TABLES:
        pd.testing.assert_frame_equal(a.table(table), b.table(table), check_exact=True)
    assert (a.metadata, a.survey, a.gateways) == (b.metadata, b.survey, b.gateways)


@pytest.mark.parametrize("writer", [
    {"index_types": IndexType.NONE, "compression": CompressionType.ZSTD},  # no message index
    {"use_summary_offsets": False, "index_types": IndexType.NONE,
     "compression": CompressionType.NONE},  # plain chunks, nothing indexed
])
def test_files_without_message_indexes_read_by_walking(writer: dict[str, Any], log_path: Path,
                                                       tmp_path: Path) -> None:
    other = _rewrite(log_path, tmp_path / "noindex.mcap", **writer)
    assert not any(ix for _, ix in chunks_with_indexes(other))
    assert_same_log(read_log(other), read_log(log_path))
    assert_same_log(read_log(other, tables={"rx", "truth"}),
                    read_log(log_path, tables={"rx", "truth"}))


def _data_end(path: Path) -> int:
    """Return the offset of the DataEnd record: where the summary section would begin."""
    with open(path, "rb") as f:
        stream = StreamReader(f)
        for r in stream.records:
            if type(r).__name__ == "DataEnd":
                return int(stream._stream.count) - 13  # opcode + length + u32 CRC
    raise AssertionError("no DataEnd")


def test_a_file_without_its_summary_reads_every_message_with_a_warning(
        log_path: Path, tmp_path: Path) -> None:
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(log_path.read_bytes()[:_data_end(log_path)])
    with pytest.warns(UserWarning, match="truncated or damaged"):
        part = read_log(cut)
    assert part.truncated
    full = read_log(log_path)
    for table in TABLES:
        pd.testing.assert_frame_equal(part.table(table), full.table(table), check_exact=True)


def test_a_damaged_chunk_before_a_cut_ends_the_read_with_its_own_error(
        log_path: Path, tmp_path: Path) -> None:
    """Chunks are read ahead, but the pass still stops at the first fault in file order."""
    chunks = chunks_with_indexes(log_path)
    data = bytearray(log_path.read_bytes())
    with open(log_path, "rb") as f:
        stream = StreamReader(f, emit_chunks=True)
        starts = []
        for r in stream.records:
            if isinstance(r, Chunk):
                starts.append(int(stream._stream.count) - len(r.data))
    victim = len(chunks) // 2
    data[starts[victim] + len(chunks[victim][0].data) // 2] ^= 0x55
    damaged = bytes(data[:starts[victim + 2]])  # and cut two chunks later
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(damaged)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        part = read_log(bad)
    (warning,) = caught
    assert "ZstdError" in str(warning.message) or "CRC mismatch" in str(warning.message)
    before = tmp_path / "before.mcap"  # the same file cut where the damaged chunk begins
    before.write_bytes(bytes(data[:starts[victim]]))
    with pytest.warns(UserWarning):
        want = read_log(before)
    for table in TABLES:
        pd.testing.assert_frame_equal(part.table(table), want.table(table), check_exact=True)
    assert 0 < len(part.rx) < len(read_log(log_path).rx)


def test_reads_leave_no_worker_thread_behind(log_path: Path) -> None:
    before = threading.active_count()
    read_log(log_path)
    stopped = iter_raw(log_path)
    next(stopped)
    del stopped  # a pass abandoned after its first chunk
    assert threading.active_count() == before
