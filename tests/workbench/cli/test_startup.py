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
    main(["--help"])
except SystemExit:
    pass
print("loaded:" + ",".join(m for m in {heavy!r} if m in sys.modules))
"""


@pytest.mark.parametrize(
    "command", ["sim", "calibrate", "importing", "table2", "record", "compare"])
def test_help_loads_none_of_the_numeric_stack(command: str) -> None:
    out = subprocess.run([sys.executable, "-c", PROBE.format(command=command, heavy=HEAVY)],
                         capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.splitlines()[-1] == "loaded:"
