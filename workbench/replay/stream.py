"""Replay a log in bounded memory: read chunk by chunk, every stage in windows, estimates out
by Parquet row group.

``replay_stream(path, "tdoa-kf", estimates="fixes.parquet")`` gives the fixes of
``replay(read_log(path), "tdoa-kf")`` (tests/workbench/replay/test_stream.py) without ever
holding the log: :func:`workbench.logformat.stream.iter_windows` reads the chunks that
overlap each window, :class:`workbench.epochs.assembly.EpochStream` and
:class:`workbench.pipelines.incremental.StreamSolver` carry the stages' state, and each
window's estimates are written and dropped. What stays in memory grows only with the
SYNCs (the clock models' history: about 50 bytes per anchor per SYNC) and one float per
fix for the error statistics.

With ``[clock] noise = "auto"`` the Kalman clock needs each column's oscillator before
its first SYNC, so the log is read twice: a first pass assembles only the SYNC side and
identifies the oscillators of each time base, exactly as the whole-log replay does.
The forward-TDoA methods stream: tdoa, tdoa-kf, tdoa-lps, tdoa-chan, tdoa-track (the
causal EKF carried across windows, :mod:`workbench.pipelines.track_stream`), and as
fixed-lag smoothers tdoa-rts (``[clock] smooth_lag_s``, 10 s, within 1e-6 m of the
whole-log smoother on the bundled samples) and tdoa-smooth (``[track] smooth_lag_s`` too,
5 s; docs/methods.md, "Incremental replay"). The measurement-layer methods (tdoa-meas,
tdoa-meas-track, tdoa-meas-smooth) read the logged tdoa table window by window instead
(:mod:`workbench.pipelines.meas_stream`). The TWR methods stream through their own window
consumer, :class:`workbench.pipelines.twr_stream.TwrWindows`, which names the tables and
columns it reads (:mod:`workbench.replay.consumer` feeds it).
"""

from __future__ import annotations

import logging
import resource
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analyses.metrics.accuracy import ErrorTally
from workbench.clocks.base import ClockParams, NoiseSource
from workbench.clocks.history import traceless
from workbench.clocks.identify import identify_clocks
from workbench.clocks.noise import column_params
from workbench.clocks.registry import ClockModel
from workbench.epochs.assembly import EpochStream, StreamPart, time_bases
from workbench.logformat.reader import read_survey, tables_present
from workbench.logformat.stream import iter_windows
from workbench.model.errors import MethodError
from workbench.model.survey import Survey, load_survey
from workbench.pipelines.clock_noise import noise_frame
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.incremental import StreamSolver
from workbench.pipelines.meas_stream import MeasStream
from workbench.pipelines.output import TRUTH_COLUMNS, PipelineOutput, StageTimer
from workbench.pipelines.pool import processes, submit, warm, worker_peak_rss_mb
from workbench.pipelines.registry import Layer, Method, method_label
from workbench.pipelines.track_params import TrackMode
from workbench.replay.run import estimates_format, estimates_frame, resolve
from workbench.replay.summary import FixTally

logger = logging.getLogger(__name__)

#: Truth rows kept behind the oldest fix still to come (the window start less the
#: stream's and the smoothers' lags, :func:`_output_lag_ns`), to interpolate its fix
#: between the truth samples around it, ns.
_TRUTH_KEEP_NS = 10_000_000_000
_TABLES = frozenset({"rx", "tx", "boot"})
#: The columns of those tables that epoch assembly reads: the others (the gateway, line
#: counters, CFO, the two-way timestamps) are not decoded, which spares a third of the
#: decoding of each pass over the log.
_COLUMNS = {"rx": ("node", "frame", "src", "seq", "ts", "rxp_dbm", "fpp_dbm", "sync_tx_ts"),
            "tx": ("node", "frame", "seq", "ts"),
            "boot": ("node",)}
#: The estimates' string columns, written to Parquet as plain strings.
_STR_COLUMNS = ("tag", "method", "status")
#: A streamed solve on worker processes goes in chunks of at most this many frames, so that
#: each wave of a window's tracked start (workbench/pipelines/solve.py) is split among them.
_STREAM_CHUNK = 2048
#: While the identification pass runs on a worker, at most this many radio events' worth
#: of assembled parts are held (about 40 MB of epochs) before the stream waits for it.
_HOLD_EVENTS = 1_000_000


@dataclass
class StreamedReplay:
    """What a streamed replay measured: fixes, ok fixes, errors against truth (ok fixes
    with truth), counts, stage seconds, peak resident memory and the events read."""

    method: str
    #: The summary's figures, tallied window by window.
    summary: FixTally = field(default_factory=FixTally)
    counts: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    events: int = 0
    #: What ``events`` counts: radio events, or the samples of a logged tdoa table.
    events_name: str = "radio events"
    wall_s: float = 0.0
    peak_rss_mb: float = 0.0
    #: The largest peak resident memory of a worker process (0: none ran), MB.
    worker_peak_rss_mb: float = 0.0
    #: What the identification pass found of each clock column (``noise = "auto"``;
    #: :func:`workbench.pipelines.clock_noise.noise_frame`), None without one.
    clocks: pd.DataFrame | None = None

    @property
    def fixes(self) -> int:
        """Return the number of fixes (rows of the estimates)."""
        return self.summary.fixes

    @property
    def ok(self) -> int:
        """Return the number of ok fixes."""
        return self.summary.ok

    @property
    def errors(self) -> ErrorTally:
        """Return the errors of the ok fixes that have truth."""
        return self.summary.errors



class _ParquetOut:
    """Estimates appended by row group to one Parquet file (or CSV, appended in pieces)."""

    def __init__(self, path: Path) -> None:
        self.path, self.kind = path, estimates_format(path)
        self._writer: Any = None
        self._schema: Any = None
        self._header = True

    def write(self, table: pd.DataFrame) -> None:
        if not len(table):
            return
        if self.kind == "csv":
            plain = table.astype(dict.fromkeys(_STR_COLUMNS, str))
            plain.to_csv(self.path, mode="w" if self._header else "a", header=self._header,
                         index=False)
            self._header = False
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._writer is None:  # the types of the frame's plain form (one row of it)
            first = table.iloc[:1].astype(dict.fromkeys(_STR_COLUMNS, str))
            self._schema = pa.Table.from_pandas(first, preserve_index=False).schema
            self._schema = self._schema.remove_metadata()
            # Dictionary pages only for the strings: on the float columns, whose values
            # hardly repeat, Arrow tries one per row group and falls back, which took more
            # than half of the writing (and made the file 20 % larger).
            self._writer = pq.ParquetWriter(self.path, self._schema,
                                            use_dictionary=list(_STR_COLUMNS))
        self._writer.write_table(_arrow_table(table, self._schema))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def _arrow_table(table: pd.DataFrame, schema: Any) -> Any:
    """Return the estimates as an Arrow table of ``schema``: the string columns as plain
    strings, the values of ``table.astype(str)``'s."""
    import pyarrow as pa

    coded = all(isinstance(table[c].dtype, pd.CategoricalDtype)
                and not (table[c].cat.codes.to_numpy() < 0).any() for c in _STR_COLUMNS)
    if not coded:  # a missing value: astype(str) spells it "nan"
        plain = table.astype(dict.fromkeys(_STR_COLUMNS, str))
        return pa.Table.from_pandas(plain, schema=schema, preserve_index=False)
    # The categoricals go to Arrow as codes and categories, decoded there: astype(str) would
    # build a Python string per row first.
    return pa.Table.from_pandas(table, preserve_index=False).cast(schema)


def streamable(method: Method, *, file: bool = False) -> None:
    """Raise MethodError (one line, why) for a method a stream cannot run: live (the lines
    as they arrive) only the radio-event TDoA methods; a replay of a file (``file``) also
    the measurement-layer ones, which read the log's tdoa table, and the TWR ones. The
    smoothers stream as fixed-lag passes."""
    if method.layer is Layer.TDOA and not file:
        raise MethodError(
            f"{method.name} cannot stream: the stream reads radio events, not the logged tdoa "
            "table it starts from; replay the log with uwb-replay (whole or --stream)")
    if method.layer in (Layer.TWR, Layer.RANGES) and not file:
        raise MethodError(
            f"{method.name} cannot run live: the live pipeline runs the forward-TDoA methods; "
            "replay the recorded log with uwb-replay (whole or --stream)")
    if method.layer not in (Layer.RADIO, Layer.TDOA, Layer.TWR, Layer.RANGES):
        raise MethodError(
            f"{method.name} cannot stream: a streamed replay runs the TDoA and TWR methods; "
            "replay it whole")


#: Per time base, the Kalman clock's per-column parameters; and the identified noise of
#: every clock column (:func:`workbench.pipelines.clock_noise.noise_frame`).
Identified = tuple[list[tuple[ClockParams, ...]], pd.DataFrame]


def identify_columns(path: Path, survey: Survey, config: MethodConfig,
                     window_ns: int) -> Identified:
    """Return each time base's per-column Kalman parameters, identified from the SYNCs of
    the whole log (the first pass of a streamed ``noise = "auto"`` replay), and the table
    of what was identified (the summary's clock lines)."""
    stream = EpochStream(survey, config.epochs, None, config.gating.nlos_gap_db,
                         ranges=False)
    parts = []
    for w in iter_windows(path, window_ns, tables=_TABLES, columns=_COLUMNS):
        parts += stream.push(w.table("rx"), w.table("tx"), w.table("boot"), w.end_ns)
    parts += stream.close()
    bases = time_bases(parts)
    del parts  # the joined time bases hold the SYNCs now
    idents = [identify_clocks(ep.syncs, config.clock.noise_min_syncs) for ep in bases]
    cols = [column_params(ep.syncs, config.clock, ident) for ep, ident in zip(bases, idents)]
    return cols, noise_frame(idents)


def _identify_logged(path: Path, survey: Survey, config: MethodConfig, window_ns: int
                     ) -> tuple[Identified, list[tuple[str, int, str]]]:
    """Return :func:`identify_columns` and the warnings it logged, for a worker process
    (whose log records would not reach the command's own lines)."""
    records: list[tuple[str, int, str]] = []

    class _Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append((record.name, record.levelno, record.getMessage()))

    keep = _Keep(logging.WARNING)
    root = logging.getLogger()
    root.addHandler(keep)
    try:
        return identify_columns(path, survey, config, window_ns), records
    finally:
        root.removeHandler(keep)


class _Identification:
    """The first pass of a ``noise = "auto"`` stream: on a worker process when the solve
    has them (it then overlaps the second pass's reading and epoch assembly, whose parts
    are held until it is done, at most ``_HOLD_EVENTS`` radio events of them), else here."""

    def __init__(self, path: Path, survey: Survey, config: MethodConfig, window_ns: int,
                 timer: StageTimer) -> None:
        self.timer = timer
        self._future: Future[Any] | None = None
        self._done: Identified | None = None
        if processes(config.solver.workers) > 1:
            self._future = submit(_identify_logged, path, survey, config, window_ns,
                                  requested=config.solver.workers)
        else:
            with timer.stage("identify"):
                self._done = identify_columns(path, survey, config, window_ns)

    def ready(self, held_events: int) -> bool:
        """Return whether the columns are known, or the parts held are enough to wait."""
        return self._future is None or self._future.done() or held_events >= _HOLD_EVENTS

    def result(self) -> Identified:
        """Return the identified columns and noise table (waiting for the worker: the
        ``identify`` stage)."""
        if self._done is None:
            assert self._future is not None
            with self.timer.stage("identify"):
                self._done, records = self._future.result()
            for name, level, message in records:
                logging.getLogger(name).log(level, "%s", message)
        return self._done


def replay_stream(
    path: str | Path,
    method: str | Method,
    *,
    config: MethodConfig | str | Path | dict[str, Any] | None = None,
    survey: Survey | str | Path | None = None,
    tag: str | None = None,
    estimates: str | Path | None = None,
    window_s: float = 30.0,
    progress: Callable[[float], None] | None = None,
    on_estimates: Callable[[pd.DataFrame], None] | None = None,
) -> StreamedReplay:
    """Return the figures of ``method`` replayed over the log at ``path`` in windows of
    ``window_s``, its estimates written to ``estimates`` (.parquet by row group, or .csv)
    and given to ``on_estimates`` a batch at a time (a Rerun sink's ``send``).

    ``[solver] workers`` other than 1 solves each window on worker processes (in chunks of
    at most ``_STREAM_CHUNK`` frames, so that a window's waves are split among them) and
    runs the identification pass of ``noise = "auto"`` on one of them, beside this one.
    ``progress(seconds of log done)`` after each window. MethodError for a method that
    cannot stream or a log without what it needs.
    """
    t0 = time.perf_counter()
    m, cfg = resolve(method, config)
    streamable(m, file=True)
    path = Path(path)
    site = survey if isinstance(survey, Survey) else (
        load_survey(survey) if survey is not None else read_survey(path))
    if site is None:
        raise MethodError("the log has no survey attached; pass one (--survey site.toml)")
    window_ns = int(window_s * 1e9)
    if window_ns <= 0:
        raise MethodError(f"window of {window_s} s: it must be positive")
    if processes(cfg.solver.workers) > 1:
        cfg = replace(cfg, solver=replace(cfg.solver, chunk=min(cfg.solver.chunk,
                                                                _STREAM_CHUNK)))
        warm(cfg.solver.workers)
    if m.layer in (Layer.TWR, Layer.RANGES):  # the TWR methods: their own window consumer
        from workbench.replay.consumer import replay_consumer, twr_consumer

        return replay_consumer(path, twr_consumer(path, site, cfg, tag, window_ns),
                               StreamedReplay(method_label(m, cfg)),
                               None if estimates is None else _ParquetOut(Path(estimates)),
                               window_ns, progress, t0, on_estimates)
    out = None if estimates is None else _ParquetOut(Path(estimates))
    timer = StageTimer()
    if m.layer is Layer.TDOA:
        return _stream_tdoa_table(path, m, MeasStream(site, cfg, tag), method_label(m, cfg),
                                  window_ns, out, timer, progress, t0, on_estimates)
    identification = None
    if cfg.clock_model in (ClockModel.KF, ClockModel.RTS) and cfg.clock.noise is NoiseSource.AUTO:
        identification = _Identification(path, site, cfg, window_ns, timer)
    label = method_label(m, cfg)
    result = StreamedReplay(label)
    stream = EpochStream(site, cfg.epochs, tag, cfg.gating.nlos_gap_db)
    solver = None
    present = tables_present(path)
    with_truth = present is None or "truth" in present
    truth = pd.DataFrame()
    start: int | None = None
    held: list[tuple[list[StreamPart], pd.DataFrame]] = []
    held_events = 0

    def open_solver() -> StreamSolver:
        """Return the solver, with the identified columns (waiting for them) if any."""
        return StreamSolver(site, cfg, None if identification is None
                            else identification.result()[0])

    def emit(pieces: list[PipelineOutput], truth: pd.DataFrame) -> None:
        _emit(pieces, result, truth if with_truth else None, out, timer, on_estimates)

    try:
        with traceless():  # no clock trace: the clock streams keep what they need
            for w in iter_windows(path, window_ns, tables=_TABLES | {"truth"}, columns=_COLUMNS):
                rx, tx = w.table("rx"), w.table("tx")
                result.events += len(rx) + len(tx)
                truth = _keep_truth(truth, w.table("truth"),
                                    w.start_ns - stream.lag_ns - _output_lag_ns(cfg))
                with timer.stage("epochs"):
                    parts = stream.push(rx, tx, w.table("boot"), w.end_ns)
                held.append((parts, truth))
                held_events += len(rx) + len(tx)
                if solver is None and (identification is None or identification.ready(held_events)):
                    solver = open_solver()
                if solver is not None:
                    for waiting, at in held:
                        emit(solver.take(waiting, timer), at)
                    held, held_events = [], 0
                start = w.start_ns if start is None else start
                if progress is not None:
                    progress((w.end_ns - start) * 1e-9)
            with timer.stage("epochs"):
                held.append((stream.close(), truth))
            if solver is None:
                solver = open_solver()
            for waiting, at in held:
                emit(solver.take(waiting, timer), at)
            emit(solver.flush(timer), truth)
    finally:
        if out is not None:
            out.close()
    result.counts = dict(stream.counts, **solver.counts)
    if identification is not None:
        result.clocks = identification.result()[1]
    result.timings_s = timer.seconds
    result.wall_s = time.perf_counter() - t0
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if processes(cfg.solver.workers) > 1:
        result.worker_peak_rss_mb = worker_peak_rss_mb()
    return result


def _output_lag_ns(cfg: MethodConfig) -> int:
    """Return how far behind its frames' epochs a method hands out fixes, past the epoch
    stream's lag: the smoothing clock's lag, and the track smoother's on top, ns."""
    lag_s = cfg.clock.smooth_lag_s if cfg.clock_model is ClockModel.RTS else 0.0
    if cfg.track.mode is TrackMode.SMOOTH:
        lag_s += cfg.track.smooth_lag_s
    return int(lag_s * 1e9)


def _emit(pieces: list[PipelineOutput], result: StreamedReplay, truth: pd.DataFrame | None,
          out: _ParquetOut | None, timer: StageTimer,
          on_estimates: Callable[[pd.DataFrame], None] | None = None) -> None:
    """Tally and write the estimates of ``pieces`` and give them to ``on_estimates``
    (``truth`` None: the log has none)."""
    for piece in pieces:
        with timer.stage("estimates"):
            est = estimates_frame(piece, result.method, truth)
            if truth is not None and "err_m" not in est.columns:  # no truth in reach yet
                est = est.assign(**dict.fromkeys(TRUTH_COLUMNS, np.nan))
            result.summary.add(est)
            if out is not None:
                out.write(est)
            if on_estimates is not None and len(est):
                on_estimates(est)


def _stream_tdoa_table(path: Path, m: Method, stream: MeasStream, label: str, window_ns: int,
                       out: _ParquetOut | None, timer: StageTimer,
                       progress: Callable[[float], None] | None, t0: float,
                       on_estimates: Callable[[pd.DataFrame], None] | None) -> StreamedReplay:
    """Return the figures of a measurement-layer method streamed over the log's tdoa table."""
    result = StreamedReplay(label, events_name="tdoa samples")
    present = tables_present(path)
    if present is not None and "tdoa" not in present:
        raise MethodError(f"{m.name} cannot stream {path.name}: the log has no tdoa rows; "
                          "measurement-layer methods need TDoA differences (an imported "
                          "dataset); use a forward-TDoA method for radio logs")
    with_truth = present is None or "truth" in present
    truth, start = pd.DataFrame(), None
    try:
        for w in iter_windows(path, window_ns, tables={"tdoa", "truth"}):
            tdoa = w.table("tdoa")
            result.events += len(tdoa)
            truth = _keep_truth(truth, w.table("truth"), w.start_ns - stream.lag_ns)
            _emit(stream.feed(tdoa, w.end_ns, timer), result, truth if with_truth else None,
                  out, timer, on_estimates)
            start = w.start_ns if start is None else start
            if progress is not None:
                progress((w.end_ns - start) * 1e-9)
        _emit(stream.flush(timer), result, truth if with_truth else None, out, timer,
              on_estimates)
    except MethodError as err:
        raise MethodError(f"{m.name}: {err}") from err
    finally:
        if out is not None:
            out.close()
    result.counts = stream.counts
    result.timings_s = timer.seconds
    result.wall_s = time.perf_counter() - t0
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _keep_truth(kept: pd.DataFrame, new: pd.DataFrame, oldest_ns: int) -> pd.DataFrame:
    """Return the truth rows to interpolate from: the new ones and the kept ones down to
    ``_TRUTH_KEEP_NS`` before ``oldest_ns`` (no frame handed out later is older)."""
    if not len(new):
        return kept
    both = new if not len(kept) else pd.concat([kept, new], ignore_index=True)
    t = both["t_ns"].to_numpy()
    cut = oldest_ns - _TRUTH_KEEP_NS
    return both if t[0] >= cut else both[t >= cut]
