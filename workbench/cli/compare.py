"""``uwb-compare``: accuracy tables of methods and variants over a corpus, and a regression gate.

    uwb-compare LOG... --method A [--method B ...] [--config VARIANT.toml ...]
                [--window START:END] [--out DIR] [--report DIR]
                [--save-baseline baseline.json] [--baseline baseline.json] [--tol-m M]
                [--tol-rel R] [--tol-pct P] [--confidence C] [--bootstrap N] [--seed S]
                [--allow-missing] [--allow-changed-logs] [--jobs N | --scheduler tcp://HOST:PORT]

Tables go to stdout; progress, skipped logs, notes, regressions and missing entries to
stderr. Exit status (:data:`EXIT_STATUSES`): 0; 1 when the gate fails against
``--baseline`` (each cause on one line, ``regression: LOG METHOD METRIC ...`` or
``missing: LOG METHOD: ...``); 2 with one line ``error: ...`` when the command itself
failed, including a baseline that nothing matches or a log that changed since it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from analyses.compare.tolerance import Tolerance
from workbench.cli.guard import exit_status_help, guarded
from workbench.model.extras import require_extra

if TYPE_CHECKING:  # the libraries load when the command runs, not for --help
    from analyses.compare.baseline import Baseline
    from analyses.compare.checks import Comparison
    from analyses.compare.run import CompareResult

#: Exit statuses of uwb-compare (as in docs/comparing.md).
EXIT_STATUSES = (
    (0, "done; with --baseline, no check fails the gate"),
    (1, "with --baseline, the gate fails: a metric regressed, a run failed on a log of the "
        "baseline, or an entry of the baseline has no run (unless --allow-missing)"),
    (2, "error: a bad option or input, no log could be replayed, nothing matches the "
        "baseline, or a log changed since it was saved (unless --allow-changed-logs)"),
    (130, "interrupted (Ctrl-C)"),
)


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser."""
    d = Tolerance()
    p = argparse.ArgumentParser(
        prog="uwb-compare",
        description="Replay logs with methods and variants: accuracy tables and a regression gate.",
        epilog=exit_status_help(EXIT_STATUSES),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="uwb-workbench logs (.mcap)")
    p.add_argument("--method", action="append", default=[], metavar="NAME",
                   help="a method to run with its defaults (repeat for more)")
    p.add_argument("--config", action="append", default=[], type=Path, metavar="VARIANT.toml",
                   help="a variant: runs with the method it names, else with every --method")
    p.add_argument("--window", metavar="START:END", help="replay only these seconds of each log")
    p.add_argument("--out", type=Path, metavar="DIR", help="write metrics.{csv,md,json} here")
    p.add_argument("--report", type=Path, metavar="DIR", help="write PNG figures and index.md here")
    p.add_argument("--save-baseline", type=Path, metavar="FILE",
                   help="store this run as a baseline")
    p.add_argument("--baseline", type=Path, metavar="FILE", help="gate this run against a baseline")
    p.add_argument("--tol-m", type=float, default=d.abs_m, metavar="M",
                   help=f"allowed worsening of a length metric, metres (default {d.abs_m})")
    p.add_argument("--tol-rel", type=float, default=d.rel, metavar="R",
                   help=f"... or this fraction of its baseline value if larger (default {d.rel})")
    p.add_argument("--tol-pct", type=float, default=d.pct_points, metavar="P",
                   help=f"allowed worsening of a percentage, points (default {d.pct_points})")
    p.add_argument("--confidence", type=float, default=d.confidence, metavar="C",
                   help=f"level of the bootstrap interval (default {d.confidence})")
    p.add_argument("--bootstrap", type=int, default=d.n_boot, metavar="N",
                   help=f"bootstrap resamples (default {d.n_boot})")
    p.add_argument("--seed", type=int, default=d.seed, help="bootstrap seed (default 0)")
    p.add_argument("--allow-missing", action="store_true",
                   help="a baseline entry that no run matches is a note, not a failure")
    p.add_argument("--allow-changed-logs", action="store_true",
                   help="compare a log even though its content (SHA-256) differs from the "
                   "baseline's")
    p.add_argument("--jobs", type=int, metavar="N", help="worker processes (default: every core)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on this Dask cluster")
    return p


def _tolerance(args: argparse.Namespace) -> Tolerance:
    return Tolerance(abs_m=args.tol_m, rel=args.tol_rel, pct_points=args.tol_pct,
                     confidence=args.confidence, n_boot=args.bootstrap, seed=args.seed)


def _report_problems(result: CompareResult) -> None:
    for r in result.results:
        for w in r.warnings:
            print(f"warning: {w}", file=sys.stderr)
    for f in result.failures:
        print(f"skipped: {f.log}{' ' + f.label if f.label else ''}: {f.error}", file=sys.stderr)


def tables_text(result: CompareResult) -> str:
    """Return the metrics tables, and for logs without truth the distances between tracks."""
    from analyses.compare.run import TRACK_COLUMNS, format_text

    text = format_text(result.table)
    no_truth = {row.log for row in result.table.itertuples() if not row.truth}
    tracks = result.tracks[result.tracks["log"].isin(no_truth)]
    if len(tracks):
        text += ("\n\nwithout truth: distance to the first method's track\n"
                 + format_text(tracks, TRACK_COLUMNS[2:]))
    return text


def _print_comparison(comparison: Comparison) -> None:
    from analyses.compare.checks import COMPARISON_COLUMNS, summary_line
    from analyses.compare.decision import Verdict
    from analyses.compare.run import format_text

    table = comparison.table()
    changed = table[table["verdict"] != Verdict.SAME.value].rename(columns={"label": "method"})
    print("\n" + summary_line(comparison))
    if len(changed):
        print(format_text(changed, COMPARISON_COLUMNS[2:]))
    for note in comparison.notes:
        print(f"note: {note}", file=sys.stderr)
    for check in comparison.missing:
        if comparison.allow_missing:
            print(f"note: {check.describe()} (--allow-missing)", file=sys.stderr)
        else:
            print(f"missing: {check.describe()}", file=sys.stderr)
    for check in comparison.regressions:
        print(f"regression: {check.describe()}", file=sys.stderr)


def _write(args: argparse.Namespace, result: CompareResult, comparison: Comparison | None
           ) -> list[Path]:
    """Return the files written for --out, --report and --save-baseline."""
    from analyses.compare.baseline import save_baseline
    from analyses.compare.checks import comparison_markdown, write_comparison
    from analyses.compare.run import write_outputs

    written: list[Path] = []
    if args.out is not None:
        written += write_outputs(result, args.out)
        written += [] if comparison is None else write_comparison(comparison, args.out)
    if args.report is not None:
        from analyses.compare.report import write_report

        md = None if comparison is None else comparison_markdown(comparison)
        written.append(write_report(result, args.report, md))
    if args.save_baseline is not None:
        written.append(save_baseline(result, args.save_baseline))
    return written


def _announce(paths: list[Path]) -> None:
    for path in paths:
        print(f"wrote {path}", file=sys.stderr)


def _gate(args: argparse.Namespace, result: CompareResult, baseline: Baseline | None,
          tol: Tolerance) -> Comparison | None:
    """Return the comparison against ``baseline`` (None without one) after writing the files.

    When a changed log refuses the comparison, the run's own files are still written.
    """
    from analyses.compare.checks import ChangedLogError, compare_to_baseline

    try:
        comparison = None if baseline is None else compare_to_baseline(
            result, baseline, tol, allow_missing=args.allow_missing,
            allow_changed_logs=args.allow_changed_logs)
    except ChangedLogError:
        _announce(_write(args, result, None))
        raise
    _announce(_write(args, result, comparison))
    return comparison


def run(args: argparse.Namespace) -> int:
    """Run the command of parsed ``args``; returns the exit status (0, or 1 if the gate fails)."""
    from analyses.compare.baseline import load_baseline
    from analyses.compare.checks import check_coverage
    from analyses.compare.parallel import check_scheduler, progress_bar
    from analyses.compare.run import CompareError, Window, build_runs, compare

    runs = build_runs(args.method, args.config)  # bad inputs fail before a long run
    window = None if args.window is None else Window.parse(args.window)
    tol = _tolerance(args)
    baseline = None if args.baseline is None else load_baseline(args.baseline)
    if baseline is not None:
        check_coverage(baseline, [Path(p).name for p in args.logs], runs)
    if args.scheduler is not None:
        check_scheduler(args.scheduler)
    if args.report is not None:
        require_extra("matplotlib", "report", "--report")
    with progress_bar(len(args.logs), "replaying", describe=lambda r: r.name) as on_done:
        result = compare(args.logs, runs, window=window, jobs=args.jobs,
                         scheduler=args.scheduler, on_done=on_done)
    _report_problems(result)
    if not any(r.runs for r in result.results):
        raise CompareError("no log could be replayed with any method (see the lines above)")
    print(tables_text(result))
    comparison = _gate(args, result, baseline, tol)
    if comparison is None:
        return 0
    _print_comparison(comparison)
    return 1 if comparison.failing else 0


def main(argv: list[str] | None = None) -> int:
    """Console entry point: parse, run, map known errors to one line and exit status 2."""
    args = build_parser().parse_args(argv)
    return guarded(lambda: run(args), error_status=2)


if __name__ == "__main__":
    sys.exit(main())
