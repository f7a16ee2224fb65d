"""The Rerun options of a command line (--rrd, --connect, --spawn, --no-rerun,
--thin-hyperbolae) and their dispatch. Light on purpose: rerun loads only when a recording
is made, so --help answers at once.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


#: At most this many fixes per (method, tag) get hyperbolae; see ``hyperbola_step``.
DEFAULT_THIN_HYPERBOLAE_MAX = 2000


def _count(text: str) -> int:
    """Return ``text`` as an integer >= 0 (an argparse type)."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def add_rerun_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the Rerun options: --rrd, --connect [URL], --spawn, --no-rerun, --thin-hyperbolae."""
    g = parser.add_argument_group(
        "Rerun output", "with none of --rrd/--connect/--spawn: LOG-stem.METHOD.rrd beside the "
        "estimates (or the log)")
    g.add_argument("--rrd", type=Path, metavar="OUT.rrd", help="write the recording to this file")
    g.add_argument("--connect", nargs="?", const=DEFAULT_CONNECT_URL, default=None, metavar="URL",
                   help=f"stream to a running Rerun viewer (default {DEFAULT_CONNECT_URL})")
    g.add_argument("--spawn", action="store_true", help="start a local Rerun viewer, stream to it")
    g.add_argument("--no-rerun", action="store_true", help="write no Rerun recording at all")
    g.add_argument("--thin-hyperbolae", type=_count, default=DEFAULT_THIN_HYPERBOLAE_MAX,
                   metavar="N", help="at most N fixes per tag get hyperbolae, evenly spaced "
                   f"(default {DEFAULT_THIN_HYPERBOLAE_MAX}; 0: all); fixes are never thinned")


def default_rrd_path(log_path: str | Path, methods: Sequence[str],
                     beside: str | Path | None = None) -> Path:
    """Return ``LOG-stem.METHOD.rrd`` (methods joined by '+') beside ``beside``, else the log."""
    p = Path(log_path)
    directory = Path(beside).parent if beside is not None else p.parent
    return directory / f"{p.stem}.{'+'.join(methods)}.rrd"


def run_sinks(args: argparse.Namespace, results: Sequence[Any] | Any, log_: Any,
              default_path: str | Path) -> Path | None:
    """Return the .rrd path written (None: only streamed, or --no-rerun) after logging results.

    With no sink named on the command line the recording goes to ``default_path``.
    """
    if args.no_rerun:
        return None
    rrd = args.rrd
    if rrd is None and args.connect is None and not args.spawn:
        rrd = Path(default_path)
    from workbench.viewer.sink import log_replay

    report = log_replay(results, log_, rrd_path=rrd, connect_url=args.connect, spawn=args.spawn,
                        thin_hyperbolae_max=args.thin_hyperbolae or None)
    return report.rrd_path


def add_live_rerun_arguments(group: Any) -> None:
    """Add the live Rerun options to an argument group: --spawn, --connect [URL], --rrd."""
    group.add_argument("--spawn", action="store_true",
                       help="start a local Rerun viewer and stream the live fixes to it")
    group.add_argument("--connect", nargs="?", const=DEFAULT_CONNECT_URL, default=None,
                       metavar="URL", help="stream the live fixes to a running Rerun viewer "
                       f"(default {DEFAULT_CONNECT_URL})")
    group.add_argument("--rrd", type=Path, metavar="OUT.rrd",
                       help="also write the live recording to this file")


def open_live_rerun(args: argparse.Namespace, survey: Any, methods: Sequence[str]) -> list[Any]:
    """Return the live Rerun sink the options ask for (none without --spawn/--connect/--rrd)."""
    if not (args.spawn or args.connect is not None or args.rrd is not None):
        return []
    from workbench.viewer.live import LiveRerunSink

    return [LiveRerunSink(survey, list(methods), spawn=args.spawn, connect_url=args.connect,
                          rrd_path=args.rrd)]
