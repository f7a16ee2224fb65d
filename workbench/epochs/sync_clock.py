"""Where each SYNC source row sits in the sync node's time bases: :class:`SyncPlacement`.

A SYNC's sources are the sync node's TX SYNC line and each anchor's ``sync_tx_ts`` (the
raw TX time its RX SYNC line carries). The sync node's clock is unwrapped over them, a
restart (a step back, a jump, a BOOT line after its first TX SYNC) starting a new time base
(segment); the state is carried across the windows of a stream
(:class:`workbench.epochs.assembly.EpochStream`).
"""

from __future__ import annotations

import numpy as np

from workbench.epochs.params import EpochParams
from workbench.epochs.unwrap import CarriedClocks

#: A SYNC source row with the TX time of one up to this much host time before it is that
#: SYNC again (a late delivery), not a step of the sync node's clock: 8 s, under half the
#: 17.6 s wrap of the 40-bit counter.
_REPEAT_NS = 8_000_000_000


class SyncPlacement:
    """The sync node's clock over a stream's SYNC source rows: :meth:`place` returns each
    row's (segment, tick); ``tx_first`` is the host time of the sync node's first TX SYNC
    (set by the caller), which :meth:`reboots` needs."""

    def __init__(self, params: EpochParams) -> None:
        self.params = params
        self.clock = CarriedClocks(1)
        self.tx_first: int | None = None
        #: (raw TX time, host time of its first row, segment, tick) of the last _REPEAT_NS
        self.seen = np.empty((0, 4), dtype=np.int64)  # rows sorted by raw TX time
        self.segment = -1

    def place(self, ts: np.ndarray, t_ns: np.ndarray,
              boots: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
        """Return (segment, tick) of each SYNC source row (raw sync-node TX time ``ts``).

        The sync node's clock runs over the first row of each TX time only: every other row
        of it (the TX SYNC line, each anchor's ``sync_tx_ts``) is the same SYNC and gets the
        first one's place. A row a gateway delivers late (its read stalled) would otherwise
        step the series back in device time and read as a restart. A row is a repeat of one
        up to ``_REPEAT_NS`` of host time before it (under half a wrap, so a TX time cannot
        recur within it).
        """
        n = len(ts)
        seg, tick = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        if not n and not boots and not self.clock.boots:
            return seg, tick  # most live windows: no SYNC, and no state to carry on
        by_time = np.argsort(t_ns, kind="stable")
        uniq, first, inverse = np.unique(ts[by_time], return_index=True, return_inverse=True)
        first_row = by_time[first]
        seen = self.seen
        at = np.minimum(np.searchsorted(seen[:, 0], uniq), max(len(seen) - 1, 0))
        known = (seen[at, 0] == uniq) & (t_ns[first_row] - seen[at, 1] <= _REPEAT_NS) \
            if len(seen) else np.zeros(len(uniq), dtype=bool)
        new_rows = first_row[~known]
        new_rows.sort()  # in the window's row order, as the rows came
        order, unw, stretch, continues = self.clock.run(
            ts[new_rows], t_ns[new_rows], np.zeros(len(new_rows), dtype=np.int64), self.params,
            boots)
        segment = np.empty(len(order), dtype=np.int64)
        if len(order):
            segment[:] = self.segment + stretch + (0 if continues[0] else 1)
            self.segment = int(segment[-1])
        u_seg = seen[at, 2].copy() if len(seen) else np.empty(len(uniq), dtype=np.int64)
        u_tick = seen[at, 3].copy() if len(seen) else np.empty(len(uniq), dtype=np.int64)
        placed_seg = np.empty(len(new_rows), dtype=np.int64)
        placed_tick = np.empty(len(new_rows), dtype=np.int64)
        placed_seg[order], placed_tick[order] = segment, unw
        pos = np.searchsorted(uniq, ts[new_rows])
        u_seg[pos], u_tick[pos] = placed_seg, placed_tick
        seg[by_time], tick[by_time] = u_seg[inverse], u_tick[inverse]
        fresh = np.column_stack([uniq, t_ns[first_row], u_seg, u_tick])[~known]
        both = np.concatenate([seen, fresh])
        if len(t_ns):
            both = both[both[:, 1] >= int(t_ns.max()) - _REPEAT_NS]
        self.seen = both[np.argsort(both[:, 0], kind="stable")]
        return seg, tick

    def reboots(self, boots: list[tuple[int, int]]) -> list[tuple[int, int]]:
        """Return the sync node's BOOT lines that restart its clock: those after its first
        TX SYNC. The others are its power-up, which precedes every SYNC of its clock, even
        the receptions that other gateways' host times place before the BOOT line (a port
        read earlier than the sync node's own delivers those rows earlier)."""
        first = self.tx_first
        return [b for b in boots if first is not None and b[0] > first]
