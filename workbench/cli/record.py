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
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from workbench.cli.guard import exit_status_help, guarded
from workbench.model.errors import WorkbenchError
from workbench.viewer.options import add_live_rerun_arguments

if TYPE_CHECKING:  # the recorder and the log writer load when a session starts
    from rich.console import Console

    from recorders.session import RecordConfig, RecordResult
    from workbench.gateway.ingest import Batch
    from workbench.model.survey import Survey
    from workbench.replay.live_process import LiveProcess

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
        live = open_live(ns, survey, [p.gateway for p in ports]) if ns.live else None
    if live is None and (ns.mqtt or ns.spawn or ns.connect is not None):
        raise WorkbenchError("--mqtt, --spawn and --connect publish live fixes: add --live METHOD")
    cfg = RecordConfig(
        out=ns.out,
        ports=ports,
        survey=survey,
        duration_s=ns.duration,
        overwrite=ns.force,
        tap=None if live is None else live.put,
    )
    stop = threading.Event()
    previous = _install_signals(stop)
    try:
        with _console_logging(err_console, ns.quiet):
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


class LiveSession:
    """What ``--live`` runs beside the recording: the live process (the pipeline and its
    outputs, docs/recording.md, "Live") that the writer thread feeds; its status line and
    summary."""

    def __init__(self, process: LiveProcess, methods: list[str]) -> None:
        self.process, self.methods = process, methods

    @property
    def put(self) -> Callable[[Batch], None]:
        """Return what the writer thread hands each parsed batch to (never waits)."""
        return self.process.put

    def finish(self) -> None:
        self.process.finish()

    def status_line(self) -> str:
        st = self.process.status
        text = [f"live {', '.join(self.methods)}: {st.published} fixes",
                *(c.summary() for c in st.sinks)]
        if dropped := self.process.input_dropped():
            text.append(f"{dropped} input lines dropped")
        if self.process.error or st.error:
            text.append("stopped")
        return "; ".join(text)

    def summary(self) -> str:
        import numpy as np

        from workbench.replay.live_stages import stages_line

        proc = self.process
        text = [self.status_line()]
        rep = proc.report
        if rep is not None and len(rep.latency_ms):
            lat = rep.latency_ms
            text.append(f"live latency (first report -> published): p50 "
                        f"{np.percentile(lat, 50):.0f} ms, p99 {np.percentile(lat, 99):.0f} ms, "
                        f"max {lat.max():.0f} ms")
            text.append(rep.cost_line)
            if line := stages_line(rep.stages_ms):
                text.append(line)
            if len(rep.input_lag_ms):
                lag = rep.input_lag_ms
                text.append(f"live input (read -> pipeline feed): p50 {np.percentile(lag, 50):.1f}"
                            f" ms, p99 {np.percentile(lag, 99):.1f} ms")
        if proc.input_dropped() or proc.status.late_rows:
            text.append(f"live input: {proc.input_dropped()} lines dropped (pipeline behind; "
                        f"recorded), {proc.status.late_rows} lines late")
        if proc.status.error:
            text.append(f"live output stopped: {proc.status.error} (the recording is complete)")
        elif proc.error:
            text.append(f"live output stopped: {proc.error} (the recording is complete)")
        return "\n".join(text)


def open_live(ns: argparse.Namespace, survey: Survey | None,
              gateways: Sequence[str] = ()) -> LiveSession:
    """Return the live session of ``--live`` with its process running (methods checked,
    outputs open), awaiting ``gateways`` (the ports) from the start."""
    from workbench.live.target import parse_mqtt_url
    from workbench.replay.live_process import SWITCH_INTERVAL_S, LiveProcess, LiveSpec

    if survey is None:
        raise WorkbenchError("--live needs --survey site.toml: the anchors' positions")
    methods = [m.strip() for m in ns.live.split(",") if m.strip()]
    if not methods:
        raise WorkbenchError("--live needs at least one method name")
    if ns.mqtt:
        parse_mqtt_url(ns.mqtt)  # a bad URL is an error before the process starts
    spec = LiveSpec(survey, tuple(methods), ns.config, tuple(gateways), ns.mqtt,
                    ns.spawn, ns.connect, ns.rrd)
    session = LiveSession(LiveProcess(spec).start(), methods)
    # the readers, the writer and the sender share one interpreter lock: hand it on every
    # millisecond (not 5), so a parsed batch goes down the pipe without waiting for a parse
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    return session


if __name__ == "__main__":
    sys.exit(main())
