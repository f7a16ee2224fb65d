"""The live pipeline in a process of its own, beside the recorder (``uwb-record --live``).

The recorder's writer thread hands each parsed batch to :meth:`LiveProcess.put`, which
appends it to a bounded queue and returns (when the queue is full the oldest batch is
dropped and counted). A sender thread takes what is queued and writes it, as numpy
columns, down a pipe to the live process; there :func:`serve` feeds the same
:class:`~workbench.replay.live.LiveFeed`, :class:`~workbench.replay.live.LiveThread` and
:class:`~workbench.replay.live.LivePipeline` that ran in the recorder before, and owns the
outputs (MQTT, Rerun). A back channel carries the live process's log records, a status
every quarter second (fixes published, the outputs' counters, lines dropped) and, at the
end, its report (latency, time per run).

Why a process: the pipeline, the outputs and the recorder's readers and writer no longer
share one interpreter lock, so neither waits for the other; and a crash or stall of the
live process cannot touch the recording. It is started with "spawn" (the recorder has
threads: no fork), ignoring SIGINT (Ctrl-C in a terminal reaches the whole process
group; the recorder ends the live process when the session ends). It ends by itself when
the recorder goes away (the end of its pipe).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import multiprocessing as mp
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from workbench.gateway.ingest import Batch
from workbench.model.errors import WorkbenchError
from workbench.model.sinks import SinkCounts
from workbench.model.survey import Survey

if TYPE_CHECKING:
    from workbench.replay.live import LiveFeed, LivePipeline, LiveThread

log = logging.getLogger(__name__)

#: How often the live process reports its status, s.
STATUS_S = 0.25
#: How long the live process may take to start (imports, outputs), s.
START_TIMEOUT_S = 120.0
#: How often a thread holding the interpreter lock lets another run, s.
SWITCH_INTERVAL_S = 0.001


class LiveProcessError(WorkbenchError):
    """The live process could not start: its one-line reason."""


@dataclass(frozen=True)
class LiveSpec:
    """What the live process runs: the methods over ``survey`` (``config`` overrides), the
    gateways awaited from the start, and the outputs (an MQTT URL; Rerun ``spawn``,
    ``connect`` URL, ``rrd`` file)."""

    survey: Survey
    methods: tuple[str, ...]
    config: Path | None = None
    gateways: tuple[str, ...] = ()
    mqtt: str | None = None
    spawn: bool = False
    connect: str | None = None
    rrd: Path | None = None


@dataclass(frozen=True)
class LiveStatus:
    """The live process's counters: fixes published, each output's counters, input lines
    dropped (the pipeline behind) and late, and why the pipeline stopped (None: it runs)."""

    published: int = 0
    sinks: tuple[SinkCounts, ...] = ()
    dropped_lines: int = 0
    late_rows: int = 0
    error: str | None = None


@dataclass(frozen=True)
class LiveReport:
    """The live process's final status, every fix's latency (first report -> published,
    ms), every batch's input lag (read -> the process's feed, ms), its cost line, and per
    stage of a fix (:data:`~workbench.replay.live_stages.STAGES`) each traced fix's ms."""

    status: LiveStatus
    latency_ms: np.ndarray = field(default_factory=lambda: np.empty(0))
    input_lag_ms: np.ndarray = field(default_factory=lambda: np.empty(0))
    cost_line: str = ""
    stages_ms: dict[str, np.ndarray] = field(default_factory=dict)


# --- the live process -----------------------------------------------------------------


class _Back:
    """The back channel, for any thread of the live process; a closed one is ignored."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn
        self._lock = threading.Lock()

    def send(self, *msg: Any) -> None:
        with self._lock, contextlib.suppress(OSError, ValueError):
            self.conn.send(msg)


class _BackHandler(logging.Handler):
    """Log records of the live process go to the recorder, which shows them."""

    def __init__(self, back: _Back) -> None:
        super().__init__(logging.WARNING)
        self.back = back

    def emit(self, record: logging.LogRecord) -> None:
        # the recorder shows the records of its packages' loggers: another's under this one
        name = record.name if record.name.split(".")[0] in ("workbench", "recorders") else __name__
        self.back.send("log", name, record.levelno, record.getMessage())


def serve(spec: LiveSpec, inbox: Connection, back_conn: Connection) -> None:
    """Run the live pipeline on the batches arriving on ``inbox`` until None or its end;
    report on ``back_conn`` (the live process's main function)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the recorder ends this process
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # a finished fix goes out without waiting a run
    back = _Back(back_conn)
    root = logging.getLogger()
    root.addHandler(_BackHandler(back))
    root.setLevel(logging.WARNING)
    logging.captureWarnings(True)  # to the recorder, never on the terminal
    try:
        _serve(spec, inbox, back)
    except Exception as err:  # one line, in the recorder, never a traceback
        back.send("log", __name__, logging.ERROR,
                  f"the live process failed: {type(err).__name__}: {err}")
        raise SystemExit(1) from None


def _serve(spec: LiveSpec, inbox: Connection, back: _Back) -> None:
    try:
        pipeline = _open(spec)
    except Exception as err:  # the recorder says it in one line and does not start
        back.send("error", str(err) if isinstance(err, WorkbenchError)
                  else f"{type(err).__name__}: {err}")
        return
    from workbench.replay.live import LiveFeed, LiveThread

    feed = LiveFeed()
    thread = LiveThread(feed, pipeline)
    thread.start()
    back.send("ready")
    _receive(inbox, feed, thread, back)
    thread.finish()
    final = pipeline.outputs.close()
    lag = np.array(feed.input_lag_ns, dtype=np.int64) * 1e-6
    back.send("final", LiveReport(_status(thread, final), pipeline.latency_ms(), lag,
                                  thread.cost_line(), pipeline.stages.ms()))


def _open(spec: LiveSpec) -> LivePipeline:
    """Return the pipeline of ``spec`` with its outputs open (methods checked first)."""
    from workbench.live.mqtt import open_mqtt_sink
    from workbench.live.outputs import LiveOutputs
    from workbench.replay.live import LivePipeline
    from workbench.viewer.options import open_live_rerun

    pipeline = LivePipeline(spec.survey, spec.methods, LiveOutputs([]), spec.config,
                            gateways=spec.gateways)
    sinks: list[Any] = [open_mqtt_sink(spec.mqtt)] if spec.mqtt else []
    rerun = argparse.Namespace(spawn=spec.spawn, connect=spec.connect, rrd=spec.rrd)
    try:
        sinks += open_live_rerun(rerun, spec.survey, spec.methods)
    except WorkbenchError as err:  # an absent viewer never keeps the recorder from recording
        log.warning("live Rerun output off: %s", err)
    pipeline.outputs = LiveOutputs(sinks)
    return pipeline


def _receive(inbox: Connection, feed: LiveFeed, thread: LiveThread, back: _Back) -> None:
    """Put every batch arriving on ``inbox`` into ``feed`` until None or the pipe's end;
    report the status every STATUS_S meanwhile."""
    next_status = time.monotonic() + STATUS_S
    while True:
        if inbox.poll(STATUS_S):
            try:
                items = inbox.recv()
            except (EOFError, OSError):  # the recorder is gone: finish what is in
                return
            if items is None:
                return
            sent_ns, batches = items
            for gateway, t_ns, events, put_ns in batches:
                feed.put(Batch(gateway, t_ns, events), (put_ns, sent_ns))
        if time.monotonic() >= next_status:
            back.send("status", _status(thread, thread.pipeline.outputs.counts()))
            next_status = time.monotonic() + STATUS_S


def _status(thread: LiveThread, sinks: tuple[SinkCounts, ...]) -> LiveStatus:
    feed = thread.feed
    return LiveStatus(thread.pipeline.published, sinks, feed.dropped_lines, feed.late_rows,
                      thread.error)


# --- the recorder's side --------------------------------------------------------------


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT meanwhile (a process started now inherits it: ignored from its start)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class LiveProcess:
    """The recorder's handle on the live process: :meth:`put` (never waits), the latest
    :attr:`status`, the final :attr:`report`, :attr:`error` when the process died.

    ``capacity`` batches are queued at most for the process; beyond it the oldest are
    dropped and counted (:attr:`dropped_lines`).
    """

    def __init__(self, spec: LiveSpec, capacity: int = 2000) -> None:
        self.spec = spec
        self.capacity = capacity
        self.status = LiveStatus()
        self.report: LiveReport | None = None
        self.error: str | None = None
        self.dropped_batches = 0
        self.dropped_lines = 0
        self._pending: deque[tuple[Batch, int]] = deque()  # with the time it was put
        self._cond = threading.Condition()
        self._closing = False
        self._gone = False
        ctx = mp.get_context("spawn")
        inbox_r, self._inbox = ctx.Pipe(duplex=False)
        self._back, back_w = ctx.Pipe(duplex=False)
        self._ends = (inbox_r, back_w)
        self._proc = ctx.Process(target=serve, args=(spec, inbox_r, back_w),
                                 name="uwb-live", daemon=True)
        self._sender = threading.Thread(target=self._send_loop, name="live-send", daemon=True)
        self._receiver = threading.Thread(target=self._back_loop, name="live-back",
                                          daemon=True)

    def start(self, timeout_s: float = START_TIMEOUT_S) -> LiveProcess:
        """Return self once the live process runs; LiveProcessError with its reason if not."""
        with _sigint_ignored():
            self._proc.start()
        for end in self._ends:
            end.close()
        self._await_ready(timeout_s)
        self._sender.start()
        self._receiver.start()
        return self

    def _await_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                msg = self._back.recv() if left > 0 and self._back.poll(left) else None
            except (EOFError, OSError):
                self._proc.join(5.0)
                raise LiveProcessError("the live process ended while starting (exit code "
                                       f"{self._proc.exitcode})") from None
            if msg is None:
                self._proc.kill()
                raise LiveProcessError(f"the live process did not start within {timeout_s:.0f} s")
            if msg[0] == "ready":
                return
            if msg[0] == "error":
                self._proc.join(5.0)
                raise LiveProcessError(msg[1])
            self._handle(msg)

    @property
    def pid(self) -> int | None:
        """Return the live process's id (None before it starts)."""
        return self._proc.pid

    def put(self, batch: Batch) -> None:
        """Queue a parsed batch for the live process (the recorder's writer thread); never
        waits: when the queue is full the oldest batch is dropped and counted."""
        if self._gone:
            return
        now = time.time_ns()
        with self._cond:
            if len(self._pending) >= self.capacity:
                old, _ = self._pending.popleft()
                self.dropped_batches += 1
                self.dropped_lines += old.n_events
            self._pending.append((batch, now))
            self._cond.notify()

    def _send_loop(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closing:
                    self._cond.wait()
                items = list(self._pending)
                self._pending.clear()
                closing = self._closing
            try:
                if items:
                    self._inbox.send((time.time_ns(), [(b.gateway, b.t_ns, dict(b.events), put)
                                                       for b, put in items]))
                if closing and not self._pending:
                    self._inbox.send(None)
                    return
            except (OSError, ValueError):  # the process is gone; the back channel says why
                self._gone = True
                return

    def _back_loop(self) -> None:
        while True:
            try:
                msg = self._back.recv()
            except (EOFError, OSError):
                break
            self._handle(msg)
        self._gone = True
        if self.report is None:
            if self.error is None:  # not stopped by finish: it died
                self._proc.join(2.0)
                code = self._proc.exitcode
                self.error = (f"the live process ended (exit code {code})" if code is not None
                              else "the live process closed its channel")
            log.error("live output stopped: %s; the recording goes on", self.error)

    def _handle(self, msg: tuple[Any, ...]) -> None:
        if msg[0] == "log":
            logging.getLogger(msg[1]).log(msg[2], "%s", msg[3])
        elif msg[0] == "status":
            self.status = msg[1]
        elif msg[0] == "final":
            self.report = msg[1]
            self.status = msg[1].status

    def finish(self, timeout_s: float = 30.0) -> None:
        """End the live process after it ran on everything queued (at most ``timeout_s``,
        then it is killed); its final report is in :attr:`report`."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._closing = True
            self._cond.notify()
        for t in (self._sender, self._receiver):
            if t.is_alive():
                t.join(max(0.0, deadline - time.monotonic()))
        self._proc.join(max(0.0, deadline - time.monotonic()))
        if self._proc.is_alive():
            self.error = self.error or (f"the live process did not end within {timeout_s:g} s "
                                        "(stalled); killed")
            self._proc.kill()
            self._proc.join(5.0)
            self._receiver.join(2.0)
        self._inbox.close()
        self._back.close()

    def input_dropped(self) -> int:
        """Return the input lines dropped so far: queued here, or in the live process."""
        return self.dropped_lines + self.status.dropped_lines
