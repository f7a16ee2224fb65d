"""LogWriter: gateway bytes and tables -> an indexed MCAP log (raw channels + JSON batches)."""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import pandas as pd
from mcap.writer import CompressionType, Writer

from workbench import __version__
from workbench.gateway.ingest import (
    TABLE_OF_KIND,
    Batch,
    Columns,
    ColumnType,
    GatewayIngest,
    GatewayStats,
)
from workbench.logformat.schema import (
    _LINK_SCHEMA,
    _OPTIONAL,
    _STATUS_EXTRA,
    FORMAT_NAME,
    FORMAT_VERSION,
    LINK_TOPIC,
    PARSE_BYTES,
    PARSE_WINDOW_NS,
    RAW_ENCODING,
    RAW_TOPIC_PREFIX,
    SCENARIO_ATTACHMENT,
    SENSOR_TABLES,
    SURVEY_ATTACHMENT,
    TABLES,
    _message_columns,
    json_schema,
    object_column,
)
from workbench.model.errors import LogFormatError
from workbench.model.survey import Survey

log = logging.getLogger(__name__)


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
        parse_window_ns: int = PARSE_WINDOW_NS,
    ) -> None:
        if batch_events < 1 or batch_window_ns <= 0:
            raise LogFormatError(
                f"batch_events ({batch_events}) and batch_window_ns ({batch_window_ns}) "
                "must be positive"
            )
        self._path = Path(path)
        #: Called with every parsed batch as it is queued for writing (a live pipeline);
        #: it must return at once.
        self.on_batch: Callable[[Batch], None] | None = None
        self._failed: str | None = None
        self._closed = False
        self._batch_events = batch_events
        self._parse_window_ns = parse_window_ns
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

    def add_gateway(self, gateway: str, port: str, connected: bool = True) -> None:
        """Register a gateway (its raw channel and its ingest); ``port`` is its pyserial URL.

        ``connected``: whether its port is open now (False: it has not opened yet, and its
        status rows say so until it does)."""
        self._check_open()
        if gateway in self._ingests:
            raise LogFormatError(f"gateway {gateway!r} was already added to {self._path}")
        with self._guard():
            self._raw_channel[gateway] = self._mcap.register_channel(
                RAW_TOPIC_PREFIX + gateway, RAW_ENCODING, 0,
                {"gateway": gateway, "port": port},
            )
        self._ingests[gateway] = GatewayIngest(gateway, port, connected)

    def write_raw(self, gateway: str, t_ns: int, data: bytes) -> Batch:
        """Return what was parsed now, after writing ``data`` (received at ``t_ns``) losslessly.

        The raw chunk is written at once. Parsing it into the typed tables is deferred
        until the gateway has ``PARSE_BYTES`` unparsed or ``parse_window_ns`` of host time
        (default ``PARSE_WINDOW_NS``; a live recording parses sooner) has passed (and at
        every flush, status, disconnect and close), so that the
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
                or t_ns - queue[0][0] >= self._parse_window_ns):
            batch = self._parse_unparsed(gateway)
        self._tick(t_ns)
        return batch

    def parse_pending(self, gateway: str | None = None) -> None:
        """Parse the deferred raw chunks of ``gateway`` (None: of every gateway) now, so a
        live tap has every row read so far."""
        for g in [gateway] if gateway is not None else list(self._unparsed):
            self._ingest_of(g)
            if self._unparsed.get(g):
                self._parse_unparsed(g)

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

    def write_sensor(self, table: str, df: pd.DataFrame) -> None:
        """Write a sensor table (one of SENSOR_TABLES, with its columns: t_ns, tag, values)."""
        if table not in SENSOR_TABLES:
            raise LogFormatError(
                f"{table!r} is not a sensor table; sensor tables are {', '.join(SENSOR_TABLES)}"
            )
        self._write_table(table, _frame_columns(table, df))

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
        if self.on_batch is not None and batch.events:
            self.on_batch(batch)
        for kind, cols in batch.events.items():
            self._queue(TABLE_OF_KIND[kind], batch.gateway, batch.t_ns, cols)
        if batch.rejects:
            n = len(batch.rejects)
            t_rej = (np.full(n, batch.t_ns, dtype=np.int64) if batch.reject_t_ns is None
                     else batch.reject_t_ns.astype(np.int64))
            self._queue("rejects", batch.gateway, batch.t_ns, {
                "t_ns": t_rej,
                "reason": np.array([r.reason.value for r in batch.rejects], dtype=object),
                "line": object_column([r.line for r in batch.rejects]),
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
