"""Benchmark the Crazyflie importers: uSD events and UTIL CSV rows per second, peak memory.

    .venv/bin/python benchmarks/bench_import.py [--minutes 10] [--repeat 3]

A seeded synthetic flight (tests/support/crazyflie_synth.py: 400 Hz TDoA, 1 kHz
accelerometer and gyroscope, 100 Hz pose and flow, 50 Hz barometer and ranges, 40 Hz
ToF) is written as a uSD event log and as the UTIL CSV. Then, each the median of
``--repeat`` runs in CPU seconds (the machine is shared; wall time would measure the
neighbours): decoding the uSD log (``parse_usd_log``), reading it into the tables
(``read_crazyflie``), the whole import to MCAP (``import_crazyflie``), and the same
for the CSV (``read_util``, ``import_util``).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

# The synthetic flight lives with the tests; the benchmark runs from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support import crazyflie_synth as cs  # noqa: E402
from workbench.importers.crazyflie import import_crazyflie, read_crazyflie  # noqa: E402
from workbench.importers.usdlog import parse_usd_log  # noqa: E402
from workbench.importers.util import import_util, read_util  # noqa: E402


def _cpu(run: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.process_time()
        run()
        times.append(time.process_time() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    streams = cs.make_flight(1, duration_s=args.minutes * 60)
    events = sum(len(s.timestamp_us) for s in streams.values())
    csv_streams = {k: v for k, v in streams.items() if k not in ("estYawError", "estDistance")}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        usd, csv, survey = root / "flight", root / "flight.csv", root / "survey.txt"
        usd.write_bytes(cs.usd_bytes(streams))
        csv.write_bytes(cs.util_csv(csv_streams))
        survey.write_text(cs.util_survey_text())
        csv_events = sum(len(s.timestamp_us) for s in csv_streams.values())
        data = usd.read_bytes()
        print(f"flight      {args.minutes:g} min, {events} uSD events ({len(data) / 1e6:.1f} MB), "
              f"CSV {csv_events} samples ({csv.stat().st_size / 1e6:.1f} MB)")
        rows = [
            ("parse_usd_log", events, lambda: parse_usd_log(data)),
            ("read_crazyflie", events, lambda: read_crazyflie(usd, survey)),
            ("import_crazyflie", events, lambda: import_crazyflie(usd, survey, root / "a.mcap")),
            ("read_util", csv_events, lambda: read_util(csv, survey)),
            ("import_util", csv_events, lambda: import_util(csv, survey, root / "b.mcap")),
        ]
        for name, n, run in rows:
            s = _cpu(run, args.repeat)
            print(f"{name:<17} {s:7.3f} s CPU  {n / s / 1e6:6.2f} M events/s")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS    {peak_mb:.0f} MB (the flight's arrays and files included)")


if __name__ == "__main__":
    main()
