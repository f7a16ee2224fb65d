"""uwb-calibrate: fit each anchor's TWR range bias and scale and write them into the survey.

    uwb-calibrate LOG --survey site.toml --out calibrated.toml [--stations stations.csv]

Truth comes from the log's truth table, or from ``--stations`` (a CSV of static
stations ``t_from_s,t_to_s,x_m,y_m[,z_m]``, seconds after the log's first row).
The fits and a box-plot summary per anchor and distance go to stdout; the survey
with ``range_bias_m`` and ``range_scale`` set goes to ``--out``. Replay applies
them as corrected = (measured - range_bias_m) / range_scale.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from workbench.cli.guard import guarded
from workbench.logformat.reader import Log, read_log
from workbench.measurements.calibration import (
    RangeFit,
    calibrated_survey,
    distance_summary,
    fit_calibration,
    positions_from_stations,
    positions_from_truth,
    read_stations,
    true_ranges_m,
)
from workbench.measurements.ranging import Scheme
from workbench.model.errors import CalibrationError
from workbench.model.survey import Survey, load_survey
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


def log_start_ns(log_: Log) -> int:
    """Return the earliest host time of the log's rx, tx, ranges and truth rows."""
    firsts = [int(t["t_ns"].min()) for t in (log_.rx, log_.tx, log_.ranges, log_.truth) if len(t)]
    if not firsts:
        raise CalibrationError(f"{log_.path} holds no rows")
    return min(firsts)


def calibrate(
    log_: Log,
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


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uwb-calibrate", description=__doc__.splitlines()[0])
    p.add_argument("log", help="a uwb-workbench log (MCAP) with DS-TWR exchanges or ranges")
    p.add_argument("--survey", help="site survey TOML (default: the survey inside the log)")
    p.add_argument("--out", required=True, help="where to write the calibrated survey TOML")
    p.add_argument("--stations", help="CSV t_from_s,t_to_s,x_m,y_m[,z_m] of static stations")
    p.add_argument("--scheme", default="ads", choices=[s.value for s in Scheme])
    p.add_argument("--tag", help="use only this tag's ranges")
    p.add_argument("--t-from-s", type=float, help="fit only ranges this long after the start")
    p.add_argument("--t-to-s", type=float, help="fit only ranges up to this long after the start")
    p.add_argument("--bin-m", type=float, default=0.25, help="distance bin of the summary (m)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run uwb-calibrate; returns the exit status (0 ok, 1 on an error, printed as one line)."""
    args = _parser().parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    log_ = read_log(args.log, tables={"rx", "tx", "ranges", "truth"})
    survey = load_survey(args.survey) if args.survey else log_.survey
    if survey is None:
        raise CalibrationError(f"{args.log} carries no survey; pass --survey site.toml")
    stations = read_stations(args.stations) if args.stations else None
    if not args.bin_m > 0:
        raise CalibrationError(f"--bin-m must be positive, got {args.bin_m}")
    result = calibrate(log_, survey, stations=stations, scheme=args.scheme, tag=args.tag,
                       t_from_s=args.t_from_s, t_to_s=args.t_to_s, bin_m=args.bin_m)
    try:
        Path(args.out).write_text(result.survey.to_toml(), encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"cannot write {args.out}: {err.strerror}") from err
    print(report(result))
    print(f"wrote {args.out} ({len(result.fits)} anchors fitted from {result.n_ranges} ranges)",
          file=sys.stderr)
    return 0

if __name__ == "__main__":
    sys.exit(main())
