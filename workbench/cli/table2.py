"""``uwb-table2``: the paper's Table II over the paper-room samples, with its bounds."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.cli.guard import guarded


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="uwb-table2",
        description="The paper's Table II reproduced: % of fixes within 20 cm and 10 cm per "
        "method and SYNC interval, beside the Cramer-Rao and causal clock bounds.",
    )
    ap.add_argument("--samples", type=Path, default=Path("data_samples"), help="sample directory")
    ap.add_argument("--methods", help="comma-separated methods (default: the paper's rows)")
    ap.add_argument(
        "--fast",
        action="store_true",
        help="solve TRF methods with the batched Gauss-Newton solver (same fixes to 1 mm)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """Print Table II for the samples; one-line error and status 1 on failure."""
    args = _parser().parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from analyses.table2.table import DEFAULT_METHODS, format_table, table2

    methods = [m for m in args.methods.split(",") if m] if args.methods else DEFAULT_METHODS
    df = table2(
        args.samples,
        list(methods),
        args.fast,
        progress=lambda msg: print(msg, file=sys.stderr),
    )
    print(format_table(df))
    return 0


if __name__ == "__main__":
    sys.exit(main())
