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
from workbench.gateway.framing import LineFramer
from workbench.gateway.swar import (
    HEX_DIGITS,
    HIGH,
    NODE_CHARS,
    U64,
    UPPER_HEX_DIGITS,
    byte_ranges,
    covers,
    crc16_lines,
    decimal,
    digits,
    first_comma,
    hex_value,
    low_bytes_mask,
    pack,
    rep,
    strings,
)
from workbench.model.constants import MAX_LINE_BYTES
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
_FRAMES = tuple(Frame)
_FRAME_NAMES = np.array([f.value for f in _FRAMES], dtype="U5")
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


# --- byte-parallel (SWAR) helpers on uint64 words; byte 0 is the first character ----------
# numpy defines a shift by 64 or more as 0, which the masks below rely on.


_FRAME_WORDS = [(pack(f.value.encode()), len(f.value)) for f in _FRAMES]
_KIND_WORDS = {Kind.RX: pack(b"RX,"), Kind.TX: pack(b"TX,"), Kind.HB: pack(b"HB,")}
_PREFIX = pack(b"$UWB,1,")
_NO_EXTRAS = [i for i, f in enumerate(_FRAMES) if not RX_EXTRAS[f]]


# --- CRC, many lines at once ------------------------------------------------------------------


# --- the fast path --------------------------------------------------------------------------


class _Cursor:
    """Candidate lines of one chunk, read field by field, all at once.

    ``p`` is each line's current field start, ``pe`` the offset of its final ``*``; ``ok``
    turns False at a line's first failed check (its later values are then meaningless).
    """

    def __init__(self, words: np.ndarray, raw: np.ndarray, p: np.ndarray, pe: np.ndarray) -> None:
        self.words, self.raw, self.p, self.pe = words, raw, p, pe
        self.ok = np.ones(len(p), dtype=bool)

    def subset(self, rows: np.ndarray) -> _Cursor:
        """Return a cursor over ``rows`` (indices into this cursor's lines)."""
        sub = _Cursor(self.words, self.raw, self.p[rows], self.pe[rows])
        sub.ok = self.ok[rows]
        return sub

    def load(self, offset: int = 0) -> np.ndarray:
        """Return the 8 bytes at ``p + offset`` of every line as a word."""
        return self.load2(offset, False)[0]

    def load2(self, offset: int = 0, both: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Return the 16 bytes at ``p + offset`` of every line as two words (the first alone
        unless ``both``): three aligned words, shifted into place."""
        at = self.p + offset if offset else self.p
        q = at >> 3
        shift = (at & 7).view(U64)
        shift <<= U64(3)
        back = U64(64) - shift
        lo, mid = self.words[q], self.words[q + 1]
        lo >>= shift
        lo |= mid << back
        if not both:
            return lo, mid
        mid >>= shift
        mid |= self.words[q + 2] << back
        return lo, mid

    def field(self, max_len: int, last: np.ndarray | bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Return (word, length) of the current field (at most 8 bytes) and step past it.

        A field ends at a comma, or at the final ``*`` where ``last``. Where it is longer
        than ``max_len`` the line is dropped.
        """
        x = self.load()
        n = first_comma(x)
        if max_len == 8:
            n += (n == 8) & (self.raw[self.p + 8] != 0x2C)
        if last is not False:
            n = np.where(last, self.pe - self.p, n)
            self.ok &= n >= 0
        self.ok &= n <= max_len
        self.p += n + 1
        return x, n

    def node(self, allow_star: bool = False) -> np.ndarray:
        """Return the node id field as NUL-padded words."""
        x, n = self.field(8)
        mask = low_bytes_mask(n)
        good = covers(byte_ranges(x, *NODE_CHARS), mask) & (n >= 1)
        if allow_star:
            good |= (n == 1) & ((x & U64(0xFF)) == U64(0x2A))
        self.ok &= good
        return x & mask

    def uint(self, max_digits: int, limit: int = 0, optional: bool = False,
             last: bool = False) -> np.ndarray:
        """Return a decimal field (int64, -1 when empty and ``optional``)."""
        x, n = self.field(max_digits, last)
        good, value = digits(x, n)
        if not optional:
            good &= n >= 1
        if limit:
            good &= value < limit
        self.ok &= good
        if optional:
            value[n == 0] = -1
        return value

    def fixed(self, frac: int, last: np.ndarray | bool = False) -> np.ndarray:
        """Return an optional ``-?[0-9]{1,3}\\.[0-9]{frac}`` field (float64, NaN when empty)."""
        x, n = self.field(5 + frac, last)
        neg = (x & U64(0xFF)) == U64(0x2D)
        n_int = n - neg - (frac + 1)
        y = x << ((8 - n) << 3).view(U64)  # right-aligned: the dot is at byte 7 - frac
        dot = ((y >> U64(8 * (7 - frac))) & U64(0xFF)) == U64(0x2E)
        keep = U64((1 << 8 * (7 - frac)) - 1)  # the bytes before the dot
        fraction = U64((1 << 64) - (1 << 8 * (8 - frac)))
        y = ((y & keep) << U64(8)) | (y & fraction)  # drops the dot: digits end at byte 7
        span = ~low_bytes_mask(8 - n_int - frac)
        self.ok &= (n == 0) | (dot & (n_int >= 1) & (n_int <= 3)
                               & covers(byte_ranges(y, (0x30, 0x39, False)), span))
        value = decimal((y & span) - (rep(0x30) & span)) / 10.0**frac
        value[neg] *= -1.0
        value[n == 0] = np.nan
        return value

    def timestamp(self, optional: bool = False, last: bool = False) -> np.ndarray:
        """Return a 10-hex-digit timestamp field (int64, -1 when empty and ``optional``)."""
        x0, x1 = self.load2()
        if last:
            empty, closed = self.pe == self.p, self.pe == self.p + 10
        else:
            empty = (x0 & U64(0xFF)) == U64(0x2C)
            closed = ((x1 >> U64(16)) & U64(0xFF)) == U64(0x2C)
        good = ((byte_ranges(x0, *HEX_DIGITS) == HIGH)
                & covers(byte_ranges(x1, *HEX_DIGITS), U64(0xFFFF)) & closed)
        self.ok &= (good | (empty & optional)) if optional else good
        low = (x1 & U64(0x0F0F)) + ((x1 >> U64(6)) & U64(0x0101)) * U64(9)  # the last two digits
        last_two = ((low & U64(0x0F)) << U64(4)) | (low >> U64(8))
        value = (hex_value(x0, 8) << 8) | last_two.view(np.int64)
        self.p += np.where(empty, 1, 11)
        if optional:
            value[empty] = -1
        return value

    def frame(self) -> np.ndarray:
        """Return the frame field as an index into ``Frame`` (int8)."""
        x, n = self.field(5)
        x &= low_bytes_mask(n)
        code = np.full(len(x), -1, dtype=np.int8)
        for i, (word, size) in enumerate(_FRAME_WORDS):
            code[(x == word) & (n == size)] = i  # the length tells "REQ" from "REQ\0"
        self.ok &= code >= 0
        return code


def _fast_rx(cur: _Cursor) -> dict[str, np.ndarray]:
    """Return the RX columns after ``<kind>,`` (garbage where ``cur.ok`` is False)."""
    frame = cur.frame()
    cols: dict[str, np.ndarray] = {"frame": frame, "src": cur.node(), "seq": cur.uint(3, 256),
                                   "ts": cur.timestamp()}
    cols["rxp_dbm"] = cur.fixed(1)
    cols["fpp_dbm"] = cur.fixed(1)
    cols["cfo_ppm"] = cur.fixed(3, last=np.isin(frame, _NO_EXTRAS))
    for frame_value in (Frame.SYNC, Frame.FINAL):
        names = RX_EXTRAS[frame_value]
        rows = np.flatnonzero(frame == _FRAMES.index(frame_value))
        sub = cur.subset(rows)
        for j, name in enumerate(names):
            cols[name] = np.full(len(frame), -1, dtype=np.int64)
            cols[name][rows] = sub.timestamp(optional=True, last=j == len(names) - 1)
        cur.ok[rows] = sub.ok
    return cols


def _fast_tx(cur: _Cursor) -> dict[str, np.ndarray]:
    """Return the TX columns after ``<kind>,``."""
    return {"frame": cur.frame(), "dst": cur.node(allow_star=True), "seq": cur.uint(3, 256),
            "ts": cur.timestamp(last=True)}


def _fast_hb(cur: _Cursor) -> dict[str, np.ndarray]:
    """Return the HB columns after ``<kind>,``."""
    return {"uptime_ms": cur.uint(8), "temp_c": cur.fixed(1),
            "rx_ok": cur.uint(8, optional=True), "rx_err": cur.uint(8, optional=True, last=True)}


_FAST_KINDS = {Kind.RX: _fast_rx, Kind.TX: _fast_tx, Kind.HB: _fast_hb}

#: Zero bytes around a chunk's pieces: CRC windows reach back before the first line and a
#: runaway field walk reads past the last one.
_PAD = 256


def _chunk_buffer(pieces: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (words, bytes, starts, lengths) of the pieces joined into one zero-padded buffer."""
    lengths = np.fromiter(map(len, pieces), dtype=np.int64, count=len(pieces))
    joined = b"".join(pieces)
    buf = bytes(_PAD) + joined + bytes(_PAD + (-len(joined)) % 8)
    starts = np.full(len(pieces), _PAD, dtype=np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])
    starts[1:] += _PAD
    return np.frombuffer(buf, dtype="<u8"), np.frombuffer(buf, dtype=np.uint8), starts, lengths


def _framed(words: np.ndarray, raw: np.ndarray, starts: np.ndarray,
            lengths: np.ndarray) -> tuple[np.ndarray, _Cursor]:
    """Return (rows, cursor) of the pieces framed as ``$UWB,1,...*CRC`` with a right CRC.

    The cursor stands at each row's node field.
    """
    ends = starts + lengths
    lf = (lengths >= 1) & (raw[ends - 1] == 0x0A)
    crlf = lf & (lengths >= 2) & (raw[ends - 2] == 0x0D)
    text = lengths - lf - crlf
    rows = np.flatnonzero((text >= 15) & (text + 2 <= MAX_LINE_BYTES))
    cur = _Cursor(words, raw, starts[rows], starts[rows] + text[rows] - 5)
    head = cur.load()
    cur.p = cur.pe
    tail = cur.load()
    good = ((head & U64(0x00FFFFFFFFFFFFFF)) == _PREFIX) & ((tail & U64(0xFF)) == U64(0x2A))
    good &= covers(byte_ranges(tail, *UPPER_HEX_DIGITS), U64(0x000000FFFFFFFF00))
    keep = np.flatnonzero(good)
    rows, cur = rows[keep], cur.subset(keep)
    wire = hex_value(tail[keep] >> U64(8), 4)
    cur.ok = crc16_lines(raw, cur.pe - (text[rows] - 6), cur.pe) == wire
    cur.p = cur.pe - (text[rows] - 12)
    return rows, cur


def _fast_chunk(pieces: Sequence[bytes], base: int) -> dict[Kind, dict[str, np.ndarray]]:
    """Return the tables of the pieces the fast path accepts (``index`` offset by ``base``)."""
    words, raw, starts, lengths = _chunk_buffer(pieces)
    rows, cur = _framed(words, raw, starts, lengths)
    node, lseq = cur.node(), cur.uint(5, 65536)
    kind_word = cur.load() & U64(0xFFFFFF)
    cur.p += 3
    tables = {}
    for kind, parse in _FAST_KINDS.items():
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
