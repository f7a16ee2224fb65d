"""A bounded drop-oldest outbox: the caller never waits for a slow or absent sink.

Recording comes first (docs/recording.md): ``put`` appends under a lock and returns; when
the outbox is full it evicts the oldest pending message, because a live view wants the
newest fixes. A worker thread hands the messages to the sink one by one. Every message
put ends as exactly one of: sent, dropped (evicted, refused by the sink, or still
pending when the outbox was closed), or pending.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Generic, TypeVar

from workbench.model.errors import OutputOptionsError

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Pending messages per sink by default: about 2 s of 10 tags at 50 Hz.
DEFAULT_CAPACITY = 1000
#: A failing sink is logged at most this often, s.
_LOG_EVERY_S = 10.0


@dataclass(frozen=True, slots=True)
class OutboxCounts:
    """A sink's counters: what went out, what did not, and what waits.

    ``sent``: accepted by the sink; ``dropped``: never sent (``evicted`` from a full
    outbox, ``refused`` by the sink, e.g. while disconnected, or ``discarded`` when the
    outbox closed before it drained); ``pending``: put and not yet handed to the sink.
    ``sent + dropped + pending`` is the number of messages put.
    """

    sent: int
    evicted: int
    refused: int
    discarded: int
    pending: int

    @property
    def dropped(self) -> int:
        """Return the messages that were never sent, for any reason."""
        return self.evicted + self.refused + self.discarded


class Outbox(Generic[T]):
    """A bounded queue drained by its own thread into ``send``.

    ``send(message) -> bool``: True when the sink took the message, False when it could
    not (counted as refused); it runs on the worker thread only, so it may wait. An
    exception from it counts as refused and is logged. ``capacity``: pending messages
    kept at most (>= 1).
    """

    def __init__(
        self, send: Callable[[T], bool], *, capacity: int = DEFAULT_CAPACITY, name: str = "outbox"
    ) -> None:
        if capacity < 1:
            raise OutputOptionsError(f"outbox capacity must be >= 1, got {capacity}")
        self._send = send
        self._name = name
        self._capacity = capacity
        self._pending: deque[T] = deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._closing = False
        self._abandoned = False
        self._in_hand = 0
        self._sent = self._evicted = self._refused = self._discarded = 0
        self._last_error_log = -_LOG_EVERY_S
        self._worker = threading.Thread(target=self._drain, name=f"outbox-{name}", daemon=True)
        self._worker.start()

    @property
    def capacity(self) -> int:
        """Return the most messages kept pending."""
        return self._capacity

    def put(self, message: T) -> None:
        """Queue ``message``; evict the oldest pending one when full. Never waits for the sink."""
        self.put_many((message,))

    def put_many(self, messages: Iterable[T]) -> None:
        """Queue ``messages`` in order, evicting the oldest pending ones beyond the capacity.

        After ``close`` the messages are counted as discarded.
        """
        batch = list(messages)
        with self._cond:
            if self._closing:
                self._discarded += len(batch)
                return
            self._evicted += max(0, len(self._pending) + len(batch) - self._capacity)
            self._pending.extend(batch)  # the deque's maxlen drops from the left
            self._cond.notify()

    def counts(self) -> OutboxCounts:
        """Return the counters now (consistent with each other)."""
        with self._cond:
            return OutboxCounts(
                self._sent,
                self._evicted,
                self._refused,
                self._discarded,
                len(self._pending) + self._in_hand,
            )

    def close(self, timeout_s: float = 2.0) -> OutboxCounts:
        """Return the final counters after draining for at most ``timeout_s``, then stopping.

        What is still pending then is discarded; a send still running is left to finish
        on its daemon thread and counted as pending.
        """
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._worker.join(max(0.0, timeout_s))
        with self._cond:
            self._abandoned = True
            self._discarded += len(self._pending)
            self._pending.clear()
        return self.counts()

    def join(self, timeout_s: float) -> OutboxCounts:
        """Return the counters after waiting at most ``timeout_s`` for the worker to stop.

        For after ``close``: a send that was still running then (the sink was stuck) ends
        counted as sent or refused, once the sink lets go.
        """
        self._worker.join(max(0.0, timeout_s))
        return self.counts()

    def _take(self) -> list[T]:
        """Return [the next message to send], waiting for one; [] when the worker must stop."""
        with self._cond:
            while not self._pending and not self._closing:
                self._cond.wait()
            if self._abandoned or not self._pending:
                return []
            self._in_hand = 1
            return [self._pending.popleft()]

    def _drain(self) -> None:
        """Hand pending messages to the sink until closed and drained (the worker thread)."""
        while taken := self._take():
            ok = self._send_one(taken[0])
            with self._cond:
                self._in_hand = 0
                if ok:
                    self._sent += 1
                else:
                    self._refused += 1

    def _send_one(self, message: T) -> bool:
        """Return whether the sink took ``message``; a raising sink refused it."""
        try:
            return self._send(message)
        except Exception as err:  # a broken sink must not stop the outbox, nor the recorder
            now = time.monotonic()
            if now - self._last_error_log >= _LOG_EVERY_S:
                self._last_error_log = now
                log.warning("%s: a message could not be sent: %s", self._name, err)
            return False
