"""``uwb-record``: record serial gateways into an MCAP log, or recover a truncated one.

    uwb-record --out session.mcap --port URL [--port URL ...] [--survey site.toml]
               [--duration S] [--quiet] [--force] [--allow-absent]
               [--live METHOD[,METHOD] [--mqtt mqtt://HOST[:PORT]/TOPIC] [--spawn]
                [--connect [URL]] [--rrd OUT.rrd] [--config VARIANT.toml]]
    uwb-record recover BROKEN.mcap FIXED.mcap

Ctrl-C or SIGTERM ends a recording properly. Errors are one line ``error: ...`` on
stderr and a non-zero exit status (:data:`EXIT_STATUSES`), never a traceback. A port
that never opened during the whole session is such an error (status 3) once the log is
finished, unless ``--allow-absent``: a typo in a port name must not look like a quiet
session.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from workbench.cli.guard import exit_status_help, guarded
from workbench.model.errors import WorkbenchError
from workbench.viewer.options import add_live_rerun_arguments, open_live_rerun

if TYPE_CHECKING:  # the recorder and the log writer load when a session starts
    from rich.console import Console

    from recorders.session import RecordConfig, RecordResult
    from workbench.live.outputs import LiveOutputs
    from workbench.model.sinks import SinkCounts
    from workbench.model.survey import Survey
    from workbench.replay.live import LiveFeed, LiveThread

#: Exit status of a session in which a port never opened (the log is still complete).
EXIT_ABSENT = 3
#: Exit statuses of uwb-record (as in docs/recording.md).
EXIT_STATUSES = (
    (0, "the session ended (Ctrl-C, SIGTERM or --duration) and every port opened at least "
        "once (with --allow-absent: whether or not it did); recover: the file was rewritten"),
    (1, "error: a bad port, option or output before recording, or the log could not be "
        "written during it (what was flushed is readable and recoverable)"),
    (2, "usage: a missing or unknown option"),
    (EXIT_ABSENT, "a port never opened during the whole session (without --allow-absent); "
                  "the log is written and valid, with every other port's lines"),
)


class _ConsoleHandler(logging.Handler):
    """Log records as ``warning: ...`` lines through a rich console (above a live table)."""

    def __init__(self, console: Console) -> None:
        super().__init__()
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        self.console.print(f"{record.levelname.lower()}: {record.getMessage()}",
                           markup=False, highlight=False, soft_wrap=True)


def _record_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uwb-record",
        description="Record UWB gateways (serial ports or pyserial URLs) into an MCAP log.\n"
        "`uwb-record recover BROKEN.mcap FIXED.mcap` repairs a truncated log.",
        epilog=exit_status_help(EXIT_STATUSES),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, type=Path, help="output .mcap file")
    p.add_argument("--port", action="append", required=True, metavar="[LABEL=]URL",
                   help="device path, rfc2217://host:port or socket://host:port; repeat per "
                   "gateway; LABEL names the gateway (default: the device's basename)")
    p.add_argument("--survey", type=Path, help="site survey TOML to store in the log")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--quiet", action="store_true",
                   help="no live table, warnings or summary; only errors")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    live = p.add_argument_group("live localisation (docs/recording.md, \"Live\")")
    live.add_argument("--live", metavar="METHOD[,METHOD]",
                      help="localise while recording with these causal TDoA methods "
                           "(needs --survey); the recording always comes first")
    live.add_argument("--config", type=Path, metavar="VARIANT.toml",
                      help="parameter overrides for the --live methods")
    live.add_argument("--mqtt", metavar="mqtt://HOST[:PORT]/TOPIC",
                      help="publish each live fix as one JSON message (QoS 0)")
    add_live_rerun_arguments(live)
    p.add_argument("--allow-absent", action="store_true",
                   help=f"a port that never opens is not an error (exit 0, not {EXIT_ABSENT}): "
                   "for gateways plugged in while recording, or not at all")
    return p


def _recover_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uwb-record recover",
        description="Rewrite every complete message of a truncated log into a valid indexed one.",
    )
    p.add_argument("broken", type=Path)
    p.add_argument("fixed", type=Path)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status (:data:`EXIT_STATUSES`)."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["recover"]:
        ns = _recover_parser().parse_args(args[1:])
        return guarded(lambda: _recover(ns))
    ns = _record_parser().parse_args(args)
    return guarded(lambda: _record(ns))


def _recover(ns: argparse.Namespace) -> int:
    from workbench.logformat.recover import recover

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = recover(ns.broken, ns.fixed)
    how = f"the source was cut ({rep.detail})" if rep.truncated else "the source was complete"
    print(f"recovered {rep.messages} messages on {rep.channels} channels from {rep.src} "
          f"into {rep.dst}; {how}")
    return 0


def _record(ns: argparse.Namespace) -> int:
    if ns.duration is not None and not ns.duration > 0:
        raise WorkbenchError(f"--duration {ns.duration} must be > 0")
    from rich.console import Console

    from recorders.ports import parse_port_args
    from recorders.session import RecordConfig, record
    from workbench.model.survey import load_survey

    survey = load_survey(ns.survey) if ns.survey is not None else None
    ports = tuple(parse_port_args(ns.port))
    err_console = Console(stderr=True)
    with _console_logging(err_console, ns.quiet):
        live = open_live(ns, survey) if ns.live else None
    if live is None and (ns.mqtt or ns.spawn or ns.connect is not None):
        raise WorkbenchError("--mqtt, --spawn and --connect publish live fixes: add --live METHOD")
    cfg = RecordConfig(
        out=ns.out,
        ports=ports,
        survey=survey,
        duration_s=ns.duration,
        overwrite=ns.force,
        tap=None if live is None else live.feed.put,
    )
    stop = threading.Event()
    previous = _install_signals(stop)
    try:
        with _console_logging(err_console, ns.quiet):
            if live is not None:
                live.start()
            try:
                if ns.quiet or not err_console.is_terminal:
                    result = record(cfg, stop=stop)
                else:
                    result = _record_live(cfg, stop, err_console, live)
            finally:
                if live is not None:
                    live.finish()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if not ns.quiet:
        _print_summary(result)
        if live is not None:
            print(live.summary())
    if result.error is not None:
        print(f"error: {result.error}", file=sys.stderr)
        return 1
    if result.absent and not ns.allow_absent:
        print(f"error: {absent_message(result)}", file=sys.stderr)
        return EXIT_ABSENT
    return 0


def absent_message(result: RecordResult) -> str:
    """Return one line naming the ports that never opened, why, and what the log holds."""
    ports = ", ".join(f"{gw} ({result.urls.get(gw, '')}: {why or 'not available'})"
                      for gw, why in result.absent.items())
    one = len(result.absent) == 1
    return (f"{'port' if one else 'ports'} never opened during the session: {ports}; "
            f"{result.out} is written and valid but holds nothing from {'it' if one else 'them'}; "
            "check the port name, or pass --allow-absent if a port may stay unplugged")


def _print_summary(result: RecordResult) -> None:
    """Print the summary table on stdout, as wide as it needs: it is never cut."""
    from rich.console import Console

    from recorders.status import summary_table

    table = summary_table(result)
    need = Console(width=100_000).measure(table).maximum
    out = Console(file=sys.stdout)
    width = max(need, out.width) if out.is_terminal else need
    Console(file=sys.stdout, width=width).print(table)


def _record_live(cfg: RecordConfig, stop: threading.Event, console: Console,
                 fixes: LiveSession | None = None) -> RecordResult:
    from rich.console import Group
    from rich.live import Live
    from rich.text import Text

    from recorders.session import Snapshot, record
    from recorders.status import RateMeter, live_table

    meter = RateMeter()
    with Live(console=console, refresh_per_second=4, transient=True) as live:

        def show(snap: Snapshot) -> None:
            table = live_table(snap, meter.update(snap))
            live.update(table if fixes is None else Group(table, Text(fixes.status_line())))

        return record(cfg, stop=stop, on_tick=show)


@contextlib.contextmanager
def _console_logging(console: Console, quiet: bool) -> Iterator[None]:
    """Show the packages' warnings as ``warning: ...`` lines while recording, then restore."""
    handler = _ConsoleHandler(console)
    handler.setLevel(logging.ERROR if quiet else logging.WARNING)
    loggers = [logging.getLogger(name) for name in ("recorders", "workbench")]
    saved = [(lg.level, lg.propagate) for lg in loggers]
    for lg in loggers:
        lg.addHandler(handler)
        lg.setLevel(logging.WARNING)
        lg.propagate = False
    try:
        yield
    finally:
        for lg, (level, propagate) in zip(loggers, saved, strict=True):
            lg.removeHandler(handler)
            lg.setLevel(level)
            lg.propagate = propagate


def _install_signals(stop: threading.Event) -> dict[int, Any]:
    """Return the previous handlers after making SIGINT and SIGTERM end the session."""

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    return {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}


#: How often a thread holding the interpreter lock lets another run, s (live).
_SWITCH_INTERVAL_S = 0.001


class LiveSession:
    """What ``--live`` runs beside the recording: the feed the writer thread fills, the
    pipeline thread and the outputs; its status line and summary."""

    def __init__(self, feed: LiveFeed, thread: LiveThread, outputs: LiveOutputs,
                 methods: list[str]) -> None:
        self.feed, self.thread, self.outputs, self.methods = feed, thread, outputs, methods
        self.final: tuple[SinkCounts, ...] | None = None

    def start(self) -> None:
        import sys

        # The readers, the writer and the pipeline share one interpreter lock: hand it on
        # every millisecond (not 5), so a read or a parsed batch does not wait behind a run.
        sys.setswitchinterval(_SWITCH_INTERVAL_S)
        self.thread.start()

    def finish(self) -> None:
        self.thread.finish()
        self.final = self.outputs.close()

    def _sinks(self) -> str:
        counts = self.final if self.final is not None else self.outputs.counts()
        return "; ".join(c.summary() for c in counts)

    def status_line(self) -> str:
        p = self.thread.pipeline
        lines = f"live {', '.join(self.methods)}: {p.published} fixes"
        sinks = self._sinks()
        return f"{lines}; {sinks}" if sinks else lines

    def summary(self) -> str:
        import numpy as np

        p, feed = self.thread.pipeline, self.feed
        lat = p.latency_ms()
        text = [self.status_line()]
        if len(lat):
            text.append(f"live latency (first report -> published): p50 "
                        f"{np.percentile(lat, 50):.0f} ms, p99 {np.percentile(lat, 99):.0f} ms, "
                        f"max {lat.max():.0f} ms")
            text.append(self.thread.cost_line())
            if feed.input_lag_ns:
                lag = np.array(feed.input_lag_ns) * 1e-6
                text.append(f"live input (read -> pipeline feed): p50 {np.percentile(lag, 50):.1f}"
                            f" ms, p99 {np.percentile(lag, 99):.1f} ms")
        if feed.dropped_lines or feed.late_rows:
            text.append(f"live input: {feed.dropped_lines} lines dropped (pipeline behind; "
                        f"recorded), {feed.late_rows} lines late")
        if self.thread.error:
            text.append(f"live output stopped: {self.thread.error} (the recording is complete)")
        return "\n".join(text)


def open_live(ns: argparse.Namespace, survey: Survey | None) -> LiveSession:
    """Return the live session of ``--live`` (methods checked, outputs open)."""
    from workbench.live.mqtt import open_mqtt_sink
    from workbench.live.outputs import LiveOutputs
    from workbench.replay.live import LiveFeed, LivePipeline, LiveThread

    if survey is None:
        raise WorkbenchError("--live needs --survey site.toml: the anchors' positions")
    methods = [m.strip() for m in ns.live.split(",") if m.strip()]
    if not methods:
        raise WorkbenchError("--live needs at least one method name")
    sinks: list[Any] = []
    if ns.mqtt:
        sinks.append(open_mqtt_sink(ns.mqtt))
    try:
        sinks += open_live_rerun(ns, survey, methods)
    except WorkbenchError as err:  # an absent viewer never keeps the recorder from recording
        logging.getLogger("workbench").warning("live Rerun output off: %s", err)
    outputs = LiveOutputs(sinks)
    pipeline = LivePipeline(survey, methods, outputs, ns.config)
    feed = LiveFeed()
    return LiveSession(feed, LiveThread(feed, pipeline), outputs, methods)


if __name__ == "__main__":
    sys.exit(main())
