"""``LiveOutputs``: one batch of fixes fanned out to every live sink, and their counters.

A sink is anything with the ``FixSink`` methods (:mod:`workbench.model.sinks`): the MQTT
sink in :mod:`workbench.live.mqtt`, or a Rerun live sink in the viewer, which implements
the same contract without either package importing the other. ``offer`` must return at
once: each sink keeps its own bounded outbox and worker thread
(:mod:`workbench.model.outbox`), so a slow or absent sink costs the caller only the time
to encode and queue.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from types import TracebackType

import pandas as pd

from workbench.model.sinks import FixSink, SinkCounts

log = logging.getLogger(__name__)


class LiveOutputs:
    """Fan batches of fixes out to sinks; a context manager that closes them.

    ``sinks``: FixSinks already open (e.g. ``open_mqtt_sink(url)``); none is allowed,
    then ``publish`` does nothing.
    """

    def __init__(self, sinks: Sequence[FixSink]) -> None:
        self._sinks = tuple(sinks)
        self._closed = False

    @property
    def sinks(self) -> tuple[FixSink, ...]:
        """Return the sinks, in the order given."""
        return self._sinks

    def publish(self, estimates: pd.DataFrame) -> None:
        """Offer rows of an estimates table (docs/methods.md) to every sink; never waits.

        Raises FixTableError (from a sink) for a batch without the estimates columns; a
        batch offered after ``close`` is counted as dropped by the sinks.
        """
        if not len(estimates):
            return
        for sink in self._sinks:
            sink.offer(estimates)

    def counts(self) -> tuple[SinkCounts, ...]:
        """Return each sink's counters now, in the order of the sinks."""
        return tuple(sink.counts() for sink in self._sinks)

    def close(self, timeout_s: float = 2.0) -> tuple[SinkCounts, ...]:
        """Return each sink's final counters after closing them (``timeout_s`` for each)."""
        self._closed = True
        return tuple(sink.close(timeout_s) for sink in self._sinks)

    def __enter__(self) -> LiveOutputs:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self._closed:
            for counts in self.close():
                log.info("%s", counts.summary())
