"""Live localisation: the incremental causal pipeline fed windows of lines as they arrive.

:class:`LivePipeline` is what ``uwb-record --live`` and ``uwb-live`` run: per method an
:class:`~workbench.epochs.assembly.EpochStream` and a
:class:`~workbench.pipelines.incremental.StreamSolver` (the code of ``uwb-replay
--stream``, no second implementation), and every fix offered to the live outputs
(:class:`~workbench.live.outputs.LiveOutputs`: MQTT, Rerun), which never wait.

:class:`LiveFeed` carries the recorder's parsed lines to the pipeline's thread: in the live
process (:mod:`workbench.replay.live_process`) the batches the recorder's writer thread
handed over are put as they arrive from its pipe; when the pipeline is behind the oldest
batches are dropped and counted (the recording keeps every line). Each
:meth:`LiveFeed.window` ends where every gateway has delivered its rows (a watermark:
the earliest of the gateways' latest read times, a read that found nothing included).

Latency: the stream hands a frame out once complete (every gateway that carries one of its
anchors has reported it or delivered a later row; :mod:`workbench.epochs.delivery`), and
:class:`LiveThread` runs as soon as a batch arrives, so a fix comes one serial read and
the pipeline's own time after its first report; after a frame gap and the stream's lag (two
frame gaps) when a gateway has gone quiet. Where each fix's time went, step by step:
:mod:`workbench.replay.live_stages`. docs/recording.md, "Live".
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from workbench.clocks.base import NoiseSource
from workbench.clocks.history import traceless
from workbench.clocks.registry import ClockModel
from workbench.epochs.assembly import EpochStream
from workbench.epochs.tables import Columns
from workbench.gateway.ingest import TABLE_OF_KIND, Batch
from workbench.live.outputs import LiveOutputs
from workbench.logformat.tables import compact, empty_table, table_frame
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.incremental import StreamSolver
from workbench.pipelines.output import StageTimer
from workbench.pipelines.registry import method_label
from workbench.pipelines.track_params import TrackMode
from workbench.replay.live_stages import STAMPS, FixStages
from workbench.replay.run import estimates_frame, resolve
from workbench.replay.stream import streamable

log = logging.getLogger(__name__)

_TABLES = ("rx", "tx", "boot")


@dataclass
class _Run:
    label: str
    stream: EpochStream
    solver: StreamSolver
    timer: StageTimer = field(default_factory=StageTimer)


def live_config(method: str, config: str | Path | None) -> tuple[Any, Any]:
    """Return (method, config) for a live run: a Kalman clock with ``noise = "auto"`` runs
    with the TCXO preset (a live stream cannot identify the oscillators before it has
    seen them), said in one warning line."""
    m, cfg = resolve(method, config)
    if cfg.track.mode is TrackMode.SMOOTH:
        raise MethodError(f"{m.name} cannot run live: the track smoother outputs an epoch only "
                          "once the track has run [track] smooth_lag_s past it; use tdoa-track "
                          "live, and tdoa-smooth on the recording")
    streamable(m)
    if cfg.clock_model is ClockModel.RTS:
        raise MethodError(f"{m.name} cannot run live: the smoothing clock waits for the SYNCs "
                          "after each frame; use a causal clock (tdoa-kf) live, and tdoa-rts "
                          "on the recording")
    if cfg.clock_model is ClockModel.KF and cfg.clock.noise is NoiseSource.AUTO:
        log.warning("%s live: the oscillators cannot be identified before the SYNCs are seen;"
                    " the Kalman clock uses the TCXO preset ([clock] noise sets another)",
                    m.name)
        cfg = replace(cfg, clock=replace(cfg.clock, noise=NoiseSource.TCXO))
    return m, cfg


class LivePipeline:
    """The causal pipeline of each method over windows of lines; fixes go to ``outputs``.

    :meth:`push` takes the next window's RX, TX and BOOT rows (each sorted by host time)
    ending at ``end_ns``; :meth:`close` publishes what the stream still holds. Counters:
    :attr:`published` fixes, per-fix latency (publish time - host time of the frame's
    first report) in :attr:`latency_ns`; where each fix of the first method spent it in
    :attr:`stages` (:mod:`workbench.replay.live_stages`).
    """

    def __init__(self, survey: Survey, methods: Sequence[str], outputs: LiveOutputs,
                 config: str | Path | None = None, lag_ns: int | None = None,
                 gateways: Sequence[str] = ()) -> None:
        self.outputs = outputs
        self.runs = []
        for name in methods:
            m, cfg = live_config(name, config)
            lag = lag_ns if lag_ns is not None else int(2 * cfg.epochs.frame_gap_ms * 1e6)
            solver = StreamSolver(survey, cfg)
            solver.details = False  # no live output shows the measurement table
            self.runs.append(_Run(method_label(m, cfg),
                                  EpochStream(survey, cfg.epochs, None,
                                              cfg.gating.nlos_gap_db, lag, complete=True,
                                              gateways=gateways),
                                  solver))
        self.published = 0
        self.latency_ns: list[np.ndarray] = []
        self.estimates: list[pd.DataFrame] = []
        self.keep = False  # keep every estimate (tests, uwb-live --estimates)
        self.stages = FixStages()

    def push(self, rx: pd.DataFrame | Columns, tx: pd.DataFrame | Columns,
             boot: pd.DataFrame | Columns | None, end_ns: int) -> int:
        """Return the fixes published after the window ending at ``end_ns``."""
        n = 0
        for run in self.runs:
            run_ns = time.time_ns()
            with run.timer.stage("epochs"):
                parts = run.stream.push(rx, tx, boot, end_ns)
            n += self._publish(run, parts, run_ns)
        return n

    def close(self) -> int:
        """Return the fixes published when the stream ends (every frame still held)."""
        return sum(self._publish(run, run.stream.close(), time.time_ns(), last=True)
                   for run in self.runs)

    def _publish(self, run: _Run, parts: list[Any], run_ns: int, last: bool = False) -> int:
        n = 0
        handed_ns = time.time_ns()
        with traceless():  # no live output shows a clock trace: keep only what is needed
            outs = run.solver.take(parts, run.timer)
            outs += run.solver.flush(run.timer) if last else []
        for out in outs:
            fix_ns = time.time_ns()
            with run.timer.stage("publish"):
                est = estimates_frame(out, run.label, None)
                if len(est):
                    self.outputs.publish(est)
            if not len(est):
                continue
            published_ns = time.time_ns()
            self.latency_ns.append(published_ns - est["t_ns"].to_numpy())
            if run is self.runs[0]:
                self.stages.note_fixes(est, run_ns, handed_ns, fix_ns, published_ns)
            if self.keep:
                self.estimates.append(est)
            n += len(est)
        self.published += n
        return n

    def latency_ms(self) -> np.ndarray:
        """Return every published fix's latency so far, ms."""
        return np.concatenate(self.latency_ns) * 1e-6 if self.latency_ns else np.empty(0)


def _columns_by_table(batches: Sequence[tuple[Batch, tuple[int, ...]]],
                      ) -> dict[str, list[dict[str, np.ndarray]]]:
    """Return the RX, TX and BOOT column parts of parsed batches, in batch order; the RX
    parts with their batch's stamps (STAMPS) as columns."""
    cols: dict[str, list[dict[str, np.ndarray]]] = {t: [] for t in _TABLES}
    for b, stamps in batches:
        for kind, c in b.events.items():
            table = TABLE_OF_KIND[kind]
            if table == "rx":
                n = len(c["t_ns"])
                cols[table].append({**c, **{k: np.full(n, v, dtype=np.int64)
                                            for k, v in zip(STAMPS, stamps, strict=True)}})
            elif table in cols:
                cols[table].append(dict(c))
    return cols


def _sorted_rows(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Return column parts as one set of columns sorted stably by host time."""
    t = np.concatenate([p["t_ns"] for p in parts])
    order = None if bool(np.all(t[1:] >= t[:-1])) else np.argsort(t, kind="stable")
    out = {}
    for k in parts[0]:
        v = np.concatenate([p[k] for p in parts]) if len(parts) > 1 else parts[0][k]
        out[k] = v if order is None else v[order]
    return out


def _table(table: str, cols: dict[str, np.ndarray]) -> Columns:
    """Return columns as the decoded log's table, for the stream: numbers as arrays, strings
    as codes and categories (the stream looks its names up by their codes). The DataFrame
    is built only if asked for: on a window of a few rows it cost as much as the rest of
    taking the window."""
    if not len(cols["t_ns"]):
        return Columns(_empty(table))
    group = compact(table, [cols])
    values = {k: v for k, v in group.items() if isinstance(v, np.ndarray)}
    cats = {k: (v.codes, v.categories) for k, v in group.items() if not isinstance(v, np.ndarray)}
    return Columns.prepared(len(cols["t_ns"]), values, cats,
                            functools.partial(table_frame, table, group))


@functools.cache
def _empty(table: str) -> pd.DataFrame:
    """Return the empty table (one per name: building one costs a millisecond; never changed)."""
    return empty_table(table)


class LiveFeed:
    """Parsed batches from the recorder to the pipeline thread, bounded; :meth:`put` never
    waits. ``capacity`` batches (about 50 ms of one gateway each) are held at most.

    A gateway's batches come in the order its bytes were read, each row stamped with its
    read time, so once a gateway has delivered rows up to time t (or an empty batch at t: a
    read that found nothing), none of its rows up to t is still to come. A window
    therefore ends just after the earliest of the gateways' latest times, over the gateways
    heard within ``silent_s`` of the latest one (a gateway that went quiet does not hold the
    others back). A row older than a window already handed on (its gateway was quiet and
    came back with older rows) is left out and counted. :attr:`arrived` is set by every
    :meth:`put`. :attr:`stamps` holds the last window's RX rows' stamps (STAMPS, ns:
    handed on and sent by the recorder, put here), for :class:`FixStages`.
    """

    def __init__(self, capacity: int = 2000, silent_s: float = 1.0) -> None:
        self._items: deque[tuple[Batch, tuple[int, ...]]] = deque()
        self._capacity = capacity
        self._lock = threading.Lock()
        self.silent_ns = int(silent_s * 1e9)
        self.dropped_batches = 0
        self.dropped_lines = 0
        self.late_rows = 0
        self._held: dict[str, list[dict[str, np.ndarray]]] = {}
        self._latest: dict[str, int] = {}
        self._end = -(2**62)
        self.arrived = threading.Event()
        #: per batch with rows: ns from its first row's read to its arrival here
        self.input_lag_ns: list[int] = []
        self.stamps: dict[str, np.ndarray] = {}

    def put(self, batch: Batch, sent: tuple[int, int] | None = None) -> None:
        """Take a parsed batch, or an empty one that only says its gateway was read up to
        ``batch.t_ns`` (as the recorder's writer thread handed it on; ``sent``: when it
        handed it on and when it was sent here, ns); drop the oldest when full."""
        now = time.time_ns()
        with self._lock:
            if len(self._items) >= self._capacity:
                old, _ = self._items.popleft()
                self.dropped_batches += 1
                self.dropped_lines += old.n_events
            self._items.append((batch, (*(sent or (now, now)), now)))
            if batch.events:
                self.input_lag_ns.append(now - batch.t_ns)
        self.arrived.set()

    def window(self, closing: bool = False) -> tuple[dict[str, Columns], int]:
        """Return (tables, end) of the rows no later row can precede: the next window for
        :meth:`LivePipeline.push` (every row held when ``closing``), each table's columns
        as a :class:`~workbench.epochs.tables.Columns`."""
        with self._lock:
            batches = list(self._items)
            self._items.clear()
        for b, _ in batches:
            last = max((int(c["t_ns"].max()) for c in b.events.values()), default=b.t_ns)
            self._latest[b.gateway] = max(self._latest.get(b.gateway, last), last)
        new = _columns_by_table(batches)
        if closing:
            last_rows = [int(p["t_ns"].max()) for parts in (*new.values(), *self._held.values())
                         for p in parts if len(p["t_ns"])]
            end = max([self._end, *last_rows]) + 1 if last_rows else self._end
        elif self._latest:
            newest = max(self._latest.values())
            end = min(t for t in self._latest.values() if t >= newest - self.silent_ns) + 1
        else:
            end = self._end
        end = max(end, self._end)
        ready = {}
        self.stamps = {}
        for name in _TABLES:
            parts = [*self._held.get(name, []), *new[name]]
            if not parts:
                ready[name] = Columns(_empty(name))
                continue
            rows = _sorted_rows(parts)
            t = rows["t_ns"]
            first = int(np.searchsorted(t, self._end, side="left"))  # older: late
            self.late_rows += first
            cut = int(np.searchsorted(t, end, side="left"))
            ready[name] = _table(name, {k: v[first:cut] for k, v in rows.items()})
            self._held[name] = [{k: v[cut:] for k, v in rows.items()}] if cut < len(t) else []
            if name == "rx":
                self.stamps = {k: rows[k][first:cut] for k in STAMPS}
        self._end = end
        return ready, end


class LiveThread(threading.Thread):
    """Runs the pipeline on the feed as soon as a batch arrives (at least every
    ``period_s``) until stopped, then on the rest."""

    def __init__(self, feed: LiveFeed, pipeline: LivePipeline, period_s: float = 0.05) -> None:
        super().__init__(name="live-pipeline", daemon=True)
        self.feed, self.pipeline, self.period_s = feed, pipeline, period_s
        self.stop_event = threading.Event()
        self.error: str | None = None
        #: per run: seconds taking the feed's window, and running the pipeline on it
        self.window_s: list[float] = []
        self.push_s: list[float] = []
        self.skipped_s: list[float] = []  # windows taken with nothing to run on

    def run(self) -> None:
        try:
            last = time.perf_counter()
            idle_ns = time.time_ns()
            while not self.stop_event.is_set():
                self.feed.arrived.wait(self.period_s)
                self.feed.arrived.clear()
                t0 = time.perf_counter()
                tables, end = self.feed.window()
                t1 = time.perf_counter()
                self.pipeline.stages.note_window(tables["rx"], self.feed.stamps, time.time_ns(),
                                                 idle_ns)
                if t1 - last < self.period_s and not any(len(t) for t in tables.values()):
                    self.skipped_s.append(t1 - t0)
                    continue  # only quiet reads: nothing can complete, a later run takes the end
                last = t1
                self.pipeline.push(tables["rx"], tables["tx"], tables["boot"], end)
                self.window_s.append(t1 - t0)
                self.push_s.append(time.perf_counter() - t1)
                idle_ns = time.time_ns()
            tables, end = self.feed.window(closing=True)
            self.pipeline.stages.note_window(tables["rx"], self.feed.stamps, time.time_ns(),
                                             idle_ns)
            self.pipeline.push(tables["rx"], tables["tx"], tables["boot"], end)
            self.pipeline.close()
        except Exception as err:  # the recorder goes on: say why the live output stopped
            self.error = f"{type(err).__name__}: {err}"
            log.error("live output stopped: %s", self.error)

    def cost_line(self) -> str:
        """Return where the pipeline's time went: runs, time per run, seconds per stage."""
        if not self.push_s:
            return "live pipeline: no run"
        per_run = (np.array(self.window_s) + np.array(self.push_s)) * 1e3
        stages: dict[str, float] = {"feed": float(np.sum(self.window_s))}
        for run in self.pipeline.runs:
            for k, v in run.timer.seconds.items():
                stages[k] = stages.get(k, 0.0) + v
        return (f"live pipeline: {len(per_run)} runs (and {len(self.skipped_s)} windows "
                f"without one, {sum(self.skipped_s):.2f} s), "
                f"p50 {np.percentile(per_run, 50):.1f} ms, "
                f"p99 {np.percentile(per_run, 99):.1f} ms per run; seconds: "
                + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))

    def finish(self, timeout_s: float = 30.0) -> None:
        """Stop after the rest of the feed is through, waiting at most ``timeout_s``."""
        self.stop_event.set()
        self.join(timeout_s)
