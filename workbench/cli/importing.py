"""``uwb-import``: bring other systems' recordings into the workbench's log format.

    uwb-import crazyflie LOG ANCHORS --out cf.mcap [--truth auto|lighthouse|mocap|none]
               [--lever-arm X,Y,Z] [--tag ID]                 (TDoA measurement layer)
    uwb-import util CSV SURVEY --out util.mcap [--lever-arm X,Y,Z] [--tag ID]
    uwb-import labyrinth FOLDER --out lab.mcap                (range measurement layer)

Each writes a log with the survey attached and the dataset's ground truth, so
``uwb-replay`` can score it (docs/importing.md). An error is one line ``error: ...``
and exit 1; a warning (a truncated log, no truth) is one line ``warning: ...``.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from workbench.cli.guard import guarded

_ANCHORS_HELP = ("anchor positions: Bitcraze's anchor_positions.yaml, a UTIL survey text "
                 "(lines anN_p,x,y,z) or its anchor_constN.npz")


def _flight_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="the MCAP log to write")
    p.add_argument("--lever-arm", metavar="X,Y,Z",
                   help="the UWB antenna in the body frame, metres: moves the truth pose to it "
                        "with the pose's quaternion (UTIL quadrotor: -0.01245,0.00127,0.0908)")
    p.add_argument("--tag", default="T1", help="the vehicle's tag id in the tables (default T1)")


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of ``uwb-import``."""
    p = argparse.ArgumentParser(prog="uwb-import", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="source", required=True)
    cf = sub.add_parser("crazyflie", help="a Crazyflie uSD event log with estTDOA samples "
                                          "(TDoA2 or TDoA3)")
    cf.add_argument("log", type=Path, help="the uSD log file (e.g. log05)")
    cf.add_argument("anchors", type=Path, help=_ANCHORS_HELP)
    _flight_options(cf)
    cf.add_argument("--truth", choices=("auto", "lighthouse", "mocap", "none"), default="auto",
                    help="lighthouse: lhPosition; mocap: estPose, else estPosition; auto: the "
                         "first present; none: no truth table")
    ut = sub.add_parser("util", help="a flight of the UTIL dataset, from its CSV release")
    ut.add_argument("csv", type=Path, help="the flight's CSV file")
    ut.add_argument("survey", type=Path, help=_ANCHORS_HELP)
    _flight_options(ut)
    lab = sub.add_parser("labyrinth", help="the TU Chemnitz labyrinth TWR dataset folder")
    lab.add_argument("folder", type=Path, help="folder with Indoor_UWB_Input.txt and _GT.txt")
    lab.add_argument("--out", type=Path, required=True, help="the MCAP log to write")
    return p


def run(args: argparse.Namespace) -> str:
    """Return a one-line account of the import that ``args`` asks for."""
    if args.source in ("crazyflie", "util"):
        return _flight(args)
    from workbench.importers.labyrinth import import_labyrinth

    lab = import_labyrinth(args.folder, args.out)
    return (f"{args.out}: {len(lab.ranges)} ranges, {len(lab.truth)} truth rows, "
            f"{len(lab.survey.anchors)} anchors ({lab.survey.dimensions}-D), "
            f"{lab.skipped_lines} other lines skipped")


def _flight(args: argparse.Namespace) -> str:
    from workbench.importers.flight import Flight, parse_lever_arm

    f: Flight
    lever = None if args.lever_arm is None else parse_lever_arm(args.lever_arm)
    if args.source == "crazyflie":
        from workbench.importers.crazyflie import import_crazyflie

        f = import_crazyflie(args.log, args.anchors, args.out, truth=args.truth,
                             lever_arm_m=lever, tag=args.tag)
    else:
        from workbench.importers.util import import_util

        f = import_util(args.csv, args.survey, args.out, lever_arm_m=lever, tag=args.tag)
    truth = f"{len(f.truth)} truth rows ({f.truth_source})" if len(f.truth) else "no truth"
    parts = [f"{len(f.tdoa)} TDoA measurements"]
    parts += [f"{len(f.ranges)} ranges"] if len(f.ranges) else []
    parts += [truth, f"{len(f.survey.anchors)} anchors ({f.survey.dimensions}-D)"]
    sensors = ", ".join(f"{t} {len(df)}" for t, df in f.sensors.items())
    return f"{args.out}: {', '.join(parts)}, sensors: {sensors or 'none'}"


def _attach_negative_values(argv: list[str]) -> list[str]:
    """Return ``argv`` with ``--lever-arm -0.01,0,0.09`` spelled ``--lever-arm=-0.01,0,0.09``.

    argparse takes a value that starts with ``-`` and is not a plain number for an option,
    and a lever arm's first coordinate is often negative.
    """
    out: list[str] = []
    for arg in argv:
        if out and out[-1] == "--lever-arm" and re.match(r"-[0-9.]", arg):
            out[-1] = f"--lever-arm={arg}"
        else:
            out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run ``uwb-import``; returns the process exit status."""
    args = build_parser().parse_args(_attach_negative_values(sys.argv[1:] if argv is None
                                                             else argv))

    def run_and_print() -> int:
        print(run(args))
        return 0

    return guarded(run_and_print)


if __name__ == "__main__":
    sys.exit(main())
