"""The bulk parser's fast path: every line of a chunk walked field by field, all at once.

The chunk's pieces are joined into one zero-padded buffer viewed as little-endian 64-bit
words (:func:`chunk_buffer`); a :class:`Cursor` loads each field as one unaligned word and
locates, validates and converts it with the SWAR arithmetic of :mod:`workbench.gateway.swar`
(numpy defines a shift by 64 or more as 0, which the masks rely on). It only accepts, and
only what the scalar codec accepts; everything else goes back to :func:`parse_line`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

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
)
from workbench.model.constants import MAX_LINE_BYTES
from workbench.model.events import (
    RX_EXTRAS,
    Frame,
    Kind,
)

FRAMES = tuple(Frame)


_FRAME_WORDS = [(pack(f.value.encode()), len(f.value)) for f in FRAMES]


_KIND_WORDS = {Kind.RX: pack(b"RX,"), Kind.TX: pack(b"TX,"), Kind.HB: pack(b"HB,")}


_PREFIX = pack(b"$UWB,1,")


_NO_EXTRAS = [i for i, f in enumerate(FRAMES) if not RX_EXTRAS[f]]


class Cursor:
    """Candidate lines of one chunk, read field by field, all at once.

    ``p`` is each line's current field start, ``pe`` the offset of its final ``*``; ``ok``
    turns False at a line's first failed check (its later values are then meaningless).
    """

    def __init__(self, words: np.ndarray, raw: np.ndarray, p: np.ndarray, pe: np.ndarray) -> None:
        self.words, self.raw, self.p, self.pe = words, raw, p, pe
        self.ok = np.ones(len(p), dtype=bool)

    def subset(self, rows: np.ndarray) -> Cursor:
        """Return a cursor over ``rows`` (indices into this cursor's lines)."""
        sub = Cursor(self.words, self.raw, self.p[rows], self.pe[rows])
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


def _fast_rx(cur: Cursor) -> dict[str, np.ndarray]:
    """Return the RX columns after ``<kind>,`` (garbage where ``cur.ok`` is False)."""
    frame = cur.frame()
    cols: dict[str, np.ndarray] = {"frame": frame, "src": cur.node(), "seq": cur.uint(3, 256),
                                   "ts": cur.timestamp()}
    cols["rxp_dbm"] = cur.fixed(1)
    cols["fpp_dbm"] = cur.fixed(1)
    cols["cfo_ppm"] = cur.fixed(3, last=np.isin(frame, _NO_EXTRAS))
    for frame_value in (Frame.SYNC, Frame.FINAL):
        names = RX_EXTRAS[frame_value]
        rows = np.flatnonzero(frame == FRAMES.index(frame_value))
        sub = cur.subset(rows)
        for j, name in enumerate(names):
            cols[name] = np.full(len(frame), -1, dtype=np.int64)
            cols[name][rows] = sub.timestamp(optional=True, last=j == len(names) - 1)
        cur.ok[rows] = sub.ok
    return cols


def _fast_tx(cur: Cursor) -> dict[str, np.ndarray]:
    """Return the TX columns after ``<kind>,``."""
    return {"frame": cur.frame(), "dst": cur.node(allow_star=True), "seq": cur.uint(3, 256),
            "ts": cur.timestamp(last=True)}


def _fast_hb(cur: Cursor) -> dict[str, np.ndarray]:
    """Return the HB columns after ``<kind>,``."""
    return {"uptime_ms": cur.uint(8), "temp_c": cur.fixed(1),
            "rx_ok": cur.uint(8, optional=True), "rx_err": cur.uint(8, optional=True, last=True)}


FAST_KINDS = {Kind.RX: _fast_rx, Kind.TX: _fast_tx, Kind.HB: _fast_hb}


#: Zero bytes around a chunk's pieces: CRC windows reach back before the first line and a
#: runaway field walk reads past the last one.
_PAD = 256


def chunk_buffer(pieces: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (words, bytes, starts, lengths) of the pieces joined into one zero-padded buffer."""
    lengths = np.fromiter(map(len, pieces), dtype=np.int64, count=len(pieces))
    joined = b"".join(pieces)
    buf = bytes(_PAD) + joined + bytes(_PAD + (-len(joined)) % 8)
    starts = np.full(len(pieces), _PAD, dtype=np.int64)
    np.cumsum(lengths[:-1], out=starts[1:])
    starts[1:] += _PAD
    return np.frombuffer(buf, dtype="<u8"), np.frombuffer(buf, dtype=np.uint8), starts, lengths


def framed(words: np.ndarray, raw: np.ndarray, starts: np.ndarray,
            lengths: np.ndarray) -> tuple[np.ndarray, Cursor]:
    """Return (rows, cursor) of the pieces framed as ``$UWB,1,...*CRC`` with a right CRC.

    The cursor stands at each row's node field.
    """
    ends = starts + lengths
    lf = (lengths >= 1) & (raw[ends - 1] == 0x0A)
    crlf = lf & (lengths >= 2) & (raw[ends - 2] == 0x0D)
    text = lengths - lf - crlf
    rows = np.flatnonzero((text >= 15) & (text + 2 <= MAX_LINE_BYTES))
    cur = Cursor(words, raw, starts[rows], starts[rows] + text[rows] - 5)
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
