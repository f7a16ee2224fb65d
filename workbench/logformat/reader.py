"""read_log and iter_raw: an MCAP log (whole, or cut by a kill or a full disk) -> tables."""

from __future__ import annotations

import json
import logging
import warnings
from collections.abc import Generator, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd
from mcap.records import Attachment, Channel, Header, Message, Metadata

from workbench import __version__
from workbench.gateway.ingest import (
    TABLE_OF_KIND,
    Batch,
    Columns,
    ColumnType,
    GatewayIngest,
)
from workbench.logformat._mcapchunk import READ_ERRORS, PendingChunk, ReadAhead
from workbench.logformat.schema import (
    _MAGIC,
    FORMAT_NAME,
    FORMAT_VERSION,
    LINK_TOPIC,
    RAW_TOPIC_PREFIX,
    SCENARIO_ATTACHMENT,
    SURVEY_ATTACHMENT,
    TABLES,
    object_column,
)
from workbench.logformat.tables import Rows, TableDecoder, empty_table
from workbench.model.errors import LogFormatError
from workbench.model.survey import Survey, parse_survey

log = logging.getLogger(__name__)

#: Worker threads that decode batch groups while a read goes on (chunks have their own).
_WORKERS = 2
_READ_BUFFER = 4 << 20  # bytes

# -- reading --------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RawChunk:
    """One byte chunk of a gateway exactly as received; ``connection`` counts from 1."""

    gateway: str
    t_ns: int
    connection: int
    data: bytes


class _Stream:
    """One sequential pass over an MCAP file that stops quietly at a cut and says why."""

    def __init__(self, path: str | Path, pool: ThreadPoolExecutor | None = None) -> None:
        self.path = Path(path)
        self.cut: str | None = None
        self.complete = False
        self._pool = pool  # decompresses chunks; a pass without one makes its own

    def records(self, skip: set[int] | None = None) -> Iterator[Any]:
        """Yield every complete record up to the end of the file or the first damaged byte.

        Chunks are opened here, with their CRC checked, rather than by the stream
        reader: its own CRC option also sums every byte of the file, a cost for
        nothing when the writer leaves the data section CRC at 0, as mcap's does.
        Each chunk is decompressed on a worker thread while the records before it
        are handed out, and its message indexes cut out the wanted messages.
        """
        with self._open() as f:
            pool = self._pool or ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-chunk")
            ahead = ReadAhead(f, pool)
            try:
                while True:
                    try:
                        item = ahead.next()
                        inner = (item.records(skip) if isinstance(item, PendingChunk)
                                 else (item,))
                    except StopIteration:
                        self.complete = True
                        return
                    except READ_ERRORS as err:
                        self.cut = f"{type(err).__name__} {err}".strip()
                        log.debug("%s: reading stopped at byte %d: %s", self.path,
                                  ahead.position, self.cut)
                        return
                    yield from inner
            finally:
                ahead.close()
                if pool is not self._pool:
                    pool.shutdown(wait=True)

    def _open(self) -> IO[bytes]:
        try:
            # A large buffer serves the many small record reads from memory: each read that
            # goes to the system releases the GIL and then queues for it behind the decoders.
            f = open(self.path, "rb", buffering=_READ_BUFFER)
        except FileNotFoundError:
            raise LogFormatError(f"log {self.path} does not exist") from None
        except OSError as err:
            raise LogFormatError(f"cannot read log {self.path}: {err.strerror}") from err
        if f.read(len(_MAGIC)) != _MAGIC:
            f.close()
            raise LogFormatError(f"{self.path} is not an MCAP file (no MCAP magic at its start)")
        f.seek(0)
        return f

    def warn_if_cut(self) -> None:
        """Warn (once per pass) when the pass ended at a cut rather than at the footer."""
        if self.cut is not None:
            warnings.warn(
                f"{self.path} is truncated or damaged ({self.cut}); read up to the cut. "
                f"`uwb-log recover {self.path} FIXED` rewrites it as a complete file",
                stacklevel=3,
            )


class _LogScan:
    """Walk a uwb-workbench log: check its format record, collect attachments, yield messages."""

    def __init__(self, path: str | Path, pool: ThreadPoolExecutor | None = None) -> None:
        self.stream = _Stream(path, pool)
        self.metadata: dict[str, str] | None = None
        self.attachments: dict[str, bytes] = {}
        self.gateways: dict[str, str] = {}
        self._channels: dict[int, Channel] = {}

    def messages(self, raw: bool = True) -> Generator[tuple[str, Message], None, None]:
        """Yield (topic, message) in file order; without the raw chunks unless ``raw``."""
        skip: set[int] | None = None if raw else set()
        for record in self.stream.records(skip):
            if self.metadata is None and not isinstance(record, Header):
                self._check_format(record)
            elif isinstance(record, Message):
                channel = self._channels.get(record.channel_id)
                if channel is None:
                    raise LogFormatError(
                        f"{self.stream.path}: message on unknown channel {record.channel_id}"
                    )
                yield channel.topic, record
            elif isinstance(record, Channel):
                self._channels[record.id] = record
                if record.topic.startswith(RAW_TOPIC_PREFIX) and skip is not None:
                    skip.add(record.id)
                if record.topic.startswith(RAW_TOPIC_PREFIX):
                    gateway = record.topic[len(RAW_TOPIC_PREFIX):]
                    self.gateways[gateway] = record.metadata.get("port", "")
            elif isinstance(record, Attachment):
                self.attachments[record.name] = record.data
        if self.metadata is None:
            how = "it was cut before its format record" if self.stream.cut else "no format record"
            raise LogFormatError(f"{self.stream.path} is not a uwb-workbench log ({how})")

    def _check_format(self, record: Any) -> None:
        path = self.stream.path
        if not (isinstance(record, Metadata) and record.name == FORMAT_NAME):
            raise LogFormatError(
                f"{path} is not a uwb-workbench log (an MCAP file without the "
                f"{FORMAT_NAME!r} metadata record first)"
            )
        version = record.metadata.get("format_version")
        if version != FORMAT_VERSION:
            raise LogFormatError(
                f"{path} is a uwb-workbench log of format_version {version!r}; this version "
                f"{__version__} reads format_version {FORMAT_VERSION!r}"
            )
        self.metadata = dict(record.metadata)


_EVENT_TABLES = (*TABLE_OF_KIND.values(), "rejects", "status")


@dataclass(frozen=True)
class Log:
    """A decoded log: metadata, survey, and one DataFrame per table (docs/architecture.md)."""

    path: Path
    metadata: dict[str, str]
    survey: Survey | None
    scenario_toml: str | None
    gateways: dict[str, str]  # gateway id -> port URL
    rx: pd.DataFrame
    tx: pd.DataFrame
    boot: pd.DataFrame
    hb: pd.DataFrame
    truth: pd.DataFrame
    ranges: pd.DataFrame
    tdoa: pd.DataFrame
    status: pd.DataFrame
    rejects: pd.DataFrame
    truncated: bool = False
    # The sensor tables (SENSOR_TABLES) of an imported flight; empty in radio logs.
    accel: pd.DataFrame = field(default_factory=lambda: empty_table("accel"))
    gyro: pd.DataFrame = field(default_factory=lambda: empty_table("gyro"))
    tof: pd.DataFrame = field(default_factory=lambda: empty_table("tof"))
    flow: pd.DataFrame = field(default_factory=lambda: empty_table("flow"))
    baro: pd.DataFrame = field(default_factory=lambda: empty_table("baro"))

    def table(self, name: str) -> pd.DataFrame:
        """Return the table ``name`` (one of TABLES)."""
        if name not in TABLES:
            raise LogFormatError(f"no table {name!r}; tables are {', '.join(TABLES)}")
        return getattr(self, name)

    def raw_chunks(self, gateway: str | None = None) -> Iterator[RawChunk]:
        """Return an iterator over the raw byte chunks (of one gateway, or all) in file order."""
        return iter_raw(self.path, gateway)


def read_log(
    path: str | Path, *, tables: set[str] | frozenset[str] | None = None, reparse: bool = False
) -> Log:
    """Return the decoded log at ``path``.

    ``tables`` limits decoding to those tables (the others come back empty).
    ``reparse`` re-derives rx, tx, boot, hb, rejects and status from the raw
    channels with the current parser instead of reading the stored batches.
    A truncated file is read up to the cut, with a warning.
    """
    wanted = set(TABLES) if tables is None else set(tables)
    unknown = wanted - set(TABLES)
    if unknown:
        raise LogFormatError(f"unknown table(s) {sorted(unknown)}; tables are {', '.join(TABLES)}")
    # Chunks decompress on their own thread, so that they never queue behind a batch group.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="uwb-chunks") as chunks, \
            ThreadPoolExecutor(max_workers=_WORKERS, thread_name_prefix="uwb-decode") as pool:
        scan = _LogScan(path, chunks)
        from_batches = wanted - set(_EVENT_TABLES) if reparse else wanted
        submitted: list[Future[Any]] = []
        decoders = {t: TableDecoder(t, scan.stream.path, pool, submitted) for t in from_batches}
        feeder = _Reparser(scan.gateways) if reparse and wanted & set(_EVENT_TABLES) else None
        for topic, msg in scan.messages(raw=feeder is not None):
            decoder = decoders.get(topic)
            if decoder is not None:
                decoder.add(msg.data)
            elif feeder is not None:
                feeder.take(topic, msg)
        during_scan = list(submitted)
        for decoder in decoders.values():  # the last groups, split to keep every worker busy
            decoder.close_group(parts=_WORKERS)
        for group in during_scan:  # a malformed batch read before the end fails before the
            group.result()         # warning, as when each group was decoded where it filled
        scan.stream.warn_if_cut()
        frames = {t: d.frame() for t, d in decoders.items()}
    if feeder is not None:
        frames.update({t: f for t, f in feeder.frames().items() if t in wanted})
    return _make_log(scan, frames)


def _make_log(scan: _LogScan, frames: dict[str, pd.DataFrame]) -> Log:
    path = scan.stream.path
    survey_bytes = scan.attachments.get(SURVEY_ATTACHMENT)
    survey = None
    if survey_bytes is not None:
        survey = parse_survey(survey_bytes.decode("utf-8"), f"{path}:{SURVEY_ATTACHMENT}")
    scenario = scan.attachments.get(SCENARIO_ATTACHMENT)
    assert scan.metadata is not None  # _LogScan.messages raised otherwise
    return Log(
        path=path,
        metadata=scan.metadata,
        survey=survey,
        scenario_toml=None if scenario is None else scenario.decode("utf-8"),
        gateways=dict(scan.gateways),
        truncated=scan.stream.cut is not None,
        **{t: frames[t] if t in frames else empty_table(t) for t in TABLES},
    )


def tables_present(path: str | Path) -> set[str] | None:
    """Return the tables the log at ``path`` holds rows of, from its summary's message
    counts (None: no summary, as in a cut log)."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    try:
        with Path(path).open("rb") as f:
            summary = SeekingReader(f).get_summary()
    except (McapError, ValueError, EOFError):
        return None
    except OSError as err:
        raise LogFormatError(f"cannot read {path}: {err.strerror or err}") from err
    if summary is None or summary.statistics is None:
        return None
    counts = summary.statistics.channel_message_counts
    return {ch.topic for cid, ch in summary.channels.items()
            if counts.get(cid, 0) and ch.topic in TABLES}


def read_survey(path: str | Path) -> Survey | None:
    """Return the survey attached to the log at ``path`` (None: none), read through the
    summary's attachment index without reading the rest (a log without a summary is
    walked)."""
    from mcap.exceptions import McapError
    from mcap.reader import SeekingReader

    p = Path(path)
    try:
        with p.open("rb") as f:
            reader = SeekingReader(f)
            if reader.get_summary() is not None:
                for att in reader.iter_attachments():
                    if att.name == SURVEY_ATTACHMENT:
                        return parse_survey(att.data.decode("utf-8"), f"{p}:{SURVEY_ATTACHMENT}")
                return None
    except OSError as err:
        raise LogFormatError(f"cannot read {p}: {err.strerror or err}") from err
    except (McapError, ValueError, EOFError):
        pass  # no readable summary (a cut log): walk it
    return read_log(p, tables=set()).survey


def iter_raw(path: str | Path, gateway: str | None = None) -> Iterator[RawChunk]:
    """Yield the raw byte chunks of ``gateway`` (or of every gateway) in file order."""
    scan = _LogScan(path)
    for topic, msg in scan.messages():
        if topic.startswith(RAW_TOPIC_PREFIX):
            gw = topic[len(RAW_TOPIC_PREFIX):]
            if gateway is None or gw == gateway:
                yield RawChunk(gw, msg.log_time, msg.sequence, msg.data)
    scan.stream.warn_if_cut()


class _Reparser:
    """Replays raw chunks and link events through fresh ingests into table columns."""

    def __init__(self, ports: Mapping[str, str]) -> None:
        self._ingests: dict[str, GatewayIngest] = {}
        self._ports = ports  # filled by the scan as raw channel records arrive
        self._rows = {t: Rows(t) for t in _EVENT_TABLES}
        self._next_status_ns: int | None = None
        self._last_t_ns: int | None = None

    def take(self, topic: str, msg: Message) -> None:
        """Feed one raw or link message; other topics are ignored."""
        if topic.startswith(RAW_TOPIC_PREFIX):
            ingest = self._ingest(topic[len(RAW_TOPIC_PREFIX):])
            self._tick(msg.log_time)
            self._add(ingest.feed(msg.log_time, msg.data))
        elif topic == LINK_TOPIC:
            # The writer's order: the status tick, the ingest's flush, then this record.
            body = json.loads(msg.data)
            ingest = self._ingest(body["gateway"])
            self._tick(body["t_ns"])
            if body["event"] == "disconnect":
                self._add(ingest.disconnected(body["t_ns"]))
            else:
                self._add(ingest.reconnected(body["t_ns"]))

    def _ingest(self, gateway: str) -> GatewayIngest:
        if gateway not in self._ingests:
            self._ingests[gateway] = GatewayIngest(gateway, self._ports.get(gateway, ""))
        return self._ingests[gateway]

    def _add(self, batch: Batch) -> None:
        for kind, cols in batch.events.items():
            self._rows[TABLE_OF_KIND[kind]].add(cols)
        if batch.rejects:
            n = len(batch.rejects)
            self._rows["rejects"].add({
                "t_ns": np.full(n, batch.t_ns, dtype=np.int64),
                "gateway": np.full(n, batch.gateway, dtype=object),
                "reason": np.array([r.reason.value for r in batch.rejects], dtype=object),
                "line": object_column([r.line for r in batch.rejects]),
            })

    def _tick(self, t_ns: int) -> None:
        self._last_t_ns = t_ns if self._last_t_ns is None else max(self._last_t_ns, t_ns)
        if self._next_status_ns is None:
            self._next_status_ns = t_ns + 1_000_000_000
        elif t_ns >= self._next_status_ns:
            self._snapshot(t_ns)
            self._next_status_ns = t_ns + 1_000_000_000

    def _snapshot(self, t_ns: int) -> None:
        stats = [ing.stats for ing in self._ingests.values()]
        cols: Columns = {"t_ns": np.full(len(stats), t_ns, dtype=np.int64)}
        for name, ctype in TABLES["status"][1:]:
            values = [getattr(s, name) for s in stats]
            cols[name] = np.array(values, dtype=object if ctype is ColumnType.STR else None)
        self._rows["status"].add(cols)

    def frames(self) -> dict[str, pd.DataFrame]:
        """Return the re-derived tables, with a final status snapshot."""
        if self._last_t_ns is not None and self._ingests:
            self._snapshot(self._last_t_ns)
        return {t: rows.frame() for t, rows in self._rows.items()}
