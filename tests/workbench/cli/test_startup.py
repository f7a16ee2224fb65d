"""Commands answer ``--help`` without loading the numeric stack, so they start at once."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("numpy", "pandas", "scipy", "rerun", "pyarrow", "mcap")
PROBE = """
import sys
from workbench.cli.{command} import main
try:
    main({args!r})
except SystemExit:
    pass
print("loaded:" + ",".join(m for m in {heavy!r} if m in sys.modules))
"""


@pytest.mark.parametrize(
    ("command", "args"),
    [(c, ["--help"]) for c in ("sim", "calibrate", "importing", "table2", "record", "compare",
                               "replay", "log")]
    + [("replay", ["--list-methods"]), ("replay", ["x.mcap", "--method", "tdoa-kf,nope"])],
)
def test_help_and_argument_errors_load_none_of_the_numeric_stack(command: str,
                                                                 args: list[str]) -> None:
    probe = PROBE.format(command=command, args=args, heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.splitlines()[-1] == "loaded:"
