"""Benchmark: the whole-log replay against the windowed one (1 s and 10 s) on the 10-minute log.

Prints, per mode, radio events/s end to end (read_log + replay) and of the replay alone,
the seconds of each stage and the peak resident memory. Each mode runs in a process of
its own, so each peak is that mode's. All modes use the TCXO noise preset (a window cannot
identify the oscillators from the whole log); "whole, auto" is today's tdoa-kf for reference.

    python benchmarks/bench_incremental.py [--log LOG.mcap] [--keep OUT.mcap] [--method tdoa-kf]

Without --log the log is simulated first (the scenario of bench_sim.py).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_replay import add_log_arguments, make_log

CHILD = """
import json, resource, sys, time
from dataclasses import replace
from workbench.clocks.base import NoiseSource
from workbench.logformat.reader import read_log
from workbench.pipelines.incremental import run_windowed
from workbench.pipelines.registry import get_method
from workbench.pipelines.tdoa_raw import run_radio
path, method, window_s, noise = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
t0 = time.perf_counter()
log = read_log(path)
t_read = time.perf_counter() - t0
cfg = get_method(method).config
cfg = replace(cfg, clock=replace(cfg.clock, noise=NoiseSource(noise)))
t1 = time.perf_counter()
if window_s > 0:
    out = run_windowed(log.rx, log.tx, log.survey, cfg, window_s, boot=log.boot)
else:
    out = run_radio(log.rx, log.tx, log.survey, cfg, boot=log.boot)
t_replay = time.perf_counter() - t1
print(json.dumps({"events": len(log.rx) + len(log.tx), "fixes": len(out.t_ns),
                  "read_s": t_read, "replay_s": t_replay, "stages": out.timings_s,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

MODES = (("whole, auto", 0.0, "auto"), ("whole", 0.0, "tcxo"), ("windows of 10 s", 10.0, "tcxo"),
         ("windows of 1 s", 1.0, "tcxo"))


def run_mode(log: Path, method: str, window_s: float, noise: str) -> dict[str, object]:
    """Return the figures of one mode, measured in a child process."""
    out = subprocess.run([sys.executable, "-c", CHILD, str(log), method, str(window_s), noise],
                         check=True, capture_output=True, text=True)
    figures: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return figures


def main() -> None:
    """Run every mode and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_log_arguments(ap)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or args.keep or Path(tmp) / "bench.mcap"
        if args.log is None:
            make_log(log, args)
        print(f"{args.method} over {log}")
        print(f"{'mode':<16} {'events/s':>10} {'replay ev/s':>12} {'read s':>7} {'replay s':>9}"
              f" {'peak RSS':>9}  stages (s)")
        for label, window_s, noise in MODES:
            f = run_mode(log, args.method, window_s, noise)
            events, read_s, replay_s = f["events"], f["read_s"], f["replay_s"]
            assert isinstance(events, int) and isinstance(read_s, float)
            assert isinstance(replay_s, float) and isinstance(f["stages"], dict)
            stages = ", ".join(f"{k} {v:.2f}" for k, v in f["stages"].items())
            print(f"{label:<16} {events / (read_s + replay_s):>10,.0f} {events / replay_s:>12,.0f}"
                  f" {read_s:>7.2f} {replay_s:>9.2f} {f['rss_mb']:>6.0f} MB  {stages}", flush=True)


if __name__ == "__main__":
    main()
