"""``uwb-replay``: run a method over a log, print a summary, write the estimates.

    uwb-replay LOG --method NAME[,NAME...] [--config VARIANT.toml]
               [--estimates OUT.parquet|OUT.csv] [--tag ID] [--survey site.toml]
               [--rrd OUT.rrd | --connect [URL] | --spawn | --no-rerun]
    uwb-replay --list-methods

The summary goes to stdout, progress to stderr; an error is one line ``error: ...``
and exit status 1. Outputs are sinks (:data:`SINKS`): each adds its options and is
called with the ReplayResult, so another output is one more entry.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from workbench.cli.guard import guarded
from workbench.model.errors import WorkbenchError
from workbench.pipelines.catalog import SUMMARIES, listing
from workbench.viewer.options import add_rerun_arguments, default_rrd_path, run_sinks

if TYPE_CHECKING:  # the pipelines, pandas and rerun load when a replay runs, not for --help
    from workbench.pipelines.config import MethodConfig
    from workbench.replay.run import ReplayResult

#: The heading of the summary's table of identified clocks.
CLOCKS_HEADING = "clocks (own noise identified from the SYNCs; < an upper bound)"
#: Show a progress bar once a log has at least this many fixes to solve.
PROGRESS_MIN_FIXES = 5000


@dataclass(frozen=True)
class Sink:
    """An output of the CLI: its options, whether the command line asks for it, and the writer."""

    name: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    wanted: Callable[[argparse.Namespace], bool]
    write: Callable[[list[ReplayResult], argparse.Namespace], str]  # returns "what went where"


def _estimates_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--estimates",
        type=Path,
        metavar="OUT.parquet|OUT.csv",
        help="write the estimates table (one row per fix)",
    )


def _write_estimates(results: list[ReplayResult], args: argparse.Namespace) -> str:
    import pandas as pd

    from workbench.replay.run import write_estimates

    table = results[0].estimates
    if len(results) > 1:  # several methods: one table, told apart by its method column
        table = pd.concat([r.estimates for r in results], ignore_index=True)
        table["method"] = table["method"].astype("category")
    write_estimates(table, args.estimates)
    return f"estimates -> {args.estimates}"


#: The outputs, in order.
SINKS: list[Sink] = [
    Sink("estimates", _estimates_args, lambda a: a.estimates is not None, _write_estimates),
]


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser (sinks add their own options)."""
    p = argparse.ArgumentParser(prog="uwb-replay", description="Replay a UWB log with a method.")
    p.add_argument("log", nargs="?", type=Path, metavar="LOG", help="a uwb-workbench log (.mcap)")
    p.add_argument("--method", metavar="NAME", help="method to run (see --list-methods)")
    p.add_argument("--config", type=Path, metavar="VARIANT.toml", help="parameter overrides")
    p.add_argument("--tag", metavar="ID", help="replay this tag only")
    p.add_argument(
        "--survey", type=Path, metavar="site.toml", help="use this survey, not the log's"
    )
    p.add_argument("--workers", type=int, metavar="N",
                   help="processes for the solve stage (default: one per core; 1: none)")
    p.add_argument("--list-methods", action="store_true", help="print the methods and exit")
    p.add_argument("--stream", nargs="?", type=float, const=30.0, default=None,
                   metavar="WINDOW_S",
                   help="replay in bounded memory: read and solve in windows of WINDOW_S "
                        "(default 30 s), estimates written as they come; the forward-TDoA "
                        "methods on radio events (tdoa, tdoa-kf, tdoa-lps, tdoa-chan, "
                        "tdoa-track; tdoa-rts and tdoa-smooth as fixed-lag smoothers); with "
                        "--rrd, --connect or --spawn each window's fixes go to Rerun too")
    for sink in SINKS:
        sink.add_arguments(p)
    add_rerun_arguments(p)
    return p


def list_methods() -> str:
    """Return one line per registered method."""
    return listing()


def summary_text(result: ReplayResult) -> str:
    """Return the replay summary: fixes, update rate, and accuracy where the log has truth."""
    from workbench.replay.summary import FixTally

    tally = FixTally()
    tally.add(result.estimates)
    return "\n".join(tally.lines(result.method, result.counts))


def _clock_lines(lg: Any, result: ReplayResult) -> list[str]:
    """Return the identified clock table of a radio log (empty for other layers)."""
    from workbench.pipelines.clock_noise import noise_lines

    if lg.rx is None or not len(lg.rx):
        return []
    return noise_lines(lg.rx, lg.tx, result.survey, result.config, getattr(lg, "boot", None))


@contextmanager
def _progress() -> Iterator[Callable[[str, int, int], None]]:
    """Yield a progress callback drawing a rich bar on stderr for long logs."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeRemainingColumn

    bar = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    tasks: dict[str, TaskID] = {}

    def update(stage: str, done: int, total: int) -> None:
        if total < PROGRESS_MIN_FIXES:
            return
        if stage not in tasks:
            bar.start()
            tasks[stage] = bar.add_task(stage, total=total)
        bar.update(tasks[stage], completed=done)

    try:
        yield update
    finally:
        if tasks:
            bar.stop()


#: Logs this large (about 90 s of a 10-tag, 50 Hz session) have enough fixes for the solve
#: to go to worker processes; smaller ones never start them (the solve would not use them).
WARM_LOG_BYTES = 16 << 20


def _with_workers(resolved: tuple[Any, MethodConfig], workers: int | None
                  ) -> tuple[Any, MethodConfig]:
    """Return (method, config) solving on ``workers`` processes: --workers N if given, else
    the variant's ``[solver] workers`` if it sets one other than 1, else one per core."""
    method, config = resolved
    if workers is None:
        workers = config.solver.workers if config.solver.workers != 1 else 0
    if workers < 0:
        raise WorkbenchError(f"--workers must be >= 0, got {workers}")
    return method, replace(config, solver=replace(config.solver, workers=workers))


def run(args: argparse.Namespace) -> int:
    """Run the command of parsed ``args``; returns the exit status."""
    if args.list_methods:
        print(list_methods())
        return 0
    if args.log is None or args.method is None:
        raise WorkbenchError("give a LOG and --method NAME (or --list-methods)")
    names = [n.strip() for n in args.method.split(",") if n.strip()]
    if not names:
        raise WorkbenchError("--method needs at least one method name")
    unknown = [n for n in names if n not in SUMMARIES]
    if unknown:  # before the pipelines load: a misspelt name answers at once
        raise WorkbenchError(f"unknown method {unknown[0]!r}; methods: {', '.join(SUMMARIES)}")
    if args.stream is not None:
        return _run_stream(args, names)
    from workbench.logformat.reader import read_log
    from workbench.model.survey import load_survey
    from workbench.pipelines.pool import warm
    from workbench.replay.run import estimates_format, replay, resolve

    # bad inputs fail before a long run
    resolved = [_with_workers(resolve(name, args.config), args.workers) for name in names]
    if args.estimates is not None:
        estimates_format(args.estimates)
    survey = None if args.survey is None else load_survey(args.survey)
    lg = read_log(args.log, tables={"rx", "tx", "boot", "truth", "tdoa", "ranges", "status"})
    if args.log.stat().st_size >= WARM_LOG_BYTES:
        # after reading (which uses both cores): the pool starts during the one-core stages
        warm(resolved[0][1].solver.workers)
    results = []
    with _progress() as progress:
        for method, config in resolved:
            results.append(replay(lg, method, config=config, tag=args.tag, survey=survey,
                                  progress=progress))
    print("\n\n".join(summary_text(r) for r in results))
    clocks = _clock_lines(lg, results[0])
    if clocks:
        print(f"\n{CLOCKS_HEADING}")
        print("\n".join(clocks))
    for sink in SINKS:
        if sink.wanted(args):
            print(sink.write(results, args))
    default = default_rrd_path(args.log, [r.method for r in results], args.estimates)
    rrd = run_sinks(args, results, lg, default)
    if rrd is not None:
        print(f"rerun -> {rrd}  (open it with: rerun {rrd})")
    return 0


def _run_stream(args: argparse.Namespace, names: list[str]) -> int:
    """Replay each method over the log in windows (``--stream``) and print its summary."""
    from workbench.model.survey import load_survey
    from workbench.replay.run import estimates_format, resolve
    from workbench.replay.stream import replay_stream

    if args.stream <= 0:
        raise WorkbenchError(f"--stream window must be positive, got {args.stream} s")
    if args.estimates is not None:
        estimates_format(args.estimates)
        if len(names) > 1:
            raise WorkbenchError("--stream with --estimates takes one method at a time")
    survey = None if args.survey is None else load_survey(args.survey)
    # a small log is read and solved before worker processes would have started
    workers = args.workers if args.workers is not None or \
        args.log.stat().st_size >= WARM_LOG_BYTES else 1
    resolved = [_with_workers(resolve(name, args.config), workers) for name in names]
    viewer = _stream_viewer(args, survey, resolved)
    blocks, results = [], []
    for method, config in resolved:
        r = replay_stream(args.log, method, config=config, survey=survey, tag=args.tag,
                          estimates=args.estimates, window_s=args.stream,
                          on_estimates=None if viewer is None else viewer.send)
        results.append(r)
        lines = r.summary.lines(r.method, r.counts)
        lines.insert(3, f"streamed      {r.events} {r.events_name} in {r.wall_s:.1f} s "
                        f"({r.events / max(r.wall_s, 1e-9) / 1e3:.0f}k events/s), "
                        f"peak RSS {r.peak_rss_mb:.0f} MB"
                        + (f" (workers: {r.worker_peak_rss_mb:.0f} MB each at most)"
                           if r.worker_peak_rss_mb else ""))
        late = r.counts.get("sync_receptions_late", 0)
        if late:
            lines.append(f"late          {late} SYNC receptions after the stream's lag")
        blocks.append("\n".join(lines))
    print("\n\n".join(blocks))
    clocks = next((r.clocks for r in results if r.clocks is not None and len(r.clocks)), None)
    if clocks is not None:
        from workbench.pipelines.clock_noise import format_noise

        print(f"\n{CLOCKS_HEADING}")
        print("\n".join(format_noise(clocks)))
    if args.estimates is not None:
        print(f"estimates -> {args.estimates}")
    if viewer is not None:
        viewer.close(timeout_s=30.0)
        if args.rrd is not None:
            print(f"rerun -> {args.rrd}  (open it with: rerun {args.rrd})")
    return 0


def _stream_viewer(args: argparse.Namespace, survey: Any,
                   resolved: list[tuple[Any, MethodConfig]]) -> Any:
    """Return the Rerun sink a streamed replay sends each window's fixes to (None without
    --rrd, --connect or --spawn): the fixes, tracks, ellipses and errors of a replay, with
    its blueprint; the clock traces and hyperbolae need the whole log (no --stream)."""
    if args.no_rerun or not (args.rrd is not None or args.connect is not None or args.spawn):
        return None
    from workbench.logformat.reader import read_survey
    from workbench.pipelines.registry import method_label
    from workbench.viewer.live import LiveRerunSink

    site = survey if survey is not None else read_survey(args.log)
    if site is None:
        raise WorkbenchError("the log has no survey attached; pass one (--survey site.toml)")
    labels = [method_label(m, cfg) for m, cfg in resolved]
    return LiveRerunSink(site, labels, spawn=args.spawn, connect_url=args.connect,
                         rrd_path=args.rrd, recording_name=f"{args.log.stem} {', '.join(labels)}")


def main(argv: list[str] | None = None) -> int:
    """Console entry point: parse, run, map known errors to one line and exit status 1."""
    args = build_parser().parse_args(argv)
    return guarded(lambda: run(args))


if __name__ == "__main__":
    sys.exit(main())
