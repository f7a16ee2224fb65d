"""Epoch assembly fed consecutive host-time windows of a log: :class:`EpochStream`.

The same assembly as :func:`workbench.epochs.tdoa.assemble_epochs`, for a stream that
is never held whole (an hour-long log read chunk by chunk, or lines as a recorder
receives them). Each window's RX/TX/BOOT rows go through the same vectorised steps, with
the state they need carried to the next window:

* **Clocks.** Per anchor and for the sync node: the last raw timestamp, its host time
  and unwrapped value, the current clock column and its origin, and BOOT lines whose
  first row after them has not arrived yet. Prepending each node's last row to the
  window's rows gives the whole-log unwrap and restart decisions exactly.
* **Clock columns** are numbered once, as they appear: the first stretch of surveyed
  anchor k is column k (a column stays empty until its anchor is heard), and a stretch
  after a restart is appended, in the order of its first row's host time (then anchor).
  A column's origin is its first unwrapped timestamp. A stream's column count can grow:
  each window's :class:`Epochs` holds every column so far.
* **SYNC epochs** stay open for ``lag - frame gap`` after their first source's host time,
  so that every anchor's reception joins them, and are then handed out in the sync
  node's TX order. An RX SYNC line without ``sync_tx_ts`` waits one frame gap for the TX
  SYNC it matches (the nearest of that seq, as the whole-log matching does).
* **RANGE frames** are handed out once closed (their last report more than a frame gap
  before the window end: no later report can join them) and at least ``lag`` old, in
  time order (ties by tag, then seq): the SYNCs before a frame have been handed out
  before it. The reports of frames not yet handed out are carried, and grouped again
  with the next window's.

With every source of an epoch or frame within ``lag`` of its first, the frames and SYNC
rows are those of the whole-log assembly, with the column layout above. A source later
than that is counted (``sync_receptions_late``) and left out. Defaults: ``lag`` = three
frame gaps (1.5 s).

A live stream (``complete=True``) hands a frame or SYNC epoch out as soon as it is
complete (:mod:`workbench.epochs.delivery`: every gateway that carries one of its anchors
has reported it from all of them or delivered a later row), after every SYNC epoch and
frame before it; the waits above remain for a gateway that has gone quiet, and for SYNC
epochs while RX SYNC lines wait for their TX SYNC. A report of a frame already handed out
(a duplicate line) is dropped and counted (``counts["range_reports_late"]``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from workbench.clocks.base import SyncTable
from workbench.epochs.corrections import power_bias_ticks
from workbench.epochs.delivery import Deliveries
from workbench.epochs.params import EpochParams
from workbench.epochs.sync_clock import SyncPlacement
from workbench.epochs.tables import Columns, column_rows
from workbench.epochs.tdoa import (
    Epochs,
    FrameTable,
    first_per_cell,
    frames_of,
    nlos_mask,
    widen_columns,
)
from workbench.epochs.unwrap import CarriedClocks, group_starts
from workbench.model.constants import C_AIR_M_S, TICK_S
from workbench.model.errors import MethodError
from workbench.model.events import Frame
from workbench.model.survey import Survey

_NO_TIME = np.iinfo(np.int64).max


def default_lag_ns(params: EpochParams) -> int:
    """Return the default lag of a stream's frames behind its window end: three frame gaps."""
    return int(3 * params.frame_gap_ms * 1e6)


@dataclass
class _OpenSync:
    """A SYNC epoch not handed out yet: its first source's host time and its receptions."""

    t_ns: int
    rx: dict[int, float] = field(default_factory=dict)
    #: the anchors that heard it (NLOS receptions too), the latest host time of its rows,
    #: and whether the sync node's TX SYNC of it is in (a live stream's completion rule)
    heard: set[int] = field(default_factory=set)
    last_ns: int = np.iinfo(np.int64).min
    tx: bool = False


@dataclass
class _Reports:
    """RANGE reports of frames not handed out yet (columns of equal length; ``tag`` the
    stream's tag codes)."""

    tag: np.ndarray
    seq: np.ndarray
    t_ns: np.ndarray
    column: np.ndarray
    local: np.ndarray
    rxp: np.ndarray

    @classmethod
    def empty(cls) -> _Reports:
        return cls(np.empty(0, dtype=np.int64), np.empty(0, np.int64), np.empty(0, np.int64),
                   np.empty(0, np.int64), np.empty(0), np.empty(0))

    def __add__(self, other: _Reports) -> _Reports:
        return _Reports(*(np.concatenate([a, b]) for a, b in zip(self.cols(), other.cols())))

    def cols(self) -> tuple[np.ndarray, ...]:
        return self.tag, self.seq, self.t_ns, self.column, self.local, self.rxp

    def rows(self, idx: np.ndarray) -> _Reports:
        return _Reports(*(c[idx] for c in self.cols()))


@dataclass(frozen=True)
class StreamPart:
    """What one window hands out for one sync-node time base (``segment``, 0, 1, ...):
    its SYNC rows and frames, with every clock column so far (``epochs``)."""

    segment: int
    epochs: Epochs


class EpochStream:
    """Epoch assembly over consecutive host-time windows (the module docstring).

    :meth:`push` takes the RX, TX and BOOT rows of the next window [.., ``end_ns``), each
    table sorted by host time, and returns what is ready; :meth:`close` hands out the
    rest. Without ``ranges`` only the SYNC side is assembled (the frames stay empty).
    :attr:`counts` has the keys of ``assemble_epochs``'s counts, summed.
    """

    def __init__(
        self,
        survey: Survey,
        params: EpochParams,
        tag: str | None = None,
        nlos_gap_db: float = 0.0,
        lag_ns: int | None = None,
        ranges: bool = True,
        complete: bool = False,
        gateways: Sequence[str] = (),
    ) -> None:
        self.survey, self.params, self.tag, self.nlos_gap_db = survey, params, tag, nlos_gap_db
        self.ranges = ranges
        #: hand frames and SYNC epochs out once complete (live), not after the fixed waits
        self.complete = complete
        self.gap_ns = int(params.frame_gap_ms * 1e6)
        self.lag_ns = default_lag_ns(params) if lag_ns is None else lag_ns
        if self.lag_ns < 2 * self.gap_ns:
            raise MethodError(f"lag of {self.lag_ns} ns: it must be at least two frame gaps")
        self.anchors = tuple(survey.anchors)
        self.anchor_m = survey.positions(list(self.anchors))
        self.sync: str | None = params.sync_node or None
        if self.sync is not None and self.sync not in survey.sync_nodes:
            raise MethodError(f"epochs.sync_node {self.sync!r} is not a sync node of the survey")
        if self.sync is None and len(survey.sync_nodes) == 1:
            self.sync = survey.sync_nodes[0]
        self._anchor_clocks = CarriedClocks(len(self.anchors))
        self._sync_place = SyncPlacement(params)
        self._column_anchor = list(range(len(self.anchors)))
        self._origin = np.zeros(len(self.anchors), dtype=np.int64)
        self._sync_open: dict[tuple[int, int], _OpenSync] = {}
        self._sync_done: dict[int, int] = {}  # segment -> last tick handed out
        self._sync_first: dict[int, int] = {}  # segment -> tick of its first SYNC row
        self._seg_start: list[int] = []  # host time of each segment's first SYNC
        #: TX SYNCs of the last two frame gaps: (t_ns, seq, segment, tick) rows
        self._tx_recent = np.empty((0, 4), dtype=np.int64)
        self._deferred: pd.DataFrame | None = None  # RX SYNC rows awaiting their TX SYNC
        self._reports = _Reports.empty()
        self._heard: set[str] = set()
        self._tags: set[str] = set()
        self._tag_code: dict[str, int] = {}
        self._tag_names: list[str] = []
        self._seen = {"range": False, "sync": False}
        self._sync_sources: set[str] = set()
        self.counts = dict.fromkeys(
            ("range_reports", "range_reports_unsurveyed", "range_reports_duplicate",
             "range_reports_late", "range_reports_nlos", "sync_receptions_nlos", "frames", "syncs",
             "sync_receptions", "sync_receptions_unmatched", "sync_receptions_late"), 0)
        self._end = np.iinfo(np.int64).min
        self._deliveries = Deliveries(self.anchors)
        self._deliveries.expect(gateways)  # a live recorder's ports, awaited from the start
        #: frames handed out lately, (tag code, seq, latest report host time) rows
        self._handed = np.empty((0, 3), dtype=np.int64)

    # -- the column layout -------------------------------------------------------------

    @property
    def n_columns(self) -> int:
        """Return the clock columns so far."""
        return len(self._column_anchor)

    def _layout(self, syncs: SyncTable, frames: FrameTable, segment: int) -> StreamPart:
        col = np.array(self._column_anchor, dtype=np.int64)
        return StreamPart(segment, Epochs(self.anchors, col, self.anchor_m[col],
                                          self.survey.dimensions, self.sync or "", syncs,
                                          frames))

    def zeta_ticks(self) -> np.ndarray:
        """Return each column's flight time from the sync node, ticks."""
        col = np.array(self._column_anchor, dtype=np.int64)
        sync_m = self.survey.positions([self.sync])[0] if self.sync else np.zeros(3)
        return np.linalg.norm(self.anchor_m[col] - sync_m, axis=1) / C_AIR_M_S / TICK_S

    # -- one window --------------------------------------------------------------------

    def push(self, rx: pd.DataFrame | Columns, tx: pd.DataFrame | Columns,
             boot: pd.DataFrame | Columns | None, end_ns: int) -> list[StreamPart]:
        """Take the rows of the window ending at ``end_ns`` and return what is ready."""
        if end_ns < self._end:
            raise MethodError("stream windows must come in time order")
        self._end = end_ns
        return self._push(Columns.of(rx), Columns.of(tx),
                          None if boot is None else Columns.of(boot))

    def _push(self, rx: Columns, tx: Columns, boot: Columns | None) -> list[StreamPart]:
        frames = rx.codes_of("frame", [Frame.RANGE.value, Frame.SYNC.value])
        self._seen["range"] |= bool((frames == 0).any())
        self._seen["sync"] |= bool((frames == 1).any())
        if self.sync is None:
            self.sync = self._pick_sync_node(rx, frames)
        of_row, local = self._anchor_rows(rx, tx, boot)
        nlos = nlos_mask(rx, self.nlos_gap_db)
        if self.complete:
            self._deliveries.note(rx, tx, boot, self.sync)
        self._heard |= set(self._values(rx, "node", frames >= 0))
        if self.sync is not None:
            is_sync_rx = (frames == 1) & (rx.codes_of("src", [self.sync]) == 0) & (of_row >= 0)
            self._sync_rows(rx, tx, boot, is_sync_rx, of_row, local, nlos)
        if self.ranges:
            self._range_rows(rx, frames, of_row, local, nlos)
        return self._ready(closing=False)

    def close(self) -> list[StreamPart]:
        """Hand out every frame and SYNC still held (the stream has ended)."""
        if self._deferred is not None and len(self._deferred):
            self._match_deferred(closing=True)
        parts = self._ready(closing=True)
        for frame, what in ((Frame.RANGE, "range"), (Frame.SYNC, "sync")):
            if not self._seen[what]:
                raise MethodError(
                    f"the log has no RX {frame} events; forward-TDoA methods need the anchors' "
                    "RX RANGE and RX SYNC lines (use tdoa-meas for logs of TDoA differences)")
        if self.sync is None:
            raise MethodError(
                f"no SYNC in the log comes from a surveyed sync node (SYNC sources: "
                f"{', '.join(sorted(self._sync_sources)) or 'none'}; survey sync nodes: "
                f"{', '.join(self.survey.sync_nodes) or 'none'})")
        present = [a for a in self.anchors if a in self._heard]
        if len(present) < self.survey.dimensions + 1:
            raise MethodError(
                f"only {len(present)} surveyed anchor(s) ({', '.join(present) or 'none'}) report "
                f"RANGE or SYNC receptions; a {self.survey.dimensions}-D fix needs "
                f"{self.survey.dimensions + 1}")
        if self.tag is not None and self.tag not in self._tags:
            raise MethodError(f"tag {self.tag!r} sent no RANGE in the log; tags: "
                              f"{', '.join(sorted(self._tags))}")
        if not self.counts["syncs"]:
            raise MethodError(
                f"no SYNC of {self.sync} can be placed in its time base: the anchors' RX SYNC "
                "lines lack sync_tx_ts and the log has no TX SYNC lines of the sync node")
        return parts

    @staticmethod
    def _values(table: Columns, name: str, rows: np.ndarray) -> list[str]:
        """Return the distinct values of string column ``name`` at ``rows``."""
        codes, categories = table.categories(name)
        codes = codes[rows]
        return [categories[c] for c in np.unique(codes[codes >= 0]).tolist()]

    def _pick_sync_node(self, rx: Columns, frames: np.ndarray) -> str | None:
        """Return the surveyed sync node heard most in this window (None: none heard yet)."""
        src = rx.table["src"].astype(str).to_numpy()[frames == 1]
        names, counts = np.unique(src, return_counts=True)
        self._sync_sources |= {str(n) for n in names}
        heard = [(int(c), str(n)) for n, c in zip(names, counts) if n in self.survey.sync_nodes]
        return max(heard)[1] if heard else None

    # -- clocks ------------------------------------------------------------------------

    def _anchor_rows(self, rx: Columns, tx: Columns,
                     boot: Columns | None) -> tuple[np.ndarray, np.ndarray]:
        """Return every RX row's clock column (-1: none) and local ticks since its origin."""
        k_rx, k_tx = rx.codes_of("node", self.anchors), tx.codes_of("node", self.anchors)
        rx_rows = np.flatnonzero((k_rx >= 0) & (rx["ts"] >= 0))
        tx_rows = np.flatnonzero((k_tx >= 0) & (tx["ts"] >= 0))
        ts = np.concatenate([column_rows(rx, "ts", rx_rows), column_rows(tx, "ts", tx_rows)])
        t_ns = np.concatenate([column_rows(rx, "t_ns", rx_rows),
                               column_rows(tx, "t_ns", tx_rows)])
        group = np.concatenate([k_rx[rx_rows], k_tx[tx_rows]])
        clocks = self._anchor_clocks
        order, unw, stretch, continues = clocks.run(
            ts.astype(np.int64), t_ns.astype(np.int64), group, self.params,
            self._boots(boot, self.anchors))
        # a stretch's column: the carried one, the anchor's first (column k), or a new one
        starts = np.flatnonzero(group_starts(stretch))
        s_group, s_first_t = group[order[starts]], t_ns[order[starts]]
        column = np.empty(len(starts), dtype=np.int64)
        new = []
        for i, g in enumerate(s_group):
            if continues[stretch[starts[i]]]:
                column[i] = clocks.column[g]
            elif clocks.column[g] < 0:
                column[i] = g
                clocks.column[g] = g
                self._origin[g] = unw[starts[i]]
            else:
                new.append(i)
        for i in sorted(new, key=lambda i: (int(s_first_t[i]), int(s_group[i]))):
            g = int(s_group[i])
            column[i] = len(self._column_anchor)
            self._column_anchor.append(g)
            self._origin = np.append(self._origin, unw[starts[i]])
            clocks.column[g] = column[i]
        # the last stretch of each group is the group's column from now on
        for i, g in enumerate(s_group):
            clocks.column[g] = column[i]
        row_column = np.repeat(column, np.diff(np.append(starts, len(stretch))))
        since = unw - self._origin[row_column]
        of_row = np.full(len(rx), -1, dtype=np.int64)
        local = np.full(len(rx), -1.0)
        from_rx = order < len(rx_rows)
        target = rx_rows[order[from_rx]]
        of_row[target] = row_column[from_rx]
        local[target] = since[from_rx].astype(float)
        if self.params.power_bias_correction:
            rxp = rx.floats("rxp_dbm")
            if len(rx_rows) == len(rx):  # every row: no gather and scatter
                local += power_bias_ticks(rxp)
            else:
                local[rx_rows] += power_bias_ticks(rxp[rx_rows])
        return of_row, local

    def _tag_codes(self, table: Columns, name: str, rows: np.ndarray) -> np.ndarray:
        """Return the stream's code (order of first appearance) of the tag of each row."""
        codes, categories = table.categories(name)
        lut = np.empty(len(categories), dtype=np.int64)
        for i, tag in enumerate(categories):
            code = self._tag_code.get(tag)
            if code is None:
                code = self._tag_code[tag] = len(self._tag_names)
                self._tag_names.append(tag)
            lut[i] = code
        return lut[codes[rows]]

    @staticmethod
    def _boots(boot: Columns | None, names: tuple[str, ...]) -> list[tuple[int, int]]:
        if boot is None or not len(boot):
            return []
        g = boot.codes_of("node", names)
        t = boot["t_ns"].astype(np.int64, copy=False)
        return [(int(a), int(b)) for a, b in zip(t[g >= 0], g[g >= 0])]

    # -- SYNC epochs -------------------------------------------------------------------

    def _sync_rows(self, rx: Columns, tx: Columns, boot: Columns | None,
                   is_sync_rx: np.ndarray, of_row: np.ndarray, local: np.ndarray,
                   nlos: np.ndarray) -> None:
        """Place the window's SYNC sources in epochs and attach the anchors' receptions."""
        sync = self.sync or ""
        is_tx = (tx.codes_of("node", [sync]) == 0) & (
            tx.codes_of("frame", [Frame.SYNC.value]) == 0)
        tx_rows = np.flatnonzero(is_tx & (tx["ts"] >= 0))
        extra = rx["sync_tx_ts"]
        with_extra = np.flatnonzero(is_sync_rx & (extra >= 0))
        ts = np.concatenate([tx["ts"][tx_rows], extra[with_extra]]).astype(np.int64)
        t_ns = np.concatenate([tx["t_ns"][tx_rows], rx["t_ns"][with_extra]]).astype(np.int64)
        place = self._sync_place
        if place.tx_first is None and len(tx_rows):
            place.tx_first = int(tx["t_ns"][tx_rows].min())
        src_seg, src_tick = place.place(ts, t_ns, place.reboots(self._boots(boot, (sync,))))
        self.counts["sync_receptions"] += int(is_sync_rx.sum())
        self.counts["sync_receptions_nlos"] += int((is_sync_rx & nlos).sum())
        if len(ts):  # one call per distinct epoch, at the earliest host time of its sources
            keys, inverse = _unique_pairs(src_seg, src_tick)
            first_t = np.full(len(keys), np.iinfo(np.int64).max)
            np.minimum.at(first_t, inverse, t_ns)
            for s, k, t in zip(keys[:, 0].tolist(), keys[:, 1].tolist(), first_t.tolist()):
                self._source(s, k, t)
            if self.complete:
                self._note_sources(src_seg, src_tick, t_ns, len(tx_rows))
        n_tx = len(tx_rows)
        self._receptions(src_seg[n_tx:], src_tick[n_tx:], of_row[with_extra],
                         local[with_extra], nlos[with_extra])
        tx_t = tx["t_ns"][tx_rows].astype(np.int64)
        tx_seq = tx["seq"][tx_rows].astype(np.int64)
        recent = np.column_stack([tx_t, tx_seq, src_seg[:n_tx], src_tick[:n_tx]])
        self._tx_recent = np.concatenate([self._tx_recent, recent])
        missing = np.flatnonzero(is_sync_rx & (extra < 0))
        if len(missing):
            waiting = pd.DataFrame({
                "t_ns": rx["t_ns"][missing].astype(np.int64),
                "seq": rx["seq"][missing].astype(np.int64),
                "column": of_row[missing], "local": local[missing], "nlos": nlos[missing]})
            self._deferred = waiting if self._deferred is None else pd.concat(
                [self._deferred, waiting], ignore_index=True)
        self._match_deferred(closing=False)

    def _source(self, segment: int, tick: int, t_ns: int) -> None:
        """Open (or update the host time of) the epoch ``(segment, tick)``."""
        if segment not in self._sync_first:
            self._sync_first[segment] = tick
            self._seg_start.append(t_ns)
        if tick <= self._sync_done.get(segment, -(1 << 62)):
            return
        ep = self._sync_open.get((segment, tick))
        if ep is None:
            self._sync_open[(segment, tick)] = _OpenSync(t_ns)
        elif t_ns < ep.t_ns:
            ep.t_ns = t_ns
        if segment < len(self._seg_start) and t_ns < self._seg_start[segment]:
            self._seg_start[segment] = t_ns

    def _note_sources(self, seg: np.ndarray, tick: np.ndarray, t_ns: np.ndarray,
                      n_tx: int) -> None:
        """Note each open epoch's latest source time and whether its TX SYNC is in."""
        for i, (s, k, t) in enumerate(zip(seg.tolist(), tick.tolist(), t_ns.tolist())):
            ep = self._sync_open.get((s, k))
            if ep is not None:
                ep.last_ns = max(ep.last_ns, t)
                ep.tx |= i < n_tx

    def _receptions(self, segment: np.ndarray, tick: np.ndarray, column: np.ndarray,
                    local: np.ndarray, nlos: np.ndarray) -> None:
        """Attach receptions to their open epochs ``(segment, tick)`` in order (a later one
        of a column replaces an earlier one); those of an epoch handed out are late."""
        get, anchor_of = self._sync_open.get, self._column_anchor
        late = 0
        # Python scalars throughout: indexing numpy arrays row by row costs more than the rest
        for s, k, c, v, bad in zip(segment.tolist(), tick.tolist(), column.tolist(),
                                   local.tolist(), nlos.tolist()):
            ep = get((s, k))
            if ep is None:
                late += 1
                continue
            ep.heard.add(anchor_of[c])
            if not bad:
                ep.rx[c] = v
        self.counts["sync_receptions_late"] += late

    def _match_deferred(self, closing: bool) -> None:
        """Match the RX SYNC rows without sync_tx_ts that have waited a frame gap."""
        waiting = self._deferred
        keep_from = self._end - 2 * self.gap_ns
        if waiting is None or not len(waiting):
            self._tx_recent = self._tx_recent[self._tx_recent[:, 0] >= keep_from]
            return
        ready = waiting["t_ns"].to_numpy() < self._end - self.gap_ns
        if closing:
            ready[:] = True
        rows, self._deferred = waiting[ready], waiting[~ready].reset_index(drop=True)
        if len(rows) and len(self._tx_recent):
            merged = pd.merge_asof(
                rows.reset_index(drop=True).assign(i=np.arange(len(rows))).sort_values("t_ns"),
                pd.DataFrame(self._tx_recent, columns=["t_ns", "seq", "segment", "tick"])
                .sort_values("t_ns"),
                on="t_ns", by="seq", direction="nearest", tolerance=self.gap_ns)
            found = merged["tick"].notna().to_numpy()
            self.counts["sync_receptions_unmatched"] += int((~found).sum())
            m = merged[found]
            for seg, tick, col, loc, nlos_row in zip(
                m["segment"].to_numpy(np.int64).tolist(), m["tick"].to_numpy(np.int64).tolist(),
                m["column"].to_numpy(np.int64).tolist(), m["local"].to_numpy(float).tolist(),
                m["nlos"].to_numpy(bool).tolist(),
            ):
                ep = self._sync_open.get((seg, tick))
                if ep is None:
                    self.counts["sync_receptions_late"] += 1
                elif not nlos_row:
                    ep.rx[col] = loc
        else:
            self.counts["sync_receptions_unmatched"] += len(rows)
        self._tx_recent = self._tx_recent[self._tx_recent[:, 0] >= keep_from]

    def _ready_syncs(self, closing: bool) -> dict[int, list[tuple[int, _OpenSync]]]:
        """Pop the epochs ready to hand out: per segment, the longest prefix in tick order
        whose first sources are older than the horizon (every one when closing)."""
        horizon = self._end - (self.lag_ns - self.gap_ns)
        out: dict[int, list[tuple[int, _OpenSync]]] = {}
        blocked: set[int] = set()
        done = self._complete_syncs() if self.complete and not closing else set()
        for seg, tick in sorted(self._sync_open):
            ep = self._sync_open[(seg, tick)]
            if seg in blocked or (not closing and ep.t_ns >= horizon
                                  and (seg, tick) not in done):
                blocked.add(seg)
                continue
            out.setdefault(seg, []).append((tick, ep))
        for seg, eps in out.items():
            for tick, _ in eps:
                del self._sync_open[(seg, tick)]
            self._sync_done[seg] = eps[-1][0]
        return out

    def _complete_syncs(self) -> set[tuple[int, int]]:
        """Return the open epochs no gateway can add to (none while RX SYNCs wait for their
        TX SYNC: those may join any of them)."""
        if self._deferred is not None and len(self._deferred):
            return set()
        keys = list(self._sync_open)
        heard = np.zeros((len(keys), len(self.anchors)), dtype=bool)
        for i, key in enumerate(keys):
            heard[i, list(self._sync_open[key].heard)] = True
        eps = [self._sync_open[k] for k in keys]
        ok = self._deliveries.complete(heard, np.array([e.last_ns for e in eps], dtype=np.int64),
                                       np.array([e.tx for e in eps], dtype=bool))
        return {k for k, done in zip(keys, ok.tolist()) if done}

    def _sync_table(self, segment: int, eps: list[tuple[int, _OpenSync]]) -> SyncTable:
        c_count = self.n_columns
        rx_ticks = np.full((len(eps), c_count), np.nan)
        for i, (_, ep) in enumerate(eps):
            for c, v in ep.rx.items():
                rx_ticks[i, c] = v
        ticks = np.array([t for t, _ in eps], dtype=np.int64)
        names = tuple(self.anchors[a] for a in self._column_anchor)
        return SyncTable(names, (ticks - self._sync_first[segment]).astype(float), rx_ticks,
                         self.zeta_ticks(), np.array([ep.t_ns for _, ep in eps], dtype=np.int64))

    # -- RANGE frames ------------------------------------------------------------------

    def _range_rows(self, rx: Columns, frames: np.ndarray, of_row: np.ndarray,
                    local: np.ndarray, nlos: np.ndarray) -> None:
        is_range = frames == 0
        if is_range.any():
            self._tags |= set(self._values(rx, "src", is_range))
        if self.tag is not None:
            is_range &= rx.codes_of("src", [self.tag]) == 0
        node_known = rx.codes_of("node", self.anchors) >= 0
        self.counts["range_reports"] += int(is_range.sum())
        self.counts["range_reports_unsurveyed"] += int((is_range & ~node_known).sum())
        self.counts["range_reports_nlos"] += int((is_range & nlos & (of_row >= 0)).sum())
        rows = np.flatnonzero(is_range & ~nlos & (of_row >= 0))
        new = _Reports(
            self._tag_codes(rx, "src", rows),
            rx["seq"][rows].astype(np.int64),
            rx["t_ns"][rows].astype(np.int64),
            of_row[rows], local[rows], rx.floats("rxp_dbm")[rows])
        if self.complete:
            new = self._without_handed(new)
        self._reports = self._reports + new

    def _without_handed(self, new: _Reports) -> _Reports:
        """Return the reports that belong to no frame handed out (within a frame gap of its
        latest report), counting the others in ``counts["range_reports_late"]``."""
        h = self._handed[self._handed[:, 2] >= self._end - 2 * self.gap_ns]
        self._handed = h
        if not len(h) or not len(new.tag):
            return new
        key = new.tag << 32 | (new.seq & 0xFFFFFFFF)
        hkey = h[:, 0] << 32 | (h[:, 1] & 0xFFFFFFFF)
        order = np.argsort(hkey, kind="stable")
        at = order[np.minimum(np.searchsorted(hkey[order], key), len(h) - 1)]
        late = (hkey[at] == key) & (new.t_ns - h[at, 2] <= self.gap_ns)
        self.counts["range_reports_late"] += int(late.sum())
        return new.rows(np.flatnonzero(~late)) if late.any() else new

    def _ready_frames(self, closing: bool) -> FrameTable:
        """Return the frames ready to hand out (time order) and carry the other reports."""
        rep = self._reports
        c_count = self.n_columns
        # tag codes in the order of the sorted names: equal times go by tag name
        order_of = np.argsort(np.argsort(np.array(self._tag_names, dtype=object)))
        tag_code = order_of[rep.tag] if len(rep.tag) else rep.tag
        names = np.array(sorted(self._tag_names), dtype=object)
        order, frame, firsts = frames_of(tag_code, rep.seq, rep.t_ns, float(self.gap_ns))
        n_frames = len(firsts)
        last_t = np.full(n_frames, np.iinfo(np.int64).min)
        np.maximum.at(last_t, frame, rep.t_ns)
        first_t = rep.t_ns[firsts]
        if closing:
            ready = np.ones(n_frames, dtype=bool)
        elif self.complete:
            ready = self._complete_frames(rep, frame, first_t, last_t)
        else:
            is_open = self._end - last_t <= self.gap_ns
            oldest_open = first_t[is_open].min(initial=_NO_TIME)
            ready = ~is_open & (first_t < self._end - self.lag_ns) & (first_t < oldest_open)
        take = ready[frame]
        self._reports = rep.rows(np.flatnonzero(~take))
        idx = np.flatnonzero(take)
        renum = np.cumsum(ready) - 1
        f_of = renum[frame[idx]]
        n_out = int(ready.sum())
        keep = first_per_cell(f_of * c_count + rep.column[idx], n_out * c_count,
                              _subset_order(order, take))
        if keep is not None:
            self.counts["range_reports_duplicate"] += len(idx) - len(keep)
            idx, f_of = idx[keep], f_of[keep]
        fr_first = firsts[ready]
        by_time = np.lexsort((rep.seq[fr_first], tag_code[fr_first], first_t[ready]))
        rank = np.empty(n_out, dtype=np.int64)
        rank[by_time] = np.arange(n_out)
        cell = rank[f_of] * c_count + rep.column[idx]
        rx_ticks = np.full(n_out * c_count, np.nan)
        rxp = np.full(n_out * c_count, np.nan)
        rx_ticks[cell], rxp[cell] = rep.local[idx], rep.rxp[idx]
        first = fr_first[by_time]
        self.counts["frames"] += n_out
        if self.complete and n_out:
            last_out = last_t[ready][by_time]
            self._handed = np.concatenate([self._handed, np.column_stack(
                [rep.tag[first], rep.seq[first], last_out])])
        return FrameTable(rep.t_ns[first], names.astype(object)[tag_code[first]],
                          rep.seq[first], rx_ticks.reshape(n_out, c_count),
                          rxp.reshape(n_out, c_count))

    def _complete_frames(self, rep: _Reports, frame: np.ndarray, first_t: np.ndarray,
                         last_t: np.ndarray) -> np.ndarray:
        """Return (frames,) True for the frames a live stream hands out now: closed (the
        fixed wait) or complete, after every SYNC epoch still open, every RX SYNC line still
        waiting for its TX SYNC, and every frame not ready that came before them."""
        heard = np.zeros((len(first_t), len(self.anchors)), dtype=bool)
        heard[frame, np.array(self._column_anchor, dtype=np.int64)[rep.column]] = True
        closed = (self._end - last_t > self.gap_ns) & (first_t < self._end - self.lag_ns)
        ready = closed | self._deliveries.complete(heard, last_t)
        hold = min([ep.t_ns for ep in self._sync_open.values()],
                   default=_NO_TIME)
        if self._deferred is not None and len(self._deferred):  # their SYNCs are not open yet
            hold = min(hold, int(self._deferred["t_ns"].min()))
        hold = min(hold, int(first_t[~ready].min(initial=_NO_TIME)))
        return ready & (first_t < hold)

    # -- handing out -------------------------------------------------------------------

    def _ready(self, closing: bool) -> list[StreamPart]:
        syncs = self._ready_syncs(closing)
        frames = self._ready_frames(closing)
        seg_start = np.array(self._seg_start, dtype=np.int64)
        frame_seg = np.maximum(np.searchsorted(seg_start, frames.t_ns, side="right") - 1, 0)
        parts = []
        for seg in sorted(set(syncs) | set(np.unique(frame_seg).tolist())):
            eps = syncs.get(seg, [])
            self.counts["syncs"] += len(eps)
            rows = np.flatnonzero(frame_seg == seg)
            if not eps and not len(rows):
                continue
            table = self._sync_table(seg, eps) if seg in self._sync_first else self._empty_syncs()
            parts.append(self._layout(table, frames.rows(rows), seg))
        self.counts["clock_columns"] = self.n_columns
        self.counts["sync_clock_segments"] = len(self._seg_start)
        return parts

    def _empty_syncs(self) -> SyncTable:
        names = tuple(self.anchors[a] for a in self._column_anchor)
        return SyncTable(names, np.empty(0), np.empty((0, self.n_columns)), self.zeta_ticks(),
                         np.empty(0, dtype=np.int64))


def _unique_pairs(major: np.ndarray, minor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (the distinct (major, minor) rows in lexicographic order (m, 2), each row's
    index among them (n,))."""
    order = np.lexsort((minor, major))
    ma, mi = major[order], minor[order]
    new = np.ones(len(order), dtype=bool)
    new[1:] = (ma[1:] != ma[:-1]) | (mi[1:] != mi[:-1])
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return np.column_stack([ma[new], mi[new]]).astype(np.int64), inverse


def _subset_order(order: np.ndarray, take: np.ndarray) -> np.ndarray:
    """Return ``order`` (a permutation of all rows) restricted to the rows ``take``,
    renumbered as positions among them."""
    position = np.cumsum(take) - 1
    sub = order[take[order]]
    return position[sub]


def assemble_epochs(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    params: EpochParams,
    tag: str | None = None,
    boot: pd.DataFrame | None = None,
    nlos_gap_db: float = 0.0,
) -> tuple[list[Epochs], dict[str, int]]:
    """Return (one Epochs per sync-node time base, counts) of whole tables: the stream fed
    one window; MethodError when events are missing.

    Receptions with rxp - fpp above ``nlos_gap_db`` (> 0) are unwrapped but not used.
    """
    rx, tx = time_ordered(rx), time_ordered(tx)
    boot = None if boot is None else time_ordered(boot)
    stream = EpochStream(survey, params, tag, nlos_gap_db)
    ends = [int(t["t_ns"].iloc[-1]) for t in (rx, tx, boot) if t is not None and len(t)]
    parts = stream.push(rx, tx, boot, max(ends, default=0) + 1) + stream.close()
    return time_bases(parts), stream.counts


def time_ordered(table: pd.DataFrame) -> pd.DataFrame:
    """Return ``table`` sorted stably by host time (itself when it already is, as a log's are)."""
    t = table["t_ns"].to_numpy()
    if bool(np.all(t[1:] >= t[:-1])):
        return table
    return table.iloc[np.argsort(t, kind="stable")].reset_index(drop=True)


def time_bases(parts: list[StreamPart]) -> list[Epochs]:
    """Return a stream's parts joined per sync-node time base, in time-base order."""
    segments: dict[int, list[Epochs]] = {}
    for part in parts:
        segments.setdefault(part.segment, []).append(part.epochs)
    return [join_parts(eps) for _, eps in sorted(segments.items())]


def join_parts(parts: list[Epochs]) -> Epochs:
    """Return one time base's consecutive parts as one Epochs (the last one's columns)."""
    last = parts[-1]
    c_count = len(last.column_anchor)
    syncs = SyncTable(
        last.syncs.anchors,
        np.concatenate([p.syncs.t_tx_ticks for p in parts]),
        widen_columns([p.syncs.rx_ticks for p in parts], c_count),
        last.syncs.zeta_ticks,
        np.concatenate([p.syncs.t_ns for p in parts]),
    )
    return Epochs(last.anchors, last.column_anchor, last.anchors_m, last.dims, last.sync_node,
                  syncs, FrameTable.concat([p.frames for p in parts], c_count))


def stream_windows(
    rx: pd.DataFrame, tx: pd.DataFrame, boot: pd.DataFrame | None, window_ns: int
) -> Iterator[tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame | None, int]]:
    """Yield (rx, tx, boot, end) of consecutive host-time windows of whole tables sorted by
    host time: what a chunked reader or a recorder hands a stream."""
    if window_ns <= 0:
        raise MethodError(f"window of {window_ns} ns: it must be positive")
    tables = [t for t in (rx, tx, boot) if t is not None and len(t)]
    if not tables:
        return
    start = min(int(t["t_ns"].iloc[0]) for t in tables)
    stop = max(int(t["t_ns"].iloc[-1]) for t in tables)
    cut = {id(t): t["t_ns"].to_numpy() for t in tables}
    lo = {id(t): 0 for t in tables}
    end = start
    while end <= stop:
        end += window_ns
        def rows(t: pd.DataFrame, end: int = end) -> pd.DataFrame:
            if not len(t):
                return t
            hi = int(np.searchsorted(cut[id(t)], end, side="left"))
            piece = t.iloc[lo[id(t)]:hi]
            lo[id(t)] = hi
            return piece

        yield rows(rx), rows(tx), None if boot is None else rows(boot), end
