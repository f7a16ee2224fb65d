"""Commands answer ``--help`` without loading the numeric stack, so they start at once; ``uwb-log
info`` identifies the clocks without scipy.optimize."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("numpy", "pandas", "scipy", "rerun", "pyarrow", "mcap")
PROBE = """
import sys
from pathlib import Path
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
                               "replay", "log", "live")]
    + [("replay", ["--list-methods"]), ("replay", ["x.mcap", "--method", "tdoa-kf,nope"])],
)
def test_help_and_argument_errors_load_none_of_the_numeric_stack(command: str,
                                                                 args: list[str]) -> None:
    probe = PROBE.format(command=command, args=args, heavy=HEAVY)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.splitlines()[-1] == "loaded:"


INFO_PROBE = """
import sys
from pathlib import Path
from workbench.cli.log import main
status = main(["info", {log!r}])
print("status:", status)
print("loaded:" + ",".join(m for m in ("scipy.optimize", "scipy") if m in sys.modules))
"""


def test_log_info_identifies_the_clocks_without_scipy_optimize() -> None:
    # importing scipy.optimize costs about 0.3 s, a third of what `uwb-log info` may take
    log = Path(__file__).resolve().parents[3] / "data_samples" / "drone-flight.mcap"
    out = subprocess.run([sys.executable, "-c", INFO_PROBE.format(log=str(log))],
                         capture_output=True, text=True, check=True, timeout=120)
    lines = out.stdout.splitlines()
    assert lines[-2:] == ["status: 0", "loaded:"]
    assert any(line.startswith("clocks (own noise identified") for line in lines)
    assert any(line.startswith("sync node ") for line in lines)
