"""Epoch assembly: a log's RX/TX tables -> SYNC tables and one row per RANGE frame.

* The clock side (:mod:`workbench.epochs.syncs`): each anchor's timestamps unwrapped as
  one series and cut at reboots into clock columns, and the SYNC epochs of the sync node.
  A sync-node restart starts a new time base: frames after it form a separate
  :class:`Epochs`.
* RANGE reports group by tag and seq; the 8-bit seq repeats, so reports of one
  tag+seq further apart in host time than ``frame_gap_ms`` are different frames.
* zeta_k = d_k / c, the flight time sync node -> anchor k, from the survey.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import SyncTable
from workbench.epochs.params import EpochParams
from workbench.epochs.syncs import AnchorColumns, anchor_columns, sync_epochs, sync_table
from workbench.epochs.tables import codes_of, column_rows
from workbench.epochs.unwrap import group_starts, group_time_order
from workbench.model.errors import MethodError
from workbench.model.events import Frame
from workbench.model.survey import Survey

_RANGE, _SYNC = 0, 1  # codes of codes_of(rx["frame"], [RANGE, SYNC])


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


def _require_events(frames: np.ndarray) -> None:
    """Raise MethodError unless the RX table holds RANGE and SYNC receptions."""
    for code, frame in ((_RANGE, Frame.RANGE), (_SYNC, Frame.SYNC)):
        if not (frames == code).any():
            raise MethodError(
                f"the log has no RX {frame} events; forward-TDoA methods need the anchors' "
                "RX RANGE and RX SYNC lines (use tdoa-meas for logs of TDoA differences)"
            )


def _pick_sync_node(rx: pd.DataFrame, frames: np.ndarray, survey: Survey, wanted: str) -> str:
    """Return the sync node: ``wanted`` if set, else the surveyed one heard most."""
    is_sync = frames == _SYNC
    heard = _code_counts(rx["src"], is_sync)
    names = sorted(name for name, count in heard.items() if count)
    counts = [heard[n] for n in names]
    if wanted:
        if wanted not in survey.sync_nodes:
            raise MethodError(f"epochs.sync_node {wanted!r} is not a sync node of the survey")
        return wanted
    candidates = [(c, n) for n, c in zip(names, counts) if n in survey.sync_nodes]
    if not candidates:
        raise MethodError(
            f"no SYNC in the log comes from a surveyed sync node (SYNC sources: "
            f"{', '.join(names) or 'none'}; survey sync nodes: "
            f"{', '.join(survey.sync_nodes) or 'none'})"
        )
    return max(candidates)[1]


def _frame_key(tag_code: np.ndarray, seq: np.ndarray) -> np.ndarray:
    """Return one int64 per report, equal exactly when (tag, seq) are: a compact sort key."""
    tag64, seq64 = tag_code.astype(np.int64), seq.astype(np.int64)
    if not len(seq64):
        return seq64
    low, span = int(seq64.min()), int(seq64.max()) - int(seq64.min()) + 1
    if span < 1 << 32:
        return (tag64 + 1) * span + (seq64 - low)
    return np.unique(np.column_stack([tag64, seq64]), axis=0, return_inverse=True)[1].ravel()


def _first_per_cell(cell: np.ndarray, n_cells: int, order: np.ndarray) -> np.ndarray | None:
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


def _frames_of(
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


def _range_frames(
    rx: pd.DataFrame, is_range: np.ndarray, cols: AnchorColumns, params: EpochParams
) -> tuple[FrameTable, int]:
    """Return (frames, duplicate reports dropped) from the RX RANGE rows of anchors.

    A clock column's second report of one frame (by host time) is a duplicate. Reports
    are written into the table in row order: a log's rows are in time order, so the
    reads and writes run along memory.
    """
    rows = np.flatnonzero(is_range & (cols.of_row >= 0))
    src = rx["src"].astype("category")
    tag_code = src.cat.codes.to_numpy()[rows]
    seq = column_rows(rx, "seq", rows)
    t_ns = column_rows(rx, "t_ns", rows).astype(np.int64, copy=False)
    order, frame, firsts = _frames_of(tag_code, seq, t_ns, params.frame_gap_ms * 1e6)
    by_time = np.argsort(t_ns[firsts], kind="stable")
    rank = np.empty(len(firsts), dtype=np.int64)
    rank[by_time] = np.arange(len(firsts))
    c_count = len(cols.anchor)
    column = cols.of_row[rows]
    keep = _first_per_cell(frame * c_count + column, len(firsts) * c_count, order)
    if keep is not None:
        rows, frame, column = rows[keep], frame[keep], column[keep]
    cell = rank[frame] * c_count + column  # the frame's row in time order, the report's column
    rx_ticks = np.full(len(firsts) * c_count, np.nan)
    rxp = np.full(len(firsts) * c_count, np.nan)
    rx_ticks[cell] = cols.local[rows]
    rxp[cell] = rx["rxp_dbm"].to_numpy(dtype=float)[rows]
    first = firsts[by_time]
    table = FrameTable(
        t_ns[first],
        np.asarray(src.cat.categories, dtype=object)[tag_code[first]],
        seq[first].astype(np.int64),
        rx_ticks.reshape(len(firsts), c_count),
        rxp.reshape(len(firsts), c_count),
    )
    return table, len(order) - len(rows)


def _code_counts(column: pd.Series, rows: np.ndarray) -> dict[str, int]:
    """Return, per value of ``column``, how many of the boolean ``rows`` hold it."""
    cat = column if isinstance(column.dtype, pd.CategoricalDtype) else column.astype("category")
    names = np.asarray(cat.cat.categories, dtype=object)
    codes = cat.cat.codes.to_numpy()[rows]
    out: dict[str, int] = {}
    for name, count in zip(names, np.bincount(codes[codes >= 0], minlength=len(names))):
        out[str(name)] = out.get(str(name), 0) + int(count)
    return out


def _values(column: pd.Series, rows: np.ndarray) -> set[str]:
    """Return the distinct values of ``column`` at the boolean ``rows`` (via categorical codes)."""
    return {name for name, count in _code_counts(column, rows).items() if count}


def _present_anchors(rx: pd.DataFrame, frames: np.ndarray, survey: Survey) -> tuple[str, ...]:
    heard_by = _values(rx["node"], frames >= 0)
    anchors = tuple(a for a in survey.anchors if a in heard_by)
    if len(anchors) < survey.dimensions + 1:
        raise MethodError(
            f"only {len(anchors)} surveyed anchor(s) ({', '.join(anchors) or 'none'}) report RANGE "
            f"or SYNC receptions; a {survey.dimensions}-D fix needs {survey.dimensions + 1}"
        )
    return anchors


def _range_rows(rx: pd.DataFrame, frames: np.ndarray, tag: str | None) -> np.ndarray:
    is_range = frames == _RANGE
    if tag is not None:
        tags = _values(rx["src"], is_range)
        if tag not in tags:
            raise MethodError(
                f"tag {tag!r} sent no RANGE in the log; tags: {', '.join(sorted(tags))}"
            )
        is_range &= codes_of(rx["src"], [tag]) == 0
    return is_range


def nlos_mask(rx: pd.DataFrame, gap_db: float) -> np.ndarray:
    """Return (n,) True where a reception looks NLOS: rxp - fpp > gap_db (never when gap_db = 0)."""
    if gap_db <= 0:
        return np.zeros(len(rx), dtype=bool)
    gap = rx["rxp_dbm"].to_numpy(dtype=float) - rx["fpp_dbm"].to_numpy(dtype=float)
    with np.errstate(invalid="ignore"):
        return gap > gap_db


def assemble_epochs(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    params: EpochParams,
    tag: str | None = None,
    boot: pd.DataFrame | None = None,
    nlos_gap_db: float = 0.0,
) -> tuple[list[Epochs], dict[str, int]]:
    """Return (one Epochs per sync-node time base, counts); MethodError when events are missing.

    Receptions with rxp - fpp above ``nlos_gap_db`` (> 0) are unwrapped but not used.
    """
    frames = codes_of(rx["frame"], [Frame.RANGE.value, Frame.SYNC.value])
    _require_events(frames)
    sync = _pick_sync_node(rx, frames, survey, params.sync_node)
    anchors = _present_anchors(rx, frames, survey)
    cols = anchor_columns(rx, tx, boot, anchors, params)
    nlos = nlos_mask(rx, nlos_gap_db)
    is_sync_rx = (frames == _SYNC) & (codes_of(rx["src"], [sync]) == 0) & (cols.of_row >= 0)
    ep = sync_epochs(rx, tx, boot, sync, is_sync_rx, params)
    if not len(ep.ticks):
        raise MethodError(
            f"no SYNC of {sync} can be placed in its time base: the anchors' RX SYNC lines lack "
            "sync_tx_ts and the log has no TX SYNC lines of the sync node"
        )
    is_range = _range_rows(rx, frames, tag)
    table, dupes = _range_frames(rx, is_range & ~nlos, cols, params)
    col_m = survey.positions(list(anchors))[cols.anchor]
    sync_rows = np.flatnonzero(is_sync_rx & (ep.of_row >= 0) & ~nlos)
    seg_start = np.array([ep.t_ns[ep.segment == s].min() for s in np.unique(ep.segment)])
    frame_seg = np.maximum(np.searchsorted(seg_start, table.t_ns, side="right") - 1, 0)
    out = []
    for s in range(len(seg_start)):
        members = np.flatnonzero(ep.segment == s)
        members = members[np.argsort(ep.ticks[members], kind="stable")]
        syncs = sync_table(
            anchors, col_m, survey.positions([sync])[0], ep, members, cols, sync_rows
        )
        out.append(
            Epochs(
                anchors,
                cols.anchor,
                col_m,
                survey.dimensions,
                sync,
                syncs,
                table.rows(np.flatnonzero(frame_seg == s)),
            )
        )
    counts = {
        "range_reports": int(is_range.sum()),
        "range_reports_unsurveyed": int((is_range & (cols.node < 0)).sum()),
        "range_reports_duplicate": dupes,
        "range_reports_nlos": int((is_range & nlos & (cols.of_row >= 0)).sum()),
        "sync_receptions_nlos": int((is_sync_rx & nlos).sum()),
        "frames": len(table),
        "syncs": len(ep.ticks),
        "sync_receptions": int(is_sync_rx.sum()),
        "sync_receptions_unmatched": int((is_sync_rx & (ep.of_row < 0)).sum()),
        "clock_columns": len(cols.anchor),
        "sync_clock_segments": len(seg_start),
    }
    return out, counts
