"""The clock side of epoch assembly: anchor clock columns, SYNC epochs and SYNC tables.

* Every anchor's timestamps (RX and TX lines) are unwrapped as one series and cut where a
  reboot restarts the counter; each stretch is one clock column (:class:`AnchorColumns`).
* The sync node's TX times come from its TX SYNC lines and the anchors' ``sync_tx_ts``
  extra, unwrapped together; an RX SYNC line without the extra is matched to the TX SYNC of
  that seq nearest in host time (:func:`sync_epochs`).
* :func:`sync_table` gives the clock models one SYNC table per sync-node segment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import SyncTable
from workbench.epochs.corrections import power_bias_ticks
from workbench.epochs.params import EpochParams
from workbench.epochs.tables import codes_of, column_rows
from workbench.epochs.unwrap import (
    group_starts,
    group_time_order,
    segment_starts,
    unwrap_groups,
)
from workbench.model.constants import C_AIR_M_S, TICK_S
from workbench.model.events import Frame


@dataclass(frozen=True)
class AnchorColumns:
    """Per RX row: clock column (-1: not an anchor's), local ticks since the column's origin.

    ``local`` is float: the integer ticks plus any reception correction.
    """

    of_row: np.ndarray
    local: np.ndarray
    anchor: np.ndarray  # (C,) anchor index of each column
    node: np.ndarray  # per RX row: the index of its node among the anchors (-1: not one)


def boots(boot: pd.DataFrame | None, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Return (t_ns, node index) of the BOOT lines of ``names``."""
    if boot is None or not len(boot):
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    g = codes_of(boot["node"], names)
    return boot["t_ns"].to_numpy(np.int64)[g >= 0], g[g >= 0]


def segments(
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


def anchor_columns(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    boot: pd.DataFrame | None,
    anchors: tuple[str, ...],
    params: EpochParams,
) -> AnchorColumns:
    """Return every RX row's clock column and local time (all RX and TX lines of each anchor)."""
    k_rx, k_tx = codes_of(rx["node"], anchors), codes_of(tx["node"], anchors)
    rx_rows = np.flatnonzero((k_rx >= 0) & (rx["ts"].to_numpy() >= 0))
    tx_rows = np.flatnonzero((k_tx >= 0) & (tx["ts"].to_numpy() >= 0))
    ts = np.concatenate([column_rows(rx, "ts", rx_rows), column_rows(tx, "ts", tx_rows)])
    t_ns = np.concatenate([column_rows(rx, "t_ns", rx_rows), column_rows(tx, "t_ns", tx_rows)])
    ts, t_ns = ts.astype(np.int64, copy=False), t_ns.astype(np.int64, copy=False)
    group = np.concatenate([k_rx[rx_rows], k_tx[tx_rows]])
    order, unwrapped, column = segments(ts, t_ns, group, params, boots(boot, anchors))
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
    return AnchorColumns(of_row, local, group[order][starts], k_rx)


@dataclass(frozen=True)
class SyncEpochs:
    """SYNC epochs of the sync node: unwrapped TX ticks, clock segment, host time; per RX row."""

    ticks: np.ndarray
    segment: np.ndarray
    t_ns: np.ndarray
    of_row: np.ndarray


def sync_epochs(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    boot: pd.DataFrame | None,
    sync: str,
    is_sync_rx: np.ndarray,
    params: EpochParams,
) -> SyncEpochs:
    """Return the SYNC epochs and the epoch of each RX row (-1: none)."""
    is_tx = (codes_of(tx["node"], [sync]) == 0) & (codes_of(tx["frame"], [Frame.SYNC.value]) == 0)
    tx_rows = np.flatnonzero(is_tx & (tx["ts"].to_numpy() >= 0))
    extra = rx["sync_tx_ts"].to_numpy()
    with_extra = np.flatnonzero(is_sync_rx & (extra >= 0))
    ts = np.concatenate([column_rows(tx, "ts", tx_rows), extra[with_extra]]).astype(np.int64)
    t_ns = np.concatenate(
        [column_rows(tx, "t_ns", tx_rows), column_rows(rx, "t_ns", with_extra)]
    ).astype(np.int64)
    order, unwrapped, segment = segments(
        ts, t_ns, np.zeros(len(ts), dtype=np.int64), params, boots(boot, (sync,))
    )
    keys, inverse = unique_pairs(segment, unwrapped)
    epoch_t_ns = np.full(len(keys), np.iinfo(np.int64).max)
    np.minimum.at(epoch_t_ns, inverse, t_ns[order])
    of_source = np.empty(len(ts), dtype=np.int64)
    of_source[order] = inverse
    of_row = np.full(len(rx), -1, dtype=np.int64)
    of_row[with_extra] = of_source[len(tx_rows) :]
    missing = np.flatnonzero(is_sync_rx & (extra < 0))
    if len(missing) and len(tx_rows):
        of_row[missing] = match_by_seq(rx, tx, missing, tx_rows, of_source[: len(tx_rows)], params)
    return SyncEpochs(keys[:, 1], keys[:, 0], epoch_t_ns, of_row)


def unique_pairs(major: np.ndarray, minor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def match_by_seq(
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
            "t_ns": column_rows(rx, "t_ns", rows).astype(np.int64),
            "seq": column_rows(rx, "seq", rows).astype(np.int64),
            "i": np.arange(len(rows)),
        }
    ).sort_values("t_ns")
    right = pd.DataFrame(
        {
            "t_ns": column_rows(tx, "t_ns", tx_rows).astype(np.int64),
            "seq": column_rows(tx, "seq", tx_rows).astype(np.int64),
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


def sync_table(
    names: tuple[str, ...],
    anchors_m: np.ndarray,
    sync_m: np.ndarray,
    ep: SyncEpochs,
    members: np.ndarray,
    cols: AnchorColumns,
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
