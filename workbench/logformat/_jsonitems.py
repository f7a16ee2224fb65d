"""Comma-separated JSON items parsed in bulk: one column's arrays of many batch messages,
joined by commas, checked exactly against the JSON grammar and turned into numpy columns.

Pure: bytes in, arrays out. Every function returns None for text it does not take, and
the caller then takes a slower path (in the end pyarrow's JSON reader). The paths:

* integers: an RE2 full match of the whole text (pyarrow.compute, without the GIL), then
  numpy's text parser; items all of one width of 10 or more digits (t_ns) eight digits at
  a time, every byte checked to be a digit;
* short items (at most 7 bytes: dBm, ppm, ids): located by their commas or quotes,
  packed into one integer each, told apart with a hash table, and each distinct item
  checked and parsed once;
* other floats and strings: an RE2 full match, then Arrow's split and its correctly
  rounded float parser.
"""

from __future__ import annotations

import re
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from workbench.gateway.ingest import ColumnType

_INT = r"-?(?:0|[1-9][0-9]*)"
_FLOAT = r"(?:-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?|null)"
#: A string without escapes, control characters or commas, so that it ends at its quote
#: and a joined column splits exactly at its commas once the quotes are gone.
_STRING = r'"[^"\\,\x00-\x1f]*"'
_ITEMS = ((ColumnType.INT, _INT), (ColumnType.FLOAT, _FLOAT), (ColumnType.STR, _STRING))
_ITEM = {t: f"^{item}$" for t, item in _ITEMS}
_JOINED = {t: f"^{item}(?:,{item})*$" for t, item in _ITEMS}
#: The item types these parsers take.
TYPES = frozenset(_JOINED)

_PLAIN = re.compile(rb'[^"\\\x00-\x1f]*')  # a JSON string body without escapes
_INT64_MAX = np.iinfo(np.int64).max  # what numpy's text parser saturates out-of-range values to
PAD = bytes(8)  # after a joined column, so that an 8-byte word can be read at its last byte
_BLOCK = 1 << 16  # rows per block of the word-at-a-time integer parser
_LOW_BYTES = np.array([(1 << (8 * k)) - 1 for k in range(8)], dtype=np.uint64)


class Codes(NamedTuple):
    """A string column as integer codes into its own list of categories."""

    codes: np.ndarray
    categories: list[str]


def plain_string(raw: bytes) -> str | None:
    """Return the JSON string body ``raw`` decoded, or None if it has escapes or controls."""
    if _PLAIN.fullmatch(raw) is None:
        return None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return None


def inside(marks: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Return how many of the sorted positions ``marks`` (quotes opening an item, or
    commas between items) fall in each of the arrays of ``lengths`` bytes joined by commas."""
    starts = np.zeros(len(lengths), dtype=np.int64)
    np.cumsum(lengths[:-1] + 1, out=starts[1:])  # each array starts after the comma before it
    return np.searchsorted(marks, starts + lengths) - np.searchsorted(marks, starts)


def holds(joined: bytes, lengths: np.ndarray, items: np.ndarray) -> bool:
    """Return whether the arrays of ``lengths`` bytes joined by commas hold ``items`` items
    each, counted by their commas (without the GIL, as Arrow counts)."""
    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths + 1, out=offsets[1:])
    offsets[-1] -= 1  # no comma after the last array
    arrays = pa.Array.from_buffers(pa.binary(), len(lengths),
                                   [None, pa.py_buffer(offsets), pa.py_buffer(joined)])
    expected = items - 1
    expected[:-1] += 1  # the comma joining each array to the next
    return bool(np.array_equal(np.asarray(pc.count_substring(arrays, ",")), expected))


def short_floats(padded: bytes, lengths: np.ndarray, rows: np.ndarray) -> np.ndarray | None:
    """Return the numbers of ``padded`` (arrays of ``lengths`` bytes joined by commas, then
    a comma and PAD) when each is at most 7 bytes and few are distinct (decibels, ppm to
    0.001), each distinct item checked and parsed once; None otherwise or when the arrays
    do not hold ``rows`` items each."""
    size = len(padded) - len(PAD) - 1
    commas = np.flatnonzero(np.frombuffer(padded, dtype=np.uint8, count=size) == 44)
    n = len(commas) + 1
    if n != rows.sum() or np.any(inside(commas, lengths) != rows - 1):
        return None
    starts = np.empty(n, dtype=np.int64)
    starts[0], starts[1:] = 0, commas + 1
    sizes = np.empty(n, dtype=np.int64)
    sizes[:-1], sizes[-1] = commas, size
    sizes -= starts
    if sizes.min() < 1 or sizes.max() > 7:
        return None
    codes, uniques = pd.factorize(_keys(padded, starts, sizes))
    if len(uniques) > n // 4:
        return None  # mostly distinct: parsing them all at once costs less
    items = _items(uniques)
    if not pc.all(pc.match_substring_regex(items, _ITEM[ColumnType.FLOAT])).as_py():
        return None
    items = items.view(pa.string())  # checked: ASCII
    values = pc.cast(pc.if_else(pc.equal(items, "null"), None, items), pa.float64())
    return np.asarray(values.fill_null(np.nan))[codes]


def _items(keys: np.ndarray) -> pa.Array:
    """Return the items that _keys packed, as Arrow binary strings."""
    sizes = (keys >> np.uint64(56)).astype(np.int64)
    data = keys.view(np.uint8).reshape(-1, 8)[np.arange(8) < sizes[:, None]]
    offsets = np.zeros(len(keys) + 1, dtype=np.int32)
    np.cumsum(sizes, out=offsets[1:])
    return pa.Array.from_buffers(pa.binary(), len(keys), [None, pa.py_buffer(offsets),
                                                         pa.py_buffer(data.tobytes())])


def _keys(padded: bytes, starts: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Return each item of at most 7 bytes as one integer: its bytes, and its size on top."""
    every = np.ndarray((len(padded) - 7,), dtype="<u8", buffer=padded, strides=(1,))
    keys = every[starts]
    keys &= _LOW_BYTES[sizes]
    keys |= sizes.astype(np.uint64) << np.uint64(56)
    return keys


def fixed_width(padded: bytes, width: int, n: int) -> np.ndarray | None:
    """Return the ``n`` integers of ``padded`` (items of ``width`` digits joined by commas,
    then a comma and PAD), parsed eight digits at a time; None unless every item is a
    plain non-negative integer of that width within int64."""
    step = width + 1
    text = np.frombuffer(padded, dtype=np.uint8)
    if len(padded) - len(PAD) != n * step or np.any(text[width:n * step:step] != 44) \
            or (width > 1 and np.any(text[0:n * step:step] == 48)):  # 48: a leading "0"
        return None
    first = width - 8 * ((width - 1) // 8)  # digits before the full groups of eight
    groups = [(0, first)] + [(o, 8) for o in range(first, width, 8)]
    words = [np.ndarray((n,), dtype="<u8", buffer=padded, offset=o, strides=(step,))
             for o, _ in groups]
    out = np.empty(n, dtype=np.uint64)
    word, scratch = np.empty(_BLOCK, dtype=np.uint64), np.empty(_BLOCK, dtype=np.uint64)
    for a in range(0, n, _BLOCK):  # blocks that stay in the cache through every pass
        b = min(a + _BLOCK, n)
        value = out[a:b]
        value[:] = 0
        for (_, digits), words_at in zip(groups, words):
            w = word[:b - a]
            np.copyto(w, words_at[a:b])
            if not _eight_digits(w, scratch[:b - a], digits):
                return None
            value *= np.uint64(10 ** digits)
            value += w
    if np.any(out > np.uint64(_INT64_MAX)):
        return None
    return out.view(np.int64)


def _eight_digits(word: np.ndarray, scratch: np.ndarray, digits: int) -> bool:
    """Replace each little-endian ``word`` by the number its first ``digits`` bytes spell;
    return False (words left undefined) if one of those bytes is not an ASCII digit."""
    if digits < 8:  # move them to the top and fill the bytes below with "0"
        word <<= np.uint64(8 * (8 - digits))
        word |= np.uint64(0x3030303030303030 >> (8 * digits))
    np.bitwise_and(word, np.uint64(0xF0F0F0F0F0F0F0F0), out=scratch)
    scratch ^= np.uint64(0x3030303030303030)  # every high nibble must be 3
    if scratch.any():
        return False
    np.bitwise_and(word, np.uint64(0x0F0F0F0F0F0F0F0F), out=scratch)
    scratch += np.uint64(0x0606060606060606)  # a low nibble above 9 carries into the high one
    scratch &= np.uint64(0xF0F0F0F0F0F0F0F0)
    if scratch.any():
        return False
    word -= np.uint64(0x3030303030303030)
    for shift, mask in ((8, 0x00FF00FF00FF00FF), (16, 0x0000FFFF0000FFFF),
                        (32, 0x00000000FFFFFFFF)):
        np.right_shift(word, np.uint64(shift), out=scratch)
        word *= np.uint64(10 ** (shift // 8))
        word += scratch
        word &= np.uint64(mask)
    return True


def short_strings(padded: bytes, lengths: np.ndarray, rows: np.ndarray) -> Codes | None:
    """Return the strings of ``padded`` (arrays of ``lengths`` bytes joined by commas, then
    a comma and PAD) when each is at most 7 bytes, found by their quotes and told apart
    as integers; None when they are longer, escaped or not as many as ``rows``."""
    size = len(padded) - len(PAD) - 1
    text = np.frombuffer(padded, dtype=np.uint8, count=size)
    quotes = np.flatnonzero(text == 34)  # 34 is '"'
    opens, closes = quotes[0::2], quotes[1::2]
    n = len(closes)
    if len(quotes) != 2 * n or n != rows.sum() or n == 0 or opens[0] != 0 \
            or closes[-1] != size - 1 or np.any(opens[1:] - closes[:-1] != 2) \
            or np.any(text[closes[:-1] + 1] != 44):  # 44 is ","
        return None
    sizes = closes - opens - 1
    if sizes.max() > 7:
        return None
    if np.any(inside(opens, lengths) != rows):
        return None
    codes, uniques = pd.factorize(_keys(padded, opens + 1, sizes))
    found = []
    for key in uniques.tolist():
        text_ = plain_string(key.to_bytes(8, "little")[:key >> 56])
        if text_ is None:
            return None
        found.append(text_)
    # Sorted, so that groups holding the same strings share one list, which joins as is.
    categories = sorted(found)
    rank = {c: i for i, c in enumerate(categories)}
    return Codes(np.array([rank[c] for c in found], dtype=np.int32)[codes], categories)


def _binary(data: bytes) -> pa.Array:
    """Return a one-element Arrow binary array over ``data`` without copying it."""
    offsets = np.array([0, len(data)], dtype=np.int32)
    return pa.Array.from_buffers(pa.binary(), 1, [None, pa.py_buffer(offsets),
                                                  pa.py_buffer(data)])


def parse_joined(joined: bytes, n: int, ctype: ColumnType) -> Any:
    """Return the ``n`` values of one joined column, or None unless it is plain JSON."""
    text = _binary(joined)
    if not pc.match_substring_regex(text, _JOINED[ctype])[0].as_py():
        return None
    if ctype is ColumnType.INT:
        values = np.fromstring(joined, dtype=np.int64, sep=",")  # checked: plain integers
        if len(values) != n or (n and values.max() == _INT64_MAX):
            return None  # out of int64 range: the general path says so
        return values
    if ctype is ColumnType.FLOAT:
        if b"n" in joined:  # null items: Arrow parses "nan" as the NaN a null becomes
            text = _binary(joined.replace(b"null", b"nan"))
        items = pc.split_pattern(text, ",").values.view(pa.string())
        values = np.asarray(pc.cast(items, pa.float64()))
        return values if len(values) == n else None
    # No commas inside the strings: without their quotes they split at every comma.
    items = pc.split_pattern(_binary(joined.translate(None, b'"')), ",").values
    if len(items) != n:
        return None
    enc = items.dictionary_encode()
    try:
        categories = enc.dictionary.cast(pa.string()).to_pylist()
    except pa.ArrowInvalid:  # not UTF-8
        return None
    return Codes(np.asarray(enc.indices).astype(np.int32), categories)
