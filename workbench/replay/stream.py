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
5 s; docs/methods.md, "Incremental replay"). The -meas- methods read the logged tdoa
table, which the stream does not read.
"""

from __future__ import annotations

import logging
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockParams, NoiseSource
from workbench.clocks.noise import column_params
from workbench.clocks.registry import ClockModel
from workbench.epochs.assembly import EpochStream, time_bases
from workbench.logformat.reader import read_survey, tables_present
from workbench.logformat.stream import iter_windows
from workbench.model.errors import MethodError
from workbench.model.survey import Survey, load_survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.incremental import StreamSolver
from workbench.pipelines.output import TRUTH_COLUMNS, PipelineOutput, StageTimer
from workbench.pipelines.registry import Layer, Method, method_label
from workbench.replay.run import estimates_format, estimates_frame, resolve

logger = logging.getLogger(__name__)

#: Truth rows kept behind the oldest frame still to come (the window start less the
#: stream's lag), to interpolate its fix between the truth samples around it, ns.
_TRUTH_KEEP_NS = 10_000_000_000
_TABLES = frozenset({"rx", "tx", "boot"})


@dataclass
class StreamedReplay:
    """What a streamed replay measured: fixes, ok fixes, errors against truth (ok fixes
    with truth), counts, stage seconds, peak resident memory and the events read."""

    method: str
    fixes: int = 0
    ok: int = 0
    err_m: list[np.ndarray] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    events: int = 0
    wall_s: float = 0.0
    peak_rss_mb: float = 0.0

    @property
    def errors_m(self) -> np.ndarray:
        """Return the error of every ok fix that has truth."""
        return np.concatenate(self.err_m) if self.err_m else np.empty(0)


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
        plain = table.astype({c: str for c in ("tag", "method", "status")})
        if self.kind == "csv":
            plain.to_csv(self.path, mode="w" if self._header else "a", header=self._header,
                         index=False)
            self._header = False
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._writer is None:
            schema = pa.Table.from_pandas(plain, preserve_index=False).schema
            self._schema = schema.remove_metadata()
            self._writer = pq.ParquetWriter(self.path, self._schema)
        self._writer.write_table(
            pa.Table.from_pandas(plain, schema=self._schema, preserve_index=False))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()


def streamable(method: Method, config: MethodConfig) -> None:
    """Raise MethodError (one line, why) for a method a streamed replay cannot run."""
    if method.layer is Layer.TDOA:
        raise MethodError(
            f"{method.name} cannot stream: the stream reads radio events, not the logged tdoa "
            "table it starts from; replay it whole (or stream tdoa-track on radio events)")
    if method.layer is not Layer.RADIO:
        raise MethodError(
            f"{method.name} cannot stream: a streamed replay runs the forward-TDoA methods "
            "(tdoa, tdoa-kf, tdoa-lps, tdoa-chan, tdoa-rts, tdoa-track, tdoa-smooth and their "
            "variants); replay it whole")


def identify_columns(path: Path, survey: Survey, config: MethodConfig,
                     window_ns: int) -> list[tuple[ClockParams, ...]]:
    """Return each time base's per-column Kalman parameters, identified from the SYNCs of
    the whole log (the first pass of a streamed ``noise = "auto"`` replay)."""
    stream = EpochStream(survey, config.epochs, None, config.gating.nlos_gap_db,
                         ranges=False)
    parts = []
    for w in iter_windows(path, window_ns, tables=_TABLES):
        parts += stream.push(w.table("rx"), w.table("tx"), w.table("boot"), w.end_ns)
    parts += stream.close()
    return [column_params(ep.syncs, config.clock) for ep in time_bases(parts)]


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
) -> StreamedReplay:
    """Return the figures of ``method`` replayed over the log at ``path`` in windows of
    ``window_s``, its estimates written to ``estimates`` (.parquet by row group, or .csv).

    ``progress(seconds of log done)`` after each window. MethodError for a method that
    cannot stream or a log without what it needs.
    """
    t0 = time.perf_counter()
    m, cfg = resolve(method, config)
    streamable(m, cfg)
    path = Path(path)
    site = survey if isinstance(survey, Survey) else (
        load_survey(survey) if survey is not None else read_survey(path))
    if site is None:
        raise MethodError("the log has no survey attached; pass one (--survey site.toml)")
    window_ns = int(window_s * 1e9)
    if window_ns <= 0:
        raise MethodError(f"window of {window_s} s: it must be positive")
    out = None if estimates is None else _ParquetOut(Path(estimates))
    timer = StageTimer()
    cols = None
    if cfg.clock_model in (ClockModel.KF, ClockModel.RTS) and cfg.clock.noise is NoiseSource.AUTO:
        with timer.stage("identify"):
            cols = identify_columns(path, site, cfg, window_ns)
    label = method_label(m, cfg)
    result = StreamedReplay(label)
    stream = EpochStream(site, cfg.epochs, tag, cfg.gating.nlos_gap_db)
    solver = StreamSolver(site, cfg, cols)
    present = tables_present(path)
    with_truth = present is None or "truth" in present
    truth = pd.DataFrame()
    start: int | None = None

    def emit(pieces: list[PipelineOutput]) -> None:
        for piece in pieces:
            with timer.stage("estimates"):
                est = estimates_frame(piece, label, truth)
                if with_truth and "err_m" not in est.columns:  # no truth in reach yet
                    est = est.assign(**dict.fromkeys(TRUTH_COLUMNS, np.nan))
                _tally(result, est)
                if out is not None:
                    out.write(est)

    try:
        for w in iter_windows(path, window_ns, tables=_TABLES | {"truth"}):
            rx, tx = w.table("rx"), w.table("tx")
            result.events += len(rx) + len(tx)
            truth = _keep_truth(truth, w.table("truth"), w.start_ns - stream.lag_ns)
            with timer.stage("epochs"):
                parts = stream.push(rx, tx, w.table("boot"), w.end_ns)
            emit(solver.take(parts, timer))
            start = w.start_ns if start is None else start
            if progress is not None:
                progress((w.end_ns - start) * 1e-9)
        with timer.stage("epochs"):
            parts = stream.close()
        emit(solver.take(parts, timer) + solver.flush(timer))
    finally:
        if out is not None:
            out.close()
    result.counts = dict(stream.counts, **solver.counts)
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


def _tally(result: StreamedReplay, est: pd.DataFrame) -> None:
    ok = (est["status"] == "ok").to_numpy()
    result.fixes += len(est)
    result.ok += int(ok.sum())
    if "err_m" in est.columns:
        err = est["err_m"].to_numpy()[ok]
        result.err_m.append(err[np.isfinite(err)])
