"""Benchmark the MCAP log format: write and read speed into columns, size per event, peak memory.

Each phase runs in its own process so its peak resident memory is its own.
Run: .venv/bin/python benchmarks/bench_log.py [--events 2000000]
 or: .venv/bin/python benchmarks/bench_log.py --file LOG.mcap [--tables rx,tx,boot,truth]
     [--repeat 5]   (read_log of an existing log, wall and CPU seconds, a fresh process each)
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

import numpy as np

from workbench.gateway.codec import format_payload

T0_NS = 1_700_000_000_000_000_000
#: Chunk sizes written: a live serial read (one-line codec below 256 lines per chunk)
#: and a coalesced or simulated chunk (bulk parser).
CHUNK_SIZES = (4096, 65536)
ANCHORS = ("A1", "A2", "A3", "A4")
BASE_FLAG = "--phase"


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_streams(
    n_events: int, chunk_bytes: int, seed: int = 1
) -> dict[str, list[tuple[int, bytes]]]:
    """Return per gateway the (t_ns, chunk) list of an anchor-only TDoA stream of n_events RX."""
    rng = np.random.default_rng(seed)
    per = n_events // len(ANCHORS)
    streams: dict[str, list[tuple[int, bytes]]] = {}
    for a_i, anchor in enumerate(ANCHORS):
        ts = rng.integers(0, 2**40, per)
        rxp = np.round(rng.uniform(-90.0, -60.0, per), 1)
        cfo = np.round(rng.normal(0.0, 5.0, per), 3)
        lines = []
        for i in range(per):
            seq = str(i // 4 % 256)
            if i % 4 == 0:
                fields = ["SYNC", "S0", seq, f"{ts[i]:010X}", f"{rxp[i]:.1f}", f"{rxp[i] - 1:.1f}",
                          f"{cfo[i]:.3f}", f"{(ts[i] + 1000) % 2**40:010X}"]
            else:
                fields = ["RANGE", f"T{i % 3}", seq, f"{ts[i]:010X}", f"{rxp[i]:.1f}",
                          f"{rxp[i] - 2:.1f}", f"{cfo[i]:.3f}"]
            lines.append(format_payload(anchor, i % 65536, "RX", fields))
        blob = b"".join(lines)
        # 1000 events/s per anchor of host time: the chunk's time is its last byte's.
        bytes_per_ns = len(blob) / (per * 1e6)
        streams[f"gw{a_i}"] = [
            (T0_NS + a_i * 1000 + int((k + chunk_bytes) / bytes_per_ns), blob[k:k + chunk_bytes])
            for k in range(0, len(blob), chunk_bytes)
        ]
    return streams


def phase_write(path: Path, n_events: int, chunk_bytes: int) -> dict[str, float]:
    """Return write figures for a log of n_events RX events fed in chunks of chunk_bytes."""
    from workbench.logformat.writer import LogWriter

    base_mb = _peak_rss_mb()
    streams = make_streams(n_events, chunk_bytes)
    merged = sorted((t, gw, chunk) for gw, chunks in streams.items() for t, chunk in chunks)
    start = time.perf_counter()
    writer = LogWriter(path, source="bench")
    for gw in streams:
        writer.add_gateway(gw, f"socket://bench:{gw}")
    next_flush = merged[0][0] + 1_000_000_000
    for t_ns, gw, chunk in merged:
        writer.write_raw(gw, t_ns, chunk)
        if t_ns >= next_flush:  # the recorder's once-a-second flush
            writer.flush()
            next_flush = t_ns + 1_000_000_000
    writer.close()
    elapsed = time.perf_counter() - start
    n_ok = sum(s.lines_ok for s in writer.stats.values())
    return {"events": n_ok, "write_s": elapsed, "write_ev_s": n_ok / elapsed,
            "bytes": path.stat().st_size, "raw_bytes": sum(len(c) for _, _, c in merged),
            "peak_mb": _peak_rss_mb() - base_mb}


def phase_read(path: Path, mode: str) -> dict[str, float]:
    """Return read figures: all tables, rx only, or a reparse from the raw channels."""
    import warnings

    from workbench.logformat.reader import read_log

    base_mb = _peak_rss_mb()
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if mode == "rx":
            log = read_log(path, tables={"rx"})
        else:
            log = read_log(path, reparse=(mode == "reparse"))
    elapsed = time.perf_counter() - start
    n = len(log.rx)
    return {"events": n, "read_s": elapsed, "read_ev_s": n / elapsed,
            "peak_mb": _peak_rss_mb() - base_mb}


def phase_read_file(path: Path, tables: str) -> dict[str, float]:
    """Return wall and CPU seconds (all threads) of one read_log of ``path`` (tables a,b,..)."""
    import warnings

    from workbench.logformat.reader import read_log

    wanted = set(tables.split(",")) if tables else None
    base_mb = _peak_rss_mb()
    wall, cpu = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a cut file is timed as read, warning and all
        log = read_log(path, tables=wanted)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    rows = sum(len(log.table(t)) for t in (wanted or ("rx",)))
    return {"wall_s": wall, "cpu_s": cpu, "rows": rows, "peak_mb": _peak_rss_mb() - base_mb}


def read_file(path: str, tables: str, repeat: int) -> None:
    """Print the wall and CPU seconds of read_log on an existing file, each run a new process."""
    runs = [_run_phase("readfile", path, tables) for _ in range(repeat)]
    wall = sorted(r["wall_s"] for r in runs)
    cpu = sorted(r["cpu_s"] for r in runs)
    print(f"read_log({path}, tables={tables or 'all'}): {runs[0]['rows']:.0f} rows, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"wall s: min {wall[0]:.3f}  median {wall[len(wall) // 2]:.3f}  max {wall[-1]:.3f}")
    print(f"CPU s:  min {cpu[0]:.3f}  median {cpu[len(cpu) // 2]:.3f}  max {cpu[-1]:.3f}  "
          f"(every thread; {repeat} runs, peak memory {runs[0]['peak_mb']:.0f} MB over imports)")


def phase_per_event_baseline(path: Path, n_msgs: int) -> dict[str, float]:
    """Return msg/s of plain mcap with one JSON message per event (the ceiling batching lifts)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    body = json.dumps({"t_ns": T0_NS, "node": "A1", "lseq": 1, "frame": "RANGE", "src": "T1",
                       "seq": 9, "ts": 270582991344, "rxp_dbm": -77.8, "fpp_dbm": -78.9,
                       "cfo_ppm": 4.905}).encode()
    start = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("e", "jsonschema", b"{}")
        cid = w.register_channel("rx", "json", sid)
        for i in range(n_msgs):
            w.add_message(cid, T0_NS + i, body, T0_NS + i)
        w.finish()
    t_write = time.perf_counter() - start
    start = time.perf_counter()
    with open(path, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))
    t_read = time.perf_counter() - start
    return {"msgs": n, "write_msg_s": n_msgs / t_write, "read_msg_s": n / t_read}


def _run_phase(*args: str) -> dict[str, float]:
    out = subprocess.run([sys.executable, __file__, BASE_FLAG, *args], check=True,
                         capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", type=int, default=2_000_000)
    parser.add_argument("--file", help="time read_log of this existing log instead")
    parser.add_argument("--tables", default="rx,tx,boot,truth",
                        help="tables for --file, comma-separated ('' for all)")
    parser.add_argument("--repeat", type=int, default=5, help="runs for --file")
    parser.add_argument(BASE_FLAG, nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase:
        name, path, *values = args.phase
        fn = {"write": lambda: phase_write(Path(path), int(values[0]), int(values[1])),
              "read": lambda: phase_read(Path(path), values[0]),
              "readfile": lambda: phase_read_file(Path(path), values[0] if values else ""),
              "baseline": lambda: phase_per_event_baseline(Path(path), int(values[0]))}[name]
        print(json.dumps(fn()))
        return
    if args.file:
        read_file(args.file, args.tables, args.repeat)
        return
    print(f"{args.events} RX events (SYNC and RANGE) from {len(ANCHORS)} gateways, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        for chunk in CHUNK_SIZES:
            path = os.path.join(tmp, f"bench{chunk}.mcap")
            w = _run_phase("write", path, str(args.events), str(chunk))
            print(f"write, {chunk}-byte chunks: {w['events']:.0f} events in {w['write_s']:.2f} s"
                  f" = {w['write_ev_s'] / 1e3:.0f}k events/s (framing, parsing, lseq, encoding)")
        print(f"size:  {w['bytes'] / 1e6:.1f} MB = {w['bytes'] / w['events']:.1f} bytes/event "
              f"(raw lines alone: {w['raw_bytes'] / w['events']:.1f} bytes/event before zstd)")
        print(f"write peak memory over imports: {w['peak_mb']:.0f} MB, of which the input "
              f"streams held in memory are {w['raw_bytes'] / 1e6:.0f} MB")
        for mode in ("all", "rx", "reparse"):
            r = _run_phase("read", path, mode)
            print(f"read ({mode}): {r['events']:.0f} events in {r['read_s']:.2f} s = "
                  f"{r['read_ev_s'] / 1e3:.0f}k events/s into DataFrames, "
                  f"peak memory {r['peak_mb']:.0f} MB over imports")
        b = _run_phase("baseline", os.path.join(tmp, "per_event.mcap"), "300000")
        print(f"baseline, one JSON message per event with plain mcap: write "
              f"{b['write_msg_s'] / 1e3:.0f}k msg/s, read {b['read_msg_s'] / 1e3:.0f}k msg/s")


if __name__ == "__main__":
    main()
