"""The uwb-workbench MCAP log format, version 1 (docs/log-format.md): write, read, recover.

The only module that opens MCAP files. A log holds every gateway byte chunk as
delivered (lossless raw channels) plus typed tables as columnar JSON batches:
one message carries many rows as parallel arrays, because one message per event
caps Python at about 200k messages/s.
"""

from __future__ import annotations

import contextlib
import json
import logging
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator, Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pajson
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from workbench import __version__
from workbench.batchjson import CompactDecoder, Filled, Layout, Runs
from workbench.errors import LogFormatError
from workbench.ingest import EVENT_COLUMNS, TABLE_OF_KIND, Batch, Columns, ColumnType
from workbench.ingest import GatewayIngest, GatewayStats
from workbench.jsonitems import Codes as _Codes
from workbench.mcapchunk import READ_ERRORS, PendingChunk, ReadAhead
from workbench.mcapchunk import chunk_records as chunk_records  # public here before the split
from workbench.survey import Survey, parse_survey

log = logging.getLogger(__name__)

FORMAT_NAME = "uwb-workbench"
FORMAT_VERSION = "1"
RAW_ENCODING = "application/octet-stream"
RAW_TOPIC_PREFIX = "raw/"
LINK_TOPIC = "link"
SURVEY_ATTACHMENT = "survey.toml"
SCENARIO_ATTACHMENT = "scenario.toml"
#: A gateway's raw chunks are parsed together once this many bytes or this much host time
#: has accumulated (and at every status, flush and close, i.e. at least once a second).
PARSE_BYTES = 256 * 1024
PARSE_WINDOW_NS = 500_000_000
_MAGIC = b"\x89MCAP0\r\n"
_S, _I, _F, _B, _Y = (ColumnType.STR, ColumnType.INT, ColumnType.FLOAT, ColumnType.BOOL,
                      ColumnType.BYTES)
_STATUS_COUNTS = ("lines_ok", "bad_crc", "bad_syntax", "unknown_kind", "bad_version", "too_long",
                  "bad_field", "duplicates", "lseq_gaps", "lines_lost", "reboots", "reconnects")

#: Every table: its columns (docs/architecture.md) in order, with their storage types.
TABLES: dict[str, tuple[tuple[str, ColumnType], ...]] = {
    **{TABLE_OF_KIND[k]: (("t_ns", _I), ("gateway", _S), *cols)
       for k, cols in EVENT_COLUMNS.items()},
    "truth": (("t_ns", _I), ("tag", _S), ("x_m", _F), ("y_m", _F), ("z_m", _F)),
    "ranges": (("t_ns", _I), ("tag", _S), ("anchor", _S), ("range_m", _F), ("var_m2", _F)),
    "tdoa": (("t_ns", _I), ("tag", _S), ("anchor_a", _S), ("anchor_b", _S), ("ddiff_m", _F),
             ("var_m2", _F)),
    "status": (("t_ns", _I), ("gateway", _S), ("port", _S), ("connected", _B),
               *((c, _I) for c in _STATUS_COUNTS)),
    "rejects": (("t_ns", _I), ("gateway", _S), ("reason", _S), ("line", _Y)),
}
#: Tables whose batches belong to one gateway: ``gateway`` is a scalar of the message.
_PER_GATEWAY = {*TABLE_OF_KIND.values(), "rejects"}
#: Columns a batch may omit when every row would be -1 (RX extras of other frames).
_OPTIONAL = {"sync_tx_ts", "poll_tx_ts", "resp_rx_ts", "final_tx_ts"}
#: Extra status fields carried in the messages (not columns of the status table).
_STATUS_EXTRA = (("bytes", _I), ("last_line_t_ns", _I))
_DESCRIPTIONS = {
    _I: "integer; -1 where the field was empty",
    _F: "number; null where the field was empty",
    _Y: "the piece's bytes, each byte as one code point U+0000..U+00FF (latin-1)",
}
#: Worker threads that decode batch groups while a read goes on (chunks have their own).
_WORKERS = 2
_READ_BUFFER = 4 << 20  # bytes


def _json_type(ctype: ColumnType) -> dict[str, Any]:
    base = {_S: "string", _I: "integer", _F: ["number", "null"], _B: "boolean", _Y: "string"}
    item: dict[str, Any] = {"type": base[ctype]}
    if ctype in _DESCRIPTIONS:
        item["description"] = _DESCRIPTIONS[ctype]
    return item


def _message_columns(table: str) -> tuple[tuple[str, ColumnType], ...]:
    """Return the per-row arrays a batch message of ``table`` carries."""
    cols = TABLES[table]
    if table in _PER_GATEWAY:
        cols = tuple(c for c in cols if c[0] != "gateway")
    return cols + (_STATUS_EXTRA if table == "status" else ())


def json_schema(table: str) -> dict[str, Any]:
    """Return the JSON Schema of one batch message of ``table``."""
    props: dict[str, Any] = {}
    required = []
    if table in _PER_GATEWAY:
        props["gateway"] = {"type": "string", "description": "gateway id of every row"}
        required.append("gateway")
    for name, ctype in _message_columns(table):
        props[name] = {"type": "array", "items": _json_type(ctype)}
        if name not in _OPTIONAL:
            required.append(name)
    props["t_ns"]["description"] = "host receive time of each row, ns since the Unix epoch"
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"uwb-workbench {table} batch, format {FORMAT_VERSION}",
        "description": "a columnar batch: parallel arrays of equal length, one entry per row",
        "type": "object",
        "properties": props,
        "required": required,
    }


_LINK_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": f"uwb-workbench gateway link event, format {FORMAT_VERSION}",
    "type": "object",
    "properties": {
        "gateway": {"type": "string"},
        "t_ns": {"type": "integer"},
        "event": {"enum": ["disconnect", "reconnect"]},
        "reason": {"type": "string"},
        "connection": {"type": "integer", "description": "connection number after the event"},
    },
    "required": ["gateway", "t_ns", "event", "reason", "connection"],
}


def _encode_column(values: np.ndarray, ctype: ColumnType) -> list[Any]:
    """Return a JSON-ready list of one column."""
    if ctype is ColumnType.FLOAT:
        out = values.tolist()
        for i in np.flatnonzero(np.isnan(values)).tolist():
            out[i] = None
        return out
    if ctype is ColumnType.BYTES:
        return [bytes(v).decode("latin-1") for v in values]
    return values.tolist()


def _objects(values: list[Any]) -> np.ndarray:
    """Return a 1-D object array of ``values`` (numpy would not nest bytes, but be explicit)."""
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


@dataclass(slots=True)
class _Pending:
    """Rows of one (table, gateway) waiting to become one message."""

    first_t_ns: int
    parts: list[Columns] = field(default_factory=list)
    rows: int = 0


class LogWriter:
    """Writes a uwb-workbench log; every method may raise LogFormatError naming the path.

    ``batch_events`` and ``batch_window_ns`` bound a batch message: it is written
    when it holds that many rows or when host time has moved that far past its
    first row.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        survey: Survey | None = None,
        source: str,
        scenario_toml: str | None = None,
        chunk_size: int = 1 << 20,
        batch_events: int = 4096,
        batch_window_ns: int = 1_000_000_000,
    ) -> None:
        if batch_events < 1 or batch_window_ns <= 0:
            raise LogFormatError(
                f"batch_events ({batch_events}) and batch_window_ns ({batch_window_ns}) "
                "must be positive"
            )
        self._path = Path(path)
        self._failed: str | None = None
        self._closed = False
        self._batch_events = batch_events
        self._window_ns = batch_window_ns
        self._pending: dict[tuple[str, str | None], _Pending] = {}
        self._deadline_ns: int | None = None
        self._next_status_ns: int | None = None
        self._last_t_ns: int | None = None
        self._ingests: dict[str, GatewayIngest] = {}
        #: Raw chunks written but not parsed yet, per gateway (see write_raw).
        self._unparsed: dict[str, list[tuple[int, bytes]]] = {}
        self._unparsed_bytes: dict[str, int] = {}
        self._raw_channel: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        try:
            self._file: IO[bytes] = open(self._path, "wb")
        except OSError as err:
            raise LogFormatError(f"cannot create log {self._path}: {err.strerror}") from err
        try:
            self._start(source, survey, scenario_toml, chunk_size)
        except LogFormatError:
            with contextlib.suppress(OSError):
                self._file.close()
            raise
        log.debug("opened log %s (source %s)", self._path, source)

    def _start(self, source: str, survey: Survey | None, scenario_toml: str | None,
               chunk_size: int) -> None:
        """Write what a truncated file must still hold: format record, survey, scenario."""
        with self._guard():
            self._mcap = Writer(self._file, chunk_size=chunk_size,
                                compression=CompressionType.ZSTD)
            self._mcap.start(profile="", library=f"{FORMAT_NAME}/{__version__}")
            self._mcap.add_metadata(FORMAT_NAME, {
                "format_version": FORMAT_VERSION, "source": source,
                "package_version": __version__,
            })
            if survey is not None:
                self._attach(SURVEY_ATTACHMENT, survey.to_toml())
            if scenario_toml is not None:
                self._attach(SCENARIO_ATTACHMENT, scenario_toml)
            self._channels = {t: self._register(t, json_schema(t)) for t in TABLES}
            self._channels[LINK_TOPIC] = self._register(LINK_TOPIC, _LINK_SCHEMA)
            self._mcap.flush()

    # -- public API -------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """Return the log's path."""
        return self._path

    @property
    def stats(self) -> dict[str, GatewayStats]:
        """Return the cumulative statistics of every gateway, by gateway id."""
        return {g: ing.stats for g, ing in self._ingests.items()}

    def add_gateway(self, gateway: str, port: str) -> None:
        """Register a gateway (its raw channel and its ingest); ``port`` is its pyserial URL."""
        self._check_open()
        if gateway in self._ingests:
            raise LogFormatError(f"gateway {gateway!r} was already added to {self._path}")
        with self._guard():
            self._raw_channel[gateway] = self._mcap.register_channel(
                RAW_TOPIC_PREFIX + gateway, RAW_ENCODING, 0,
                {"gateway": gateway, "port": port},
            )
        self._ingests[gateway] = GatewayIngest(gateway, port)

    def write_raw(self, gateway: str, t_ns: int, data: bytes) -> Batch:
        """Return what was parsed now, after writing ``data`` (received at ``t_ns``) losslessly.

        The raw chunk is written at once. Parsing it into the typed tables is deferred
        until the gateway has ``PARSE_BYTES`` unparsed or ``PARSE_WINDOW_NS`` of host time
        has passed (and at every flush, status, disconnect and close), so that the
        columnar parser sees many serial reads at once; each line keeps its chunk's time.
        """
        ingest = self._ingest_of(gateway)
        with self._guard():
            self._add(self._raw_channel[gateway], t_ns, t_ns, bytes(data),
                      sequence=ingest.stats.reconnects + 1)
        queue = self._unparsed.setdefault(gateway, [])
        queue.append((t_ns, bytes(data)))
        self._unparsed_bytes[gateway] = self._unparsed_bytes.get(gateway, 0) + len(data)
        batch = Batch(gateway, t_ns, {})
        if (self._unparsed_bytes[gateway] >= PARSE_BYTES
                or t_ns - queue[0][0] >= PARSE_WINDOW_NS):
            batch = self._parse_unparsed(gateway)
        self._tick(t_ns)
        return batch

    def _parse_unparsed(self, gateway: str) -> Batch:
        """Return the batch of the gateway's deferred raw chunks, queued for writing."""
        chunks = self._unparsed.pop(gateway, [])
        self._unparsed_bytes[gateway] = 0
        batch = self._ingests[gateway].feed_many(chunks)
        self._add_batch(batch)
        return batch

    def _parse_all(self) -> None:
        for gateway in list(self._unparsed):
            self._parse_unparsed(gateway)

    def mark_disconnect(self, gateway: str, t_ns: int, reason: str) -> Batch:
        """Return what the pending half line yielded; records that the gateway went away."""
        ingest = self._ingest_of(gateway)
        self._parse_unparsed(gateway)
        self._tick(t_ns)
        batch = ingest.disconnected(t_ns)
        self._link(gateway, t_ns, "disconnect", reason, batch)
        return batch

    def mark_reconnect(self, gateway: str, t_ns: int) -> Batch:
        """Return what a pending half line yielded; records that the gateway is back."""
        ingest = self._ingest_of(gateway)
        self._parse_unparsed(gateway)
        self._tick(t_ns)
        batch = ingest.reconnected(t_ns)
        self._link(gateway, t_ns, "reconnect", "", batch)
        return batch

    def write_truth(self, t_ns: Any, tag: Any, x_m: Any, y_m: Any, z_m: Any) -> None:
        """Write ground-truth positions; arrays (N,) of ns and metres, ``tag`` a str or (N,)."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        try:
            tags = np.broadcast_to(np.asarray(tag, dtype=object), t.shape)
        except ValueError:
            raise LogFormatError(
                f"write_truth: tag must be one id or {t.shape[0]} ids, got shape "
                f"{np.shape(tag)}"
            ) from None
        cols = {"t_ns": t, "tag": tags.astype(str).astype(object)}
        for name, v in (("x_m", x_m), ("y_m", y_m), ("z_m", z_m)):
            arr = np.atleast_1d(np.asarray(v, dtype=np.float64))
            if arr.shape != t.shape:
                raise LogFormatError(f"write_truth: {name} has shape {arr.shape}, t_ns {t.shape}")
            cols[name] = arr
        self._write_table("truth", cols)

    def write_truth_table(self, df: pd.DataFrame) -> None:
        """Write a truth table (columns t_ns, tag, x_m, y_m, z_m), as :meth:`write_truth`."""
        self.write_truth(df["t_ns"].to_numpy(), df["tag"].to_numpy(), df["x_m"].to_numpy(),
                         df["y_m"].to_numpy(), df["z_m"].to_numpy())

    def write_ranges(self, df: pd.DataFrame) -> None:
        """Write a ranges table (columns t_ns, tag, anchor, range_m, var_m2)."""
        self._write_table("ranges", _frame_columns("ranges", df))

    def write_tdoa(self, df: pd.DataFrame) -> None:
        """Write a TDoA table (columns t_ns, tag, anchor_a, anchor_b, ddiff_m, var_m2)."""
        self._write_table("tdoa", _frame_columns("tdoa", df))

    def set_survey(self, survey: Survey) -> None:
        """Store ``survey`` in the log; the last one stored is the one the reader returns."""
        self._check_open()
        with self._guard():
            self._attach(SURVEY_ATTACHMENT, survey.to_toml())

    def write_status(self, t_ns: int) -> None:
        """Write a snapshot of every gateway's cumulative statistics at host time ``t_ns``."""
        self._check_open()
        if not self._ingests:
            return
        self._parse_all()
        rows = [ing.stats for ing in self._ingests.values()]
        cols: Columns = {"t_ns": np.full(len(rows), t_ns, dtype=np.int64)}
        for name, _ in (*TABLES["status"][1:], *_STATUS_EXTRA):
            cols[name] = np.array([getattr(s, name) for s in rows])
        self._emit("status", None, [cols])

    def flush(self) -> None:
        """Write every pending batch and close the open chunk, so a crash loses nothing before."""
        self._check_open()
        self._parse_all()
        for key in list(self._pending):
            self._emit_pending(key)
        with self._guard():
            self._mcap.flush()

    def close(self) -> None:
        """Write pending batches, a final status, the index and footer; idempotent."""
        if self._closed:
            return
        try:
            if self._failed is None:
                self.flush()
                if self._last_t_ns is not None:
                    self.write_status(self._last_t_ns)
                with self._guard():
                    self._mcap.finish()
        finally:
            self._closed = True
            with contextlib.suppress(OSError):
                self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------

    @contextlib.contextmanager
    def _guard(self) -> Iterator[None]:
        """Turn an OSError (disk full, device gone) into a LogFormatError naming the path."""
        try:
            yield
        except OSError as err:
            self._failed = err.strerror or str(err)
            raise LogFormatError(
                f"cannot write log {self._path}: {self._failed}; what was written before "
                f"can be read, or rewritten with `uwb-log recover {self._path} FIXED`"
            ) from err

    def _check_open(self) -> None:
        if self._closed:
            raise LogFormatError(f"log {self._path} is closed")
        if self._failed is not None:
            raise LogFormatError(f"log {self._path} failed earlier: {self._failed}")

    def _ingest_of(self, gateway: str) -> GatewayIngest:
        self._check_open()
        try:
            return self._ingests[gateway]
        except KeyError:
            raise LogFormatError(
                f"gateway {gateway!r} is not in {self._path}; call add_gateway first"
            ) from None

    def _attach(self, name: str, text: str) -> None:
        self._mcap.add_attachment(0, self._last_t_ns or 0, name, "application/toml",
                                  text.encode("utf-8"))

    def _register(self, topic: str, schema: dict[str, Any]) -> int:
        data = json.dumps(schema, separators=(",", ":")).encode("utf-8")
        schema_id = self._mcap.register_schema(f"uwb_workbench.{topic}", "jsonschema", data)
        return self._mcap.register_channel(topic, "json", schema_id)

    def _add(self, channel: int, log_t_ns: int, pub_t_ns: int, data: bytes,
             sequence: int | None = None) -> None:
        if sequence is None:
            sequence = self._seq.get(channel, 0)
            self._seq[channel] = sequence + 1
        self._mcap.add_message(channel, log_t_ns, data, pub_t_ns, sequence)
        self._last_t_ns = pub_t_ns if self._last_t_ns is None else max(self._last_t_ns, pub_t_ns)

    def _link(self, gateway: str, t_ns: int, event: str, reason: str, batch: Batch) -> None:
        self._add_batch(batch)
        connection = self._ingests[gateway].stats.reconnects + 1
        body = {"gateway": gateway, "t_ns": t_ns, "event": event, "reason": reason,
                "connection": connection}
        with self._guard():
            self._add(self._channels[LINK_TOPIC], t_ns, t_ns, json.dumps(body).encode())

    def _add_batch(self, batch: Batch) -> None:
        for kind, cols in batch.events.items():
            self._queue(TABLE_OF_KIND[kind], batch.gateway, batch.t_ns, cols)
        if batch.rejects:
            n = len(batch.rejects)
            t_rej = (np.full(n, batch.t_ns, dtype=np.int64) if batch.reject_t_ns is None
                     else batch.reject_t_ns.astype(np.int64))
            self._queue("rejects", batch.gateway, batch.t_ns, {
                "t_ns": t_rej,
                "reason": np.array([r.reason.value for r in batch.rejects], dtype=object),
                "line": _objects([r.line for r in batch.rejects]),
            })

    def _write_table(self, table: str, cols: Columns) -> None:
        """Queue a whole table in parts of at most batch_events rows and one window of time."""
        self._check_open()
        t = cols["t_ns"]
        if len(t) == 0:
            return
        order = np.argsort(t, kind="stable")
        cols = {k: v[order] for k, v in cols.items()}
        t = cols["t_ns"]
        bucket = (t - t[0]) // self._window_ns
        cuts = np.flatnonzero(np.diff(bucket)) + 1
        bounds = np.union1d(cuts, np.arange(0, len(t), self._batch_events)).tolist()
        for start, stop in zip(bounds, [*bounds[1:], len(t)]):
            self._queue(table, None, int(t[start]), {k: v[start:stop] for k, v in cols.items()})
        self._tick(int(t[-1]))

    def _queue(self, table: str, gateway: str | None, t_ns: int, cols: Columns) -> None:
        """Add rows (all at or after ``t_ns``) to their batch, writing the batch first when the
        rows would overflow it in count or in time, and after when it is full."""
        key = (table, gateway)
        pending = self._pending.get(key)
        n = len(cols["t_ns"])
        if pending is not None and (
            pending.rows + n > self._batch_events
            or int(cols["t_ns"].max()) >= pending.first_t_ns + self._window_ns
        ):
            self._emit_pending(key)
            pending = None
        if pending is None:
            pending = self._pending[key] = _Pending(first_t_ns=t_ns)
            due = t_ns + self._window_ns
            self._deadline_ns = due if self._deadline_ns is None else min(self._deadline_ns, due)
        pending.parts.append(cols)
        pending.rows += n
        if pending.rows >= self._batch_events:
            self._emit_pending(key)

    def _tick(self, t_ns: int) -> None:
        """Write batches older than the window and the once-a-second status as host time moves."""
        self._last_t_ns = t_ns if self._last_t_ns is None else max(self._last_t_ns, t_ns)
        if self._deadline_ns is not None and t_ns >= self._deadline_ns:
            for key, p in list(self._pending.items()):
                if t_ns >= p.first_t_ns + self._window_ns:
                    self._emit_pending(key)
            firsts = [p.first_t_ns for p in self._pending.values()]
            self._deadline_ns = min(firsts) + self._window_ns if firsts else None
        if self._next_status_ns is None:
            self._next_status_ns = t_ns + 1_000_000_000
        elif t_ns >= self._next_status_ns:
            self.write_status(t_ns)
            self._next_status_ns = t_ns + 1_000_000_000

    def _emit_pending(self, key: tuple[str, str | None]) -> None:
        pending = self._pending.pop(key)
        self._emit(key[0], key[1], pending.parts)

    def _emit(self, table: str, gateway: str | None, parts: list[Columns]) -> None:
        body: dict[str, Any] = {} if gateway is None else {"gateway": gateway}
        t = np.concatenate([p["t_ns"] for p in parts])
        for name, ctype in _message_columns(table):
            values = np.concatenate([p[name] for p in parts]) if len(parts) > 1 else parts[0][name]
            if name in _OPTIONAL and not np.any(values != -1):
                continue
            body[name] = _encode_column(values, ctype)
        data = json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")
        with self._guard():
            self._add(self._channels[table], int(t[0]), int(t.max()), data)


def _frame_columns(table: str, df: pd.DataFrame) -> Columns:
    """Return the columns of a measurement DataFrame as arrays; raises naming missing columns."""
    spec = TABLES[table]
    missing = [name for name, _ in spec if name not in df.columns]
    if missing:
        raise LogFormatError(f"{table} table lacks column(s) {', '.join(missing)}")
    out: Columns = {}
    for name, ctype in spec:
        col = df[name]
        if ctype is ColumnType.STR:
            out[name] = col.astype(str).to_numpy(dtype=object)
        elif ctype is ColumnType.FLOAT:
            out[name] = col.to_numpy(dtype=np.float64)
        else:
            out[name] = col.to_numpy(dtype=np.int64)
    return out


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

    def messages(self, raw: bool = True) -> Iterator[tuple[str, Message]]:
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


def _arrow_type(ctype: ColumnType) -> pa.DataType:
    return {_S: pa.string(), _I: pa.int64(), _F: pa.float64(), _B: pa.bool_(),
            _Y: pa.string()}[ctype]


def _arrow_schema(table: str) -> pa.Schema:
    fields = [pa.field("gateway", pa.string())] if table in _PER_GATEWAY else []
    fields += [pa.field(n, pa.list_(_arrow_type(c))) for n, c in _message_columns(table)]
    return pa.schema(fields)


class _TableDecoder:
    """Collects the batch messages of one table and decodes them group by group into columns.

    With a pool, each full group is decoded on a worker while reading goes on; its
    future joins ``submitted``, the pass's list of groups in the order they filled up.
    """

    _GROUP_BYTES = 16 << 20

    def __init__(self, table: str, path: Path, pool: ThreadPoolExecutor | None = None,
                 submitted: list[Future[Any]] | None = None) -> None:
        self.table = table
        self._path = path
        self._schema = _arrow_schema(table)
        names = {name for name, _ in _message_columns(table)}
        layout = Layout(_message_columns(table), table in _PER_GATEWAY,
                        frozenset(_OPTIONAL & names))
        self._compact = CompactDecoder(layout) if layout.supported else None
        self._pool = pool
        self._submitted = [] if submitted is None else submitted
        self._payloads: list[bytes] = []
        self._bytes = 0
        self._groups: list[Future[dict[str, Any]]] = []

    def add(self, payload: bytes) -> None:
        """Queue one message's JSON payload."""
        self._payloads.append(payload)
        self._bytes += len(payload)
        if self._bytes >= self._GROUP_BYTES:
            self.close_group()

    def close_group(self, parts: int = 1) -> None:
        """Start decoding the messages queued since the last group (at once, without a pool),
        as up to ``parts`` groups that workers can decode side by side."""
        if not self._payloads:
            return
        payloads, self._payloads, self._bytes = self._payloads, [], 0
        step = -(-len(payloads) // max(1, parts))
        for start in range(0, len(payloads), step):
            group = payloads[start:start + step]
            if self._pool is None:
                done: Future[dict[str, Any]] = Future()
                done.set_result(self._decode(group))  # raises here, as the caller expects
            else:
                done = self._pool.submit(self._decode, group)
                self._submitted.append(done)
            self._groups.append(done)

    def _decode(self, payloads: list[bytes]) -> dict[str, Any]:
        """Return the columns of one group: the compact decoder's, else the general path's."""
        group = None if self._compact is None else self._compact.decode(payloads)
        return self._parse_json(payloads) if group is None else group

    def _parse_json(self, payloads: list[bytes]) -> dict[str, Any]:
        """Return the columns of a group parsed as general JSON (any layout, any writer)."""
        # Line breaks are JSON whitespace outside strings; newline-delimited parsing needs none.
        payloads[:] = [p.replace(b"\n", b" ").replace(b"\r", b" ")
                       if b"\n" in p or b"\r" in p else p for p in payloads]
        # A block must hold the longest message: pyarrow never splits a row across blocks.
        block = max(1 << 22, 2 * max(len(p) for p in payloads))
        buf = b"\n".join(payloads)
        payloads.clear()  # the caller's list too: the messages now live in buf only
        opts = pajson.ParseOptions(explicit_schema=self._schema, unexpected_field_behavior="ignore")
        try:
            tab = pajson.read_json(pa.BufferReader(buf), parse_options=opts,
                                   read_options=pajson.ReadOptions(block_size=block))
        except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
            raise LogFormatError(f"{self._path}: a {self.table} batch is malformed: {err}") from err
        del buf
        group = self._columns(tab)
        del tab
        pa.default_memory_pool().release_unused()  # the group now lives in numpy memory
        return group

    def _columns(self, tab: pa.Table) -> dict[str, Any]:
        t_col = tab.column("t_ns")
        if t_col.null_count:
            raise LogFormatError(f"{self._path}: a {self.table} batch has no t_ns array")
        lengths = pc.list_value_length(t_col).to_numpy().astype(np.int64)
        cols: dict[str, Any] = {}
        for name, ctype in TABLES[self.table]:
            if name == "gateway" and self.table in _PER_GATEWAY:
                enc = tab.column(name).combine_chunks().dictionary_encode()
                codes = np.repeat(enc.indices.to_numpy(zero_copy_only=False).astype(np.int32),
                                  lengths)
                cols[name] = _Codes(codes, enc.dictionary.to_pylist())
            else:
                cols[name] = self._flatten(name, ctype, tab.column(name), lengths)
        return cols

    def _flatten(self, name: str, ctype: ColumnType, col: pa.ChunkedArray,
                 lengths: np.ndarray) -> Any:
        col_lengths = pc.fill_null(pc.list_value_length(col), -1).to_numpy()
        valid = col_lengths >= 0
        if not valid.all() and name not in _OPTIONAL:
            raise LogFormatError(f"{self._path}: a {self.table} batch lacks its {name} array")
        if np.any(col_lengths[valid] != lengths[valid]):
            raise LogFormatError(
                f"{self._path}: a {self.table} batch has a {name} array of another length"
            )
        values = _arrow_to_numpy(pc.list_flatten(col).combine_chunks(), ctype)
        if valid.all():
            return values
        out = np.full(int(lengths.sum()), -1, dtype=np.int64)
        out[np.repeat(valid, lengths)] = values
        return out

    def frame(self) -> pd.DataFrame:
        """Return the decoded table, sorted by t_ns (stable)."""
        self.close_group()
        groups, self._groups = self._groups, []
        return _frame_of_groups(self.table, [g.result() for g in groups], self._pool)


def _frame_of_groups(table: str, groups: list[dict[str, Any]],
                     pool: ThreadPoolExecutor | None = None) -> pd.DataFrame:
    """Return the table made of column groups (numpy arrays, or _Codes for strings), sorted
    stably by t_ns; with a pool, its columns are merged and sorted in parallel."""
    if not groups:
        return empty_table(table)
    t = np.concatenate([g.pop("t_ns") for g in groups])
    order = np.argsort(t, kind="stable") if len(t) > 1 and np.any(t[1:] < t[:-1]) else None

    def column(spec: tuple[str, ColumnType]) -> Any:
        name, ctype = spec
        if name == "t_ns":
            return t if order is None else t[order]
        # Each group's column is freed once merged, so the groups shrink as columns are made.
        return _sorted_column([g.pop(name) for g in groups], ctype, order)

    specs = TABLES[table]
    cols = list(map(column, specs) if pool is None else pool.map(column, specs))
    return pd.DataFrame(dict(zip([name for name, _ in specs], cols)), copy=False)


def _sorted_column(parts: list[Any], ctype: ColumnType, order: np.ndarray | None) -> Any:
    """Return one column of the frame: its group parts joined and put in ``order``."""
    fills = {p.value for p in parts if isinstance(p, Filled)}
    if len(fills) == 1 and all(isinstance(p, Filled) for p in parts):
        return np.full(sum(p.rows for p in parts), fills.pop(), dtype=np.int64)
    if fills:
        parts = [np.full(p.rows, p.value, dtype=np.int64) if isinstance(p, Filled) else p
                 for p in parts]
    if ctype is ColumnType.STR:
        merged = _merge_codes(parts)
        del parts[:]  # the caller's list too: each part is freed before the sorted copy
        codes = merged.codes if order is None else merged.codes[order]
        return pd.Categorical.from_codes(codes,
                                         categories=pd.Index(merged.categories, dtype="str"))
    col = np.concatenate(parts)
    del parts[:]
    return col if order is None else col[order]


def _arrow_to_numpy(arr: pa.Array, ctype: ColumnType) -> Any:
    """Return one flattened Arrow column as numpy (strings as codes into categories)."""
    # np.array(...) copies out of Arrow's pool, which can then return the parse buffers.
    if ctype is ColumnType.STR:
        enc = arr.dictionary_encode()
        return _Codes(np.array(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int32),
                      enc.dictionary.to_pylist())
    if ctype is ColumnType.BYTES:
        return _objects([s.encode("latin-1") for s in arr.to_pylist()])
    if ctype is ColumnType.INT:
        arr = pc.fill_null(arr, -1)
    dtype = {_I: np.int64, _F: np.float64, _B: bool}[ctype]
    return np.array(arr.to_numpy(zero_copy_only=False), dtype=dtype)


def _merge_codes(parts: list[_Codes | Runs]) -> _Codes:
    """Return one code column over the sorted union of the parts' categories."""
    union = sorted(set().union(*(p.categories for p in parts)))
    if all(isinstance(p, _Codes) and p.categories == union for p in parts):
        return _Codes(np.concatenate([p.codes for p in parts]), union)  # nothing to remap
    index = {c: i for i, c in enumerate(union)}
    remapped = []
    for p in parts:
        lut = np.array([index[c] for c in p.categories], dtype=np.int32)
        remapped.append(lut[p.codes] if len(p.codes) else p.codes.astype(np.int32))
    if all(isinstance(p, Runs) for p in parts):  # one string per message: expanded once
        return _Codes(np.repeat(np.concatenate(remapped), np.concatenate([p.rows for p in parts])),
                      union)
    expanded = [np.repeat(codes, p.rows) if isinstance(p, Runs) else codes
                for codes, p in zip(remapped, parts)]
    return _Codes(np.concatenate(expanded), union)


def empty_table(table: str) -> pd.DataFrame:
    """Return a table with no rows and the columns and dtypes of a decoded one."""
    cols = {name: _sorted_column([_Codes(np.empty(0, dtype=np.int32), [])], c, None)
            if c is ColumnType.STR else
            np.empty(0, dtype={_I: np.int64, _F: np.float64, _B: bool, _Y: object}[c])
            for name, c in TABLES[table]}
    return pd.DataFrame(cols, copy=False)


def _compact(table: str, parts: list[Columns]) -> dict[str, Any]:
    """Return in-memory column parts (the reparse path) as one group of compact columns."""
    group: dict[str, Any] = {}
    for name, ctype in TABLES[table]:
        values = np.concatenate([p[name] for p in parts])
        if ctype is ColumnType.STR:
            cats, codes = np.unique(values.astype(str), return_inverse=True)
            group[name] = _Codes(codes.astype(np.int32), cats.tolist())
        elif ctype is ColumnType.BYTES:
            group[name] = _objects(list(values))
        else:
            group[name] = values.astype({_I: np.int64, _F: np.float64, _B: bool}[ctype])
    return group


class _Rows:
    """Rows of one table arriving in small parts, compacted into groups as they pile up."""

    _GROUP_ROWS = 1 << 16

    def __init__(self, table: str) -> None:
        self.table = table
        self._parts: list[Columns] = []
        self._rows = 0
        self._groups: list[dict[str, Any]] = []

    def add(self, cols: Columns) -> None:
        """Append one part (the table's columns, equal lengths)."""
        self._parts.append(cols)
        self._rows += len(cols["t_ns"])
        if self._rows >= self._GROUP_ROWS:
            self._close_group()

    def _close_group(self) -> None:
        if self._parts:
            self._groups.append(_compact(self.table, self._parts))
        self._parts, self._rows = [], 0

    def frame(self) -> pd.DataFrame:
        """Return the table of every row added."""
        self._close_group()
        groups, self._groups = self._groups, []
        return _frame_of_groups(self.table, groups)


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
        decoders = {t: _TableDecoder(t, scan.stream.path, pool, submitted) for t in from_batches}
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
        **{t: frames.get(t, empty_table(t)) for t in TABLES},
    )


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
        self._rows = {t: _Rows(t) for t in _EVENT_TABLES}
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
                "line": _objects([r.line for r in batch.rejects]),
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


# -- recovery -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What :func:`recover` copied, and where and why reading the source stopped."""

    src: Path
    dst: Path
    messages: int
    channels: int
    metadata: int
    attachments: int
    truncated: bool
    detail: str  # the read error at the cut, "" when the source was complete


def recover(src: str | Path, dst: str | Path) -> RecoverReport:
    """Return a report after rewriting every complete record of ``src`` into an indexed ``dst``."""
    src_p, dst_p = Path(src), Path(dst)
    if dst_p.exists() and src_p.exists() and dst_p.samefile(src_p):
        raise LogFormatError(f"recover: {dst_p} is the source file; choose another output")
    stream = _Stream(src_p)
    records = stream.records()
    try:
        out = open(dst_p, "wb")
    except OSError as err:
        raise LogFormatError(f"cannot create {dst_p}: {err.strerror}") from err
    try:
        counts = _copy_records(records, Writer(out, compression=CompressionType.ZSTD))
    except OSError as err:
        raise LogFormatError(f"cannot write {dst_p}: {err.strerror}") from err
    finally:
        out.close()
    log.info("recovered %d messages from %s into %s (cut: %s)", counts[0], src_p, dst_p,
             stream.cut or "none")
    return RecoverReport(src_p, dst_p, *counts, stream.cut is not None, stream.cut or "")


def _copy_records(records: Iterator[Any], writer: Writer) -> tuple[int, int, int, int]:
    """Return (messages, channels, metadata, attachments) after copying ``records``."""
    schemas: dict[int, int] = {0: 0}
    channels: dict[int, int] = {}
    n_msg = n_meta = n_att = 0
    started = False
    for rec in records:
        if isinstance(rec, Header):
            writer.start(profile=rec.profile, library=rec.library)
            started = True
        elif not started:
            writer.start()
            started = True
        if isinstance(rec, Schema):
            schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
        elif isinstance(rec, Channel):
            channels[rec.id] = writer.register_channel(
                rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
            )
        elif isinstance(rec, Message) and rec.channel_id in channels:
            writer.add_message(channels[rec.channel_id], rec.log_time, rec.data,
                               rec.publish_time, rec.sequence)
            n_msg += 1
        elif isinstance(rec, Metadata):
            writer.add_metadata(rec.name, rec.metadata)
            n_meta += 1
        elif isinstance(rec, Attachment):
            writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type,
                                  rec.data)
            n_att += 1
    if not started:
        writer.start()
    writer.finish()
    return n_msg, len(channels), n_meta, n_att
