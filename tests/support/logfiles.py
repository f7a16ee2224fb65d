"""Broken copies of logs, for the tests of what readers do with them."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader


def damaged_copy(src: Path, dst: Path) -> int:
    """Return the offset of the chunk damaged in ``dst``: a copy of ``src`` with one byte in
    the middle of its middle chunk flipped."""
    with open(src, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    victim = chunks[len(chunks) // 2]
    data = bytearray(src.read_bytes())
    data[victim.chunk_start_offset + victim.chunk_length // 2] ^= 0x55
    dst.write_bytes(bytes(data))
    return int(victim.chunk_start_offset)
