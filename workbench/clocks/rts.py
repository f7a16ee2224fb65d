"""Offline clock smoothing: Rauch-Tung-Striebel over the SYNCs on both sides of a reception.

Only a replay can do this: the SYNCs after a RANGE are in the log. The Kalman filter
of :mod:`workbench.clocks.kf` runs forward; the smoother runs backward,

    J_i = P_i|i F_i+1^T P_i+1|i^-1,   x_i|N = x_i|i + J_i (x_i+1|N - x_i+1|i),
    P_i|N = P_i|i + J_i (P_i+1|N - P_i+1|i) J_i^T,

and a reception at sync time tau between SYNCs i and i+1 gets the smoothed state of
tau itself, as if tau were a step without a measurement:

    x_tau|i = F(tau - t_i) x_i|i,   P_tau|i = F P_i|i F^T + Q(tau - t_i),
    J = P_tau|i F(t_i+1 - tau)^T P_i+1|i^-1,   x_tau|N = x_tau|i + J (x_i+1|N - x_i+1|i).

(This is exact because F and Q compose over sub-intervals.) tau is first taken from
linear interpolation of the smoothed local times around it, then corrected once with
the state at tau.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.clocks.base import (
    ClockEstimate,
    ClockParams,
    ClockStatus,
    KfBackend,
    SyncTable,
    process_noise_ticks,
)
from workbench.clocks.history import sync_rows
from workbench.clocks.kf import (
    KfHistory,
    KfStream,
    causal_map,
    kf_trace,
    last_started_before,
    local_times_ticks,
    run_filter,
)


def smooth(syncs: SyncTable, hist: KfHistory, params: ClockParams) -> tuple[np.ndarray, np.ndarray]:
    """Return the smoothed (x (n, K, 2), P (n, K, 2, 2)), NaN before an anchor's first SYNC."""
    if params.backend is KfBackend.FILTERPY:
        return _smooth_filterpy(syncs, hist, params)
    x_s, p_s = hist.x_post.copy(), hist.p_post.copy()
    gains, f = _gains(syncs, hist)
    dt = np.diff(syncs.t_tx_ticks)
    q = np.stack([process_noise_ticks(dt, c) for c in hist.params], axis=1)  # (n - 1, K, 2, 2)
    a = np.eye(2) - gains @ f  # I - J F
    for i in range(len(syncs.t_tx_ticks) - 2, -1, -1):
        g, gt = gains[i], gains[i].transpose(0, 2, 1)
        x_s[i] = hist.x_post[i] + np.einsum("kab,kb->ka", g, x_s[i + 1] - hist.x_prior[i + 1])
        # P_i|N = P_i|i - J P_i+1|i J^T + J P_i+1|N J^T, written as a sum of PSD terms: the
        # plain form cancels catastrophically right after the wide initial skew prior.
        p_s[i] = a[i] @ hist.p_post[i] @ a[i].transpose(0, 2, 1) + g @ (q[i] + p_s[i + 1]) @ gt
    return _mask_unstarted(hist, x_s, p_s)


def _gains(syncs: SyncTable, hist: KfHistory) -> tuple[np.ndarray, np.ndarray]:
    """Return (J_i (n - 1, K, 2, 2), F_i+1 (n - 1, 1, 2, 2)); J is zero before an anchor starts."""
    dt = np.diff(syncs.t_tx_ticks)
    f = np.zeros((len(dt), 1, 2, 2))
    f[:, 0, 0, 0] = f[:, 0, 1, 1] = 1.0
    f[:, 0, 0, 1] = dt
    p_pred = hist.p_prior[1:].copy()
    p_post = hist.p_post[:-1].copy()
    cold = hist.n_meas[:-1] == 0  # the filter has not started at row i: no smoothing across it
    p_pred[cold] = np.eye(2)
    p_post[cold] = 0.0
    return p_post @ f.transpose(0, 1, 3, 2) @ np.linalg.inv(p_pred), f


def _mask_unstarted(hist: KfHistory, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (x, p) with NaN where the anchor's filter had not started."""
    cold = hist.n_meas == 0
    x[cold] = np.nan
    p[cold] = np.nan
    return x, p


def _smooth_filterpy(
    syncs: SyncTable, hist: KfHistory, params: ClockParams
) -> tuple[np.ndarray, np.ndarray]:
    """Return the smoothed states computed by filterpy's rts_smoother, one anchor at a time."""
    from filterpy.kalman import KalmanFilter

    x_s, p_s = hist.x_post.copy(), hist.p_post.copy()
    dts = np.diff(syncs.t_tx_ticks, prepend=syncs.t_tx_ticks[:1])
    fs = np.zeros((len(dts), 2, 2))
    fs[:, 0, 0] = fs[:, 1, 1] = 1.0
    fs[:, 0, 1] = dts
    kf = KalmanFilter(dim_x=2, dim_z=1)
    for k in range(syncs.n_anchors):
        rows = np.flatnonzero(hist.n_meas[:, k] > 0)
        if len(rows) < 2:
            continue
        qs = process_noise_ticks(dts, hist.params[k])
        xs, ps, _, _ = kf.rts_smoother(
            hist.x_post[rows, k][:, :, None], hist.p_post[rows, k], Fs=fs[rows], Qs=qs[rows]
        )
        x_s[rows, k], p_s[rows, k] = xs[:, :, 0], ps
    return _mask_unstarted(hist, x_s, p_s)


def rts(syncs: SyncTable, query_ticks: np.ndarray, params: ClockParams) -> ClockEstimate:
    """Return the receptions ``query_ticks`` (n, K) mapped with the smoothed (two-sided) clock."""
    hist = run_filter(syncs, params)
    x_s, p_s = smooth(syncs, hist, params)
    t_out, v_out, s_out = smoothed_map(syncs, hist, x_s, p_s, query_ticks, params)
    return ClockEstimate(t_out, v_out, s_out, kf_trace(syncs, hist, x_s, p_s))


def smoothed_map(
    syncs: SyncTable,
    hist: KfHistory,
    x_s: np.ndarray,
    p_s: np.ndarray,
    query_ticks: np.ndarray,
    params: ClockParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_sync, var, status) (n, K): receptions mapped with the smoothed states."""
    t_out, v_out, s_out = causal_map(
        syncs, x_s, p_s, hist.n_meas, hist.shift_ticks, query_ticks, params, hist.params
    )
    local = local_times_ticks(syncs, x_s, hist.shift_ticks)
    n = len(syncs.t_tx_ticks)
    for k in range(syncs.n_anchors):
        rows = np.flatnonzero(s_out[:, k] == ClockStatus.OK)
        j = last_started_before(local[:, k], hist.n_meas[:, k], query_ticks[rows, k])
        inside = (j >= 0) & (j + 1 < n)
        rows, j = rows[inside], j[inside]
        q = query_ticks[rows, k]
        t, v = _interpolate(syncs, hist, x_s, p_s, local, k, j, q, hist.params[k])
        t_out[rows, k], v_out[rows, k] = t, v
    return t_out, v_out, s_out


class FixedLagRtsStream(KfStream):
    """The smoothing clock fed in windows (:class:`workbench.clocks.history.ClockStream`):
    a fixed-lag smoother.

    The forward filter is carried as the Kalman clock's stream carries it (the SYNC rows so
    far and :class:`workbench.clocks.kf.KfFilter`, widened alike); :meth:`estimate`
    runs the backward pass from the last SYNC so far down to the rows its receptions need
    (a margin of ``_BACK_ROWS`` before the earliest), which is exactly the whole-table
    smoother of the SYNCs so far on those rows. A caller that maps a reception only once
    the SYNCs of ``lag`` after it are in (:class:`workbench.pipelines.incremental.
    StreamSolver`) gets the whole-log result but for the SYNCs later than that.
    """

    def _map(self, syncs: SyncTable, hist: KfHistory, query_ticks: np.ndarray, rows: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the receptions smoothed over the SYNCs so far: the backward pass down to
        ``_BACK_ROWS`` before the first row the queries map from (``rows`` (K,):
        :func:`~workbench.clocks.kf.earliest_rows`)."""
        n = len(syncs.t_tx_ticks)
        first = int(np.maximum(rows, 0).min()) if len(query_ticks) and n and rows.size else 0
        lo = max(first - _BACK_ROWS, 0)
        part, h = sync_rows(syncs, lo, len(syncs.t_tx_ticks)), _rows_of(hist, lo)
        x_s, p_s = smooth(part, h, self.params)
        return smoothed_map(part, h, x_s, p_s, query_ticks, self.params)

    def trace(self) -> pd.DataFrame:
        """Return the clock trace of every SYNC so far, smoothed over all of them."""
        syncs, hist = self.buffer.table, self._whole()
        x_s, p_s = smooth(syncs, hist, self.params)
        return kf_trace(syncs, hist, x_s, p_s)


#: SYNC rows smoothed before the last one preceding a window's earliest reception.
_BACK_ROWS = 8


def _rows_of(hist: KfHistory, lo: int) -> KfHistory:
    """Return the history from row ``lo`` on (views)."""
    return KfHistory(hist.shift_ticks, hist.x_prior[lo:], hist.p_prior[lo:], hist.x_post[lo:],
                     hist.p_post[lo:], hist.innov_ticks[lo:], hist.innov_var_ticks2[lo:],
                     hist.n_meas[lo:], hist.params)


def _interpolate(
    syncs: SyncTable,
    hist: KfHistory,
    x_s: np.ndarray,
    p_s: np.ndarray,
    local: np.ndarray,
    k: int,
    j: np.ndarray,
    q: np.ndarray,
    params: ClockParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (t_sync, var) of queries ``q`` of anchor ``k`` between SYNC rows j and j+1."""
    arr0 = syncs.t_tx_ticks[j] + syncs.zeta_ticks[k]
    arr1 = syncs.t_tx_ticks[j + 1] + syncs.zeta_ticks[k]
    frac = (q - local[j, k]) / (local[j + 1, k] - local[j, k])
    dt1 = frac * (arr1 - arr0)
    dt2 = (arr1 - arr0) - dt1
    f1, f2 = _transition(dt1), _transition(dt2)
    x_tau = np.einsum("nab,nb->na", f1, hist.x_post[j, k])
    p_tau = f1 @ hist.p_post[j, k] @ f1.transpose(0, 2, 1) + process_noise_ticks(dt1, params)
    gain = p_tau @ f2.transpose(0, 2, 1) @ np.linalg.inv(hist.p_prior[j + 1, k])
    x_tau = x_tau + np.einsum("nab,nb->na", gain, x_s[j + 1, k] - hist.x_prior[j + 1, k])
    p_tau = p_tau + gain @ (p_s[j + 1, k] - hist.p_prior[j + 1, k]) @ gain.transpose(0, 2, 1)
    local_tau = arr0 + dt1 + hist.shift_ticks[k] + x_tau[:, 0]
    tau = arr0 + dt1 + (q - local_tau) / (1.0 + x_tau[:, 1])
    return tau, p_tau[:, 0, 0]


def _transition(dt: np.ndarray) -> np.ndarray:
    """Return F (n, 2, 2) = [[1, dt], [0, 1]] per entry of ``dt``."""
    f = np.zeros((len(dt), 2, 2))
    f[:, 0, 0] = f[:, 1, 1] = 1.0
    f[:, 0, 1] = dt
    return f
