"""Range calibration over a log: its DS-TWR ranges against truth or static stations ->
per-anchor bias and scale fits, a per-distance summary and the calibrated survey.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from workbench.measurements.calibration import (
    RangeFit,
    calibrated_survey,
    distance_summary,
    fit_calibration,
    positions_from_stations,
    positions_from_truth,
    true_ranges_m,
)
from workbench.measurements.ranging import Scheme
from workbench.model.errors import CalibrationError
from workbench.model.survey import Survey
from workbench.pipelines.twr import measure_ranges
from workbench.pipelines.twr_params import TwrParams

_BOX_WIDTH = 41


@dataclass(frozen=True, slots=True)
class CalibrationResult:
    """What :func:`calibrate` found: the fits, the per-distance summary, the new survey."""

    fits: dict[str, RangeFit]
    summary: pd.DataFrame
    survey: Survey
    n_ranges: int


def log_start_ns(log_: Any) -> int:
    """Return the earliest host time of the log's rx, tx, ranges and truth rows."""
    firsts = [int(t["t_ns"].min()) for t in (log_.rx, log_.tx, log_.ranges, log_.truth) if len(t)]
    if not firsts:
        raise CalibrationError(f"{log_.path} holds no rows")
    return min(firsts)


def calibrate(
    log_: Any,
    survey: Survey,
    *,
    stations: pd.DataFrame | None = None,
    scheme: str = Scheme.ASYMMETRIC.value,
    tag: str | None = None,
    t_from_s: float | None = None,
    t_to_s: float | None = None,
    bin_m: float = 0.25,
) -> CalibrationResult:
    """Return the per-anchor calibration of ``log_`` against its truth or static ``stations``.

    ``t_from_s`` / ``t_to_s`` (seconds after the log's start) restrict the ranges used,
    so that a fit on one part of a log can be checked on the rest.
    """
    ranges, _ = measure_ranges(log_, TwrParams(scheme=Scheme(scheme)))
    if tag is not None:
        ranges = ranges[ranges["tag"].astype(str) == tag]
    t0 = log_start_ns(log_)
    t_s = (ranges["t_ns"].to_numpy(np.int64) - t0) * 1e-9
    keep = np.ones(len(ranges), dtype=bool)
    if t_from_s is not None:
        keep &= t_s >= t_from_s
    if t_to_s is not None:
        keep &= t_s <= t_to_s
    ranges = ranges[keep].reset_index(drop=True)
    t_ns = ranges["t_ns"].to_numpy(np.int64)
    if stations is not None:
        pos = positions_from_stations(t_ns, stations, t0)
    elif len(log_.truth):
        pos = positions_from_truth(t_ns, ranges["tag"].to_numpy(), log_.truth)
    else:
        raise CalibrationError(f"{log_.path} has no truth table; give the stations (--stations)")
    true_m = true_ranges_m(ranges, pos, survey)
    fits = fit_calibration(ranges, true_m)
    summary = distance_summary(ranges, true_m, bin_m=bin_m)
    return CalibrationResult(fits, summary, calibrated_survey(survey, fits), len(ranges))


def _box(row: Any, lo: float, hi: float) -> str:
    """Return a text box plot of one summary row on the axis [lo, hi] metres."""
    cells = [" "] * _BOX_WIDTH

    def at(v: float) -> int:
        return int(round((v - lo) / (hi - lo) * (_BOX_WIDTH - 1))) if hi > lo else 0

    for i in range(at(row.min_m), at(row.max_m) + 1):
        cells[i] = "-"
    for i in range(at(row.q1_m), at(row.q3_m) + 1):
        cells[i] = "="
    cells[at(row.min_m)] = cells[at(row.max_m)] = "|"
    cells[at(row.median_m)] = "#"
    return "".join(cells)


def report(result: CalibrationResult) -> str:
    """Return the fits and the box-plot summary as text lines."""
    out = ["anchor   range_bias_m  range_scale  residual_std_m      n  true range (m)"]
    for f in result.fits.values():
        note = "" if f.slope_fitted else "  (one distance: bias only)"
        out.append(f"{f.anchor:<8} {f.bias_m:>12.4f} {f.scale:>12.5f} {f.residual_std_m:>15.4f} "
                   f"{f.n:>6}  {f.true_min_m:.2f}..{f.true_max_m:.2f}{note}")
    s = result.summary
    lo, hi = float(s["min_m"].min()), float(s["max_m"].max())
    out += ["", f"measured - true per anchor and distance; box axis {lo:+.3f} .. {hi:+.3f} m "
            "(| min/max, = quartiles, # median)",
            "anchor   true_m      n    min_m     q1_m  median_m    q3_m    max_m"]
    for row in s.itertuples(index=False):
        out.append(f"{row.anchor:<8} {row.true_m:>6.2f} {row.n:>6} {row.min_m:>8.3f} "
                   f"{row.q1_m:>8.3f} {row.median_m:>8.3f} {row.q3_m:>8.3f} {row.max_m:>8.3f}  "
                   f"{_box(row, lo, hi)}")
    return "\n".join(out)
