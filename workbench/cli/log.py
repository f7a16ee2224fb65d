"""``uwb-log``: summarise a uwb-workbench log (``info``) or rewrite a truncated one (``recover``).

The summary is a library function (:func:`workbench.logformat.summary.summarize`); ``main``
only parses arguments, calls the library and maps a WorkbenchError to ``error: ...`` and
exit 2.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from typing import TYPE_CHECKING

from workbench.cli.guard import guarded

if TYPE_CHECKING:  # the log format loads when a command runs, not for --help
    from workbench.logformat.reader import Log


def _info(path: str) -> None:
    from workbench.logformat.reader import read_log
    from workbench.logformat.summary import format_summary, summarize

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = read_log(path)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    print(format_summary(summarize(log)))
    clocks = _clock_lines(log)
    if clocks:
        print("clocks (own noise identified from the SYNCs; < an upper bound)")
        print("\n".join(clocks))


def _clock_lines(log: Log) -> list[str]:
    """Return the identified clock table of a log with SYNCs and a survey (else empty)."""
    from workbench.pipelines.clock_noise import noise_lines

    if log.survey is None or log.rx is None or not len(log.rx):
        return []
    return noise_lines(log.rx, log.tx, log.survey, boot=log.boot)


def _recover(src: str, dst: str) -> None:
    from workbench.logformat.recover import recover

    r = recover(src, dst)
    state = f"cut ({r.detail})" if r.truncated else "complete"
    print(f"{r.dst}: {r.messages} messages on {r.channels} channels, {r.metadata} metadata, "
          f"{r.attachments} attachments; the source was {state}")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uwb-log", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="summarise a log")
    info.add_argument("log")
    rec = sub.add_parser("recover", help="rewrite a truncated log as a complete indexed file")
    rec.add_argument("broken")
    rec.add_argument("fixed")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Return the exit status of ``uwb-log`` with ``argv`` (default: the command line)."""
    args = _parser().parse_args(argv)

    def run() -> int:
        if args.command == "info":
            _info(args.log)
        else:
            _recover(args.broken, args.fixed)
        return 0

    return guarded(run, error_status=2)


if __name__ == "__main__":
    sys.exit(main())
