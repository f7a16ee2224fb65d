"""``uwb-live``: play a recorded log through the live pipeline, at real time or faster.

    uwb-live LOG [--method METHOD[,METHOD]] [--speed X] [--mqtt mqtt://HOST[:PORT]/TOPIC]
             [--spawn] [--connect [URL]] [--rrd OUT.rrd] [--config VARIANT.toml]
             [--survey site.toml]

The log is read window by window (50 ms of host time each at real time, 50 ms x X at
``--speed X``, 2 s with ``--speed 0``) and each window is handed to the same
:class:`workbench.replay.live.LivePipeline` that ``uwb-record --live`` runs, when its end
is due at ``--speed`` (session seconds per wall second; 0: as fast as it goes). For
demos, and for testing a subscriber without hardware.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from workbench.cli.guard import guarded
from workbench.model.errors import WorkbenchError
from workbench.viewer.options import add_live_rerun_arguments, open_live_rerun

#: Host time per window handed to the pipeline, ns.
WINDOW_NS = 50_000_000


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser."""
    p = argparse.ArgumentParser(prog="uwb-live",
                                description="Play a recorded log through the live pipeline.")
    p.add_argument("log", type=Path, metavar="LOG", help="a uwb-workbench log (.mcap)")
    p.add_argument("--method", default="tdoa-kf", metavar="METHOD[,METHOD]",
                   help="causal TDoA methods to run (tdoa, tdoa-kf, tdoa-lps, tdoa-chan, "
                        "tdoa-track; default tdoa-kf)")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="session seconds per wall second (default 1: real time; 0: no wait)")
    p.add_argument("--config", type=Path, metavar="VARIANT.toml", help="parameter overrides")
    p.add_argument("--survey", type=Path, metavar="site.toml", help="use this survey")
    p.add_argument("--mqtt", metavar="mqtt://HOST[:PORT]/TOPIC",
                   help="publish each fix as one JSON message (QoS 0)")
    add_live_rerun_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    """Play the log; print what was published. Returns the exit status."""
    if args.speed < 0:
        raise WorkbenchError(f"--speed must be >= 0, got {args.speed}")
    methods = [m.strip() for m in args.method.split(",") if m.strip()]
    if not methods:
        raise WorkbenchError("--method needs at least one method name")
    from workbench.live.mqtt import open_mqtt_sink
    from workbench.live.outputs import LiveOutputs
    from workbench.logformat.reader import read_survey
    from workbench.logformat.stream import iter_windows
    from workbench.model.survey import load_survey
    from workbench.replay.live import LivePipeline

    survey = load_survey(args.survey) if args.survey is not None else read_survey(args.log)
    if survey is None:
        raise WorkbenchError("the log has no survey attached; pass one (--survey site.toml)")
    sinks = [open_mqtt_sink(args.mqtt)] if args.mqtt else []
    sinks += open_live_rerun(args, survey, methods)
    outputs = LiveOutputs(sinks)
    try:
        pipeline = LivePipeline(survey, methods, outputs, args.config)
        start_wall, start_log = time.monotonic(), None
        # 50 ms of log per window at real time; as many per wall second when faster (the
        # stages' cost per window stays the same), 2 s windows with no wait at all
        window_ns = int(WINDOW_NS * args.speed) if args.speed >= 1 else (
            WINDOW_NS if args.speed > 0 else 40 * WINDOW_NS)
        for w in iter_windows(args.log, window_ns, tables={"rx", "tx", "boot"}):
            start_log = w.start_ns if start_log is None else start_log
            if args.speed > 0:
                due = start_wall + (w.end_ns - start_log) * 1e-9 / args.speed
                time.sleep(max(0.0, due - time.monotonic()))
            pipeline.push(w.table("rx"), w.table("tx"), w.table("boot"), w.end_ns)
        pipeline.close()
    finally:
        counts = outputs.close(timeout_s=30.0)  # a recording or file takes what is pending
    print(f"live {', '.join(methods)}: {pipeline.published} fixes published")
    for c in counts:
        print(c.summary())
    return 0


def main(argv: list[str] | None = None) -> int:
    """Console entry point: parse, run, map known errors to one line and exit status 1."""
    args = build_parser().parse_args(argv)
    return guarded(lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
