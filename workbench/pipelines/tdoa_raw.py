"""Forward-TDoA pipeline over radio events: epochs -> clock model -> TDoA pairs -> solver."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockEstimate, ClockParams, ClockStatus, SyncTable
from workbench.clocks.noise import column_params
from workbench.clocks.registry import ClockModel, open_clock
from workbench.epochs.assembly import assemble_epochs
from workbench.epochs.tdoa import Epochs, FrameTable
from workbench.measurements.params import PairMode
from workbench.measurements.tdoa import (
    TdoaBatch,
    anchor_variances_m2,
    build_tdoa,
    distinct_anchors,
)
from workbench.model.constants import TICK_M
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig, SolverKind
from workbench.pipelines.output import (
    PipelineOutput,
    StageTimer,
    concat_outputs,
    measurement_frame,
    no_rows,
)
from workbench.pipelines.solve import (
    Progress,
    Track,
    TrackStarts,
    predicted_ddiff_m,
    solve_fixes,
)
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus

log = logging.getLogger(__name__)


def frame_status(est: ClockEstimate, batch: TdoaBatch, dims: int) -> np.ndarray:
    """Return (n,) the reason a frame cannot be solved ("" when it can).

    A frame needs dims + 1 anchors with a mapped time. Otherwise the reason is the most
    common clock status among the anchors that heard it but were not mapped, else
    ``too_few_anchors``; a frame the physical gate left short is ``physical_gate``.
    """
    status = np.full(len(batch.pair_a), "", dtype=object)
    short = batch.n_anchors < dims + 1
    reasons = (ClockStatus.NOT_READY, ClockStatus.STALE, ClockStatus.UNRELIABLE)
    counts = np.stack([(est.status == r).sum(axis=1) for r in reasons], axis=1)
    labels = np.array([r.label for r in reasons], dtype=object)[np.argmax(counts, axis=1)]
    status[short] = np.where(counts.max(axis=1) > 0, labels, "too_few_anchors")[short]
    gated_short = ~short & (batch.used.sum(axis=1) < dims) & batch.gated.any(axis=1)
    status[gated_short] = FixStatus.PHYSICAL_GATE.value
    return status


def arrivals_m(est: ClockEstimate, batch: TdoaBatch) -> np.ndarray:
    """Return (n, K) arrival times x c, metres from each frame's earliest, without gated anchors."""
    t = est.t_sync_ticks.copy()
    rows, cols = np.nonzero(batch.gated)
    t[rows, batch.pair_b[rows, cols]] = np.nan
    with np.errstate(all="ignore"):
        first = np.nanmin(np.where(np.isfinite(t), t, np.inf), axis=1)
    return (t - np.where(np.isfinite(first), first, 0.0)[:, None]) * TICK_M


def _n_anchors_used(
    fixes: FixBatch,
    batch: TdoaBatch,
    rows: np.ndarray,
    pairs: PairMode,
    kind: SolverKind,
    k_count: int,
) -> np.ndarray:
    """Return (len(rows),) anchors behind each solution: measurements + 1 with a reference, else
    the distinct anchors of the pairs of frames ``rows``."""
    if pairs is PairMode.REFERENCE or kind is SolverKind.CHAN:
        return np.where(fixes.n_meas > 0, fixes.n_meas + 1, 0)
    sub = batch.rows(rows)
    return distinct_anchors(sub.pair_a, sub.pair_b, sub.used, k_count)


def _solve(
    epochs: Epochs,
    est: ClockEstimate,
    batch: TdoaBatch,
    config: MethodConfig,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    progress: Progress | None,
    starts: TrackStarts | None = None,
) -> tuple[FixBatch, np.ndarray]:
    """Return (fixes, n_anchors) for every frame, solving only the solvable ones.

    ``starts``: the tracked start of earlier windows of this time base (updated).
    """
    n = len(batch.pair_a)
    pre = frame_status(est, batch, epochs.dims)
    todo = np.flatnonzero(pre == "")
    toa = arrivals_m(est, batch)
    sigma = np.sqrt(anchor_variances_m2(est.var_ticks2, config.clock.rx_var_ticks2, True))
    solved = solve_fixes(
        epochs.anchors_m,
        epochs.dims,
        batch,
        toa,
        sigma,
        config.solver,
        config.gating,
        bounds,
        progress,
        rows=todo,
        track=Track(epochs.frames.tag, epochs.frames.t_ns),
        starts=starts,
    )
    xyz, cov = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    rms, n_meas = np.full(n, np.nan), np.zeros(n, dtype=np.int64)
    status = pre.astype(STATUS_DTYPE)
    xyz[todo], cov[todo], rms[todo], n_meas[todo] = (
        solved.xyz_m,
        solved.cov_m2,
        solved.residual_rms_m,
        solved.n_meas,
    )
    status[todo] = solved.status
    n_anchors = np.zeros(n, dtype=np.int64)
    n_anchors[todo] = _n_anchors_used(
        solved,
        batch,
        todo,
        config.measurements.pairs,
        config.solver.kind,
        len(epochs.column_anchor),
    )
    return FixBatch(xyz, cov, rms, n_meas, status), n_anchors


def _run_epochs(
    epochs: Epochs,
    survey: Survey,
    config: MethodConfig,
    timer: StageTimer,
    progress: Progress | None,
) -> PipelineOutput:
    """Return the fixes of the frames of one sync-node time base."""
    return solve_epochs(epochs, survey, config, timer, progress)[0]


def solve_epochs(
    epochs: Epochs,
    survey: Survey,
    config: MethodConfig,
    timer: StageTimer,
    progress: Progress | None,
) -> tuple[PipelineOutput, ClockEstimate, TdoaBatch]:
    """Return (fixes, clock estimate, TDoA batch) of the frames of one sync-node time base.

    The whole time base is one window of :class:`TimeBaseSolver`; with ``noise = "auto"``
    the Kalman clock's oscillators are identified from the whole SYNC table first.
    """
    with timer.stage("clock"):
        cols = None
        if config.clock_model is ClockModel.KF:
            cols = column_params(epochs.syncs, config.clock)
    solver = TimeBaseSolver(TimeBase.of(epochs), survey, config, cols)
    out, est, batch = solver.step(epochs.syncs, epochs.frames, timer, progress)
    with timer.stage("clock"):
        trace = solver.close()
    out = replace(out, clock_traces=trace)
    return out, replace(est, trace=trace), batch


@dataclass(frozen=True)
class TimeBase:
    """What the stages need of one sync-node time base besides its SYNCs and frames:
    the anchors present (K), each clock column's anchor (C,), name and position (C, 3), the
    fix dimension, the sync node and its flight time to each column (C,) ticks."""

    anchors: tuple[str, ...]
    column_anchor: np.ndarray
    column_names: tuple[str, ...]
    anchors_m: np.ndarray
    dims: int
    sync_node: str
    zeta_ticks: np.ndarray

    @classmethod
    def of(cls, epochs: Epochs) -> TimeBase:
        """Return the time base of ``epochs``."""
        return cls(epochs.anchors, epochs.column_anchor, epochs.syncs.anchors,
                   epochs.anchors_m, epochs.dims, epochs.sync_node, epochs.syncs.zeta_ticks)


class TimeBaseSolver:
    """The clock, measurement and solve stages of one time base, fed in windows.

    :meth:`push` takes the next rows of the SYNC table and the next frames (in time order)
    and returns their fixes; it carries the clock model's state (:func:`open_clock`) and
    each tag's tracked start. Each frame is mapped against the SYNCs pushed so far, so a
    caller pushes a frame once every SYNC before it has been pushed (docs/methods.md,
    "Incremental replay"). :meth:`close` returns the clock trace of every SYNC.
    """

    def __init__(
        self,
        base: TimeBase,
        survey: Survey,
        config: MethodConfig,
        cols: tuple[ClockParams, ...] | None = None,
    ) -> None:
        self.base, self.config = base, config
        self.clock = open_clock(config.clock_model, config.clock, base.column_names,
                                base.zeta_ticks, cols)
        margin_m = config.solver.bounds_margin_m
        self.bounds = survey.bounds_m(margin_m) if margin_m >= 0 else None
        self.starts: TrackStarts = {}
        #: build each window's measurement table (residuals per pair); live outputs skip it
        self.details = True

    def widen(self, base: TimeBase, cols: tuple[ClockParams, ...] | None = None) -> None:
        """Take the clock columns appended to the time base (``base`` has every column);
        ``cols`` the Kalman clock's parameters of every column."""
        if len(base.column_names) > len(self.base.column_names):
            self.clock.widen(base.column_names, base.zeta_ticks, cols)
        self.base = base

    def push(
        self,
        syncs: SyncTable,
        frames: FrameTable,
        timer: StageTimer | None = None,
        progress: Progress | None = None,
    ) -> PipelineOutput:
        """Return the fixes of ``frames`` after the SYNC rows ``syncs`` (clock traces empty)."""
        return self.step(syncs, frames, timer or StageTimer(), progress)[0]

    def step(
        self,
        syncs: SyncTable,
        frames: FrameTable,
        timer: StageTimer,
        progress: Progress | None,
    ) -> tuple[PipelineOutput, ClockEstimate, TdoaBatch]:
        """Return (fixes, clock estimate, TDoA batch) of :meth:`push`."""
        base, config = self.base, self.config
        with timer.stage("clock"):
            self.clock.advance(syncs)
            est = ClockEstimate(*self.clock.estimate(frames.rx_ticks), no_rows())
        with timer.stage("measurements"):
            margin = config.gating.physical_margin_m if config.gating.physical else None
            batch = build_tdoa(est.t_sync_ticks, est.var_ticks2, frames.rxp_dbm, base.anchors_m,
                               base.dims, config.measurements, config.clock.rx_var_ticks2,
                               margin)
        view = Epochs(base.anchors, base.column_anchor, base.anchors_m, base.dims,
                      base.sync_node, syncs, frames)
        with timer.stage("solve"):
            fixes, n_anchors = _solve(view, est, batch, config, self.bounds, progress,
                                      self.starts)
        details = no_rows()
        with timer.stage("details"):
            if self.details:
                resid = batch.measured_m - predicted_ddiff_m(
                    base.anchors_m, base.dims, fixes.xyz_m, batch.pair_a, batch.pair_b
                )
                details = measurement_frame(base.column_names, batch.pair_a, batch.pair_b,
                                            batch.measured_m, batch.sigma_m, batch.gated, resid)
        counts = {"measurements_gated_physical": int(batch.gated.sum())}
        out = PipelineOutput(base.dims, frames.t_ns, frames.tag, frames.seq, fixes, n_anchors,
                             details, no_rows(), counts)
        return out, est, batch

    def close(self) -> pd.DataFrame:
        """Return the clock trace of every SYNC pushed."""
        return self.clock.trace()


def run_radio(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    config: MethodConfig,
    tag: str | None = None,
    progress: Progress | None = None,
    boot: pd.DataFrame | None = None,
) -> PipelineOutput:
    """Return the fixes of every RANGE frame of the RX/TX tables with the configured stages.

    ``boot`` (the log's BOOT lines, optional) marks counter restarts exactly.
    """
    timer = StageTimer()
    with timer.stage("epochs"):
        parts, counts = assemble_epochs(
            rx, tx, survey, config.epochs, tag, boot, config.gating.nlos_gap_db
        )
    outs = [_run_epochs(ep, survey, config, timer, progress) for ep in parts]
    out = concat_outputs(outs, survey.dimensions)
    counts.update({k: sum(o.counts.get(k, 0) for o in outs) for k in outs[0].counts})
    log.debug("stage seconds: %s", timer.seconds)
    return PipelineOutput(
        out.dims,
        out.t_ns,
        out.tag,
        out.seq,
        out.fixes,
        out.n_anchors,
        out.measurements,
        out.clock_traces,
        counts,
        timer.seconds,
    )
