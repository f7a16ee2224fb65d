"""What every command line shares: known errors become one line on stderr and an exit status."""

from __future__ import annotations

import sys
from collections.abc import Callable

from workbench.errors import WorkbenchError


def guarded(run: Callable[[], int], *, error_status: int = 1) -> int:
    """Return ``run()``'s exit status; a known error prints ``error: ...`` and returns
    ``error_status`` instead of a traceback, Ctrl-C prints ``error: interrupted`` (130)."""
    try:
        return run()
    except (WorkbenchError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return error_status
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
