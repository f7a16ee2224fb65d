"""The drop-oldest outbox: put never waits, the oldest go first when full, every message counted."""

from __future__ import annotations

import threading
import time

import pytest

from workbench.model.errors import OutputOptionsError
from workbench.model.outbox import Outbox, OutboxCounts


class GatedSink:
    """A sink that blocks on its first message until released, recording what it gets."""

    def __init__(self, accept: bool = True) -> None:
        self.got: list[int] = []
        self.first = threading.Event()
        self.release = threading.Event()
        self.accept = accept

    def __call__(self, message: int) -> bool:
        self.first.set()
        assert self.release.wait(10)
        self.got.append(message)
        return self.accept


def _stuck(capacity: int) -> tuple[GatedSink, Outbox[int]]:
    """Return a gated sink and its outbox, the worker holding message -1 in the stuck sink."""
    sink = GatedSink()
    box: Outbox[int] = Outbox(sink, capacity=capacity)
    box.put(-1)
    assert sink.first.wait(5)
    return sink, box


def _wait(outbox: Outbox[int], done: int, timeout_s: float = 5.0) -> OutboxCounts:
    """Return the counts once ``done`` messages are sent or dropped (or at the timeout)."""
    deadline = time.monotonic() + timeout_s
    while True:
        c = outbox.counts()
        if c.sent + c.dropped >= done or time.monotonic() > deadline:
            return c
        time.sleep(0.005)


def test_a_full_outbox_evicts_the_oldest_pending_and_counts_them() -> None:
    sink, box = _stuck(capacity=3)
    for i in range(9):
        box.put(i)
    c = box.counts()
    assert (c.sent, c.evicted, c.pending) == (0, 6, 4)  # 0..5 evicted; -1 in hand, 6, 7, 8 wait
    sink.release.set()
    c = _wait(box, 10)
    assert sink.got == [-1, 6, 7, 8]
    assert (c.sent, c.dropped, c.pending) == (4, 6, 0)
    box.close()


def test_put_returns_at_once_while_the_sink_is_stuck() -> None:
    sink, box = _stuck(capacity=100)
    worst = 0.0
    for i in range(5000):
        t = time.perf_counter()
        box.put(i)
        worst = max(worst, time.perf_counter() - t)
    assert worst < 0.05, f"a put took {worst * 1e3:.1f} ms with the sink stuck"
    assert box.counts().evicted == 5000 - 100
    sink.release.set()
    box.close()


def test_put_many_beyond_the_capacity_keeps_the_newest() -> None:
    sink, box = _stuck(capacity=4)
    box.put_many(range(10))
    sink.release.set()
    c = _wait(box, 11)
    assert sink.got == [-1, 6, 7, 8, 9]
    assert (c.sent, c.evicted) == (5, 6)
    box.close()


def test_refused_and_raising_sends_are_dropped_and_the_worker_goes_on() -> None:
    def sink(message: int) -> bool:
        if message % 3 == 1:
            raise ConnectionError("broker gone")
        return message % 3 == 0

    box: Outbox[int] = Outbox(sink, capacity=100)
    box.put_many(range(30))
    c = _wait(box, 30)
    assert (c.sent, c.refused, c.evicted, c.pending) == (10, 20, 0, 0)
    box.close()


def test_close_drains_what_is_pending_then_discards_later_puts() -> None:
    got: list[int] = []
    box: Outbox[int] = Outbox(lambda m: got.append(m) is None, capacity=1000)
    box.put_many(range(500))
    c = box.close(timeout_s=5)
    assert got == list(range(500))
    assert (c.sent, c.dropped, c.pending) == (500, 0, 0)
    box.put_many(range(7))
    c = box.counts()
    assert (c.sent, c.discarded, c.pending) == (500, 7, 0)


def test_close_with_a_stuck_sink_returns_in_time_and_discards_the_pending() -> None:
    sink, box = _stuck(capacity=10)
    box.put_many(range(1, 6))
    t = time.monotonic()
    c = box.close(timeout_s=0.2)
    assert time.monotonic() - t < 2
    assert (c.sent, c.discarded, c.pending) == (0, 5, 1)  # -1 is still in the sink's hands
    sink.release.set()
    c = box.join(5)  # the send in hand finishes, then the worker stops
    assert (c.sent, c.discarded, c.pending) == (1, 5, 0)


def test_every_message_from_many_threads_is_counted_once_in_order_per_thread() -> None:
    got: list[tuple[int, int]] = []
    box: Outbox[tuple[int, int]] = Outbox(lambda m: got.append(m) is None, capacity=50)
    n_threads, n_each = 4, 5000

    def producer(k: int) -> None:
        for i in range(n_each):
            box.put((k, i))

    threads = [threading.Thread(target=producer, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    c = box.close(timeout_s=5)
    assert c.sent + c.dropped == n_threads * n_each and c.pending == 0
    assert c.sent == len(got)
    for k in range(n_threads):
        seen = [i for j, i in got if j == k]
        assert seen == sorted(seen)


@pytest.mark.parametrize("capacity", [0, -5])
def test_a_capacity_below_one_is_refused(capacity: int) -> None:
    with pytest.raises(OutputOptionsError, match=f"capacity must be >= 1, got {capacity}"):
        Outbox(lambda m: True, capacity=capacity)
