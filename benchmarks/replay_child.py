"""One replay, whole or streamed, in a process of its own; prints its figures as one JSON
line (the streamed-against-whole benchmarks run it: bench_stream_meas.py, bench_twr.py).

    python benchmarks/replay_child.py MODE LOG METHOD WINDOW_S OUT.parquet TABLE[,TABLE]

MODE is ``stream`` (``replay_stream``, windows of WINDOW_S) or ``whole`` (``read_log`` and
``replay``); the events counted are the rows of the tables named (what the method reads).
The peak is the process's own ``VmHWM``, not ``ru_maxrss``: Linux carries that over
``exec``, so a child of a large parent would report the parent's size.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path


def _peak_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as status:
        kb = next(int(line.split()[1]) for line in status if line.startswith("VmHWM"))
    return kb / 1024


def main() -> None:
    """Run the replay the arguments name and print its figures."""
    warnings.simplefilter("ignore")
    mode, path, method, window_s, out, tables = sys.argv[1:7]
    t0 = time.perf_counter()
    if mode == "stream":
        from workbench.replay.stream import replay_stream

        r = replay_stream(path, method, estimates=out, window_s=float(window_s))
        events, fixes, ok = r.events, r.fixes, r.ok
    else:
        from workbench.logformat.reader import read_log
        from workbench.replay.run import replay, write_estimates

        log = read_log(path)
        events = sum(len(getattr(log, t)) for t in tables.split(","))
        est = replay(log, method).estimates
        write_estimates(est, Path(out))
        fixes, ok = len(est), int((est["status"] == "ok").sum())
    wall = time.perf_counter() - t0
    print(json.dumps({"events": events, "fixes": fixes, "ok": ok, "wall_s": wall,
                      "peak_mb": _peak_mb()}))


if __name__ == "__main__":
    main()
