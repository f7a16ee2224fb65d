"""Replay a log in bounded memory: read chunk by chunk, every stage in windows, estimates out
by Parquet row group.

``replay_stream(path, "tdoa-kf", estimates="fixes.parquet")`` gives the fixes of
``replay(read_log(path), "tdoa-kf")`` (tests/workbench/replay/test_stream.py) without ever
holding the log: :func:`workbench.logformat.stream.iter_windows` reads the chunks that
overlap each window, :class:`workbench.epochs.assembly.EpochStream` and
:class:`workbench.pipelines.incremental.StreamSolver` carry the stages' state, and each
window's estimates are written and dropped. What stays in memory is bounded: the clock
models keep a horizon of SYNCs (:mod:`workbench.clocks.history`) and the summary a
bounded tally (:mod:`workbench.replay.summary`).

With ``[clock] noise = "auto"`` the Kalman clock needs each column's oscillator before
its first SYNC, which only the SYNCs of the whole log identify: the log is read once, and
the assembled windows wait in a temporary file (about 200 bytes per frame) until the
log's SYNC tables, kept in memory, have identified the oscillators of each time base
exactly as the whole-log replay does; they are then solved in order.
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
import pickle
import resource
import tempfile
import time
from collections.abc import Callable, Iterator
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
from workbench.epochs.tdoa import FrameTable
from workbench.logformat.reader import read_survey, tables_present
from workbench.logformat.stream import iter_windows
from workbench.model.errors import MethodError
from workbench.model.survey import Survey, load_survey
from workbench.pipelines.clock_noise import noise_frame
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.incremental import StreamSolver
from workbench.pipelines.meas_stream import MeasStream
from workbench.pipelines.output import TRUTH_COLUMNS, PipelineOutput, StageTimer
from workbench.pipelines.pool import map_ordered, processes, warm, worker_peak_rss_mb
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


def _identified(parts: list[StreamPart], config: MethodConfig) -> Identified:
    """Return each time base's per-column Kalman parameters from the SYNCs of ``parts``,
    and the table of what was identified (the summary's clock lines)."""
    bases = time_bases(parts)
    del parts[:]  # the joined time bases hold the SYNCs now
    idents = [identify_clocks(ep.syncs, config.clock.noise_min_syncs) for ep in bases]
    cols = [column_params(ep.syncs, config.clock, ident) for ep, ident in zip(bases, idents)]
    return cols, noise_frame(idents)


def _identify(parts: list[StreamPart], config: MethodConfig) -> Identified:
    """Return :func:`_identified`, on a worker process when the solve has them: its peak
    (about 0.5 kB per SYNC and column at its height) then adds to a worker's, not to this
    process's, whose own is the stream's. The worker's warnings are logged here."""
    workers = processes(config.solver.workers)
    if workers <= 1:
        return _identified(parts, config)
    done, records = next(map_ordered(_identified_logged, [(parts, config)], workers))
    for name, level, message in records:
        logging.getLogger(name).log(level, "%s", message)
    return done


def _identified_logged(parts: list[StreamPart], config: MethodConfig
                       ) -> tuple[Identified, list[tuple[str, int, str]]]:
    """Return :func:`_identified` and the warnings it logged, for a worker process (whose
    log records would not reach the command's own lines)."""
    records: list[tuple[str, int, str]] = []

    class _Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append((record.name, record.levelno, record.getMessage()))

    keep = _Keep(logging.WARNING)
    root = logging.getLogger()
    root.addHandler(keep)
    try:
        return _identified(parts, config), records
    finally:
        root.removeHandler(keep)


class _Spill:
    """The windows' parts (and the truth around them) of a ``noise = "auto"`` stream, kept
    in a temporary file until the SYNCs of the whole log have identified the oscillators;
    their SYNC sides stay here for that (about 100 bytes per SYNC epoch of the log).

    One pass over the log: the stream's SYNC tables are those of the whole-log assembly,
    so the identification is the whole-log replay's, bit for bit, and the frames wait on
    disk (about 200 bytes each) instead of the log being read and assembled twice."""

    def __init__(self) -> None:
        try:
            self._file = tempfile.TemporaryFile(prefix="uwb-stream-")
        except OSError as err:
            raise _spill_error(err) from err
        self._count = 0
        self.syncs: list[StreamPart] = []

    def put(self, parts: list[StreamPart], truth: pd.DataFrame) -> None:
        """Keep one window's parts, their SYNC side in memory, the rest on disk."""
        if not parts:
            return
        self.syncs += [_sync_side(p) for p in parts if len(p.epochs.syncs.t_ns)]
        packed = [_packed(p) for p in parts]
        try:
            pickle.dump((packed, truth), self._file, protocol=pickle.HIGHEST_PROTOCOL)
        except OSError as err:  # a full disk
            raise _spill_error(err) from err
        self._count += 1

    def items(self) -> Iterator[tuple[list[StreamPart], pd.DataFrame]]:
        """Return the kept windows' (parts, truth), in order."""
        self._file.seek(0)
        for _ in range(self._count):
            packed, truth = pickle.load(self._file)  # this process's own file
            yield [_unpacked(p, names) for p, names in packed], truth

    def close(self) -> None:
        self._file.close()


def _spill_error(err: OSError) -> MethodError:
    return MethodError(
        f"a noise = \"auto\" stream keeps its windows in a temporary file until the log's "
        f"SYNCs are read, and cannot write one ({err.strerror or err}); set TMPDIR to a "
        "folder with room (about half the log's size)")


def _packed(part: StreamPart) -> tuple[StreamPart, np.ndarray]:
    """Return the part with its frames' tags as codes into the names returned (pickling an
    object array writes every string)."""
    codes, names = pd.factorize(part.epochs.frames.tag)
    return _with_tags(part, codes), np.asarray(names, dtype=object)


def _unpacked(part: StreamPart, names: np.ndarray) -> StreamPart:
    """Return the part :func:`_packed` made, its tags names again."""
    return _with_tags(part, names[part.epochs.frames.tag])


def _with_tags(part: StreamPart, tag: np.ndarray) -> StreamPart:
    frames = replace(part.epochs.frames, tag=tag)
    return StreamPart(part.segment, replace(part.epochs, frames=frames))


def _sync_side(part: StreamPart) -> StreamPart:
    """Return the part without its frames (what the identification reads: the SYNCs)."""
    frames = FrameTable.concat([], len(part.epochs.column_anchor))
    return StreamPart(part.segment, replace(part.epochs, frames=frames))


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
    at most ``_STREAM_CHUNK`` frames, so that a window's waves are split among them). With
    ``noise = "auto"`` the log is read once: the windows' parts wait in a temporary file
    (:class:`_Spill`) until its SYNCs have identified the oscillators, then are solved.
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
    label = method_label(m, cfg)
    result = StreamedReplay(label)
    stream = EpochStream(site, cfg.epochs, tag, cfg.gating.nlos_gap_db)
    auto = (cfg.clock_model in (ClockModel.KF, ClockModel.RTS)
            and cfg.clock.noise is NoiseSource.AUTO)
    # noise = "auto": the windows wait on disk until the log's SYNCs have been read
    spill = _Spill() if auto else None
    solver = None if auto else _solver(site, cfg)
    present = tables_present(path)
    with_truth = present is None or "truth" in present
    truth = pd.DataFrame()
    start: int | None = None

    def emit(pieces: list[PipelineOutput], truth: pd.DataFrame) -> None:
        _emit(pieces, result, truth if with_truth else None, out, timer, on_estimates)

    def take(parts: list[StreamPart], truth: pd.DataFrame) -> None:
        if solver is not None:
            emit(solver.take(parts, timer), truth)
            return
        assert spill is not None
        with timer.stage("spill"):
            spill.put(parts, truth)

    try:
        with traceless():  # no clock trace: the clock streams keep what they need
            for w in iter_windows(path, window_ns, tables=_TABLES | {"truth"}, columns=_COLUMNS):
                rx, tx = w.table("rx"), w.table("tx")
                result.events += len(rx) + len(tx)
                truth = _keep_truth(truth, w.table("truth"),
                                    w.start_ns - stream.lag_ns - _output_lag_ns(cfg))
                with timer.stage("epochs"):
                    parts = stream.push(rx, tx, w.table("boot"), w.end_ns)
                take(parts, truth)
                start = w.start_ns if start is None else start
                if progress is not None:
                    progress((w.end_ns - start) * 1e-9)
            with timer.stage("epochs"):
                parts = stream.close()
            take(parts, truth)
            if spill is not None:
                with timer.stage("identify"):
                    cols, result.clocks = _identify(spill.syncs, cfg)
                solver = _solver(site, cfg, cols)
                for waiting, at in _timed(spill.items(), timer):
                    emit(solver.take(waiting, timer), at)
            assert solver is not None
            emit(solver.flush(timer), truth)
    finally:
        if out is not None:
            out.close()
        if spill is not None:
            spill.close()
    result.counts = dict(stream.counts, **solver.counts)
    result.timings_s = timer.seconds
    result.wall_s = time.perf_counter() - t0
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if processes(cfg.solver.workers) > 1:
        result.worker_peak_rss_mb = worker_peak_rss_mb()
    return result


def _solver(site: Survey, cfg: MethodConfig,
            cols: list[tuple[ClockParams, ...]] | None = None) -> StreamSolver:
    """Return the stream's solver, making no per-fix measurement table: no output of a
    streamed replay shows it (the estimates and the Rerun fixes do not)."""
    solver = StreamSolver(site, cfg, cols)
    solver.details = False
    return solver


def _timed(items: Iterator[Any], timer: StageTimer) -> Iterator[Any]:
    """Return ``items``, the time taken to make each one counted as the ``spill`` stage."""
    while True:
        with timer.stage("spill"):
            item = next(items, None)
        if item is None:
            return
        yield item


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
