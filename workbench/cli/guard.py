"""What every command line shares: known errors become one line on stderr and an exit status."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable
from typing import Any, TextIO

from workbench.model.errors import WorkbenchError


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: TextIO | None = None, line: str | None = None) -> None:
    print(f"warning: {message}", file=sys.stderr if file is None else file)


def guarded(run: Callable[[], int], *, error_status: int = 1) -> int:
    """Return ``run()``'s exit status; a known error prints ``error: ...`` and returns
    ``error_status`` instead of a traceback, Ctrl-C prints ``error: interrupted`` (130).

    Warnings the library raises meanwhile (a truncated log, say) print as one line
    ``warning: ...`` instead of Python's two-line form with a source location.
    """
    with warnings.catch_warnings():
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
