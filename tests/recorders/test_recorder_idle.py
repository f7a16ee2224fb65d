"""A live recorder's readers say when a port had nothing to read (Idle), in order with the
gateway's chunks; the writer's coalescing keeps that order and other gateways' runs."""

from __future__ import annotations

import queue
import threading

from recorders.ports import Chunk, Idle, PortReader, PortSpec
from recorders.session import coalesce


class _Quiet:
    """A port that has nothing to read, three times, then asks the reader to stop."""

    in_waiting = 0
    timeout: float | None = None

    def __init__(self, stop: threading.Event) -> None:
        self.stop, self.reads = stop, 0

    def read(self, size: int) -> bytes:
        self.reads += 1
        if self.reads == 3:
            self.stop.set()
        return b""


def test_a_quiet_port_gives_idle_items_only_when_live() -> None:
    for idle_s, want in ((0.005, 3), (None, 0)):
        out: queue.Queue[object] = queue.Queue()
        stop = threading.Event()
        port = _Quiet(stop)
        reader = PortReader(PortSpec("g1", "loop://"), out, stop, idle_s=idle_s)  # type: ignore[arg-type]
        assert reader._pump(port) is None  # type: ignore[arg-type]
        items = [out.get_nowait() for _ in range(out.qsize())]
        assert len(items) == want and all(isinstance(i, Idle) for i in items)
        assert port.timeout == idle_s


def test_coalescing_keeps_an_idle_after_its_gateways_chunks() -> None:
    items = [Chunk("g1", 1, b"a"), Chunk("g2", 2, b"x"), Chunk("g1", 3, b"b"), Idle("g1", 4),
             Chunk("g2", 5, b"y"), Chunk("g1", 6, b"c")]
    got = coalesce(items, 1_000_000)  # type: ignore[arg-type]
    assert got == [Chunk("g1", 3, b"ab"), Idle("g1", 4), Chunk("g2", 5, b"xy"),
                   Chunk("g1", 6, b"c")]
