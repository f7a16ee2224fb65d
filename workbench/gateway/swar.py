"""Byte-parallel (SWAR) arithmetic on little-endian 64-bit words, for the bulk parser.

A word holds eight bytes of a line. These helpers locate, validate and convert a field in
all lines at once: the first comma, byte ranges, decimal and hex digits, and strings; and
the CRC-16 of every line, two bytes per step through a 65536-entry table.
"""

from __future__ import annotations

from binascii import crc_hqx
from functools import cache

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from workbench.model.constants import MAX_LINE_BYTES

U64 = np.uint64
ONE = U64(1)
ONES = U64(0x0101010101010101)
HIGH = U64(0x8080808080808080)


@cache
def rep(byte: int) -> np.uint64:
    """Return ``byte`` repeated in all eight bytes of a word."""
    return U64(byte * 0x0101010101010101)


def pack(text: bytes) -> np.uint64:
    """Return ``text`` (at most 8 bytes) as a word."""
    return U64(int.from_bytes(text, "little"))


def first_comma(x: np.ndarray) -> np.ndarray:
    """Return the index (int64, 0..7) of the first ``,`` in each word, 8 when there is none."""
    t = x ^ rep(0x2C)
    flags = t - ONES
    flags &= ~t
    flags &= HIGH  # exact at the lowest flagged byte, which is all that is used
    below = flags - ONE
    below &= ~flags
    return (np.bitwise_count(below) >> 3).astype(np.int64)


def byte_ranges(x: np.ndarray, *spans: tuple[int, int, bool]) -> np.ndarray:
    """Return words with 0x80 set in the ASCII bytes of ``x`` inside any of ``spans``.

    A span is (lo, hi, fold): ``fold`` tests ``x | 0x20`` (letters of either case).
    A non-ASCII byte can only disturb the bytes after it, and is itself never flagged.
    """
    hit = None
    for lo, hi, fold in spans:
        y = x | rep(0x20) if fold else x
        span = (y + rep(0x80 - lo)) & ~(y + rep(0x7F - hi))
        hit = span if hit is None else hit | span
    assert hit is not None
    hit &= ~x
    hit &= HIGH
    return hit


def low_bytes_mask(n: np.ndarray) -> np.ndarray:
    """Return words whose first ``n`` (int64) bytes are 0xFF: all of them when n >= 8 or < 0."""
    m = ONE << (n.view(U64) << U64(3))
    m -= ONE
    return m


def covers(flags: np.ndarray, mask: np.ndarray | np.uint64) -> np.ndarray:
    """Return whether every byte selected by ``mask`` is flagged."""
    return (flags & mask) == (HIGH & mask)


def decimal(digits: np.ndarray) -> np.ndarray:
    """Return the int64 value of right-aligned digit values (0..9 per byte, leading bytes 0)."""
    v = digits * U64(10)
    v += digits >> U64(8)
    lo = (v & U64(0x000000FF000000FF)) * U64(100 + (1000000 << 32))
    lo += ((v >> U64(16)) & U64(0x000000FF000000FF)) * U64(1 + (10000 << 32))
    return (lo >> U64(32)).view(np.int64)


def digits(x: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (valid, value) of the ``n`` (0..8) decimal digits at the start of ``x``."""
    mask = low_bytes_mask(n)
    valid = covers(byte_ranges(x, (0x30, 0x39, False)), mask)
    shift = ((8 - n) << 3).view(U64)
    return valid, decimal(((x & mask) - (rep(0x30) & mask)) << shift)


def hex_value(x: np.ndarray, n: int) -> np.ndarray:
    """Return the value (int64) of the ``n`` (1..8) hex digits (any case) at the start of ``x``."""
    v = (x & U64((1 << 8 * n) - 1)) << U64(8 * (8 - n))
    v = (v & rep(0x0F)) + ((v >> U64(6)) & ONES) * U64(9)
    v = ((v & U64(0x00FF00FF00FF00FF)) << U64(4)) | ((v >> U64(8)) & U64(0x00FF00FF00FF00FF))
    v = ((v & U64(0x0000FFFF0000FFFF)) << U64(8)) | ((v >> U64(16)) & U64(0x0000FFFF0000FFFF))
    return (((v & U64(0xFFFFFFFF)) << U64(16)) | (v >> U64(32))).view(np.int64)


HEX_DIGITS = ((0x30, 0x39, False), (0x61, 0x66, True))
UPPER_HEX_DIGITS = ((0x30, 0x39, False), (0x41, 0x46, False))
NODE_CHARS = ((0x30, 0x39, False), (0x61, 0x7A, True), (0x5F, 0x5F, False), (0x2D, 0x2D, False))


def strings(words: np.ndarray) -> np.ndarray:
    """Return NUL-padded ASCII words as a numpy str array (U8)."""
    chars = words.astype("<u8", copy=False).view(np.uint8).reshape(-1, 8)
    return chars.astype(np.uint32).view("U8").reshape(-1)


@cache
def crc_tables() -> tuple[np.ndarray, np.ndarray]:
    """Return (step, zeros): ``step[c]`` is the CRC state after two zero bytes from state c;
    ``zeros[odd, k]`` the CRC of k zero bytes from 0xFFFF (odd=0), or from the state that
    reading ``$`` turns into 0xFFFF (odd=1: an odd-length payload is read from its ``$``).

    The CRC is affine: the CRC of a message from an initial state is its CRC from state 0
    (which leading zero bytes leave alone) xor the CRC of as many zero bytes from that
    initial state. Two bytes at a time, the register goes to ``step[state ^ word]``.
    """
    byte_table = np.array([crc_hqx(b"\0", i << 8) for i in range(256)], dtype=np.uint32)
    state = np.arange(1 << 16, dtype=np.uint32)
    for _ in range(2):
        state = ((state << 8) & 0xFFFF) ^ byte_table[state >> 8]
    before_dollar = next(s for s in range(1 << 16) if crc_hqx(b"$", s) == 0xFFFF)
    zeros = [[crc_hqx(bytes(k), init) for k in range(MAX_LINE_BYTES + 1)]
             for init in (0xFFFF, before_dollar)]
    return state.astype(np.uint16), np.array(zeros, dtype=np.uint16)


def crc16_lines(raw: np.ndarray, first: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Return the CRC (uint16) of ``raw[first:end]`` for every row; ``raw[first - 1]`` is ``$``.

    All rows advance together two bytes per step. Each message is right-aligned in a common
    window and the rows are sorted longest first, so the rows a step must update (those
    whose message has begun) are a prefix. An odd-length message is taken from its ``$``.
    """
    step, zeros = crc_tables()
    odd = (end - first) & 1
    length = end - first + odd
    crc = np.empty(len(first), dtype=np.uint16)
    for band in (length <= 128, length > 128):  # keeps the window small for usual lines
        rows = np.flatnonzero(band)
        if len(rows) == 0:
            continue
        rows = rows[np.argsort((-length[rows]).astype(np.int16), kind="stable")]
        half = length[rows] // 2
        width = 2 * int(half[0])
        window = sliding_window_view(raw, width)[end[rows] - width]
        words = np.ascontiguousarray(window.view(">u2").T, dtype=np.uint16)
        begun = np.searchsorted(-half, np.arange(-width // 2, 0), side="right")
        state = np.zeros(len(rows), dtype=np.uint16)
        mixed = np.empty_like(state)
        for word, n in zip(words, begun.tolist()):
            np.bitwise_xor(state[:n], word[:n], out=mixed[:n])
            np.take(step, mixed[:n], out=state[:n], mode="clip")
        crc[rows] = state ^ zeros[odd[rows], length[rows]]
    return crc
