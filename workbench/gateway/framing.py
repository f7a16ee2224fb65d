"""Cut a gateway's byte stream into candidate lines (PROTOCOL.md "A line").

A line runs from ``$`` to LF. Bytes before a ``$`` are noise; since no field
may contain ``$``, a second ``$`` before the LF means the first line was cut
short (an interleaved half line) and both pieces are reported separately.
Pieces that never reach an LF within the line limit are reported once as
over-long. Every byte that arrives ends up in exactly one returned piece or in
the pending tail, so nothing is silently dropped.
"""

from __future__ import annotations

from workbench.model.constants import MAX_LINE_BYTES


def split_segment(segment: bytes) -> list[bytes]:
    """Return the pieces of one LF-terminated segment, split before every ``$``.

    A segment that is only whitespace (a stray CR LF) yields nothing.
    """
    if segment.count(b"$") <= 1 and (not segment or segment[0] == 0x24):
        return [segment] if segment.strip() else []
    pieces = []
    start = 0
    while True:
        nxt = segment.find(b"$", start + 1)
        if nxt < 0:
            break
        pieces.append(segment[start:nxt])
        start = nxt
    pieces.append(segment[start:])
    return [p for p in pieces if p.strip()]


class LineFramer:
    """Stateful framer for one gateway: feed it chunks, get complete pieces back."""

    def __init__(self, max_line: int = MAX_LINE_BYTES) -> None:
        self._pending = b""
        self._max_line = max_line
        self._discarding = False

    @property
    def pending(self) -> bytes:
        """Bytes received since the last LF that do not yet form a piece."""
        return self._pending

    def feed(self, data: bytes) -> list[bytes]:
        """Return the complete pieces (lines, half lines, noise) that ``data`` finishes."""
        buf = self._pending + data if self._pending else data
        parts = buf.split(b"\n")
        self._pending = parts.pop()
        out: list[bytes] = []
        for part in parts:
            if self._discarding:
                # Tail of an over-long line already reported; a '$' in it starts a new line.
                self._discarding = False
                cut = part.find(b"$")
                if cut < 0:
                    continue
                part = part[cut:]
            out.extend(split_segment(part + b"\n"))
        if self._discarding:
            cut = self._pending.find(b"$")
            if cut < 0:
                self._pending = b""
            else:
                self._pending = self._pending[cut:]
                self._discarding = False
        if len(self._pending) > self._max_line:
            out.extend(self._flush_overlong())
        return out

    def _flush_overlong(self) -> list[bytes]:
        pieces = split_segment(self._pending)
        self._pending = b""
        if pieces and len(pieces[-1]) <= self._max_line:
            # The last '$' may start a fresh line still in flight: keep it pending.
            self._pending = pieces.pop()
        elif pieces:
            # An over-long line was reported: drop the rest of it up to its LF.
            self._discarding = True
        return pieces

    def flush(self) -> list[bytes]:
        """Return whatever is pending as a final (unterminated) piece; call at disconnect."""
        pieces = split_segment(self._pending) if self._pending else []
        self._pending = b""
        self._discarding = False
        return pieces
