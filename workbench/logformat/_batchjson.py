"""Columnar JSON batches in the writer's own compact layout, decoded many messages at once.

``LogWriter._emit`` writes a batch as ``json.dumps(body, separators=(",", ":"))`` of a
dict whose keys come in the table's column order, optional arrays left out::

    {"gateway":"A1","t_ns":[1735732800010000000,...],"node":["A1",...],"lseq":[0,...],...}

pyarrow's JSON reader (the general path in workbench.logformat) parses that at about
100 MB/s. This decoder finds each array by its key with ``bytes.find``, checks that every
array holds its message's rows, joins one column's arrays over many messages and hands
the joined text to workbench.logformat._jsonitems; a string repeated through a message's array (a
gateway's own node id) is checked whole and kept once per message.

Pure: bytes in, numpy columns out. Anything it does not recognise (another key order,
unknown keys, whitespace, escapes in strings, nulls in integer arrays, integers outside
int64, arrays of unequal length) makes :meth:`CompactDecoder.decode` return None, and the
caller parses the group as general JSON; so valid JSON from any writer reads the same,
and invalid JSON fails the way the general path says.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from workbench.gateway.ingest import ColumnType
from workbench.logformat._jsonitems import (
    PAD,
    TYPES,
    Codes,
    fixed_width,
    holds,
    parse_joined,
    plain_string,
    short_floats,
    short_strings,
)
from workbench.model.errors import LogFormatError

_WIDE = 10  # items of at least this many digits, all of one width, are parsed 8 digits at once
_MAX_DIGITS = 19
_MAX_BYTES = (1 << 31) - 64  # a group's text, so that a joined column has 32-bit offsets


class Filled(NamedTuple):
    """A group's column that holds one value on every row (an absent optional array)."""

    rows: int
    value: int


class Runs(NamedTuple):
    """A string column that holds one string per message: ``codes[i]`` on ``rows[i]`` rows."""

    codes: np.ndarray
    rows: np.ndarray
    categories: list[str]


@dataclass(frozen=True, slots=True)
class Layout:
    """What one table's batch message holds, in the order the writer writes it."""

    columns: tuple[tuple[str, ColumnType], ...]  # the per-row arrays
    per_gateway: bool  # a scalar "gateway" comes first
    optional: frozenset[str]  # arrays left out when every row is -1

    @property
    def supported(self) -> bool:
        """Return whether every array is of a type this decoder parses."""
        return all(c in TYPES for _, c in self.columns)


class CompactDecoder:
    """Decodes groups of batch messages of one layout; see the module docstring."""

    def __init__(self, layout: Layout, skip: frozenset[str] = frozenset()) -> None:
        """``skip``: arrays (or the scalar "gateway") located but not parsed, left out of
        the columns; never t_ns, whose items are the rows."""
        if not layout.supported:
            raise LogFormatError("the compact decoder parses str, int and float arrays only")
        self._layout = layout
        if not layout.columns or layout.columns[0][0] != "t_ns":
            raise LogFormatError("a batch's first array is t_ns, whose length is the rows'")
        if "t_ns" in skip:
            raise LogFormatError("t_ns cannot be skipped: its items are the batch's rows")
        self._skip = skip
        first = "," if layout.per_gateway else "{"
        self._keys = [f'{first if i == 0 else ","}"{name}":['.encode()
                      for i, (name, _) in enumerate(layout.columns)]
        self._strings = [c is ColumnType.STR for _, c in layout.columns]
        self._optional = [name in layout.optional for name, _ in layout.columns]

    def decode(self, payloads: list[bytes]) -> dict[str, Any] | None:
        """Return the rows of ``payloads`` as columns by name (with "gateway" for a
        per-gateway table): int64 and float64 arrays, strings as Codes; None when a
        payload is not in the compact layout or a column is not plain JSON numbers or
        strings, so that the caller parses them as general JSON."""
        if sum(len(p) for p in payloads) >= _MAX_BYTES:
            return None  # beyond Arrow's 32-bit offsets
        located = self._locate(payloads)
        if located is None:
            return None
        gateways, starts, ends = located
        rows = _rows(payloads, starts[0], ends[0])
        cols: dict[str, Any] = {}
        if self._layout.per_gateway and "gateway" not in self._skip:
            gateway = _gateway_column(gateways, rows)
            if gateway is None:
                return None
            cols["gateway"] = gateway
        for k, (name, ctype) in enumerate(self._layout.columns):
            if name in self._skip:
                continue
            col = _column(payloads, starts[k], ends[k], rows, ctype)
            if col is None:
                return None
            cols[name] = col
        return cols

    def _locate(self, payloads: list[bytes]) -> tuple[list[bytes], list[list[int]],
                                                      list[list[int]]] | None:
        """Return each message's gateway and the [start, end) of each array in it (-1 for
        an absent optional array), or None when a message is laid out otherwise."""
        starts: list[list[int]] = [[] for _ in self._keys]
        ends: list[list[int]] = [[] for _ in self._keys]
        specs = [(key, len(key), string, optional, at.append, to.append) for key, string, optional,
                 at, to in zip(self._keys, self._strings, self._optional, starts, ends)]
        gateways: list[bytes] = []
        per_gateway = self._layout.per_gateway
        try:
            for p in payloads:
                startswith, find = p.startswith, p.find
                pos = 0
                if per_gateway:
                    if not startswith(b'{"gateway":"'):
                        return None
                    pos = find(b'"', 12)
                    if pos < 0:
                        return None
                    gateways.append(p[12:pos])
                    pos += 1
                for key, size, string, optional, add_start, add_end in specs:
                    if startswith(key, pos):
                        s = pos + size
                        if string:
                            e = s if p[s] == 93 else find(b'"]', s + 1) + 1  # 93 is "]"
                        else:
                            e = find(b"]", s)
                        if e < s:
                            return None
                        add_start(s)
                        add_end(e)
                        pos = e + 1
                    elif optional:
                        add_start(-1)
                        add_end(-1)
                    else:
                        return None
                if pos != len(p) - 1 or p[pos] != 125:  # 125 is "}"
                    return None
        except IndexError:  # a message cut short after a key
            return None
        return gateways, starts, ends


def _rows(payloads: list[bytes], starts: list[int], ends: list[int]) -> list[int]:
    """Return each message's rows: the items of its t_ns array, from the array's length
    when the first item is wide (t_ns items have 19 digits for centuries), else counted.

    Lengths can mislead only if the items are not all that wide; then the t_ns column,
    decoded first, fails its own checks (which count items) and the group goes to the
    general path."""
    pieces = [memoryview(p)[s:e] for p, s, e in zip(payloads, starts, ends) if e > s]
    width = _common_width(pieces) if pieces else 0
    if width < _WIDE:
        return _counts(payloads, starts, ends)
    return [(e - s + 1) // (width + 1) for s, e in zip(starts, ends)]


def _counts(payloads: list[bytes], starts: list[int], ends: list[int]) -> list[int]:
    """Return the number of comma-separated items in each message's array (0 if absent)."""
    return [p.count(b",", s, e) + (e > s) for p, s, e in zip(payloads, starts, ends)]


def _gateway_column(gateways: list[bytes], rows: list[int]) -> Runs | None:
    """Return the per-row gateway codes, or None for a gateway string with escapes."""
    index: dict[bytes, int] = {}
    categories: list[str] = []
    codes = np.empty(len(gateways), dtype=np.int32)
    for i, g in enumerate(gateways):
        code = index.get(g)
        if code is None:
            text = plain_string(g)
            if text is None:
                return None
            categories.append(text)
            code = index[g] = len(index)
        codes[i] = code
    return Runs(codes, np.array(rows, dtype=np.int64), categories)


def _column(payloads: list[bytes], starts: list[int], ends: list[int], rows: list[int],
            ctype: ColumnType) -> Any:
    """Return one column over every message (-1 rows where an optional array is absent),
    or None when an array has another length than the message's rows or is not plain."""
    present = [s >= 0 for s in starts]
    if not any(present):  # an optional array no message of the group carries
        return Filled(sum(rows), -1)
    if ctype is not ColumnType.INT and all(present):
        short = _short(payloads, starts, ends, rows, ctype)
        if short is not None:
            return short
    if ctype is ColumnType.INT:
        values = _integers(payloads, starts, ends, rows)
    else:
        counts = _counts(payloads, starts, ends)
        if any(c != r for c, r, here in zip(counts, rows, present) if here):
            return None
        pieces = [memoryview(p)[s:e] for p, s, e in zip(payloads, starts, ends) if e > s]
        values = parse_joined(b",".join(pieces), sum(rows), ctype) if pieces else _empty(ctype)
    if values is None or all(present):
        return values
    out = np.full(sum(rows), -1, dtype=np.int64)
    out[np.repeat(np.array(present, dtype=bool), rows)] = values
    return out


def _short(payloads: list[bytes], starts: list[int], ends: list[int], rows: list[int],
           ctype: ColumnType) -> Any:
    """Return a string or float column by its fast paths (one string repeated per message,
    or short items told apart by their bytes), which count each array's items themselves;
    None leaves it to the general one."""
    if ctype is ColumnType.STR:
        constant = _constant_strings(payloads, starts, ends, rows)
        if constant is not None:
            return constant
    if any(e == s and r for s, e, r in zip(starts, ends, rows)):
        return None  # an empty array where the message has rows
    pieces = [memoryview(p)[s:e] for p, s, e in zip(payloads, starts, ends) if e > s]
    if not pieces:
        return None
    padded = b",".join([*pieces, PAD])
    lengths = np.array([len(p) for p in pieces], dtype=np.int64)
    items = np.array([r for r, s, e in zip(rows, starts, ends) if e > s], dtype=np.int64)
    if ctype is ColumnType.STR:
        return short_strings(padded, lengths, items)
    return short_floats(padded, lengths, items)


def _integers(payloads: list[bytes], starts: list[int], ends: list[int],
              rows: list[int]) -> np.ndarray | None:
    """Return the integers of the messages' arrays (those present), or None unless each
    holds its message's rows of plain JSON integers within int64."""
    here = [(p, s, e, r) for p, s, e, r in zip(payloads, starts, ends, rows) if s >= 0]
    if any(e == s and r for _, s, e, r in here):
        return None  # an empty array where the message has rows
    pieces = [memoryview(p)[s:e] for p, s, e, _ in here if e > s]
    if not pieces:
        return _empty(ColumnType.INT)
    lengths = np.array([len(p) for p in pieces], dtype=np.int64)
    items = np.array([r for _, s, e, r in here if e > s], dtype=np.int64)
    n = int(items.sum())
    width = _common_width(pieces)
    if width >= _WIDE:
        if np.any((lengths + 1) // (width + 1) != items):
            return None  # an array of another length than its message's rows
        padded = b",".join([*pieces, PAD])
        values = fixed_width(padded, width, n)  # items of that width only, or None
        if values is not None:
            return values
        joined = padded[:-len(PAD) - 1]
    else:
        joined = b",".join(pieces)
    if not holds(joined, lengths, items):
        return None
    return parse_joined(joined, n, ColumnType.INT)


def _common_width(pieces: list[memoryview]) -> int:
    """Return the width of the first item when every array's length allows items of that
    width only (t_ns: 19 digits for centuries), else 0."""
    first = bytes(pieces[0][:_MAX_DIGITS + 1])
    width = first.find(b",") if b"," in first else len(first)
    if width < _WIDE or width > _MAX_DIGITS \
            or any((len(p) + 1) % (width + 1) for p in pieces):
        return 0
    return width


def _constant_strings(payloads: list[bytes], starts: list[int], ends: list[int],
                      rows: list[int]) -> Runs | None:
    """Return a string column whose every message repeats one string (a gateway's own
    node id), checked without splitting it into items; None when some message does not.

    With a first item ``t`` free of commas, an array of n*(len(t)+1)-1 bytes that ends with
    ``t`` and holds n-1 separate copies of ``t,`` is exactly n copies of ``t`` joined by
    commas: the copies cannot reach into the last ``t``, so they fill all before it."""
    index: dict[bytes, int] = {}
    categories: list[str] = []
    codes = np.zeros(len(payloads), dtype=np.int32)
    for i, (p, s, e, n) in enumerate(zip(payloads, starts, ends, rows)):
        if n == 0:
            if e != s:
                return None
            continue
        token = p[s:p.find(b'"', s + 1) + 1]
        size = len(token)
        if size < 2 or b"," in token or (e - s) != n * (size + 1) - 1 \
                or not p.startswith(token, e - size) or p.count(token + b",", s, e) != n - 1:
            return None
        code = index.get(token)
        if code is None:
            text = plain_string(token[1:-1])
            if text is None:
                return None
            categories.append(text)
            code = index[token] = len(index)
        codes[i] = code
    if not categories:
        return None  # no rows at all: nothing to repeat
    return Runs(codes, np.array(rows, dtype=np.int64), categories)


def _empty(ctype: ColumnType) -> Any:
    if ctype is ColumnType.STR:
        return Codes(np.empty(0, dtype=np.int32), [])
    return np.empty(0, dtype=np.int64 if ctype is ColumnType.INT else np.float64)
