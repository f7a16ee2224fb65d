"""The paper's clock model, with its algebra corrected: skew from the last two SYNCs.

For anchor k and its last two SYNC receptions i-1, i before a reception at local
time t_T,k (all in ticks):

    m_k,i = (t_S,k,i - t_S,k,i-1) / (t_S,i - t_S,i-1)        (anchor ticks per sync tick)
    t_hat = t_S,i + zeta_k + (t_T,k - t_S,k,i) / m_k,i

t_S,i is the sync node's TX time of SYNC i, t_S,k,i anchor k's RX time of it and
zeta_k = d_k / c the flight time between them. The anchor heard SYNC i at sync-node
time t_S,i + zeta_k; the local interval since then, divided by the local rate, is the
sync-node interval. (The paper puts zeta_k inside the division: docs/methods.md.)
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
from workbench.clocks.history import KEEP_TRACE, SyncBuffer, horizon_start, no_trace
from workbench.model.constants import TICK_S


def two_sync_times(
    t_tx_ticks: np.ndarray, rx_ticks: np.ndarray, zeta_ticks: float, query_ticks: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_hat, j, a) for one anchor: sync-node times of its receptions.

    ``t_tx_ticks``, ``rx_ticks`` (m,): the SYNCs this anchor heard, in order;
    ``query_ticks`` (q,): local reception times. ``j`` is the index of the last SYNC
    before each query (t_hat is NaN where j < 1) and ``a`` the extrapolation ratio
    (t_T,k - t_S,k,j) / (t_S,k,j - t_S,k,j-1), used for the variance.
    """
    j = last_index_before(rx_ticks, query_ticks)
    ok = j >= 1
    jj = np.where(ok, j, 1)
    if len(rx_ticks) < 2:
        nan = np.full(query_ticks.shape, np.nan)
        return nan, j, nan
    d_rx = rx_ticks[jj] - rx_ticks[jj - 1]
    m = d_rx / (t_tx_ticks[jj] - t_tx_ticks[jj - 1])
    since = query_ticks - rx_ticks[jj]
    t_hat = np.where(ok, t_tx_ticks[jj] + zeta_ticks + since / m, np.nan)
    return t_hat, j, np.where(ok, since / d_rx, np.nan)


def two_sync(syncs: SyncTable, query_ticks: np.ndarray, params: ClockParams) -> ClockEstimate:
    """Return the receptions ``query_ticks`` (n, K) mapped with the two-SYNC skew model.

    The variance is that of t_hat from independent offset errors of the two SYNCs,
    R ((1 + a)^2 + a^2), plus the oscillator wander over the extrapolation.
    """
    stream = TwoSyncStream(params, syncs.anchors, syncs.zeta_ticks, keep_trace=True)
    stream.advance(syncs)
    return ClockEstimate(*stream.estimate(query_ticks), stream.trace())


class TwoSyncStream:
    """The two-SYNC model fed in windows (:class:`workbench.clocks.history.ClockStream`).

    Its state is the SYNC rows so far: a reception's last two SYNCs may be any way back.
    Opened where :data:`~workbench.clocks.history.KEEP_TRACE` is False (or ``keep_trace``
    False), it keeps only the rows later receptions can need
    (:func:`~workbench.clocks.history.horizon_start`) and each column's last two SYNCs before
    them with the count of the others (:meth:`SyncBuffer.fold`), so a window's mapping runs
    over the rows of the horizon, not of the log; a reception older than that is a
    MethodError, and so is asking for the trace.
    """

    def __init__(self, params: ClockParams, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
                 keep_trace: bool | None = None) -> None:
        self.params = params
        self.buffer = SyncBuffer(anchors, zeta_ticks)
        self.keep_trace = KEEP_TRACE.get() if keep_trace is None else keep_trace
        self.dropped = 0  # SYNC rows let go so far

    def advance(self, chunk: SyncTable) -> None:
        """Take the next rows of the SYNC table."""
        self.buffer.append(chunk)

    def estimate(self, query_ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (t_sync, var, status) (n, K) of receptions against the SYNCs so far."""
        t, v, s, rows = _map(self.buffer, query_ticks, self.params)
        if not self.keep_trace:
            self.dropped += self.buffer.fold(horizon_start(self.buffer.table.t_tx_ticks, rows))
        return t, v, s

    @property
    def nbytes(self) -> int:
        """Return the bytes of the stream's state (the SYNC rows held)."""
        return self.buffer.nbytes

    def trace(self) -> pd.DataFrame:
        """Return the clock trace of the SYNCs so far; MethodError once rows were let go."""
        if self.dropped:
            raise no_trace()
        return _trace(self.buffer.table, self.params)

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
              cols: tuple[ClockParams, ...] | None = None) -> None:
        """Take the columns appended to the table (every column's ``anchors``, ``zeta``)."""
        self.buffer.widen(anchors, zeta_ticks)


def _map(
    buffer: SyncBuffer, query_ticks: np.ndarray, params: ClockParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_sync, var, status) (n, K) of :func:`two_sync` against the rows of ``buffer``,
    and (K,) per column the row its earliest query maps from (:meth:`SyncBuffer.count`)."""
    syncs = buffer.table
    t_out, v_out, s_out = empty_estimate(query_ticks.shape)
    first = np.full(syncs.n_anchors, -1, dtype=np.int64)
    r_var = params.sync_var_ticks2
    max_ticks = params.max_extrapolation_s / TICK_S
    min_j = max(params.min_syncs, 2) - 1
    for k in range(syncs.n_anchors):
        heard = np.flatnonzero(~np.isnan(syncs.rx_ticks[:, k]))
        rows = np.flatnonzero(~np.isnan(query_ticks[:, k]))
        q = query_ticks[rows, k]
        rx = syncs.rx_ticks[heard, k]
        t_hat, j, a = two_sync_times(syncs.t_tx_ticks[heard], rx, syncs.zeta_ticks[k], q)
        j_all, first[k] = buffer.count(k, heard, j)
        since = q - rx[np.maximum(j, 0)] if len(heard) else q * np.nan
        status = np.full(len(q), ClockStatus.OK, dtype=np.int8)
        status[j_all < min_j] = ClockStatus.NOT_READY
        status[(status == ClockStatus.OK) & (since > max_ticks)] = ClockStatus.STALE
        ok = status == ClockStatus.OK
        t_out[rows[ok], k] = t_hat[ok]
        wander = offset_noise_ticks2(since[ok], params)
        v_out[rows[ok], k] = r_var * ((1 + a[ok]) ** 2 + a[ok] ** 2) + wander
        s_out[rows, k] = status
    return t_out, v_out, s_out, first


def _trace(syncs: SyncTable, params: ClockParams) -> pd.DataFrame:
    """Return the two-SYNC clock trace: skew of each SYNC pair, innovation = extrapolation error."""
    n, k_count = syncs.rx_ticks.shape
    skew = np.full((n, k_count), np.nan)
    innov = np.full((n, k_count), np.nan)
    offsets = syncs.offsets_ticks()
    for k in range(k_count):
        idx = np.flatnonzero(~np.isnan(syncs.rx_ticks[:, k]))
        if len(idx) < 2:
            continue
        d_tx = np.diff(syncs.t_tx_ticks[idx])
        s = np.diff(offsets[idx, k]) / d_tx  # m - 1, the skew of each pair
        skew[idx[1:], k] = s
        innov[idx[2:], k] = offsets[idx[2:], k] - (offsets[idx[1:-1], k] + s[:-1] * d_tx[1:])
    sigma_off = np.where(np.isnan(syncs.rx_ticks), np.nan, np.sqrt(params.sync_var_ticks2))
    resid = np.where(np.isnan(syncs.rx_ticks), np.nan, 0.0)  # the estimate is the measurement
    return trace_frame(syncs, skew, resid, innov, sigma_off, np.full_like(skew, np.nan))
