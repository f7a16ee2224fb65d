"""What every command line shares: known errors become one line on stderr and an exit status."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import textwrap
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TextIO

from workbench.model.errors import WorkbenchError


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    print(f"warning: {message}", file=sys.stderr if file is None else file)


#: The packages whose logged warnings a command shows.
_OWN_LOGGERS = ("workbench", "recorders", "analyses")


class _WarningLines(logging.Handler):
    """The packages' logged warnings as ``warning: ...`` lines on stderr, each text once."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self._seen: set[str] = set()

    def emit(self, record: logging.LogRecord) -> None:
        if not record.name.startswith(_OWN_LOGGERS):
            return
        line = f"{record.levelname.lower()}: {record.getMessage()}"
        if line not in self._seen:  # one per cause, however many methods run into it
            self._seen.add(line)
            print(line, file=sys.stderr)


@contextlib.contextmanager
def _logged_warnings() -> Iterator[None]:
    root = logging.getLogger()
    handler = _WarningLines()
    root.addHandler(handler)
    try:
        yield
    finally:
        root.removeHandler(handler)


#: The environment variables that set the BLAS libraries' thread counts.
_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_blas_thread() -> None:
    """Run BLAS on one thread in this process and its workers, unless the user set otherwise.

    Every matrix the pipelines hand to BLAS or LAPACK is small (a clock fit's 648 x 36, the
    solvers' 3 x 3), where OpenBLAS's threads only add their hand-off. On a busy machine
    they also spin while waiting for each other: under two CPU-bound neighbours the clock
    identification of the 10-minute benchmark log took 0.55-0.96 s with OpenBLAS's
    default threads and 0.27-0.47 s with one. It has effect only before numpy is first
    imported, which no command does before its arguments are parsed.
    """
    for name in _BLAS_THREADS:
        os.environ.setdefault(name, "1")


def guarded(run: Callable[[], int], *, error_status: int = 1) -> int:
    """Return ``run()``'s exit status; a known error prints ``error: ...`` and returns
    ``error_status`` instead of a traceback, Ctrl-C prints ``error: interrupted`` (130).

    Warnings the library raises or logs meanwhile (a truncated log, an anchor with too
    few SYNCs) print as one line ``warning: ...``, each text once, instead of Python's
    two-line form with a source location.
    """
    single_blas_thread()
    with warnings.catch_warnings(), _logged_warnings():
        warnings.showwarning = _warning_line
        return _run(run, error_status)


def _run(run: Callable[[], int], error_status: int) -> Any:
    try:
        return run()
    except (WorkbenchError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return error_status
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


def exit_status_help(statuses: Sequence[tuple[int, str]]) -> str:
    """Return an ``exit status:`` block for a parser's epilog, one indented entry per status.

    For a parser with ``formatter_class=argparse.RawDescriptionHelpFormatter``, which
    keeps the block's line breaks.
    """
    lines = ["exit status:"]
    for code, text in statuses:
        lines += textwrap.wrap(text, width=78, initial_indent=f"  {code:<5}",
                               subsequent_indent=" " * 7, break_on_hyphens=False)
    return "\n".join(lines)
