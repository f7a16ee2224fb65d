"""The SYNCs of one time base received so far, for the causal clock models run in windows.

A causal clock model maps a reception with the SYNCs before it only, so a stream can
feed it the SYNC table in consecutive row chunks (in table order: by sync-node TX time)
and map each window's receptions against what has arrived. :class:`Rows` is a growable
(n, ...) array (capacity doubles, so appending a chunk costs its own size); the
:class:`SyncBuffer` keeps the table's rows so far as one :class:`SyncTable` view.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Protocol

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockParams, SyncTable

#: Whether the clock streams opened now keep every SYNC's history for their clock trace
#: (``ClockStream.trace``); a replay that writes no trace sets it False, and the Kalman
#: streams then keep only the SYNCs later receptions can need (kf.KfStream).
KEEP_TRACE: ContextVar[bool] = ContextVar("KEEP_TRACE", default=True)


@contextmanager
def traceless() -> Iterator[None]:
    """Open the clock streams of this block, on this thread, without their clock trace
    (:data:`KEEP_TRACE` False): a streamed or live replay, which writes none."""
    token = KEEP_TRACE.set(False)
    try:
        yield
    finally:
        KEEP_TRACE.reset(token)


class Rows:
    """A growable array of rows of shape ``tail`` and ``dtype``; :attr:`view` the rows so far
    (after the first ones :meth:`drop` let go)."""

    def __init__(self, tail: tuple[int, ...], dtype: type | np.dtype = float) -> None:
        self._data = np.empty((16, *tail), dtype=dtype)
        self._lo = self._n = 0

    def __len__(self) -> int:
        return self._n - self._lo

    def append(self, rows: np.ndarray) -> None:
        """Append ``rows`` (m, *tail)."""
        need = self._n + len(rows)
        if need > len(self._data):  # move the rows kept to a new array twice their size
            live = len(self)
            grown = np.empty((max(live + len(rows), 2 * live, 16), *self._data.shape[1:]),
                             dtype=self._data.dtype)
            grown[:live] = self.view
            self._data, self._lo, self._n = grown, 0, live
            need = live + len(rows)
        self._data[self._n : need] = rows
        self._n = need

    def drop(self, m: int) -> None:
        """Let go of the first ``m`` rows (their memory is reused at the next growth)."""
        self._lo = min(self._lo + m, self._n)

    @property
    def view(self) -> np.ndarray:
        """Return the rows so far (a view: valid until the next append)."""
        return self._data[self._lo : self._n]

    def widen(self, columns: np.ndarray) -> None:
        """Append columns along the first axis of the tail: ``columns`` (n, m, ...) holds
        their values for the rows so far (a clock column that appeared later)."""
        tail, live = self._data.shape[1:], len(self)
        grown = np.empty((len(self._data), tail[0] + columns.shape[1], *tail[1:]),
                         dtype=self._data.dtype)
        grown[:live, : tail[0]] = self.view
        grown[:live, tail[0] :] = columns
        self._data, self._lo, self._n = grown, 0, live


def sync_rows(syncs: SyncTable, lo: int, hi: int) -> SyncTable:
    """Return the rows ``lo:hi`` of ``syncs`` (``t_tx_ticks`` keeps the table's origin)."""
    return SyncTable(
        syncs.anchors,
        syncs.t_tx_ticks[lo:hi],
        syncs.rx_ticks[lo:hi],
        syncs.zeta_ticks,
        syncs.t_ns[lo:hi],
    )


class SyncBuffer:
    """The SYNC rows of one table so far: chunks appended in table order."""

    def __init__(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray) -> None:
        self.anchors = anchors
        self.zeta_ticks = zeta_ticks
        self._t_tx = Rows(())
        self._rx = Rows((len(anchors),))
        self._t_ns = Rows((), np.int64)

    def __len__(self) -> int:
        return len(self._t_tx)

    def append(self, chunk: SyncTable) -> None:
        """Append the next rows of the table."""
        self._t_tx.append(chunk.t_tx_ticks)
        self._rx.append(chunk.rx_ticks)
        self._t_ns.append(chunk.t_ns)

    def drop(self, m: int) -> None:
        """Let go of the first ``m`` rows so far."""
        for rows in (self._t_tx, self._rx, self._t_ns):
            rows.drop(m)

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray) -> None:
        """Take the columns appended to the table since (``anchors`` and ``zeta_ticks`` are
        every column's): not heard in the rows so far."""
        new = len(anchors) - len(self.anchors)
        self.anchors, self.zeta_ticks = anchors, zeta_ticks
        self._rx.widen(np.full((len(self), new), np.nan))

    @property
    def table(self) -> SyncTable:
        """Return the rows so far as a SyncTable (views: valid until the next append)."""
        return SyncTable(
            self.anchors, self._t_tx.view, self._rx.view, self.zeta_ticks, self._t_ns.view
        )


class ClockStream(Protocol):
    """A causal clock model fed in windows: SYNC rows in, receptions mapped against them.

    ``advance`` takes the next rows of the SYNC table; ``estimate`` maps receptions
    ``query_ticks`` (n, K) against every SYNC so far (a causal model reads only the ones
    before each reception, so the later rows change nothing); ``trace`` is the clock
    trace of every SYNC so far. Fed the whole table at once, a stream is the model's
    whole-log function. ``widen`` takes clock columns appended to the table (an anchor
    that restarted): ``anchors`` and ``zeta_ticks`` of every column, ``cols`` the Kalman
    clock's parameters of every column (None for the other models).
    """

    def advance(self, chunk: SyncTable) -> None: ...

    def estimate(self, query_ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def trace(self) -> pd.DataFrame: ...

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
              cols: tuple[ClockParams, ...] | None) -> None: ...
