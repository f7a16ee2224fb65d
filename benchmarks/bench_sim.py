"""Benchmark: simulate a 10-minute, 8-anchor, 10-tag, 50 Hz periodic-TDoA session straight to MCAP.

Prints events/s (gateway lines per wall second, end to end), the wall time of each
stage, the file size and the peak resident memory. Run: python benchmarks/bench_sim.py
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from workbench.sim.scenario import parse_scenario
from workbench.sim.session import deliver_world, write_log
from workbench.sim.world import simulate


def scenario_text(duration_s: float, n_anchors: int, n_tags: int, rate_hz: float) -> str:
    """Return a scenario: anchors on two rings of a 20 x 20 m hall, tags on circles."""
    lines = [
        "seed = 1",
        f"duration_s = {duration_s}",
        "[survey]",
        "version = 1",
        'name = "bench-hall"',
        'frame = "hall"',
        "dimensions = 3",
    ]
    corners = [(0, 0), (20, 0), (20, 20), (0, 20), (10, 0), (20, 10), (10, 20), (0, 10)]
    for i in range(n_anchors):
        x, y = corners[i % len(corners)]
        z = 0.5 if i % 2 == 0 else 3.0
        lines += [
            "[[survey.node]]",
            f'id = "A{i + 1}"',
            'role = "anchor"',
            f"position_m = [{x}, {y}, {z}]",
        ]
    lines += ["[[survey.node]]", 'id = "S0"', 'role = "sync"', "position_m = [10.0, 10.0, 3.5]"]
    lines += [
        "[protocol]",
        'kind = "tdoa-periodic"',
        "sync_interval_ms = 100",
        "range_delay_ms = 1.0",
        "slot_ms = 1.5",
        f"rate_hz = {rate_hz}",
    ]
    for j in range(n_tags):
        lines += [
            "[[tag]]",
            f'id = "T{j + 1}"',
            'trajectory = "circle"',
            f"center_m = [10.0, 10.0, {1.0 + 0.1 * j}]",
            f"radius_m = {2.0 + 0.5 * j}",
            f"period_s = {20.0 + j}",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=600.0, help="session length, s")
    ap.add_argument("--anchors", type=int, default=8)
    ap.add_argument("--tags", type=int, default=10)
    ap.add_argument("--rate", type=float, default=50.0, help="RANGE rate per tag, Hz")
    args = ap.parse_args()
    sc = parse_scenario(scenario_text(args.duration, args.anchors, args.tags, args.rate), "bench")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        world = simulate(sc)
        t1 = time.perf_counter()
        streams = deliver_world(world)
        t2 = time.perf_counter()
        summary = write_log(out, world, streams)
        t3 = time.perf_counter()
    wall = t3 - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(
        f"session: {args.duration:g} s, {args.anchors} anchors, {args.tags} tags, {args.rate:g} Hz"
    )
    print(f"lines (events): {summary.lines}")
    print(f"simulate: {t1 - t0:.2f} s  link: {t2 - t1:.2f} s  mcap write: {t3 - t2:.2f} s")
    print(
        f"wall: {wall:.2f} s  events/s: {summary.lines / wall:,.0f}"
        f"  (world only: {summary.lines / (t1 - t0):,.0f})"
    )
    print(f"file: {summary.file_bytes / 1e6:.1f} MB  peak RSS: {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
