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

import numpy as np
import pandas as pd

from workbench.epochs.tables import codes_of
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

    def _index(self, column: pd.Series) -> np.ndarray:
        """Return each row's gateway index, adding the gateways not seen before."""
        if isinstance(column.dtype, pd.CategoricalDtype):  # the log's tables: no hashing
            codes = column.cat.codes.to_numpy()
            names = [str(n) for n in column.cat.categories]
        else:
            codes, uniques = pd.factorize(column.to_numpy())
            names = [str(n) for n in uniques]
        idx = np.empty(len(names), dtype=np.int64)
        for i, name in enumerate(names):
            if name not in self.names:
                self.names.append(name)
                self.last_ns = np.append(self.last_ns, np.iinfo(np.int64).min)
                self.carries = np.vstack([self.carries, np.zeros(len(self.anchors), dtype=bool)])
                self.sends_tx = np.append(self.sends_tx, False)
            idx[i] = self.names.index(name)
        return idx[codes]

    def note(self, rx: pd.DataFrame, tx: pd.DataFrame, boot: pd.DataFrame | None,
             sync: str | None) -> None:
        """Take a window's rows (every table with a ``gateway`` column)."""
        for table in (rx, tx, boot):
            if table is None or not len(table) or "gateway" not in table:
                continue
            g = self._index(table["gateway"])
            np.maximum.at(self.last_ns, g, table["t_ns"].to_numpy(np.int64))
            if table is rx:
                k = codes_of(rx["node"], self.anchors)
                self.carries[g[k >= 0], k[k >= 0]] = True
            elif table is tx and sync is not None:
                is_sync = (codes_of(tx["node"], [sync]) == 0) & (
                    codes_of(tx["frame"], [Frame.SYNC.value]) == 0)
                self.sends_tx[g[is_sync]] = True

    def complete(self, heard: np.ndarray, last_ns: np.ndarray,
                 tx: np.ndarray | None = None) -> np.ndarray:
        """Return (n,) True where no gateway can still add to an item: per gateway, its
        anchors all heard it (``heard`` (n, K)), or (``tx`` (n,) given: a TX SYNC of it is
        in) it has delivered a row later than the item's latest (``last_ns`` (n,))."""
        ok = np.full(len(last_ns), bool(self.names))
        for g in range(len(self.names)):
            later = self.last_ns[g] > last_ns
            if self.carries[g].any():
                ok &= later | heard[:, self.carries[g]].all(axis=1)
            if tx is not None and self.sends_tx[g]:
                ok &= later | tx
        return ok
