"""Forward-TDoA replay in host-time windows: the clock, measurement and solve stages of
:mod:`workbench.pipelines.tdoa_raw` fed a window at a time, as a live recorder would.

Per sync-node time base a :class:`~workbench.pipelines.tdoa_raw.TimeBaseSolver` carries the
clock model's state and each tag's tracked start from window to window. Window k ends at
``end = the time base's first host time + (k + 1) window``; it pushes

* the SYNC rows that have arrived by then: the longest prefix of the table (in sync-node
  TX order) whose host times are all before ``end``;
* the frames whose first report is older than ``end - lag``: ``lag`` (default twice
  ``epochs.frame_gap_ms``, 1 s) covers a frame's own reports (within one frame gap) and a
  SYNC heard before a reception but delivered up to one frame gap after it.

With that the fixes are bit for bit those of the whole-log replay (tests/workbench/
pipelines/test_incremental.py). Epoch assembly (unwrap, clock columns, frames) still runs
over the whole log first: docs/methods.md, "Incremental replay", says what is left.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockParams, SyncTable
from workbench.clocks.history import sync_rows
from workbench.clocks.registry import ClockModel
from workbench.epochs.tdoa import Epochs, FrameTable, assemble_epochs
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import PipelineOutput, StageTimer, concat_outputs
from workbench.pipelines.solve import Progress
from workbench.pipelines.tdoa_raw import TimeBase, TimeBaseSolver


def default_lag_ns(config: MethodConfig) -> int:
    """Return the lag of a frame behind the window end: two frame gaps, ns."""
    return int(2 * config.epochs.frame_gap_ms * 1e6)


def windows(
    epochs: Epochs, window_ns: int, lag_ns: int
) -> Iterator[tuple[SyncTable, FrameTable]]:
    """Yield (SYNC rows, frames) of consecutive host-time windows of ``window_ns``, the last
    one holding whatever is left (the stream closes)."""
    if window_ns <= 0:
        raise MethodError(f"window of {window_ns} ns: it must be positive")
    syncs, frames = epochs.syncs, epochs.frames
    arrived = np.maximum.accumulate(syncs.t_ns)  # a row is pushed once all before it are
    start = int(min(syncs.t_ns[:1].min(initial=np.iinfo(np.int64).max),
                    frames.t_ns[:1].min(initial=np.iinfo(np.int64).max)))
    last = int(max(arrived[-1:].max(initial=start), frames.t_ns[-1:].max(initial=start)))
    s_done = f_done = 0
    end = start
    while s_done < len(arrived) or f_done < len(frames):
        end += window_ns
        closing = end - lag_ns > last
        s_hi = len(arrived) if closing else int(np.searchsorted(arrived, end, side="left"))
        f_hi = len(frames) if closing else int(
            np.searchsorted(frames.t_ns, end - lag_ns, side="left"))
        yield sync_rows(syncs, s_done, s_hi), frames.rows(np.arange(f_done, f_hi))
        s_done, f_done = s_hi, f_hi


def run_windowed(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    config: MethodConfig,
    window_s: float,
    tag: str | None = None,
    boot: pd.DataFrame | None = None,
    lag_ns: int | None = None,
    cols: tuple[ClockParams, ...] | None = None,
    progress: Progress | None = None,
) -> PipelineOutput:
    """Return the fixes of every RANGE frame, the stages after epoch assembly run in windows
    of ``window_s``: the same fixes as :func:`workbench.pipelines.tdoa_raw.run_radio`.

    ``cols``: the Kalman clock's per-column parameters, for every time base (required with
    ``noise = "auto"``, which a stream cannot identify; else from the fixed noise source).
    The smoothing clock (``rts``) is not causal and is refused.
    """
    if config.clock_model is ClockModel.RTS:
        raise MethodError("the rts clock smooths over later SYNCs: it cannot run in windows")
    lag = default_lag_ns(config) if lag_ns is None else lag_ns
    timer = StageTimer()
    with timer.stage("epochs"):
        parts, counts = assemble_epochs(
            rx, tx, survey, config.epochs, tag, boot, config.gating.nlos_gap_db
        )
    outs = []
    for ep in parts:
        solver = TimeBaseSolver(TimeBase.of(ep), survey, config, cols)
        pieces = [solver.step(s, f, timer, progress)[0]
                  for s, f in windows(ep, int(window_s * 1e9), lag)]
        with timer.stage("clock"):
            trace = solver.close()
        whole = concat_outputs(pieces, survey.dimensions)
        gated = sum(p.counts["measurements_gated_physical"] for p in pieces)
        outs.append(PipelineOutput(whole.dims, whole.t_ns, whole.tag, whole.seq, whole.fixes,
                                   whole.n_anchors, whole.measurements, trace,
                                   {"measurements_gated_physical": gated}))
    out = concat_outputs(outs, survey.dimensions)
    counts.update({k: sum(o.counts.get(k, 0) for o in outs) for k in outs[0].counts})
    return PipelineOutput(out.dims, out.t_ns, out.tag, out.seq, out.fixes, out.n_anchors,
                          out.measurements, out.clock_traces, counts, timer.seconds)
