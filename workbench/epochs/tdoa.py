"""Epoch assembly: a log's RX/TX tables -> SYNC tables and one row per RANGE frame.

* Every anchor's timestamps (all its RX and TX lines) are unwrapped as one series,
  so its SYNC and RANGE receptions share one time line. A reboot restarts a counter
  at an arbitrary value (:func:`workbench.epochs.unwrap.segment_starts`); each
  stretch of an anchor's clock between restarts is one *clock column*, so the clock
  models only ever see continuous clocks.
* The sync node's TX times come from its own TX SYNC lines and from the
  ``sync_tx_ts`` extra of the anchors' RX SYNC lines, unwrapped together. A SYNC is
  identified by its unwrapped sync-node TX time (an RX SYNC line without the extra
  is matched to the TX SYNC line of that seq nearest in host time). A sync-node
  restart starts a new time base: frames after it form a separate :class:`Epochs`.
* RANGE reports group by tag and seq; the 8-bit seq repeats, so reports of one
  tag+seq further apart in host time than ``frame_gap_ms`` are different frames.
* zeta_k = d_k / c, the flight time sync node -> anchor k, from the survey.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import SyncTable
from workbench.epochs.corrections import power_bias_ticks
from workbench.epochs.unwrap import (
    group_starts,
    group_time_order,
    segment_starts,
    unwrap_groups,
)
from workbench.model.constants import C_AIR_M_S, TICK_S
from workbench.model.errors import MethodError
from workbench.model.events import Frame
from workbench.model.survey import Survey
from workbench.pipelines.config import EpochParams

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


@dataclass(frozen=True)
class _Columns:
    """Per RX row: clock column (-1: not an anchor's), local ticks since the column's origin.

    ``local`` is float: the integer ticks plus any reception correction.
    """

    of_row: np.ndarray
    local: np.ndarray
    anchor: np.ndarray  # (C,) anchor index of each column
    node: np.ndarray  # per RX row: the index of its node among the anchors (-1: not one)


def codes_of(column: pd.Series, names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Return, per row, the index of the row's value in ``names`` (-1: not there / missing)."""
    cat = column if isinstance(column.dtype, pd.CategoricalDtype) else column.astype("category")
    lut = np.array([names.index(c) if c in names else -1 for c in cat.cat.categories] + [-1])
    return lut[cat.cat.codes.to_numpy()]


def _col(df: pd.DataFrame, name: str, rows: np.ndarray) -> np.ndarray:
    """Return column ``name`` at the ascending ``rows`` (the column itself, read-only, for all)."""
    values = df[name].to_numpy()
    return values if len(rows) == len(values) else values[rows]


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


def _boots(boot: pd.DataFrame | None, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Return (t_ns, node index) of the BOOT lines of ``names``."""
    if boot is None or not len(boot):
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    g = codes_of(boot["node"], names)
    return boot["t_ns"].to_numpy(np.int64)[g >= 0], g[g >= 0]


def _segments(
    ts: np.ndarray,
    t_ns: np.ndarray,
    group: np.ndarray,
    params: EpochParams,
    boots: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (order, unwrapped, column) of rows sorted by (group, host time).

    A column is one stretch of a clock between restarts.
    """
    order = group_time_order(t_ns, group)
    ts, t_ns, group = ts[order], t_ns[order], group[order]
    unwrapped = unwrap_groups(ts, t_ns, group)
    restart = segment_starts(unwrapped, t_ns, group, params.clock_jump_ms * 1e-3, *boots)
    return order, unwrapped, np.cumsum(group_starts(group) | restart) - 1


def _anchor_columns(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    boot: pd.DataFrame | None,
    anchors: tuple[str, ...],
    params: EpochParams,
) -> _Columns:
    """Return every RX row's clock column and local time (all RX and TX lines of each anchor)."""
    k_rx, k_tx = codes_of(rx["node"], anchors), codes_of(tx["node"], anchors)
    rx_rows = np.flatnonzero((k_rx >= 0) & (rx["ts"].to_numpy() >= 0))
    tx_rows = np.flatnonzero((k_tx >= 0) & (tx["ts"].to_numpy() >= 0))
    ts = np.concatenate([_col(rx, "ts", rx_rows), _col(tx, "ts", tx_rows)])
    t_ns = np.concatenate([_col(rx, "t_ns", rx_rows), _col(tx, "t_ns", tx_rows)])
    ts, t_ns = ts.astype(np.int64, copy=False), t_ns.astype(np.int64, copy=False)
    group = np.concatenate([k_rx[rx_rows], k_tx[tx_rows]])
    order, unwrapped, column = _segments(ts, t_ns, group, params, _boots(boot, anchors))
    starts = np.flatnonzero(group_starts(column))
    origin = np.minimum.reduceat(unwrapped, starts) if len(starts) else np.empty(0, np.int64)
    # a column's rows are one run of the sorted order: its origin repeats over the run
    since_origin = unwrapped - np.repeat(origin, np.diff(np.append(starts, len(column))))
    of_row = np.full(len(rx), -1, dtype=np.int64)
    local = np.full(len(rx), -1.0)
    from_rx = order < len(rx_rows)
    target = rx_rows[order[from_rx]]
    of_row[target] = column[from_rx]
    local[target] = since_origin[from_rx].astype(float)
    if params.power_bias_correction:
        rxp = rx["rxp_dbm"].to_numpy(dtype=float)
        if len(rx_rows) == len(rx):  # every row: no gather and scatter
            local += power_bias_ticks(rxp)
        else:
            local[rx_rows] += power_bias_ticks(rxp[rx_rows])
    return _Columns(of_row, local, group[order][starts], k_rx)


@dataclass(frozen=True)
class _SyncEpochs:
    """SYNC epochs of the sync node: unwrapped TX ticks, clock segment, host time; per RX row."""

    ticks: np.ndarray
    segment: np.ndarray
    t_ns: np.ndarray
    of_row: np.ndarray


def _sync_epochs(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    boot: pd.DataFrame | None,
    sync: str,
    is_sync_rx: np.ndarray,
    params: EpochParams,
) -> _SyncEpochs:
    """Return the SYNC epochs and the epoch of each RX row (-1: none)."""
    is_tx = (codes_of(tx["node"], [sync]) == 0) & (codes_of(tx["frame"], [Frame.SYNC.value]) == 0)
    tx_rows = np.flatnonzero(is_tx & (tx["ts"].to_numpy() >= 0))
    extra = rx["sync_tx_ts"].to_numpy()
    with_extra = np.flatnonzero(is_sync_rx & (extra >= 0))
    ts = np.concatenate([_col(tx, "ts", tx_rows), extra[with_extra]]).astype(np.int64)
    t_ns = np.concatenate([_col(tx, "t_ns", tx_rows), _col(rx, "t_ns", with_extra)]).astype(
        np.int64
    )
    order, unwrapped, segment = _segments(
        ts, t_ns, np.zeros(len(ts), dtype=np.int64), params, _boots(boot, (sync,))
    )
    keys, inverse = _unique_pairs(segment, unwrapped)
    epoch_t_ns = np.full(len(keys), np.iinfo(np.int64).max)
    np.minimum.at(epoch_t_ns, inverse, t_ns[order])
    of_source = np.empty(len(ts), dtype=np.int64)
    of_source[order] = inverse
    of_row = np.full(len(rx), -1, dtype=np.int64)
    of_row[with_extra] = of_source[len(tx_rows) :]
    missing = np.flatnonzero(is_sync_rx & (extra < 0))
    if len(missing) and len(tx_rows):
        of_row[missing] = _match_by_seq(rx, tx, missing, tx_rows, of_source[: len(tx_rows)], params)
    return _SyncEpochs(keys[:, 1], keys[:, 0], epoch_t_ns, of_row)


def _unique_pairs(major: np.ndarray, minor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (keys (m, 2), inverse (n,)): np.unique of the rows (major, minor), axis=0.

    The distinct pairs in lexicographic order and, per row, the index of its pair.
    """
    order = np.lexsort((minor, major))
    ma, mi = major[order], minor[order]
    new = np.ones(len(order), dtype=bool)
    new[1:] = (ma[1:] != ma[:-1]) | (mi[1:] != mi[:-1])
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return np.column_stack([ma[new], mi[new]]).astype(np.int64), inverse


def _match_by_seq(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    rows: np.ndarray,
    tx_rows: np.ndarray,
    tx_epoch: np.ndarray,
    params: EpochParams,
) -> np.ndarray:
    """Return the epoch of RX SYNC ``rows`` lacking sync_tx_ts: nearest TX SYNC of that seq."""
    left = pd.DataFrame(
        {
            "t_ns": _col(rx, "t_ns", rows).astype(np.int64),
            "seq": _col(rx, "seq", rows).astype(np.int64),
            "i": np.arange(len(rows)),
        }
    ).sort_values("t_ns")
    right = pd.DataFrame(
        {
            "t_ns": _col(tx, "t_ns", tx_rows).astype(np.int64),
            "seq": _col(tx, "seq", tx_rows).astype(np.int64),
            "epoch": tx_epoch,
        }
    ).sort_values("t_ns")
    merged = pd.merge_asof(
        left,
        right,
        on="t_ns",
        by="seq",
        direction="nearest",
        tolerance=int(params.frame_gap_ms * 1e6),
    )
    out = np.full(len(rows), -1, dtype=np.int64)
    found = merged["epoch"].notna().to_numpy()
    out[merged["i"].to_numpy()[found]] = merged["epoch"].to_numpy()[found].astype(np.int64)
    return out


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
    rx: pd.DataFrame, is_range: np.ndarray, cols: _Columns, params: EpochParams
) -> tuple[FrameTable, int]:
    """Return (frames, duplicate reports dropped) from the RX RANGE rows of anchors.

    A clock column's second report of one frame (by host time) is a duplicate. Reports
    are written into the table in row order: a log's rows are in time order, so the
    reads and writes run along memory.
    """
    rows = np.flatnonzero(is_range & (cols.of_row >= 0))
    src = rx["src"].astype("category")
    tag_code = src.cat.codes.to_numpy()[rows]
    seq, t_ns = _col(rx, "seq", rows), _col(rx, "t_ns", rows).astype(np.int64, copy=False)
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


def _sync_table(
    names: tuple[str, ...],
    anchors_m: np.ndarray,
    sync_m: np.ndarray,
    ep: _SyncEpochs,
    members: np.ndarray,
    cols: _Columns,
    rows: np.ndarray,
) -> SyncTable:
    """Return the SYNC table of the epochs ``members`` (one sync segment), every clock column."""
    pos = np.full(len(ep.ticks), -1, dtype=np.int64)
    pos[members] = np.arange(len(members))
    rx_ticks = np.full((len(members), len(cols.anchor)), np.nan)
    hit = rows[pos[ep.of_row[rows]] >= 0]
    rx_ticks[pos[ep.of_row[hit]], cols.of_row[hit]] = cols.local[hit]
    dist_m = np.linalg.norm(anchors_m - sync_m, axis=1)
    ticks = ep.ticks[members]
    return SyncTable(
        anchors=tuple(names[i] for i in cols.anchor),
        t_tx_ticks=(ticks - ticks[0]).astype(float),
        rx_ticks=rx_ticks,
        zeta_ticks=dist_m / C_AIR_M_S / TICK_S,
        t_ns=ep.t_ns[members],
    )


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
    cols = _anchor_columns(rx, tx, boot, anchors, params)
    nlos = nlos_mask(rx, nlos_gap_db)
    is_sync_rx = (frames == _SYNC) & (codes_of(rx["src"], [sync]) == 0) & (cols.of_row >= 0)
    ep = _sync_epochs(rx, tx, boot, sync, is_sync_rx, params)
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
        syncs = _sync_table(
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
