"""The SYNCs of one time base received so far, for the causal clock models run in windows.

A causal clock model maps a reception with the SYNCs before it only, so a stream can
feed it the SYNC table in consecutive row chunks (in table order: by sync-node TX time)
and map each window's receptions against what has arrived. :class:`Rows` is a growable
(n, ...) array (capacity doubles, so appending a chunk costs its own size); the
:class:`SyncBuffer` keeps the table's rows so far as one :class:`SyncTable` view.

A stream that writes no clock trace (:data:`KEEP_TRACE` False) lets go of the rows its
later receptions cannot need (:func:`horizon_start`): the Kalman clocks drop them outright,
the two-SYNC and LPS clocks fold them (:meth:`SyncBuffer.fold`), keeping each column's last
two SYNCs among them and the count of the others.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Protocol

import numpy as np
import pandas as pd

from workbench.clocks.base import ClockParams, SyncTable
from workbench.model.constants import TICK_S
from workbench.model.errors import MethodError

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


#: Kept before the row a window's earliest reception maps from, in a stream that lets the
#: older SYNC rows go: SYNC time (s) and rows (the fixed-lag smoother's margin, rts.py).
KEEP_BEHIND_S = 60.0
KEEP_ROWS = 16
#: SYNCs of each column a fold keeps however old: the two-SYNC skew reads the last two.
PIN_DEPTH = 2


def horizon_start(t_tx_ticks: np.ndarray, rows: np.ndarray) -> int:
    """Return how many of the first SYNC rows a stream without trace can let go: those more
    than :data:`KEEP_BEHIND_S` of SYNC time (and :data:`KEEP_ROWS` rows) before the first row
    the window's queries mapped from. ``t_tx_ticks`` (n,) the rows so far; ``rows`` (K,) per
    column the row its earliest query mapped from (-1 or n: none, needs none; later
    receptions are later)."""
    need = rows[(rows >= 0) & (rows < len(t_tx_ticks))]
    if not len(need):
        return 0
    first = int(need.min())
    m = int(np.searchsorted(t_tx_ticks, t_tx_ticks[first] - KEEP_BEHIND_S / TICK_S,
                            side="left"))
    return max(min(m, first - KEEP_ROWS), 0)


def too_old() -> MethodError:
    """Return the error of a reception that would map from a SYNC row let go."""
    return MethodError(f"a reception older than the {KEEP_BEHIND_S:g} s of SYNCs kept before "
                       "the last window's earliest one; receptions must come in time order")


def no_trace() -> MethodError:
    """Return the error of asking a stream that let SYNC rows go for its clock trace."""
    return MethodError("no clock trace: this stream kept only the SYNCs its receptions "
                       "needed (clocks.history.KEEP_TRACE was False)")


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

    @property
    def nbytes(self) -> int:
        """Return the bytes held (the rows so far and the room for more)."""
        return self._data.nbytes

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
    """The SYNC rows of one table so far: chunks appended in table order.

    After a :meth:`fold` the first rows are SYNCs older than the rest that some column still
    reads, and :attr:`unheld` (K,) counts per column the SYNCs it heard that are no longer in
    the rows: each column's heard rows are the last ones it heard.
    """

    def __init__(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray) -> None:
        self.anchors = anchors
        self.zeta_ticks = zeta_ticks
        self._t_tx = Rows(())
        self._rx = Rows((len(anchors),))
        self._t_ns = Rows((), np.int64)
        self.unheld = np.zeros(len(anchors), dtype=np.int64)

    def __len__(self) -> int:
        return len(self._t_tx)

    def append(self, chunk: SyncTable) -> None:
        """Append the next rows of the table."""
        self._t_tx.append(chunk.t_tx_ticks)
        self._rx.append(chunk.rx_ticks)
        self._t_ns.append(chunk.t_ns)

    @property
    def nbytes(self) -> int:
        """Return the bytes the rows hold (:attr:`Rows.nbytes`)."""
        return self._t_tx.nbytes + self._rx.nbytes + self._t_ns.nbytes

    def drop(self, m: int) -> None:
        """Let go of the first ``m`` rows so far."""
        for rows in (self._t_tx, self._rx, self._t_ns):
            rows.drop(m)

    def fold(self, m: int, extra: tuple[Rows, ...] = ()) -> int:
        """Let go of the first ``m`` rows but each column's last :data:`PIN_DEPTH` SYNCs
        among them, and return how many went. The rows kept become the first ones, NaN in
        the columns that heard later SYNCs; ``extra``: per-row arrays beside the table's,
        folded alike (their values in the columns set NaN are left: no column reads them).
        """
        rx = self._rx.view[:m]
        heard = ~np.isnan(rx)
        from_here = np.cumsum(heard[::-1], axis=0)[::-1]  # SYNCs heard from each row on
        pin = heard & (from_here <= PIN_DEPTH)
        keep = np.flatnonzero(pin.any(axis=1))
        gone = m - len(keep)
        if gone <= 0:
            return 0
        self.unheld += heard.sum(axis=0) - pin.sum(axis=0)
        own = [(self._t_tx, self._t_tx.view[keep]), (self._t_ns, self._t_ns.view[keep]),
               (self._rx, np.where(pin[keep], rx[keep], np.nan))]
        beside = [(rows, rows.view[keep]) for rows in extra]
        self.drop(gone)
        for rows, _ in beside:
            rows.drop(gone)
        for rows, values in own + beside:
            rows.view[: len(keep)] = values
        return gone

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray) -> None:
        """Take the columns appended to the table since (``anchors`` and ``zeta_ticks`` are
        every column's): not heard in the rows so far."""
        new = len(anchors) - len(self.anchors)
        self.anchors, self.zeta_ticks = anchors, zeta_ticks
        self._rx.widen(np.full((len(self), new), np.nan))
        self.unheld = np.append(self.unheld, np.zeros(new, dtype=np.int64))

    def count(self, k: int, rows: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, int]:
        """Return (j_all, row) of column ``k``'s queries: ``rows`` the rows the column heard,
        ``j`` (q,) the index among them of each query's last SYNC (-1: none). ``j_all`` is
        that index among every SYNC the column heard (the NOT_READY rule's count); ``row``
        the first row a fold must keep for the column's later queries, the SYNC it heard
        after the one its earliest query maps from (a fold keeps the two before; -1: none,
        the column's last two SYNCs are all it reads). MethodError for a query before the
        column's second SYNC kept, once some went (the SYNCs it needs may be gone)."""
        if not len(j):
            return j, -1
        unheld, first = int(self.unheld[k]), int(j.min())
        if unheld and first < 1:
            raise too_old()
        after = max(first, 1) + 1
        return j + unheld, int(rows[after]) if after < len(rows) else -1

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
