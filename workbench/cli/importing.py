"""``uwb-import``: bring other systems' recordings into the workbench's log format.

    uwb-import crazyflie LOG05 ANCHORS.yaml --out cf.mcap     (TDoA measurement layer)
    uwb-import labyrinth FOLDER --out lab.mcap                (range measurement layer)

Each writes a log with the survey attached and the dataset's ground truth, so
``uwb-replay`` can score it. An error is one line ``error: ...`` and exit 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from workbench.cli.guard import guarded


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``uwb-import``."""
    p = argparse.ArgumentParser(prog="uwb-import", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="source", required=True)
    cf = sub.add_parser("crazyflie", help="a Crazyflie uSD event log with TDoA3 measurements")
    cf.add_argument("log", type=Path, help="the uSD log file (e.g. log05)")
    cf.add_argument("anchors", type=Path, help="anchor_positions.yaml")
    cf.add_argument("--out", type=Path, required=True, help="the MCAP log to write")
    lab = sub.add_parser("labyrinth", help="the TU Chemnitz labyrinth TWR dataset folder")
    lab.add_argument("folder", type=Path, help="folder with Indoor_UWB_Input.txt and _GT.txt")
    lab.add_argument("--out", type=Path, required=True, help="the MCAP log to write")
    return p


def run(args: argparse.Namespace) -> str:
    """Return a one-line account of the import that ``args`` asks for."""
    if args.source == "crazyflie":
        from workbench.importers.crazyflie import import_crazyflie

        cf = import_crazyflie(args.log, args.anchors, args.out)
        return (f"{args.out}: {len(cf.tdoa)} TDoA measurements, {len(cf.truth)} truth rows, "
                f"{len(cf.survey.anchors)} anchors ({cf.survey.dimensions}-D)")
    from workbench.importers.labyrinth import import_labyrinth

    lab = import_labyrinth(args.folder, args.out)
    return (f"{args.out}: {len(lab.ranges)} ranges, {len(lab.truth)} truth rows, "
            f"{len(lab.survey.anchors)} anchors ({lab.survey.dimensions}-D), "
            f"{lab.skipped_lines} other lines skipped")


def main(argv: list[str] | None = None) -> int:
    """Run ``uwb-import``; returns the process exit status."""
    args = build_parser().parse_args(argv)

    def run_and_print() -> int:
        print(run(args))
        return 0

    return guarded(run_and_print)


if __name__ == "__main__":
    sys.exit(main())
