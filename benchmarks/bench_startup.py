"""How fast the commands answer: --help, --list-methods, a bad argument, and uwb-log info.

Each command runs as a fresh process, as a user types it; the script prints the median wall
and CPU time over ``--repeat`` runs (CPU time is the steadier figure on a loaded machine).

    python benchmarks/bench_startup.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SAMPLE = ROOT / "data_samples" / "paper-tdoa-100ms.mcap"
FLIGHT = ROOT / "data_samples" / "drone-flight.mcap"
COMMANDS = [
    ["uwb-replay", "--help"],
    ["uwb-replay", "--list-methods"],
    ["uwb-replay", str(SAMPLE), "--method", "tdoa-kff"],
    ["uwb-record", "--help"],
    ["uwb-compare", "--help"],
    ["uwb-sim", "--help"],
    ["uwb-import", "--help"],
    ["uwb-calibrate", "--help"],
    ["uwb-table2", "--help"],
    ["uwb-log", "info", str(SAMPLE)],
    ["uwb-log", "info", str(FLIGHT)],
]


def _one(cmd: list[str]) -> tuple[float, float]:
    """Return (wall s, CPU s of the child) of one run of ``cmd``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([str(BIN / cmd[0]), *cmd[1:]], stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, check=False, env=os.environ)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    print(f"{'command':<60} {'wall s':>7} {'cpu s':>7}")
    for cmd in COMMANDS:
        runs = [_one(cmd) for _ in range(args.repeat)]
        wall = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        shown = " ".join(c.replace(str(ROOT) + "/", "") for c in cmd)
        print(f"{shown:<60} {wall:7.2f} {cpu:7.2f}")


if __name__ == "__main__":
    main()
