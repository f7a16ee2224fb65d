"""What a live output sink promises: ``FixSink``, and the counters it reports, ``SinkCounts``.

Here, below every output layer, so that a sink in any of them (MQTT in
``workbench.live``, Rerun in ``workbench.viewer``) implements the same contract without
importing another, and ``workbench.live.outputs.LiveOutputs`` fans fixes out to all.
pandas only names the type of a batch (no import at run time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import pandas as pd


@dataclass(frozen=True, slots=True)
class SinkCounts:
    """A sink's counters for the live table and the final summary.

    ``sent``: fixes the sink delivered (for MQTT QoS 0: written to the broker's socket);
    ``dropped``: fixes that never went out (the oldest evicted from a full outbox,
    refused while disconnected, lost in a broken connection, or left at close);
    ``pending``: fixes waiting in the outbox; ``connected``: whether the sink can send now.
    """

    name: str
    sent: int
    dropped: int
    pending: int
    connected: bool

    def summary(self) -> str:
        """Return one line: ``NAME: S sent, D dropped, P pending (connected|disconnected)``."""
        state = "connected" if self.connected else "disconnected"
        return (
            f"{self.name}: {self.sent} sent, {self.dropped} dropped, {self.pending} pending "
            f"({state})"
        )


class FixSink(Protocol):
    """What LiveOutputs needs of a sink."""

    @property
    def name(self) -> str:
        """Return the sink's name for tables and logs (e.g. its URL)."""
        ...

    def offer(self, estimates: pd.DataFrame) -> None:
        """Queue rows of an estimates table for sending; never waits for the sink."""
        ...

    def counts(self) -> SinkCounts:
        """Return the counters now."""
        ...

    def close(self, timeout_s: float) -> SinkCounts:
        """Return the final counters after sending what is pending for at most ``timeout_s``."""
        ...
