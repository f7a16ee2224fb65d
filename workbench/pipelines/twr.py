"""The TWR methods: ranges -> calibration -> epochs -> solver or tracker, for the registry.

    twr-closed   closed form (3 anchors 2-D; linear least squares with more)
    twr-powell   Powell on the range cost; two-anchor mode with bounds and history
    twr-bfgs     BFGS on the range cost; two-anchor mode with history (clipped to the box)
    twr-lsq      least squares (TRF) on the range cost; two-anchor mode with bounds and history
    twr-ekf      constant-velocity EKF over single ranges with the tag's range bias, gated
    twr-meas     a log that already holds ranges: windowed batched least squares

Every method takes ranges from DS-TWR exchanges in the rx/tx tables (asymmetric
double-sided by default) or, when the log has none, from its ranges table;
applies each anchor's survey calibration, corrected = (measured - range_bias_m)
/ range_scale; forms one epoch per arriving range; and returns the pipelines'
``PipelineOutput`` (one fix per epoch) through :func:`run_twr`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import pandas as pd

from workbench.epochs.exchanges import assemble_exchanges, exchange_ranges
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.track_params import TrackMode
from workbench.pipelines.twr_params import RangeSource, TwrParams, TwrSolver, no_ranges_message
from workbench.pipelines.twr_stream import Progress, TwrStream, resolve_source

if TYPE_CHECKING:
    from workbench.pipelines.output import PipelineOutput

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class TwrMethodSpec:
    """A registry entry: name, entry layer and default params (its summary is in the
    catalogue, :mod:`workbench.pipelines.catalog`).

    ``layer`` is "radio" (DS-TWR exchanges, or ranges when the log has none) or "ranges"
    (the log's ranges table only).
    """

    name: str
    layer: str
    params: TwrParams
    track: TrackMode = TrackMode.OFF


def twr_methods() -> list[TwrMethodSpec]:
    """Return the TWR methods' registry entries."""
    p = TwrParams()
    return [
        TwrMethodSpec("twr-closed", "radio", replace(p, solver=TwrSolver.CLOSED)),
        TwrMethodSpec("twr-powell", "radio", replace(p, solver=TwrSolver.POWELL)),
        TwrMethodSpec("twr-bfgs", "radio", replace(p, solver=TwrSolver.BFGS)),
        TwrMethodSpec("twr-lsq", "radio", replace(p, solver=TwrSolver.TRF)),
        TwrMethodSpec("twr-ekf", "radio", replace(p, solver=TwrSolver.EKF)),
        TwrMethodSpec("twr-smooth", "radio", replace(p, solver=TwrSolver.EKF), TrackMode.SMOOTH),
        TwrMethodSpec("twr-meas", "ranges",
                      replace(p, solver=TwrSolver.BATCHED, source=RangeSource.RANGES)),
    ]


def _source(log_: Any, params: TwrParams) -> tuple[RangeSource, pd.DataFrame | None]:
    """Return where the log's ranges come from (and its ranges table when that is it);
    MethodError when the log has no exchanges, or neither exchanges nor ranges."""
    rx = getattr(log_, "rx", None)
    has_final = rx is not None and len(rx) > 0 and bool((rx["frame"].astype(str) == "FINAL").any())
    source = resolve_source(params, has_final)
    where = getattr(log_, "path", "the log")
    if source is RangeSource.EXCHANGES:
        if not has_final:
            raise MethodError(f"{where}: no DS-TWR exchanges (RX FINAL lines) in this log")
        return source, None
    table = getattr(log_, "ranges", None)
    if table is None or len(table) == 0:
        raise MethodError(f"{where}: {no_ranges_message(params.source)}")
    return source, table


def measure_ranges(log_: Any, params: TwrParams) -> tuple[pd.DataFrame, dict[str, int]]:
    """Return (ranges with columns t_ns, tag, anchor, range_m, var_m2[, seq], counts).

    "exchanges" computes them from DS-TWR exchanges; "ranges" reads the log's ranges
    table; "auto" takes exchanges when the log has RX FINAL lines, else the table.
    """
    source, table = _source(log_, params)
    if table is not None:
        return table, {"ranges": len(table)}
    ex = assemble_exchanges(log_.rx, log_.tx, max_exchange_ns=int(params.max_exchange_ms * 1e6))
    ranges = exchange_ranges(ex, scheme=params.scheme, sigma_m=params.sigma_m)
    return ranges, {"exchanges": len(ex), "ranges": len(ranges)}


def run_twr(log_: Any, params: TwrParams, survey: Survey, tag: str | None = None,
            progress: Progress | None = None, smooth: bool = False) -> PipelineOutput:
    """Return the fixes of a TWR method with ``params`` over the log's tables (one per epoch):
    :class:`~workbench.pipelines.twr_stream.TwrStream` fed the whole log as one window.

    ``smooth``: the EKF's track is RTS-smoothed (twr-smooth), over the whole track.
    ``log_`` needs rx and tx (exchanges) or ranges; raises MethodError when it has neither,
    when a range names an anchor missing from the survey, or when too few anchors remain.
    """
    from workbench.pipelines.output import PipelineOutput, concat_outputs

    source, table = _source(log_, params)
    stream = TwrStream(survey, params, source, tag=tag, smooth=smooth)
    pieces = [stream.feed(getattr(log_, "rx", None), getattr(log_, "tx", None), table,
                          progress=progress), stream.flush()]
    stream.report(log)
    out = concat_outputs([p for p in pieces if len(p.t_ns)] or pieces[:1], survey.dimensions)
    return PipelineOutput(out.dims, out.t_ns, out.tag, out.seq, out.fixes, out.n_anchors,
                          out.measurements, out.clock_traces, stream.counts,
                          stream.timer.seconds)
