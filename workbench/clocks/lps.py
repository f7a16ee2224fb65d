"""The Bitcraze Loco Positioning (TDoA3) clock-ratio estimator, as a peer baseline (RADIO.md).

Per anchor, each pair of consecutive SYNCs it heard gives a candidate clock ratio
delta(sync-node TX) / delta(anchor RX) (sync ticks per local tick). A candidate
within ``lps_accept_ppm`` of the current ratio is accepted and blended
(``lps_blend_old`` old + the rest new) and fills a leaky bucket (at most
``lps_bucket_max``); a candidate outside drains the bucket, and once the bucket is
empty the next one outside replaces the ratio outright (if it is a plausible crystal
ratio at all). A reception maps as t_S,i + zeta_k + (t_T,k - t_S,k,i) * ratio from
the last SYNC i before it; with ``lps_require_reliable`` a reception is mapped only
when the ratio update at that SYNC was accepted, as the Bitcraze engine only uses a
sample when its clock correction is reliable.

The recursion branches per SYNC, so it runs as a plain loop per anchor over its
SYNCs (cheap: a few float operations each).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.clocks.base import (
    ClockEstimate,
    ClockParams,
    ClockStatus,
    SyncTable,
    empty_estimate,
    last_index_before,
    offset_noise_ticks2,
    trace_frame,
)
from workbench.clocks.history import KEEP_TRACE, Rows, SyncBuffer, horizon_start, no_trace
from workbench.model.constants import TICK_S


def lps_ratios(
    d_tx: np.ndarray, d_rx: np.ndarray, params: ClockParams
) -> tuple[np.ndarray, np.ndarray]:
    """Return (ratio, accepted) after each consecutive-SYNC candidate d_tx / d_rx (m - 1,).

    ``ratio`` is NaN until the first plausible candidate.
    """
    out, ok, _ = lps_steps(d_tx, d_rx, params, (float("nan"), 0))
    return out, ok


def lps_steps(
    d_tx: np.ndarray, d_rx: np.ndarray, params: ClockParams, state: tuple[float, int]
) -> tuple[np.ndarray, np.ndarray, tuple[float, int]]:
    """Return (ratio, accepted, state) of :func:`lps_ratios` from ``state`` (ratio, bucket)."""
    accept = params.lps_accept_ppm * 1e-6
    spec = params.lps_max_skew_ppm * 1e-6
    blend = params.lps_blend_old
    ratio, bucket = state
    out = np.empty(len(d_tx))
    ok = np.zeros(len(d_tx), dtype=bool)
    for i, cand in enumerate((d_tx / d_rx).tolist()):
        if abs(cand - ratio) < accept:  # False while ratio is NaN
            ratio = blend * ratio + (1.0 - blend) * cand
            bucket = min(bucket + 1, params.lps_bucket_max)
            ok[i] = True
        elif bucket > 0:
            bucket -= 1
        elif abs(cand - 1.0) < spec:
            ratio = cand
        out[i] = ratio
    return out, ok, (ratio, bucket)


def lps(syncs: SyncTable, query_ticks: np.ndarray, params: ClockParams) -> ClockEstimate:
    """Return the receptions ``query_ticks`` (n, K) mapped with the LPS clock-ratio estimator."""
    stream = LpsStream(params, syncs.anchors, syncs.zeta_ticks, keep_trace=True)
    stream.advance(syncs)
    return ClockEstimate(*stream.estimate(query_ticks), stream.trace())


class LpsStream:
    """The LPS estimator fed in windows (:class:`workbench.clocks.history.ClockStream`).

    State: the SYNC rows so far, the ratio in force after each SYNC an anchor heard and
    whether that update was accepted (per row and column), and per column the recursion's
    (ratio, bucket) and its last heard SYNC (the first candidate of the next chunk). Opened
    where :data:`~workbench.clocks.history.KEEP_TRACE` is False (or ``keep_trace`` False), it
    folds the rows and their ratios as the two-SYNC stream does
    (:class:`workbench.clocks.two_sync.TwoSyncStream`): a mapping reads a column's last SYNC
    before the reception and the one before that (the variance), and the count of the SYNCs
    the column heard.
    """

    def __init__(self, params: ClockParams, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
                 keep_trace: bool | None = None) -> None:
        self.params = params
        self.buffer = SyncBuffer(anchors, zeta_ticks)
        self.keep_trace = KEEP_TRACE.get() if keep_trace is None else keep_trace
        self.dropped = 0  # SYNC rows let go so far
        k_count = len(anchors)
        self._ratio = Rows((k_count,))
        self._ok = Rows((k_count,), bool)
        self._state = [(float("nan"), 0)] * k_count
        self._last: list[tuple[float, float] | None] = [None] * k_count  # (t_tx, rx)

    def advance(self, chunk: SyncTable) -> None:
        """Take the next rows of the SYNC table: run each column's ratio recursion over them."""
        self.buffer.append(chunk)
        n, k_count = chunk.rx_ticks.shape
        ratio, ok = np.full((n, k_count), np.nan), np.zeros((n, k_count), dtype=bool)
        for k in range(k_count):
            idx = np.flatnonzero(~np.isnan(chunk.rx_ticks[:, k]))
            if not len(idx):
                continue
            tx, rx = chunk.t_tx_ticks[idx], chunk.rx_ticks[idx, k]
            last = self._last[k]
            if last is not None:  # the candidate across the chunk boundary comes first
                tx, rx = np.concatenate([[last[0]], tx]), np.concatenate([[last[1]], rx])
            r, a, self._state[k] = lps_steps(np.diff(tx), np.diff(rx), self.params,
                                             self._state[k])
            first = 0 if last is not None else 1  # a column's first SYNC has no ratio yet
            ratio[idx[first:], k], ok[idx[first:], k] = r, a
            self._last[k] = (float(tx[-1]), float(rx[-1]))
        self._ratio.append(ratio)
        self._ok.append(ok)

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
              cols: tuple[ClockParams, ...] | None = None) -> None:
        """Take the columns appended to the table (every column's ``anchors``, ``zeta``)."""
        new = len(anchors) - len(self.buffer.anchors)
        n = len(self.buffer)
        self.buffer.widen(anchors, zeta_ticks)
        self._ratio.widen(np.full((n, new), np.nan))
        self._ok.widen(np.zeros((n, new), dtype=bool))
        self._state += [(float("nan"), 0)] * new
        self._last += [None] * new

    def estimate(self, query_ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (t_sync, var, status) (n, K) of receptions against the SYNCs so far."""
        t, v, s, rows = _map(self.buffer, self._ratio.view, self._ok.view, query_ticks,
                             self.params)
        if not self.keep_trace:
            m = horizon_start(self.buffer.table.t_tx_ticks, rows)
            self.dropped += self.buffer.fold(m, (self._ratio, self._ok))
        return t, v, s

    @property
    def nbytes(self) -> int:
        """Return the bytes of the stream's state (the SYNC rows held and their ratios)."""
        return self.buffer.nbytes + self._ratio.nbytes + self._ok.nbytes

    def trace(self) -> pd.DataFrame:
        """Return the clock trace of the SYNCs so far; MethodError once rows were let go."""
        if self.dropped:
            raise no_trace()
        syncs = self.buffer.table
        n, k_count = syncs.rx_ticks.shape
        skew, innov = np.full((n, k_count), np.nan), np.full((n, k_count), np.nan)
        accepted = np.zeros((n, k_count), dtype=bool)
        for k in range(k_count):
            idx = np.flatnonzero(~np.isnan(syncs.rx_ticks[:, k]))
            if len(idx) < 2:
                continue
            rx, tx = syncs.rx_ticks[idx, k], syncs.t_tx_ticks[idx]
            ratio = self._ratio.view[idx, k]
            skew[idx, k] = 1.0 / ratio - 1.0
            accepted[idx, k] = self._ok.view[idx, k]
            innov[idx[2:], k] = (tx[1:-1] + np.diff(rx)[1:] * ratio[1:-1]) - tx[2:]
        resid = np.where(np.isnan(syncs.rx_ticks), np.nan, 0.0)
        sigma = np.full((n, k_count), np.nan)
        return trace_frame(syncs, skew, resid, innov, sigma, sigma, accepted)


def _map(
    buffer: SyncBuffer,
    ratios: np.ndarray,
    oks: np.ndarray,
    query_ticks: np.ndarray,
    params: ClockParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_sync, var, status) (n, K): receptions mapped with the ratio in force after
    each SYNC of ``buffer``, ``ratios`` (m, K), accepted ``oks`` (m, K); and (K,) per column
    the row its earliest query maps from (:meth:`SyncBuffer.count`)."""
    syncs = buffer.table
    t_out, v_out, s_out = empty_estimate(query_ticks.shape)
    first = np.full(syncs.n_anchors, -1, dtype=np.int64)
    r_var = params.sync_var_ticks2
    for k in range(syncs.n_anchors):
        idx = np.flatnonzero(~np.isnan(syncs.rx_ticks[:, k]))
        if buffer.unheld[k] + len(idx) < 2:
            s_out[~np.isnan(query_ticks[:, k]), k] = ClockStatus.NOT_READY
            continue
        rx, tx = syncs.rx_ticks[idx, k], syncs.t_tx_ticks[idx]
        ratio, ok = ratios[idx, k], oks[idx, k]
        rows = np.flatnonzero(~np.isnan(query_ticks[:, k]))
        q = query_ticks[rows, k]
        j = last_index_before(rx, q)
        j_all, first[k] = buffer.count(k, idx, j)
        jj = np.maximum(j, 0)
        since = q - rx[jj]
        status = np.full(len(q), ClockStatus.OK, dtype=np.int8)
        status[(j_all < max(params.min_syncs, 2) - 1) | np.isnan(ratio[jj])] = (
            ClockStatus.NOT_READY)
        if params.lps_require_reliable:
            status[(status == ClockStatus.OK) & ~ok[jj]] = ClockStatus.UNRELIABLE
        status[(status == ClockStatus.OK) & (since * TICK_S > params.max_extrapolation_s)] = (
            ClockStatus.STALE
        )
        good = status == ClockStatus.OK
        t_out[rows[good], k] = tx[jj[good]] + syncs.zeta_ticks[k] + since[good] * ratio[jj[good]]
        # the ratio is (mostly) the last two-SYNC ratio: the two-SYNC variance applies
        a = since[good] / np.diff(rx)[np.maximum(jj[good] - 1, 0)]
        wander = offset_noise_ticks2(since[good], params)
        v_out[rows[good], k] = r_var * ((1 + a) ** 2 + a**2) + wander
        s_out[rows, k] = status
    return t_out, v_out, s_out, first
