"""A recorded log's raw chunks parsed as the recorder's writer does, and fed to a live
feed window by window."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from workbench.gateway.ingest import Batch, GatewayIngest
from workbench.logformat.reader import iter_raw
from workbench.replay.live import LiveFeed


def raw_batches(log: Path, seconds: float) -> Iterator[Batch]:
    """Yield the parsed batch of each raw chunk of the first ``seconds`` of ``log``."""
    ingests: dict[str, GatewayIngest] = {}
    t0 = None
    for chunk in iter_raw(log):
        t0 = chunk.t_ns if t0 is None else t0
        if chunk.t_ns - t0 > seconds * 1e9:
            return
        ing = ingests.setdefault(chunk.gateway, GatewayIngest(chunk.gateway, chunk.gateway))
        yield ing.feed(chunk.t_ns, chunk.data)


def feed_windows(log: Path, feed: LiveFeed, seconds: float) -> Iterator[tuple[Any, int]]:
    """Yield the feed's (tables, end) after each raw chunk of the first ``seconds``."""
    for batch in raw_batches(log, seconds):
        feed.put(batch)
        yield feed.window()
