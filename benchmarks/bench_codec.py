"""Print the line-parsing rates of the one-line codec and the bulk parser on realistic traffic.

Traffic: ~1M lines from format_line, about 85 % anchor RX RANGE/SYNC lines, TX SYNC lines of
the sync node, heartbeats and a few REQ/POLL/RESP/FINAL/BOOT lines. Reports lines/s from
wall-clock and from process CPU time (the machine is shared: CPU time is the steadier
figure), and the peak memory the bulk parser allocates (tracemalloc, which sees numpy).

    .venv/bin/python benchmarks/bench_codec.py [--lines 1000000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

from workbench.gateway.bulk import parse_buffer, parse_lines
from workbench.gateway.codec import format_line, parse_line
from workbench.model.constants import TS_MASK
from workbench.model.events import Boot, Event, Frame, Heartbeat, Role, Rx, Tx

ANCHORS = [f"A{i}" for i in range(1, 9)]
TAGS = [f"T{i}" for i in range(1, 5)]


def traffic(n: int, seed: int = 1) -> list[bytes]:
    """Return ``n`` realistic gateway lines (a fixed mix of kinds, seeded values)."""
    rng = np.random.default_rng(seed)
    kind = rng.choice(8, size=n, p=[0.45, 0.40, 0.08, 0.03, 0.01, 0.01, 0.01, 0.01]).tolist()
    node = rng.integers(0, len(ANCHORS), n).tolist()
    tag = rng.integers(0, len(TAGS), n).tolist()
    lseq = rng.integers(0, 65536, n).tolist()
    seq = rng.integers(0, 256, n).tolist()
    ts = rng.integers(0, TS_MASK, (n, 2)).tolist()
    rxp = (np.round(rng.uniform(-95, -60, n), 1)).tolist()
    fpp = (np.round(rng.uniform(-99, -62, n), 1)).tolist()
    cfo = (np.round(rng.normal(0, 8, n), 3)).tolist()
    lines = []
    for i in range(n):
        lines.append(format_line(_event(kind[i], ANCHORS[node[i]], TAGS[tag[i]], lseq[i], seq[i],
                                        ts[i], rxp[i], fpp[i], cfo[i])))
    return lines


def _event(kind: int, node: str, tag: str, lseq: int, seq: int, ts: list[int], rxp: float,
           fpp: float, cfo: float) -> Event:
    if kind == 0:
        return Rx(node, lseq, Frame.RANGE, tag, seq, ts[0], rxp, fpp, cfo)
    if kind == 1:
        return Rx(node, lseq, Frame.SYNC, "S0", seq, ts[0], rxp, fpp, cfo, sync_tx_ts=ts[1])
    if kind == 2:
        return Tx("S0", lseq, Frame.SYNC, "*", seq, ts[0])
    if kind == 3:
        return Heartbeat(node, lseq, ts[1] % 10**8, 31.5, ts[0] % 10**6, seq)
    if kind == 4:
        return Rx("S0", lseq, Frame.REQ, tag, seq, ts[0], rxp, fpp, None)
    if kind == 5:
        return Rx(node, lseq, Frame.POLL, tag, seq, ts[0], rxp, fpp, None)
    if kind == 6:
        return Rx(node, lseq, Frame.FINAL, tag, seq, ts[0], rxp, fpp, None,
                  poll_tx_ts=ts[1], resp_rx_ts=ts[0] ^ 1, final_tx_ts=ts[1] ^ 2)
    return Boot(node, lseq % 2, "fw1.2", Role.ANCHOR, 16436)


def timed(work: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Return the best (wall s, CPU s) of ``repeat`` runs of ``work``."""
    wall, cpu = [], []
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        work()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def report(name: str, n: int, wall: float, cpu: float) -> None:
    print(f"{name:34s} {n:>9d} lines  {n / wall / 1e6:6.2f} M lines/s wall  "
          f"{n / cpu / 1e6:6.2f} M lines/s cpu")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    t0 = time.perf_counter()
    lines = traffic(args.lines)
    buf = b"".join(lines)
    print(f"generated {len(lines)} lines ({len(buf) / len(lines):.1f} bytes each) "
          f"in {time.perf_counter() - t0:.1f} s")

    few = lines[: min(len(lines), 200_000)]
    report("scalar parse_line", len(few), *timed(lambda: [parse_line(p) for p in few], 1))
    report("bulk parse_lines", len(lines), *timed(lambda: parse_lines(lines), args.repeat))
    report("bulk parse_buffer (with framing)", len(lines),
           *timed(lambda: parse_buffer(buf), args.repeat))

    tracemalloc.start()
    parsed = parse_lines(lines)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    out = sum(col.nbytes for kind in ("rx", "tx", "boot", "hb")
              for col in getattr(parsed, kind).values())
    out += parsed.kind.nbytes + parsed.node.nbytes + parsed.lseq.nbytes + parsed.reason.nbytes
    print(f"bulk peak allocation {peak / 2**20:.0f} MiB (result {out / 2**20:.0f} MiB, "
          f"input {len(buf) / 2**20:.0f} MiB); process peak RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**10:.0f} MiB")
    accepted = int((parsed.kind >= 0).sum())
    print(f"accepted {accepted} of {len(parsed)}; rejects {len(parsed.rejects)}")


if __name__ == "__main__":
    main()
