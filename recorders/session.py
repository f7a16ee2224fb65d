"""A recording session: reader threads -> one queue -> one writer thread -> LogWriter.

Only the writer thread touches the MCAP writer. Each read is stamped with its
receive time. The writer takes the queue every ``batch_s`` (50 ms); a
gateway's reads taken together are written as one raw chunk stamped with the
last read's time, as long as they span at most ``coalesce_s`` (0.25 s, reached
only when the writer is behind). The bytes are unchanged; fewer, larger
chunks cost far less to parse.

The writer flushes every ``flush_interval_s`` (0.5 s), so a recorder killed
with SIGKILL loses at most that much plus what was still queued; ``recover``
rewrites the rest into a complete file. A write failure (disk full, device
gone) stops the session with the writer's one-line message; what was flushed
stays readable.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import serial

from recorders.errors import PortError, RecorderError
from recorders.ports import (
    Chunk,
    Idle,
    LinkChange,
    OpenFailure,
    PortReader,
    PortSpec,
    PortState,
    classify,
    describe,
    open_port,
)
from workbench.gateway.ingest import Batch, GatewayStats
from workbench.logformat.schema import PARSE_WINDOW_NS
from workbench.logformat.writer import LogWriter
from workbench.model.errors import LogFormatError
from workbench.model.survey import Survey

log = logging.getLogger(__name__)

_NS_PER_S = 1_000_000_000
_END = object()
#: At most this many queued items are taken at once, and merged into one chunk.
_MAX_TAKE = 8192
_MAX_RUN = 4096
#: A live recording takes the queue without waiting for reads to pile up, keeps each read
#: a chunk of its own (its lines keep their read time), parses what it took once the queue
#: is drained (every read at once when it keeps up, many in one pass when behind), and has
#: each reader report a quiet port after this many seconds (an
#: :class:`~recorders.ports.Idle`: the pipeline's watermark).
_LIVE_IDLE_S = 0.005


@dataclass(frozen=True, slots=True)
class RecordConfig:
    """What to record and how; ``duration_s`` None records until stopped."""

    out: Path
    ports: tuple[PortSpec, ...]
    survey: Survey | None = None
    duration_s: float | None = None
    flush_interval_s: float = 0.5
    silent_after_s: float = 5.0
    overwrite: bool = False
    #: The writer takes the queue at most this often; a gateway's reads meanwhile are one chunk.
    batch_s: float = 0.05
    #: When the writer is behind, a gateway's queued reads within this span become one chunk.
    coalesce_s: float = 0.25
    #: Called by the writer thread with each parsed batch once it is in the file (live
    #: localisation); it must return at once. A tap that raises is dropped with a warning.
    tap: Callable[[Batch], None] | None = None


@dataclass(frozen=True, slots=True)
class GatewayView:
    """One gateway as the status display sees it: reader state plus cumulative counts."""

    gateway: str
    url: str
    state: str  # a PortState value, or "silent"
    silent_s: float
    last_error: str
    stats: GatewayStats


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The whole session at one moment, for the live status table."""

    elapsed_s: float
    gateways: tuple[GatewayView, ...]
    queued: int


@dataclass(frozen=True, slots=True)
class RecordResult:
    """How a session ended: final per-gateway statistics, the write error if any, and the
    gateways whose port never opened during the whole session (with the last reason)."""

    out: Path
    elapsed_s: float
    gateways: dict[str, GatewayStats]
    urls: dict[str, str]
    error: str | None = None
    peak_queued: int = 0
    absent: dict[str, str] = field(default_factory=dict)

    def lines_per_s(self, gateway: str) -> float:
        """Return the accepted lines per second of ``gateway`` over the session."""
        return self.gateways[gateway].lines_ok / self.elapsed_s if self.elapsed_s > 0 else 0.0


def coalesce(items: list[object], window_ns: int) -> list[object]:
    """Return ``items`` with runs of one gateway's chunks merged, order kept per gateway.

    Chunks of a gateway are merged while their receive times stay within
    ``window_ns`` of the run's first and no link change of that gateway comes
    between; the merged chunk carries the last read's receive time (every byte
    of it had arrived by then). Items of other gateways and sentinels pass through.
    """
    out: list[object] = []
    runs: dict[str, list[Chunk]] = {}

    def close(gateway: str) -> None:
        run = runs.pop(gateway, None)
        if run:
            data = run[0].data if len(run) == 1 else b"".join(c.data for c in run)
            out.append(Chunk(gateway, run[-1].t_ns, data))

    for item in items:
        if isinstance(item, Chunk):
            run = runs.get(item.gateway)
            if run and (item.t_ns - run[0].t_ns > window_ns or len(run) >= _MAX_RUN):
                close(item.gateway)
            runs.setdefault(item.gateway, []).append(item)
            continue
        if isinstance(item, LinkChange | Idle):
            close(item.gateway)
        else:
            for gateway in list(runs):
                close(gateway)
        out.append(item)
    for gateway in list(runs):
        close(gateway)
    return out


class _WriterThread(threading.Thread):
    """Drains the queue into the LogWriter; flushes on a timer; the only user of ``writer``."""

    def __init__(
        self, writer: LogWriter, inbox: queue.Queue[object], stop: threading.Event,
        flush_interval_s: float, coalesce_s: float, batch_s: float,
        tap: Callable[[Batch], None] | None = None,
    ) -> None:
        super().__init__(name="mcap-writer", daemon=True)
        self.tap = tap
        if tap is not None:
            writer.on_batch = self._tapped
        self.writer, self.inbox, self.stop = writer, inbox, stop
        self.flush_interval_s = flush_interval_s
        self.coalesce_ns = round(coalesce_s * _NS_PER_S)
        self.batch_s = batch_s
        self.error: str | None = None
        self.stats: dict[str, GatewayStats] = writer.stats
        self.peak_queued = 0
        self._last_flush = time.monotonic()
        self._last_data = time.monotonic()
        self._last_status = time.monotonic()

    def run(self) -> None:
        try:
            done = False
            while not done:
                for item in coalesce(self._take(), self.coalesce_ns):
                    if item is _END:
                        done = True
                        break
                    self._handle(item)
                if self.tap is not None:  # live: the rows of every read taken, at once
                    self.writer.parse_pending()
                self._tick()
        except LogFormatError as err:
            self.error = str(err)
            self.stop.set()
        finally:
            self._close()

    def _take(self) -> list[object]:
        """Return the queued items: waits briefly for the first, then takes what is there."""
        try:
            items = [self.inbox.get(timeout=min(0.1, self.flush_interval_s))]
        except queue.Empty:
            return []
        if self.batch_s > 0:
            time.sleep(self.batch_s)  # let reads pile up: fewer, larger chunks to parse
        with contextlib.suppress(queue.Empty):
            while len(items) < _MAX_TAKE:
                items.append(self.inbox.get_nowait())
        return items

    def _tapped(self, batch: Batch) -> None:
        """Hand a parsed batch to the tap; a tap that raises is dropped, the recording goes on."""
        if self.tap is None:
            return
        try:
            self.tap(batch)
        except Exception as err:  # the recording goes on without it
            log.warning("live output stopped (%s: %s); recording goes on",
                        type(err).__name__, err)
            self.tap = None

    def _handle(self, item: object) -> None:
        w = self.writer
        if isinstance(item, Chunk):
            w.write_raw(item.gateway, item.t_ns, item.data)
            self._last_data = time.monotonic()
        elif isinstance(item, Idle):
            if self.tap is not None:  # the rows read before it first, then the watermark
                w.parse_pending(item.gateway)
                self._tapped(Batch(item.gateway, item.t_ns, {}))
        elif isinstance(item, LinkChange):
            if item.up:
                w.mark_reconnect(item.gateway, item.t_ns)
            else:
                w.mark_disconnect(item.gateway, item.t_ns, item.reason)

    def _tick(self) -> None:
        now = time.monotonic()
        self.peak_queued = max(self.peak_queued, self.inbox.qsize())
        if now - self._last_flush < self.flush_interval_s:
            return
        # While bytes flow the writer adds a status row every second of host time
        # by itself; when every gateway is silent, do it here.
        if now - self._last_data >= 1.0 and now - self._last_status >= 1.0:
            self.writer.write_status(time.time_ns())
            self._last_status = now
        self.writer.flush()
        self.stats = self.writer.stats
        self._last_flush = now

    def _close(self) -> None:
        try:
            self.writer.close()
        except LogFormatError as err:
            self.error = self.error or str(err)
        self.stats = self.writer.stats


class Recorder:
    """One session: open the ports and the output, run, and finish the file properly."""

    def __init__(self, cfg: RecordConfig, stop: threading.Event | None = None) -> None:
        if not cfg.ports:
            raise RecorderError("no port to record; give at least one --port")
        self.cfg = cfg
        self.stop = stop or threading.Event()
        self._inbox: queue.Queue[object] = queue.Queue()
        self._readers: list[PortReader] = []
        self._writer: _WriterThread | None = None
        self._t0 = time.monotonic()
        self._silent: set[str] = set()

    def start(self) -> None:
        """Open ports and output and start the threads; raises RecorderError / LogFormatError."""
        _check_output(self.cfg.out, self.cfg.overwrite)
        first = _first_open(self.cfg.ports)
        try:
            writer = LogWriter(self.cfg.out, survey=self.cfg.survey, source="uwb-record",
                               parse_window_ns=PARSE_WINDOW_NS)
        except LogFormatError:
            _close_all([ser for ser, _ in first])
            raise
        for spec, (ser, _) in zip(self.cfg.ports, first, strict=True):
            writer.add_gateway(spec.gateway, spec.url, connected=ser is not None)
        live = self.cfg.tap is not None
        self._writer = _WriterThread(writer, self._inbox, self.stop, self.cfg.flush_interval_s,
                                     0.0 if live else self.cfg.coalesce_s,
                                     0.0 if live else self.cfg.batch_s, self.cfg.tap)
        self._writer.start()
        inbox: queue.Queue[Chunk | LinkChange | Idle] = self._inbox  # type: ignore[assignment]
        for spec, (ser, why) in zip(self.cfg.ports, first, strict=True):
            self._readers.append(PortReader(spec, inbox, self.stop, ser, first_error=why,
                                            idle_s=_LIVE_IDLE_S if live else None))
        self._t0 = time.monotonic()
        for r in self._readers:
            r.start()

    @property
    def failed(self) -> bool:
        """Return True when the writer has stopped on an error."""
        return self._writer is not None and self._writer.error is not None

    def expired(self) -> bool:
        """Return True when the configured duration is over."""
        d = self.cfg.duration_s
        return d is not None and time.monotonic() - self._t0 >= d

    def snapshot(self) -> Snapshot:
        """Return the current state of every gateway (thread-safe reads of published values)."""
        assert self._writer is not None
        stats = self._writer.stats
        now = time.monotonic()
        views = []
        for r in self._readers:
            idle_s = now - r.last_data_s
            state = r.state.value
            if r.state is PortState.CONNECTED and idle_s >= self.cfg.silent_after_s:
                state = "silent"
            self._note_silence(r.spec.gateway, state == "silent", idle_s)
            views.append(GatewayView(r.spec.gateway, r.spec.url, state, idle_s, r.last_error,
                                     stats[r.spec.gateway]))
        return Snapshot(now - self._t0, tuple(views), self._inbox.qsize())

    def _note_silence(self, gateway: str, silent: bool, idle_s: float) -> None:
        if silent and gateway not in self._silent:
            log.warning("gateway %s: no data for %.0f s", gateway, idle_s)
            self._silent.add(gateway)
        elif not silent and gateway in self._silent:
            log.warning("gateway %s: data again", gateway)
            self._silent.discard(gateway)

    def finish(self) -> RecordResult:
        """Return the result after stopping readers, draining the queue and closing the file."""
        self.stop.set()
        for r in self._readers:
            r.join()
        assert self._writer is not None
        self._inbox.put(_END)
        self._writer.join()
        elapsed = time.monotonic() - self._t0
        absent = {r.spec.gateway: r.last_error for r in self._readers if r.connections == 0}
        return RecordResult(
            out=self.cfg.out,
            elapsed_s=elapsed,
            gateways=dict(self._writer.stats),
            urls={s.gateway: s.url for s in self.cfg.ports},
            error=self._writer.error,
            peak_queued=self._writer.peak_queued,
            absent=absent,
        )


def _check_output(out: Path, overwrite: bool) -> None:
    """Raise RecorderError when ``out`` cannot or should not be written (before opening ports)."""
    if out.is_dir():
        raise RecorderError(f"cannot write {out}: it is a directory")
    if out.exists() and not overwrite:
        raise RecorderError(f"{out} exists; choose another --out or pass --force to overwrite")
    parent = out.parent
    if not parent.is_dir():
        raise RecorderError(f"cannot write {out}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise RecorderError(f"cannot write {out}: permission denied")


def _first_open(specs: tuple[PortSpec, ...]) -> list[tuple[serial.SerialBase | None, str]]:
    """Return each port opened, or (None, why) when missing for now; PortError when hopeless."""
    opened: list[tuple[serial.SerialBase | None, str]] = []
    for spec in specs:
        try:
            opened.append((open_port(spec.url), ""))
        except (OSError, serial.SerialException, PortError) as err:
            if classify(err) is OpenFailure.FATAL:
                _close_all([ser for ser, _ in opened])
                raise PortError(_fatal_message(spec, err)) from err
            why = describe(err)
            log.warning("gateway %s: port %s not available (%s); retrying",
                        spec.gateway, spec.url, why)
            opened.append((None, why))
    return opened


def _fatal_message(spec: PortSpec, err: BaseException) -> str:
    if isinstance(err, PortError):
        return str(err)
    text = f"cannot open port {spec.url}: {describe(err)}"
    if getattr(err, "errno", None) in (errno.EACCES, errno.EPERM):
        text += " (is your user in the group that owns the device, e.g. dialout?)"
    return text


def _close_all(ports: list[serial.SerialBase | None]) -> None:
    for ser in ports:
        if ser is not None:
            ser.close()


def record(
    cfg: RecordConfig,
    *,
    stop: threading.Event | None = None,
    on_tick: Callable[[Snapshot], None] | None = None,
    tick_s: float = 0.25,
) -> RecordResult:
    """Return the result of recording until ``stop`` is set, the duration ends or a write fails.

    ``on_tick`` receives a :class:`Snapshot` every ``tick_s`` (the live table).
    """
    rec = Recorder(cfg, stop)
    rec.start()
    try:
        while not rec.stop.wait(tick_s):
            snap = rec.snapshot()
            if on_tick is not None:
                on_tick(snap)
            if rec.expired() or rec.failed:
                break
    finally:
        result = rec.finish()
    return result
