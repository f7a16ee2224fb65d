"""Benchmark: peak memory of the oscillator identification against the SYNC series' length.

Seeded SYNC tables (the simulator's oscillator noise, workbench/sim/clock.py: a TCXO sync node
and K TCXO anchors, 150 ps stamps, 100 ms SYNCs) of N, 4N and 16N SYNCs; for each, the
tracemalloc peak of ``column_params`` above what was allocated before it, per SYNC and column,
beside the table's own size, and the time it took.

    python benchmarks/bench_ident_memory.py [--syncs 9000] [--anchors 8] [--seed 5]
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

from workbench.clocks.base import ClockParams, SyncTable
from workbench.clocks.noise import column_params
from workbench.model.constants import TICK_S
from workbench.sim.clock import time_deviation_s

TCXO = (2e-19, 2e-20)
PERIOD_S = 0.1


def sync_table(n: int, k: int, seed: int) -> SyncTable:
    """Return n SYNCs heard by k anchors: sync node and anchors TCXOs, 150 ps stamps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * PERIOD_S + 1.0
    sync_x, _ = time_deviation_s(TCXO[0], 0.0, TCXO[1], n, PERIOD_S, rng, flicker=False)
    s_read = t * (1.0 - 3e-6) + sync_x
    rx = np.empty((n, k))
    for c in range(k):
        x, _ = time_deviation_s(TCXO[0], 0.0, TCXO[1], n, PERIOD_S, rng, flicker=False)
        rx[:, c] = t * (1.0 + (5.0 + 3 * c) * 1e-6) + x + rng.standard_normal(n) * 150e-12
    return SyncTable(
        anchors=tuple(f"A{c}" for c in range(k)),
        t_tx_ticks=(s_read - s_read[0]) / TICK_S,
        rx_ticks=(rx - rx[0]) / TICK_S,
        zeta_ticks=np.zeros(k),
        t_ns=(t * 1e9).astype(np.int64),
    )


def table_bytes(s: SyncTable) -> int:
    """Return the bytes of the table's arrays."""
    return sum(a.nbytes for a in (s.t_tx_ticks, s.rx_ticks, s.zeta_ticks, s.t_ns))


def peak_bytes(s: SyncTable) -> tuple[int, float, tuple[ClockParams, ...]]:
    """Return (tracemalloc peak of column_params above its start, seconds, its result)."""
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    t0 = time.perf_counter()
    out = column_params(s, ClockParams())
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak, dt, out


def main() -> None:
    """Print the identification's peak memory at N, 4N and 16N SYNCs."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--syncs", type=int, default=9000, help="N, SYNCs of the shortest series")
    ap.add_argument("--anchors", type=int, default=8)
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    print(f"{'SYNCs':>8} {'table MB':>9} {'peak MB':>8} {'B/SYNC/col':>10} {'s':>6}  h0, h-2 A0")
    for n in (args.syncs, 4 * args.syncs, 16 * args.syncs):
        s = sync_table(n, args.anchors, args.seed)
        peak, dt, out = peak_bytes(s)
        per = peak / (n * args.anchors)
        print(f"{n:>8} {table_bytes(s) / 1e6:>9.1f} {peak / 1e6:>8.1f} {per:>10.0f} {dt:>6.1f}"
              f"  {out[0].h0:.3g}, {out[0].hm2:.3g}")


if __name__ == "__main__":
    main()
