"""Benchmark the batch decoders: the compact decoder against orjson and msgspec with numpy.

Decodes the same batch messages of the benchmark log (rx, tx, truth) three ways, each into
the reader's columns and then a DataFrame, and checks that the DataFrames are equal:

* compact: workbench.logformat's own decoder (_batchjson + _jsonitems), as read_log runs it;
* orjson: ``orjson.loads`` per message, then one numpy array per column;
* msgspec: ``msgspec.json.Decoder`` of a typed Struct per table (which checks every
  item's type, as the compact decoder checks the grammar), then numpy as for orjson.

Groups of messages as read_log makes them (16 MB) and as iter_windows does (one chunk's).
Prints rows/s and microseconds per message, single-threaded, the best of --repeat runs.

    python benchmarks/bench_batch_decode.py --log LOG.mcap [--repeat 3]

Without --log the benchmark session is simulated first (bench_replay.py's scenario).
Needs the bench extra: pip install -e '.[bench]' (orjson and msgspec, pinned).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgspec
import numpy as np
import orjson
import pandas as pd

from workbench.gateway.ingest import ColumnType
from workbench.logformat._jsonitems import Codes
from workbench.logformat.reader import _LogScan
from workbench.logformat.schema import _OPTIONAL, _PER_GATEWAY, TABLES, _message_columns
from workbench.logformat.tables import TableDecoder, frame_of_groups

BENCH_TABLES = ("rx", "tx", "truth")
READ_LOG_GROUP = 16 << 20  # bytes: TableDecoder._GROUP_BYTES
CHUNK_GROUP = 16  # messages of one table in one 1 MiB chunk of the benchmark log, about


def payloads_of(path: Path) -> dict[str, list[bytes]]:
    """Return the batch payloads of BENCH_TABLES in file order."""
    out: dict[str, list[bytes]] = {t: [] for t in BENCH_TABLES}
    for topic, msg in _LogScan(path).messages(raw=False):
        if topic in out:
            out[topic].append(msg.data)
    return out


def groups_by_bytes(payloads: list[bytes], limit: int) -> list[list[bytes]]:
    groups, group, size = [], [], 0
    for p in payloads:
        group.append(p)
        size += len(p)
        if size >= limit:
            groups.append(group)
            group, size = [], 0
    return [*groups, group] if group else groups


def groups_by_count(payloads: list[bytes], n: int) -> list[list[bytes]]:
    return [payloads[i:i + n] for i in range(0, len(payloads), n)]


# -- the library decoders: Python objects -> the reader's columns -------------------------


def _struct_of(table: str) -> type[msgspec.Struct]:
    """Return a msgspec Struct of one batch message of ``table`` (its JSON Schema's types)."""
    item = {ColumnType.INT: int, ColumnType.FLOAT: float | None, ColumnType.STR: str,
            ColumnType.BOOL: bool, ColumnType.BYTES: str}
    fields: list[Any] = [("gateway", str)] if table in _PER_GATEWAY else []
    for name, ctype in _message_columns(table):
        if name in _OPTIONAL:
            fields.append((name, list[item[ctype]] | None, None))  # type: ignore[index]
        else:
            fields.append((name, list[item[ctype]]))  # type: ignore[index]
    required = [f for f in fields if len(f) == 2]
    optional = [f for f in fields if len(f) == 3]
    return msgspec.defstruct(f"{table}_batch", [*required, *optional])


def _strings(values: np.ndarray) -> Codes:
    codes, uniques = pd.factorize(values, sort=True)
    return Codes(codes.astype(np.int32), [str(u) for u in uniques])


def _arrays(table: str, body: Any, get: Any) -> dict[str, np.ndarray]:
    """Return one decoded message (a dict or a Struct; ``get`` reads a field, None when
    absent) as numpy arrays, so that no group's worth of Python objects piles up."""
    t = np.array(get(body, "t_ns"), dtype=np.int64)
    out = {"t_ns": t}
    if table in _PER_GATEWAY:
        out["gateway"] = np.full(len(t), get(body, "gateway"), dtype=object)
    for name, ctype in TABLES[table]:
        if name in out:
            continue
        values = get(body, name)
        if values is None:  # an optional array the message leaves out
            out[name] = np.full(len(t), -1, dtype=np.int64)
            continue
        if len(values) != len(t):
            raise ValueError(f"a {table} batch has a {name} array of another length")
        dtype = {ColumnType.INT: np.int64, ColumnType.FLOAT: np.float64,
                 ColumnType.STR: object}[ctype]
        out[name] = np.array(values, dtype=dtype)  # None -> NaN for floats
    return out


def columns_of(table: str, parts: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Return the reader's columns of per-message arrays (strings as Codes)."""
    cols: dict[str, Any] = {}
    for name, ctype in TABLES[table]:
        joined = np.concatenate([p[name] for p in parts])
        cols[name] = _strings(joined) if ctype is ColumnType.STR else joined
    return cols


def decode_orjson(table: str, group: list[bytes]) -> dict[str, Any]:
    return columns_of(table, [_arrays(table, orjson.loads(p), dict.get) for p in group])


def msgspec_decoder(table: str) -> Any:
    decoder = msgspec.json.Decoder(_struct_of(table))

    def decode(group: list[bytes]) -> dict[str, Any]:
        return columns_of(table, [_arrays(table, decoder.decode(p), getattr) for p in group])
    return decode


# -- the benchmark -----------------------------------------------------------------------


def best_of(repeat: int, fn: Any, groups: list[list[bytes]]) -> tuple[float, list[Any]]:
    """Return the best wall seconds of decoding every group, and the last run's columns."""
    best, out = float("inf"), []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = [fn(g) for g in groups]
        best = min(best, time.perf_counter() - t0)
    return best, out


def frame(table: str, groups: list[dict[str, Any]]) -> pd.DataFrame:
    return frame_of_groups(table, groups)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, help="the benchmark log (simulated when left out)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.log
        if path is None:
            from bench_replay import make_log
            path = Path(tmp) / "bench.mcap"
            make_log(path, SimpleNamespace(duration=600.0, anchors=8, tags=10, rate=50.0))
        run(path, args.repeat)


def run(path: Path, repeat: int) -> None:
    payloads = payloads_of(path)
    print(f"log {path.name}: " + ", ".join(f"{t} {len(p):,} messages" for t, p in payloads.items())
          + f"; {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; best of {repeat}")
    print(f"{'table':6} {'groups':28} {'decoder':8} {'rows/s':>12} {'us/message':>11} "
          f"{'speed vs compact':>16}")
    for table, msgs in payloads.items():
        rows = sum(len(orjson.loads(p)["t_ns"]) for p in msgs)
        compact = TableDecoder(table, path)
        decoders = {"compact": compact.decode, "orjson": lambda g, t=table: decode_orjson(t, g),
                    "msgspec": msgspec_decoder(table)}
        for label, groups in (("read_log's (16 MB)", groups_by_bytes(msgs, READ_LOG_GROUP)),
                              (f"a chunk's ({CHUNK_GROUP} messages)",
                               groups_by_count(msgs, CHUNK_GROUP))):
            seconds: dict[str, float] = {}
            frames: dict[str, pd.DataFrame] = {}
            for name, fn in decoders.items():
                seconds[name], cols = best_of(repeat, lambda g, f=fn: f(list(g)), groups)
                frames[name] = frame(table, cols)
            for name in decoders:
                same = frames[name].equals(frames["compact"]) and all(
                    frames[name][c].dtype == frames["compact"][c].dtype
                    for c in frames["compact"].columns)
                if not same:
                    raise SystemExit(f"{name} decodes {table} differently from compact")
                print(f"{table:6} {label:28} {name:8} {rows / seconds[name]:12,.0f} "
                      f"{seconds[name] / len(msgs) * 1e6:11.1f} "
                      f"{seconds['compact'] / seconds[name]:15.2f}x")
    print("every decoder's DataFrames are equal to the compact decoder's (values and dtypes)")


if __name__ == "__main__":
    main()
