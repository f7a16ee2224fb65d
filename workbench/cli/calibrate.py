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
from pathlib import Path

from workbench.cli.guard import guarded
from workbench.model.errors import CalibrationError

#: The DS-TWR schemes (workbench.measurements.ranging.Scheme), here so --help loads no numpy.
SCHEMES = ("ads", "sds", "ss")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uwb-calibrate", description=__doc__.splitlines()[0])
    p.add_argument("log", help="a uwb-workbench log (MCAP) with DS-TWR exchanges or ranges")
    p.add_argument("--survey", help="site survey TOML (default: the survey inside the log)")
    p.add_argument("--out", required=True, help="where to write the calibrated survey TOML")
    p.add_argument("--stations", help="CSV t_from_s,t_to_s,x_m,y_m[,z_m] of static stations")
    p.add_argument("--scheme", default="ads", choices=SCHEMES)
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
    from workbench.logformat.reader import read_log
    from workbench.measurements.calibration import read_stations
    from workbench.model.survey import load_survey
    from workbench.pipelines.calibrate import calibrate, report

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
