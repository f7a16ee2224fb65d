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
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from workbench.epochs.exchanges import assemble_exchanges, exchange_ranges
from workbench.epochs.twr import Epochs, build_epochs
from workbench.measurements.calibration import correct_ranges
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.track_params import TrackMode
from workbench.pipelines.twr_params import RangeSource, TwrParams, TwrSolver
from workbench.solvers.fixes import STATUS_DTYPE, FixBatch, FixStatus
from workbench.solvers.twoanchor import HistoryConfig, solve_with_history
from workbench.solvers.twr import Bounds, Solver, range_residuals_m, solve, solve_batched
from workbench.tracks.twr_ekf import EkfConfig, run_ekf

if TYPE_CHECKING:
    from workbench.pipelines.output import PipelineOutput

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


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


def measure_ranges(log_: Any, params: TwrParams) -> tuple[pd.DataFrame, dict[str, int]]:
    """Return (ranges with columns t_ns, tag, anchor, range_m, var_m2[, seq], counts).

    "exchanges" computes them from DS-TWR exchanges; "ranges" reads the log's ranges
    table; "auto" takes exchanges when the log has RX FINAL lines, else the table.
    """
    rx = getattr(log_, "rx", None)
    has_final = rx is not None and len(rx) > 0 and bool((rx["frame"].astype(str) == "FINAL").any())
    source = RangeSource(params.source)
    if source is RangeSource.AUTO:
        source = RangeSource.EXCHANGES if has_final else RangeSource.RANGES
    where = getattr(log_, "path", "the log")
    if source is RangeSource.EXCHANGES:
        if rx is None or not has_final:
            raise MethodError(f"{where}: no DS-TWR exchanges (RX FINAL lines) in this log")
        ex = assemble_exchanges(rx, log_.tx, max_exchange_ns=int(params.max_exchange_ms * 1e6))
        ranges = exchange_ranges(ex, scheme=params.scheme, sigma_m=params.sigma_m)
        return ranges, {"exchanges": len(ex), "ranges": len(ranges)}
    table = getattr(log_, "ranges", None)
    if table is None or len(table) == 0:
        raise MethodError(f"{where}: neither DS-TWR exchanges (RX FINAL lines) nor a ranges table")
    return table, {"ranges": len(table)}


def _anchors(survey: Survey, params: TwrParams) -> tuple[str, ...]:
    chosen = params.anchors or tuple(survey.anchors)
    missing = [a for a in chosen if a not in survey.anchors]
    if missing:
        raise MethodError(f"twr.anchors {', '.join(missing)} are not anchors of the survey")
    if len(chosen) < survey.dimensions:
        raise MethodError(
            f"{len(chosen)} anchor(s) cannot fix a tag in {survey.dimensions}-D: two-anchor mode "
            f"needs {survey.dimensions}, an unambiguous fix {survey.dimensions + 1}"
        )
    return tuple(chosen)


def _bounds(survey: Survey, params: TwrParams) -> Bounds | None:
    if params.bounds == "none":
        return None
    if params.bounds == "box":
        return np.array(params.box_m[:3]), np.array(params.box_m[3:])
    return survey.bounds_m(params.margin_m)


def _epochs(log_: Any, survey: Survey, params: TwrParams, tag: str | None,
            counts: dict[str, int]) -> Epochs:
    ranges, c = measure_ranges(log_, params)
    counts.update(c)
    if tag is not None:
        ranges = ranges[ranges["tag"].astype(str) == tag]
        if len(ranges) == 0:
            raise MethodError(f"no ranges of tag {tag!r}")
    anchors = _anchors(survey, params)
    names = ranges["anchor"].astype(str)
    # Ranges from surveyed anchors left out by twr.anchors are dropped; ranges from an
    # anchor missing from the survey stay, and build_epochs refuses them by name.
    ranges = ranges[~names.isin(survey.anchors) | names.isin(anchors)]
    if params.calibrate:
        ranges = correct_ranges(ranges, survey)
    ep = build_epochs(ranges, anchors, window_ns=int(params.window_ms * 1e6),
                      default_var_m2=params.sigma_m**2)
    counts.update(epochs=len(ep), ranges_dropped=ep.dropped)
    return ep


def _empty(n: int) -> FixBatch:
    return FixBatch(np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan), np.full(n, np.nan),
                    np.zeros(n, dtype=np.int64),
                    np.full(n, FixStatus.TOO_FEW_MEASUREMENTS.value, dtype=STATUS_DTYPE))


def _solve_tag(e: Epochs, anchors_m: np.ndarray, dims: int, params: TwrParams,
               bounds: Bounds | None, smooth: bool = False) -> FixBatch:
    """Return one fix per epoch of one tag by the configured solver or tracker."""
    sigma = np.sqrt(e.var_m2)
    if TwrSolver(params.solver) is TwrSolver.EKF:
        return _track(e, anchors_m, dims, params, smooth)
    solver = Solver(TwrSolver(params.solver).value)
    if params.history:
        start = np.array(params.start_m) if params.start_m else None
        cfg = HistoryConfig(solver=solver, bounds_m=bounds, start_m=start)
        return solve_with_history(anchors_m, e.range_m, cfg, dims=dims, sigma_m=sigma)
    return solve(anchors_m, e.range_m, solver=solver, dims=dims, sigma_m=sigma, bounds_m=bounds,
                 min_meas=None)


def _track(e: Epochs, anchors_m: np.ndarray, dims: int, params: TwrParams,
           smooth: bool = False) -> FixBatch:
    """Return the EKF's state per epoch (RTS-smoothed with ``smooth``), started at the first
    windowed fix that solves."""
    full = np.flatnonzero(np.isfinite(e.range_m).sum(axis=1) >= dims + 1)[:20]
    first = solve_batched(anchors_m, e.range_m[full], dims=dims, sigma_m=np.sqrt(e.var_m2[full]))
    ok = np.flatnonzero(first.ok)
    if ok.size == 0:
        return _empty(len(e))
    i0 = int(full[ok[0]])
    cfg = EkfConfig(accel_psd_m2_s3=params.accel_psd_m2_s3, gate_sigma=params.gate_sigma,
                    reset_after=params.reset_after, range_bias_sigma_m=params.range_bias_sigma_m,
                    range_bias_walk_m_sqrt_s=params.range_bias_walk_m_sqrt_s,
                    huber_k=params.huber_k)
    r, v = e.arriving()
    track = run_ekf(anchors_m, e.t_ns[i0:], e.trigger[i0:], r[i0:], v[i0:], first.xyz_m[ok[0]],
                    dims=dims, cfg=cfg, smooth=smooth)
    fb = track.fixes
    if cfg.has_bias:
        log.info("twr-ekf: tag %s range bias %+.3f +- %.3f m at the end", e.tag[0],
                 track.range_bias_m[-1], track.range_bias_sigma_m[-1])
    head = _empty(i0)
    return FixBatch(*(np.concatenate([getattr(head, f), getattr(fb, f)])
                      for f in ("xyz_m", "cov_m2", "residual_rms_m", "n_meas", "status")))


def _measurements(ep: Epochs, fb: FixBatch, anchors_m: np.ndarray, dims: int,
                  ekf: bool) -> pd.DataFrame:
    """Return a row per fix per range used: fix, anchor, range_m, sigma_m, gated, residual_m."""
    used = np.isfinite(ep.range_m)
    if ekf:  # the tracker uses the arriving range only
        used = np.zeros_like(used)
        used[np.arange(len(ep)), ep.trigger] = True
    fix, col = np.nonzero(used)
    pos = np.nan_to_num(fb.xyz_m[:, :dims])
    res = range_residuals_m(pos, anchors_m[:, :dims], np.nan_to_num(ep.range_m))
    gated = fb.status[fix] == FixStatus.RESIDUAL_GATE.value
    return pd.DataFrame({
        "fix": fix.astype(np.int64),
        "anchor": pd.Categorical.from_codes(col, categories=pd.Index(list(ep.anchors))),
        "range_m": ep.range_m[fix, col], "sigma_m": np.sqrt(ep.var_m2[fix, col]),
        "gated": gated, "residual_m": np.where(fb.ok[fix], res[fix, col], np.nan),
    })


def run_twr(log_: Any, params: TwrParams, survey: Survey, tag: str | None = None,
            progress: Progress | None = None, smooth: bool = False) -> PipelineOutput:
    """Return the fixes of a TWR method with ``params`` over the log's tables (one per epoch).

    ``smooth``: the EKF's track is RTS-smoothed (twr-smooth).
    ``log_`` needs rx and tx (exchanges) or ranges; raises MethodError when it has neither,
    when a range names an anchor missing from the survey, or when too few anchors remain.
    """
    from workbench.pipelines.output import PipelineOutput  # the registry imports this module

    timings: dict[str, float] = {}
    counts: dict[str, int] = {}
    t0 = time.perf_counter()
    ep = _epochs(log_, survey, params, tag, counts)
    timings["ranges+epochs"] = time.perf_counter() - t0
    anchors_m = survey.positions(list(ep.anchors))
    dims, bounds = survey.dimensions, _bounds(survey, params)
    fb = _empty(len(ep))
    parts = {f: getattr(fb, f) for f in ("xyz_m", "cov_m2", "residual_rms_m", "n_meas", "status")}
    t1 = time.perf_counter()
    tags = pd.unique(ep.tag)
    for k, name in enumerate(tags):
        rows = np.flatnonzero(ep.tag == name)
        one = _solve_tag(ep.select(rows), anchors_m, dims, params, bounds, smooth)
        for f, arr in parts.items():
            arr[rows] = getattr(one, f)
        if progress is not None:
            progress("solve", k + 1, len(tags))
    timings["solve"] = time.perf_counter() - t1
    fb = FixBatch(**parts)
    counts["fixes_ok"] = int(fb.ok.sum())
    log.info("twr %s: %d epochs, %d fixes ok", TwrSolver(params.solver).value, len(ep),
             counts["fixes_ok"])
    meas = _measurements(ep, fb, anchors_m, dims, TwrSolver(params.solver) is TwrSolver.EKF)
    return PipelineOutput(dims=dims, t_ns=ep.t_ns, tag=ep.tag.astype(str), seq=ep.seq, fixes=fb,
                          n_anchors=fb.n_meas.copy(), measurements=meas,
                          clock_traces=pd.DataFrame(), counts=counts, timings_s=timings)
