"""What epoch assembly (:mod:`workbench.epochs.assembly`) hands the clock models and solvers:
one row per RANGE frame (:class:`FrameTable`) and per time base (:class:`Epochs`), and the
grouping of RANGE reports into frames.

RANGE reports group by tag and seq; the 8-bit seq repeats, so reports of one tag+seq
further apart in host time than ``frame_gap_ms`` are different frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import SyncTable
from workbench.epochs.tables import Columns
from workbench.epochs.unwrap import group_starts, group_time_order


@dataclass(frozen=True)
class FrameTable:
    """RANGE frames, one row each, time-ordered.

    t_ns (n,) host time of the frame's first report; tag (n,) str; seq (n,) int;
    rx_ticks (n, C) local RX time per clock column (ticks since the column's origin,
    NaN: not heard); rxp_dbm (n, C) received power (NaN: not heard or not reported).
    """

    t_ns: np.ndarray
    tag: np.ndarray
    seq: np.ndarray
    rx_ticks: np.ndarray
    rxp_dbm: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    def rows(self, idx: np.ndarray) -> FrameTable:
        """Return the frames ``idx``."""
        return FrameTable(
            self.t_ns[idx], self.tag[idx], self.seq[idx], self.rx_ticks[idx], self.rxp_dbm[idx]
        )

    @classmethod
    def concat(cls, parts: list[FrameTable], c_count: int) -> FrameTable:
        """Return consecutive frame tables as one, ``c_count`` clock columns wide (a part
        with fewer columns was cut before the later ones appeared: NaN there)."""
        if not parts:
            none = np.empty(0, dtype=np.int64)
            return cls(none, np.empty(0, dtype=object), none, np.empty((0, c_count)),
                       np.empty((0, c_count)))
        return cls(
            np.concatenate([p.t_ns for p in parts]).astype(np.int64),
            np.concatenate([p.tag for p in parts]),
            np.concatenate([p.seq for p in parts]).astype(np.int64),
            widen_columns([p.rx_ticks for p in parts], c_count),
            widen_columns([p.rxp_dbm for p in parts], c_count),
        )


def widen_columns(parts: list[np.ndarray], c_count: int) -> np.ndarray:
    """Return the (n_i, c_i) arrays stacked as one (sum n_i, c_count), NaN where c_i ended."""
    out = np.full((sum(len(a) for a in parts), c_count), np.nan)
    at = 0
    for a in parts:
        out[at : at + len(a), : a.shape[1]] = a
        at += len(a)
    return out


@dataclass(frozen=True)
class Epochs:
    """The frames of one sync-node time base and its SYNC table, per clock column.

    anchors: the surveyed anchors present (K); column_anchor (C,) the anchor of each
    clock column; anchors_m (C, 3) each column's position.
    """

    anchors: tuple[str, ...]
    column_anchor: np.ndarray
    anchors_m: np.ndarray
    dims: int
    sync_node: str
    syncs: SyncTable
    frames: FrameTable


def _frame_key(tag_code: np.ndarray, seq: np.ndarray) -> np.ndarray:
    """Return one int64 per report, equal exactly when (tag, seq) are: a compact sort key."""
    tag64, seq64 = tag_code.astype(np.int64), seq.astype(np.int64)
    if not len(seq64):
        return seq64
    low, span = int(seq64.min()), int(seq64.max()) - int(seq64.min()) + 1
    if span < 1 << 32:
        return (tag64 + 1) * span + (seq64 - low)
    return np.unique(np.column_stack([tag64, seq64]), axis=0, return_inverse=True)[1].ravel()


def first_per_cell(cell: np.ndarray, n_cells: int, order: np.ndarray) -> np.ndarray | None:
    """Return the entries to keep, ascending: of each cell the one first in ``order``.

    None when every cell holds at most one entry (nothing to drop).
    """
    counts = np.bincount(cell, minlength=n_cells)
    if not len(cell) or counts.max() <= 1:
        return None
    position = np.empty(len(order), dtype=np.int64)
    position[order] = np.arange(len(order))
    repeated = np.flatnonzero(counts[cell] > 1)
    repeated = repeated[np.lexsort((position[repeated], cell[repeated]))]
    keep = counts[cell] == 1
    keep[repeated[group_starts(cell[repeated])]] = True
    return np.flatnonzero(keep)


def frames_of(
    tag_code: np.ndarray, seq: np.ndarray, t_ns: np.ndarray, gap_ns: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (order, frame, firsts) of RANGE reports (n,).

    ``order``: the reports by (tag, seq, host time); ``frame`` (n,): each report's frame
    number in that order (a new tag+seq, or a gap over ``gap_ns``, starts one);
    ``firsts``: each frame's first report.
    """
    key = _frame_key(tag_code, seq)
    order = group_time_order(t_ns, key)
    new = group_starts(key[order])
    new[1:] |= np.diff(t_ns[order]) > gap_ns
    frame = np.empty(len(order), dtype=np.int64)
    frame[order] = np.cumsum(new) - 1
    return order, frame, order[np.flatnonzero(new)]


def nlos_mask(rx: pd.DataFrame | Columns, gap_db: float) -> np.ndarray:
    """Return (n,) True where a reception looks NLOS: rxp - fpp > gap_db (never when gap_db = 0)."""
    if gap_db <= 0:
        return np.zeros(len(rx), dtype=bool)
    cols = Columns.of(rx)
    gap = cols.floats("rxp_dbm") - cols.floats("fpp_dbm")
    with np.errstate(invalid="ignore"):
        return gap > gap_db


