"""Benchmark iter_windows on the 10-minute benchmark log and a 60-minute one: events/s, peak RSS.

Both logs are the benchmark session of bench_sim.py (8 anchors, 10 tags at 50 Hz, 100 ms
SYNC), 10 and 60 minutes long. Each run is its own process, so that its peak resident
memory (ru_maxrss) is its own; read_log of the same tables is measured beside it.

    python benchmarks/bench_stream.py [--log10 LOG] [--log60 LOG] [--window-s 1.0]
        [--keep DIR]   (simulate the logs missing into DIR and keep them)

A missing log is simulated first (the 60-minute one takes about 11 minutes and 6 GB).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

TABLES = "rx,tx,boot,truth"  # what a TDoA replay reads
PHASE = "--phase"


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def phase_stream(path: str, window_ns: int) -> dict[str, float]:
    """Return the figures of one pass of iter_windows, holding one window at a time."""
    from workbench.logformat.stream import iter_windows

    base = _peak_rss_mb()
    t0 = time.perf_counter()
    events = windows = most = 0
    for window in iter_windows(path, window_ns, tables=set(TABLES.split(","))):
        n = len(window.tables["rx"]) + len(window.tables["tx"])
        events += n
        most = max(most, n)
        windows += 1
    wall = time.perf_counter() - t0
    return {"events": events, "wall_s": wall, "windows": windows, "most": most,
            "peak_mb": _peak_rss_mb(), "imports_mb": base}


def phase_read_log(path: str) -> dict[str, float]:
    """Return the figures of read_log of the same tables, for comparison."""
    from workbench.logformat.reader import read_log

    base = _peak_rss_mb()
    t0 = time.perf_counter()
    lg = read_log(path, tables=set(TABLES.split(",")))
    wall = time.perf_counter() - t0
    return {"events": len(lg.rx) + len(lg.tx), "wall_s": wall, "peak_mb": _peak_rss_mb(),
            "imports_mb": base}


def _run(*args: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, PHASE, *args], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _log(path: Path | None, minutes: int, into: Path) -> Path:
    if path is not None:
        return path
    from bench_replay import make_log

    out = into / f"bench{minutes}.mcap"
    if not out.exists():
        make_log(out, SimpleNamespace(duration=60.0 * minutes, anchors=8, tags=10, rate=50.0))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log10", type=Path, help="the 10-minute benchmark log")
    ap.add_argument("--log60", type=Path, help="the 60-minute benchmark log")
    ap.add_argument("--window-s", type=float, default=1.0)
    ap.add_argument("--keep", type=Path, help="simulate missing logs into this folder")
    ap.add_argument("--no-read-log", action="store_true", help="skip the read_log comparison")
    ap.add_argument(PHASE, nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.phase:
        name, path, *rest = args.phase
        print(json.dumps(phase_stream(path, int(rest[0])) if name == "stream"
                         else phase_read_log(path)))
        return
    window_ns = int(args.window_s * 1e9)
    with tempfile.TemporaryDirectory() as tmp:
        into = args.keep or Path(tmp)
        logs = {10: _log(args.log10, 10, into), 60: _log(args.log60, 60, into)}
        print(f"tables {TABLES}, windows of {args.window_s:g} s; {os.cpu_count()} CPUs, "
              f"load average {os.getloadavg()[0]:.1f}")
        for minutes, path in logs.items():
            s = _run("stream", str(path), str(window_ns))
            print(f"{minutes:2d} min, iter_windows: {s['events']:,.0f} events in "
                  f"{s['wall_s']:.2f} s = {s['events'] / s['wall_s']:,.0f} events/s; "
                  f"{s['windows']:,.0f} windows (at most {s['most']:,.0f} events); peak RSS "
                  f"{s['peak_mb']:.0f} MB ({s['peak_mb'] - s['imports_mb']:.0f} MB over imports)")
            if not args.no_read_log:
                r = _run("read_log", str(path))
                print(f"{minutes:2d} min, read_log:     {r['events']:,.0f} events in "
                      f"{r['wall_s']:.2f} s = {r['events'] / r['wall_s']:,.0f} events/s; "
                      f"peak RSS {r['peak_mb']:.0f} MB "
                      f"({r['peak_mb'] - r['imports_mb']:.0f} MB over imports)")


if __name__ == "__main__":
    main()
