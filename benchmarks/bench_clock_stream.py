"""Benchmark: a streamed replay's clock state and per-window clock cost as the log grows.

Runs ``replay_stream`` (what ``uwb-replay LOG --method M --stream`` runs) with the clock
stream's ``advance`` and ``estimate`` timed per window (thread CPU time with ``--cpu``, else
wall time), and prints, per time base, the bytes of the stream's SYNC state (its arrays,
room for growth included) at 10 minutes of SYNC time and at the end, the clock stage's
milliseconds per window over the ``--span-min`` minutes to each, and the rows held.

The code before a change runs from another tree on ``PYTHONPATH`` (the state is measured
from the stream's arrays, so it needs no property of the new code):

    python benchmarks/bench_clock_stream.py LOG [--method tdoa] [--window-s 30] [--cpu]
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np

# the installed workbench, or the tree on PYTHONPATH (no sys.path entry of this checkout)
from workbench.clocks.history import Rows, SyncBuffer
from workbench.clocks.lps import LpsStream
from workbench.clocks.two_sync import TwoSyncStream
from workbench.replay.stream import replay_stream


def state_bytes(obj: Any) -> int:
    """Return the bytes of the growable arrays of a clock stream (and its SYNC buffer)."""
    total = 0
    for value in vars(obj).values():
        if isinstance(value, Rows):
            total += value._data.nbytes
        elif isinstance(value, SyncBuffer):
            total += state_bytes(value)
    return total


def instrument(cls: type, clock: Any, seen: dict[int, list[tuple[float, float, int, int]]]
               ) -> None:
    """Time ``cls``'s advance + estimate; per stream, record (last SYNC time s, clock s,
    state bytes, rows held) after each estimate."""
    advance, estimate = cls.advance, cls.estimate
    spent: dict[int, float] = {}

    def timed_advance(self: Any, chunk: Any) -> None:
        t0 = clock()
        advance(self, chunk)
        spent[id(self)] = spent.get(id(self), 0.0) + clock() - t0

    def timed_estimate(self: Any, query: np.ndarray) -> Any:
        t0 = clock()
        out = estimate(self, query)
        s = spent.pop(id(self), 0.0) + clock() - t0
        t = self.buffer.table.t_ns
        if len(t):
            seen.setdefault(id(self), []).append(
                (float(t[-1]) * 1e-9, s, state_bytes(self), len(self.buffer)))
        return out

    cls.advance, cls.estimate = timed_advance, timed_estimate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--method", default="tdoa", choices=["tdoa", "tdoa-lps"])
    ap.add_argument("--window-s", type=float, default=30.0)
    ap.add_argument("--span-min", type=float, default=5.0)
    ap.add_argument("--cpu", action="store_true", help="thread CPU time, steadier under load")
    args = ap.parse_args()
    clock = time.thread_time if args.cpu else time.perf_counter
    seen: dict[int, list[tuple[float, float, int, int]]] = {}
    instrument(TwoSyncStream if args.method == "tdoa" else LpsStream, clock, seen)
    t0 = time.perf_counter()
    out = replay_stream(args.log, args.method, estimates=None, window_s=args.window_s,
                        config={"solver": {"workers": 1}})
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{args.log.name} {args.method}: {out.events} events, {out.fixes} fixes, "
          f"{wall:.1f} s, peak RSS {peak:.0f} MB")
    span = args.span_min * 60.0
    for n, rows in enumerate(seen.values()):
        t = np.array([r[0] for r in rows])
        t = t - t[0]
        ms = np.array([r[1] for r in rows]) * 1e3
        at10 = int(np.searchsorted(t, 600.0, side="right")) - 1
        by10 = (t > t[at10] - span) & (t <= t[at10])
        last = t > t[-1] - span
        print(f"  time base {n}: {len(rows)} windows over {t[-1] / 60:.1f} min of SYNCs; "
              f"clock ms/window: {ms[by10].mean():.2f} over the {args.span_min:g} min to "
              f"{t[at10] / 60:.1f} min, {ms[last].mean():.2f} over the last; state "
              f"{rows[at10][2] / 1e3:.0f} kB at {t[at10] / 60:.1f} min, "
              f"{rows[-1][2] / 1e3:.0f} kB at the end ({rows[-1][3]} rows held)")

if __name__ == "__main__":
    main()
