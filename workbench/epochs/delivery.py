"""What each gateway has delivered to a stream so far: the completion rule of a live stream.

A gateway's lines reach the host in the order its nodes wrote them, each stamped with the
time of the read that brought it in. Once a gateway has delivered a row read later than
every report of a frame (or SYNC epoch) so far, its own report of that frame, had there been
one, is in: the frame is complete for that gateway. A gateway whose anchors have all
reported the frame is complete for it as well. Which gateway carries which anchor is read
off the rows (the ``gateway`` and ``node`` columns of the RX table), and a gateway that
sends the sync node's TX SYNC lines is awaited for SYNC epochs the same way.

The rule assumes a gateway's read holds every line its nodes finished before the device
event of any line another gateway delivered earlier (serial latency shorter than the spread
of the host's reads); docs/recording.md, "Live".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from workbench.epochs.tables import Columns
from workbench.model.events import Frame


class Deliveries:
    """Per gateway seen: its latest row's host time, the anchors it carries, whether it sends
    the sync node's TX SYNCs. ``anchors`` are the stream's surveyed anchors (K)."""

    def __init__(self, anchors: tuple[str, ...]) -> None:
        self.anchors = anchors
        self.names: list[str] = []
        self.last_ns = np.empty(0, dtype=np.int64)
        self.carries = np.zeros((0, len(anchors)), dtype=bool)
        self.sends_tx = np.zeros(0, dtype=bool)
        self.unseen: set[str] = set()  # awaited gateways (expect) with no row yet

    def expect(self, gateways: Sequence[str]) -> None:
        """Await ``gateways`` (a recorder's ports) before they are seen: until one delivers
        its first row it may carry any anchor and send the TX SYNCs, so nothing is complete
        without a later row of it (the fixed waits still hand items out). Without this, the
        first items of a session, before the last port has opened, would be complete
        without its buffered lines."""
        new = [g for g in gateways if g not in self.names]
        self.names += new
        self.last_ns = np.append(self.last_ns, np.full(len(new), np.iinfo(np.int64).min))
        self.carries = np.vstack([self.carries, np.zeros((len(new), len(self.anchors)), bool)])
        self.sends_tx = np.append(self.sends_tx, np.zeros(len(new), dtype=bool))
        self.unseen |= set(new)

    def _index(self, table: Columns) -> np.ndarray:
        """Return each row's gateway index, adding the gateways not seen before."""
        codes, names = table.categories("gateway")
        idx = np.empty(len(names), dtype=np.int64)
        for i, name in enumerate(names):
            if name not in self.names:
                self.names.append(name)
                self.last_ns = np.append(self.last_ns, np.iinfo(np.int64).min)
                self.carries = np.vstack([self.carries, np.zeros(len(self.anchors), dtype=bool)])
                self.sends_tx = np.append(self.sends_tx, False)
            idx[i] = self.names.index(name)
        return idx[codes]

    def note(self, rx: pd.DataFrame | Columns, tx: pd.DataFrame | Columns,
             boot: pd.DataFrame | Columns | None, sync: str | None) -> None:
        """Take a window's rows (every table with a ``gateway`` column)."""
        for which, frame in enumerate((rx, tx, boot)):
            if frame is None or not len(frame) or "gateway" not in frame:
                continue
            table = Columns.of(frame)
            g = self._index(table)
            np.maximum.at(self.last_ns, g, table["t_ns"].astype(np.int64, copy=False))
            if self.unseen:
                self.unseen -= {self.names[i] for i in np.unique(g).tolist()}
            if which == 0:
                k = table.codes_of("node", self.anchors)
                self.carries[g[k >= 0], k[k >= 0]] = True
            elif which == 1 and sync is not None:
                is_sync = (table.codes_of("node", [sync]) == 0) & (
                    table.codes_of("frame", [Frame.SYNC.value]) == 0)
                self.sends_tx[g[is_sync]] = True

    def complete(self, heard: np.ndarray, last_ns: np.ndarray,
                 tx: np.ndarray | None = None) -> np.ndarray:
        """Return (n,) True where no gateway can still add to an item: per gateway, its
        anchors all heard it (``heard`` (n, K)), or (``tx`` (n,) given: a TX SYNC of it is
        in) it has delivered a row later than the item's latest (``last_ns`` (n,))."""
        ok = np.full(len(last_ns), bool(self.names))
        for g in range(len(self.names)):
            later = self.last_ns[g] > last_ns
            if self.names[g] in self.unseen:
                ok &= later
                continue
            if self.carries[g].any():
                ok &= later | heard[:, self.carries[g]].all(axis=1)
            if tx is not None and self.sends_tx[g]:
                ok &= later | tx
        return ok
