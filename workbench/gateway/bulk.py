"""Bulk (columnar) parsing of many gateway lines at once, PROTOCOL.md version 1.

:func:`parse_lines` returns, piece by piece, exactly what :func:`workbench.gateway.codec.parse_line`
returns (same accept/reject decision, same :class:`Reject` class, same values), but as numpy
columns and at columnar speed.

How: the pieces of a chunk are joined into one zero-padded buffer viewed as little-endian
64-bit words. A fast path walks every line field by field, all lines at once: each field is
loaded as one unaligned 8-byte word and located, validated and converted with byte-parallel
(SWAR) integer arithmetic on the words. The CRCs are computed for all lines together, two
bytes per step through a 65536-entry table. The fast path only *accepts*, and only what the
scalar codec accepts, with the same values; it is stricter (a lseq with leading zeros, a
9-digit heartbeat counter, a BOOT line are left to the scalar).
Every piece it does not accept goes to :func:`parse_line`, so rejects carry the scalar
reason and detail exactly. Valid traffic stays almost entirely on the fast path.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from workbench.gateway.codec import parse_line
from workbench.gateway.fastpath import _KIND_WORDS, FAST_KINDS, FRAMES, chunk_buffer, framed
from workbench.gateway.framing import LineFramer
from workbench.gateway.swar import (
    U64,
    strings,
)
from workbench.model.events import (
    RX_EXTRAS,
    Boot,
    Event,
    Frame,
    Heartbeat,
    Kind,
    Reject,
    Rejected,
    Role,
    Rx,
    Tx,
)

if TYPE_CHECKING:
    import pandas as pd

log = logging.getLogger(__name__)

#: Per-piece ``kind`` codes of :class:`Parsed`; a rejected piece has :data:`REJECTED`.
KIND_CODES: dict[Kind, int] = {Kind.BOOT: 0, Kind.HB: 1, Kind.TX: 2, Kind.RX: 3}
REJECTED: int = -1

#: Columns of each per-kind table, in order (docs/architecture.md, without t_ns/gateway).
COLUMNS: dict[Kind, tuple[str, ...]] = {
    Kind.RX: (
        "index", "node", "lseq", "frame", "src", "seq", "ts", "rxp_dbm", "fpp_dbm", "cfo_ppm",
        "sync_tx_ts", "poll_tx_ts", "resp_rx_ts", "final_tx_ts",
    ),
    Kind.TX: ("index", "node", "lseq", "frame", "dst", "seq", "ts"),
    Kind.BOOT: ("index", "node", "lseq", "fw", "role", "ant_delay_ticks"),
    Kind.HB: ("index", "node", "lseq", "uptime_ms", "temp_c", "rx_ok", "rx_err"),
}
_DTYPES: dict[str, str] = {
    "index": "i8", "node": "U8", "lseq": "i4", "frame": "U5", "src": "U8", "dst": "U8",
    "seq": "i4", "ts": "i8", "rxp_dbm": "f8", "fpp_dbm": "f8", "cfo_ppm": "f8",
    "sync_tx_ts": "i8", "poll_tx_ts": "i8", "resp_rx_ts": "i8", "final_tx_ts": "i8",
    "fw": "O", "role": "U6", "ant_delay_ticks": "i8", "uptime_ms": "i8", "temp_c": "f8",
    "rx_ok": "i8", "rx_err": "i8",
}
_STRING_COLUMNS = frozenset(k for k, v in _DTYPES.items() if v[0] in "UO")
_FRAME_NAMES = np.array([f.value for f in FRAMES], dtype="U5")
#: Pieces per fast-path pass: big enough to amortise numpy's per-call cost, small enough
#: for the working set to stay in cache.
CHUNK_PIECES = 32768


@dataclass(frozen=True)
class Parsed:
    """Columns of many parsed pieces: per-piece summary, one table per kind, the rejects.

    ``kind`` (int8 :data:`KIND_CODES`, -1 rejected), ``node`` (str, '' when rejected),
    ``lseq`` (int32, -1 when rejected) and ``reason`` (a :class:`Reject` value, '' when
    accepted) have one entry per input piece. Each table maps the names of
    :data:`COLUMNS` to equal-length arrays; ``index`` is the piece's position in the input.
    Missing integers are -1, missing floats NaN, timestamps int64 ticks. Strings are numpy
    str arrays, except the free-text ``fw``: an object array of str, since a numpy str array
    would drop trailing NUL characters the codec keeps.
    ``rejects[j]`` is the scalar codec's :class:`Rejected` for piece ``reject_index[j]``.
    """

    kind: np.ndarray
    node: np.ndarray
    lseq: np.ndarray
    reason: np.ndarray
    rx: dict[str, np.ndarray]
    tx: dict[str, np.ndarray]
    boot: dict[str, np.ndarray]
    hb: dict[str, np.ndarray]
    rejects: tuple[Rejected, ...]
    reject_index: np.ndarray

    def __len__(self) -> int:
        """Return the number of input pieces."""
        return len(self.kind)

    def table(self, kind: Kind) -> dict[str, np.ndarray]:
        """Return the table of ``kind``."""
        return {Kind.RX: self.rx, Kind.TX: self.tx, Kind.BOOT: self.boot, Kind.HB: self.hb}[kind]

    def event(self, i: int) -> Event | Rejected:
        """Return piece ``i`` as the record :func:`parse_line` gives (tests, the live path)."""
        code = int(self.kind[i])
        if code == REJECTED:
            return self.rejects[int(np.searchsorted(self.reject_index, i))]
        kind = next(k for k, c in KIND_CODES.items() if c == code)
        table = self.table(kind)
        row = {name: table[name][int(np.searchsorted(table["index"], i))] for name in table}
        return _record(kind, row)


def _record(kind: Kind, row: dict[str, Any]) -> Event:
    """Return the event of one table row (numpy scalars -> Python values, -1/NaN -> None)."""
    def opt_int(name: str) -> int | None:
        return None if row[name] < 0 else int(row[name])

    def opt_float(name: str) -> float | None:
        return None if np.isnan(row[name]) else float(row[name])

    node, lseq = str(row["node"]), int(row["lseq"])
    if kind is Kind.BOOT:
        return Boot(node, lseq, str(row["fw"]), Role(str(row["role"])), opt_int("ant_delay_ticks"))
    if kind is Kind.HB:
        return Heartbeat(node, lseq, int(row["uptime_ms"]), opt_float("temp_c"),
                         opt_int("rx_ok"), opt_int("rx_err"))
    frame = Frame(str(row["frame"]))
    if kind is Kind.TX:
        return Tx(node, lseq, frame, str(row["dst"]), int(row["seq"]), int(row["ts"]))
    extras = {name: opt_int(name) for name in RX_EXTRAS[frame]}
    return Rx(node, lseq, frame, str(row["src"]), int(row["seq"]), int(row["ts"]),
              opt_float("rxp_dbm"), opt_float("fpp_dbm"), opt_float("cfo_ppm"), **extras)


def _fast_chunk(pieces: Sequence[bytes], base: int) -> dict[Kind, dict[str, np.ndarray]]:
    """Return the tables of the pieces the fast path accepts (``index`` offset by ``base``)."""
    words, raw, starts, lengths = chunk_buffer(pieces)
    rows, cur = framed(words, raw, starts, lengths)
    node, lseq = cur.node(), cur.uint(5, 65536)
    kind_word = cur.load() & U64(0xFFFFFF)
    cur.p += 3
    tables = {}
    for kind, parse in FAST_KINDS.items():
        sel = np.flatnonzero(cur.ok & (kind_word == _KIND_WORDS[kind]))
        sub = cur.subset(sel)
        cols = parse(sub)
        keep = sel[sub.ok]
        cols = {name: col[sub.ok] for name, col in cols.items()}
        cols.update(index=rows[keep] + base, node=node[keep], lseq=lseq[keep])
        tables[kind] = {name: cols[name] for name in COLUMNS[kind]}
    return tables


def _typed(kind: Kind, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Return fast-path columns (ids as words, frames as codes) in the layout of ``kind``.

    Strings are made only once all chunks are joined: a str column is four times the size.
    """
    out = {}
    for name in COLUMNS[kind]:
        col = cols[name]
        if name == "frame":
            col = _FRAME_NAMES[col]
        elif name in ("node", "src", "dst"):
            col = strings(col)
        out[name] = np.asarray(col, dtype=_DTYPES[name])
    return out


# --- the scalar path and assembly -----------------------------------------------------------


def _empty(kind: Kind) -> dict[str, np.ndarray]:
    """Return a table of ``kind`` without rows."""
    return {name: np.empty(0, dtype=_DTYPES[name]) for name in COLUMNS[kind]}


def _from_events(kind: Kind, index: list[int], events: list[Event]) -> dict[str, np.ndarray]:
    """Return the table of scalar-parsed ``events`` of one ``kind`` at input positions ``index``."""
    cols: dict[str, np.ndarray] = {"index": np.asarray(index, dtype=np.int64)}
    for name in COLUMNS[kind][1:]:
        values = [getattr(e, name) for e in events]
        dtype = np.dtype(_DTYPES[name])
        if dtype.kind in "UO":
            cols[name] = np.asarray([str(v) for v in values], dtype=dtype)
        else:
            missing = np.nan if dtype.kind == "f" else -1
            cols[name] = np.asarray([missing if v is None else v for v in values], dtype=dtype)
    return cols


def _merge(fast: dict[str, np.ndarray], slow: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Return the rows of two tables, each sorted by ``index``, as one table sorted by it."""
    if len(slow["index"]) == 0:
        return fast
    at = np.searchsorted(fast["index"], slow["index"])
    merged = {}
    for name, col in fast.items():
        if col.dtype.kind == "U" and slow[name].dtype.itemsize > col.dtype.itemsize:
            col = col.astype(slow[name].dtype)
        merged[name] = np.insert(col, at, slow[name])
    return merged


def _scalar(pieces: Sequence[bytes], index: np.ndarray) -> tuple[
        dict[Kind, dict[str, np.ndarray]], list[Rejected], np.ndarray]:
    """Return (tables, rejects, reject index) of the pieces at ``index``, parsed one by one."""
    found: dict[Kind, tuple[list[int], list[Event]]] = {k: ([], []) for k in KIND_CODES}
    rejects: list[Rejected] = []
    reject_index: list[int] = []
    for i in index.tolist():
        result = parse_line(pieces[i])
        if isinstance(result, Rejected):
            rejects.append(result)
            reject_index.append(i)
        else:
            at, events = found[result.kind]
            at.append(i)
            events.append(result)
    tables = {k: _from_events(k, at, events) for k, (at, events) in found.items()}
    return tables, rejects, np.asarray(reject_index, dtype=np.int64)


def parse_lines(pieces: Sequence[bytes]) -> Parsed:
    """Return the columns of ``pieces``, piece by piece equal to :func:`parse_line` of each.

    ``pieces`` are candidate lines as :meth:`LineFramer.feed` returns them (normally
    ``$...*CRC\\r\\n``, but any bytes are accepted and classified).
    """
    n = len(pieces)
    chunks = [_fast_chunk(pieces[i:i + CHUNK_PIECES], i) for i in range(0, n, CHUNK_PIECES)]
    fast = {}
    for kind in KIND_CODES:
        parts = [chunk[kind] for chunk in chunks if kind in chunk]
        fast[kind] = (_typed(kind, {name: np.concatenate([p[name] for p in parts])
                                    for name in COLUMNS[kind]}) if parts else _empty(kind))
    del chunks
    done = np.zeros(n, dtype=bool)
    for table in fast.values():
        done[table["index"]] = True
    rest = np.flatnonzero(~done)
    slow, rejects, reject_index = _scalar(pieces, rest)
    log.debug("%d of %d pieces parsed one by one", len(rest), n)
    tables = {kind: _merge(fast[kind], slow[kind]) for kind in KIND_CODES}
    return _assemble(n, tables, rejects, reject_index)


def _assemble(n: int, tables: dict[Kind, dict[str, np.ndarray]], rejects: list[Rejected],
              reject_index: np.ndarray) -> Parsed:
    """Return the :class:`Parsed` of ``n`` pieces from its tables and rejects."""
    kind = np.full(n, REJECTED, dtype=np.int8)
    node = np.zeros(n, dtype="U8")  # all '' (zeros also leaves untouched pages unmapped)
    lseq = np.full(n, -1, dtype=np.int32)
    for k, table in tables.items():
        kind[table["index"]] = KIND_CODES[k]
        node[table["index"]] = table["node"]
        lseq[table["index"]] = table["lseq"]
    reason = np.zeros(n, dtype="U12")
    reason[reject_index] = [r.reason.value for r in rejects]
    return Parsed(kind, node, lseq, reason, tables[Kind.RX], tables[Kind.TX],
                  tables[Kind.BOOT], tables[Kind.HB], tuple(rejects), reject_index)


def parse_buffer(buf: bytes) -> Parsed:
    """Return the columns of every piece in ``buf``, framed as one whole stream (then flushed)."""
    framer = LineFramer()
    pieces = framer.feed(buf)
    pieces.extend(framer.flush())
    return parse_lines(pieces)


def to_frames(parsed: Parsed) -> dict[str, pd.DataFrame]:
    """Return the tables as DataFrames (``rx``, ``tx``, ``boot``, ``hb``, ``rejects``).

    String columns become categoricals; ``rejects`` has ``index``, ``reason``, ``line``
    (bytes) and ``detail``.
    """
    import pandas as pd

    frames = {}
    for kind in KIND_CODES:
        table = parsed.table(kind)
        frames[kind.value.lower()] = pd.DataFrame({
            name: pd.Categorical(col) if name in _STRING_COLUMNS else col
            for name, col in table.items()
        })
    frames["rejects"] = pd.DataFrame({
        "index": parsed.reject_index,
        "reason": pd.Categorical([r.reason.value for r in parsed.rejects],
                                 categories=[r.value for r in Reject]),
        "line": pd.Series([r.line for r in parsed.rejects], dtype=object),
        "detail": pd.Series([r.detail for r in parsed.rejects], dtype=object),
    })
    return frames
