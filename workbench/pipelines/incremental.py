"""Forward-TDoA replay in host-time windows: every stage of :mod:`workbench.pipelines.tdoa_raw`
fed a window at a time, as a chunked reader or a live recorder feeds it.

:class:`~workbench.epochs.assembly.EpochStream` assembles each window's lines into SYNC
rows and RANGE frames, carrying open frames, open SYNC epochs and every clock's unwrap
state; :class:`StreamSolver` keeps one :class:`~workbench.pipelines.tdoa_raw.TimeBaseSolver`
per sync-node time base (the clock model's state and each tag's tracked start) and widens
it when a clock column appears (an anchor restarted); a method with a track runs its
snapshot fixes on through :class:`~workbench.pipelines.track_stream.TrackStream`. The fixes
are bit for bit those of the whole-log replay, which is the same stream fed one window
(tests/workbench/pipelines/test_incremental.py, test_track_stream.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockParams, SyncTable
from workbench.clocks.registry import ClockModel
from workbench.epochs.assembly import EpochStream, StreamPart, stream_windows
from workbench.epochs.tdoa import FrameTable
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import PipelineOutput, StageTimer, concat_outputs
from workbench.pipelines.solve import Progress
from workbench.pipelines.tdoa_raw import TimeBase, TimeBaseSolver
from workbench.pipelines.track_stream import TrackStream, tracked

#: Per time base (0, 1, ...), the Kalman clock's parameters of every clock column.
ColumnParams = Sequence[tuple[ClockParams, ...]]


class StreamSolver:
    """The clock, measurement and solve stages over an :class:`EpochStream`'s parts.

    ``cols``: the Kalman clock's per-column parameters of each time base (required with
    ``noise = "auto"``, which a stream cannot identify before it has seen the SYNCs; else
    from the fixed noise source). The smoothing clock (``rts``) runs as a fixed-lag
    smoother: a frame is mapped once the SYNCs of ``[clock] smooth_lag_s`` after it are
    in, and :meth:`flush` maps the rest when the stream ends. The track methods (``[track]
    mode``) hand out the track instead of the snapshot fixes (:mod:`track_stream`).
    """

    def __init__(self, survey: Survey, config: MethodConfig, cols: ColumnParams | None = None):
        self.survey, self.config, self.cols = survey, config, cols
        self.solvers: dict[int, TimeBaseSolver] = {}
        self.gated = 0
        #: The smoothing clock maps a frame once the SYNCs of ``smooth_lag_s`` after it are in.
        self.smoothing = config.clock_model is ClockModel.RTS
        self.lag_ns = int(config.clock.smooth_lag_s * 1e9) if self.smoothing else 0
        self._held: dict[int, list[FrameTable]] = {}
        self._last_sync_ns: dict[int, int] = {}
        self.track = TrackStream(survey, config) if tracked(config) else None
        #: each fix's measurement table (False: live, whose outputs do not show it)
        self.details = True

    @property
    def counts(self) -> dict[str, int]:
        """Return the stages' counts so far (physical gate; the track's rejections, losses)."""
        track = self.track.counts if self.track is not None else {}
        return {"measurements_gated_physical": self.gated, **track}

    def _cols(self, segment: int, n: int) -> tuple[ClockParams, ...] | None:
        if self.cols is None:
            return None
        if segment >= len(self.cols) or len(self.cols[segment]) < n:
            raise MethodError(f"clock parameters given for {len(self.cols)} time base(s); time "
                              f"base {segment} has {n} clock columns")
        return tuple(self.cols[segment])

    def take(self, parts: list[StreamPart], timer: StageTimer,
             progress: Progress | None = None) -> list[PipelineOutput]:
        """Return the fixes of the frames of ``parts`` (clock traces empty)."""
        outs = []
        for part in parts:
            if self.smoothing:  # an earlier time base gets no more SYNCs: map what it holds
                outs += self.flush(timer, progress, before=part.segment)
            ep = part.epochs
            base = TimeBase.of(ep)
            solver = self.solvers.get(part.segment)
            cols = self._cols(part.segment, len(ep.column_anchor))
            with timer.stage("clock"):
                if solver is None:
                    n = len(ep.column_anchor)
                    solver = TimeBaseSolver(base, self.survey, self.config,
                                            None if cols is None else cols[:n])
                    solver.details = self.details
                    self.solvers[part.segment] = solver
                else:
                    solver.widen(base, cols)
            frames = self._release(part.segment, ep.syncs, ep.frames)
            outs += self._step(part.segment, solver, ep.syncs, frames, timer, progress)
        return outs

    def _step(self, segment: int, solver: TimeBaseSolver, syncs: SyncTable, frames: FrameTable,
              timer: StageTimer, progress: Progress | None) -> list[PipelineOutput]:
        """Return the fixes of ``frames`` after ``syncs``, or what they add to the track."""
        out, est, batch = solver.step(syncs, frames, timer, progress)
        self.gated += out.counts["measurements_gated_physical"]
        if self.track is None:
            return [out]
        with timer.stage("track"):
            return self.track.take(segment, frames, out.fixes, est, batch,
                                   solver.base.anchors_m, solver.base.column_names)

    def _release(self, segment: int, syncs: SyncTable, frames: FrameTable) -> FrameTable:
        """Return the frames to map now: all of them, or for the smoothing clock those with
        the SYNCs of the lag after them in (the others are held)."""
        if not self.smoothing:
            return frames
        if len(syncs.t_ns):
            self._last_sync_ns[segment] = int(syncs.t_ns.max())
        every = FrameTable.concat([*self._held.get(segment, []), frames],
                            len(self.solvers[segment].base.column_names))
        threshold = self._last_sync_ns.get(segment, -(2**62)) - self.lag_ns
        cut = int(np.searchsorted(every.t_ns, threshold, side="right"))  # frames are in time order
        self._held[segment] = [every.rows(np.arange(cut, len(every)))]
        return every.rows(np.arange(cut))

    def flush(self, timer: StageTimer, progress: Progress | None = None,
              before: int | None = None) -> list[PipelineOutput]:
        """Return the fixes of the frames still held (the stream has ended), or those of the
        time bases before ``before``."""
        outs = []
        for segment, held in sorted(self._held.items()):
            if before is not None and segment >= before:
                continue
            solver = self.solvers[segment]
            frames = FrameTable.concat(held, len(solver.base.column_names))
            self._held[segment] = []
            if not len(frames):
                continue
            empty = SyncTable(solver.base.column_names, np.empty(0),
                              np.empty((0, len(solver.base.column_names))),
                              solver.base.zeta_ticks, np.empty(0, dtype=np.int64))
            outs += self._step(segment, solver, empty, frames, timer, progress)
        if before is None and self.track is not None:
            with timer.stage("track"):
                outs += self.track.close()
        return outs

    def traces(self) -> pd.DataFrame:
        """Return the clock trace of every SYNC of every time base so far."""
        traces = [s.close() for _, s in sorted(self.solvers.items())]
        return pd.concat(traces, ignore_index=True) if len(traces) > 1 else traces[0]


def run_windowed(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    config: MethodConfig,
    window_s: float,
    tag: str | None = None,
    boot: pd.DataFrame | None = None,
    lag_ns: int | None = None,
    cols: ColumnParams | None = None,
    progress: Progress | None = None,
) -> PipelineOutput:
    """Return the fixes of every RANGE frame, every stage run in windows of ``window_s``:
    the same fixes as :func:`workbench.pipelines.tdoa_raw.run_radio` (the track methods:
    :func:`workbench.pipelines.tdoa_track.run_radio_track`)."""
    timer = StageTimer()
    stream = EpochStream(survey, config.epochs, tag, config.gating.nlos_gap_db, lag_ns)
    solver = StreamSolver(survey, config, cols)
    pieces = []
    for w_rx, w_tx, w_boot, end in stream_windows(rx, tx, boot, int(window_s * 1e9)):
        with timer.stage("epochs"):
            parts = stream.push(w_rx, w_tx, w_boot, end)
        pieces += solver.take(parts, timer, progress)
    with timer.stage("epochs"):
        parts = stream.close()
    pieces += solver.take(parts, timer, progress) + solver.flush(timer, progress)
    with timer.stage("clock"):
        trace = solver.traces()
    return finish(pieces, trace, dict(stream.counts, **solver.counts), survey.dimensions, timer)


def finish(pieces: list[PipelineOutput], trace: pd.DataFrame, counts: dict[str, int],
           dims: int, timer: StageTimer) -> PipelineOutput:
    """Return the pieces of a stream as one output, with its counts and stage times."""
    out = concat_outputs(pieces, dims)
    return PipelineOutput(out.dims, out.t_ns, out.tag, out.seq, out.fixes, out.n_anchors,
                          out.measurements, trace, counts, timer.seconds, out.velocity_mps)
