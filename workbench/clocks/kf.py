"""Kalman-filtered clocks: per anchor state [offset, skew] against the sync node's clock.

State x = [offset_ticks, skew] with offset = anchor local time - sync-node time and
skew = d(offset)/d(sync time) = m - 1. Between SYNCs i-1 and i (dt ticks of sync
time) x' = F x with F = [[1, dt], [0, 1]] and process noise Q from the oscillators
(:func:`workbench.clocks.base.process_noise_ticks`). A SYNC reception measures the
offset, H = [1, 0], with variance R = sync_var_factor * sigma_ts^2.

The filter steps through every SYNC of the table, one clock column at a time (an
anchor that missed a SYNC is only predicted; the model composes exactly, F(a) F(b) =
F(a+b) and Q(a+b) = F(b) Q(a) F(b)^T + Q(b), so this equals predicting across the gap).
The default backend (``"numpy"``: numpy in, numpy out) writes the 2x2 algebra out on
Python floats, a few dozen float operations per step; stepping (K,) numpy vectors
instead costs a microsecond per call and was 4x slower with 8 anchors. ``backend =
"filterpy"`` runs the same filter with ``filterpy.kalman.KalmanFilter``; the default
is about 60x faster, and tests hold the two equal.

Each clock column has its own parameters (:func:`workbench.clocks.noise.column_params`:
with ``noise = "auto"`` its own identified oscillator). Causal: a reception is mapped with
the posterior of the last SYNC before it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.clocks.base import (
    ClockEstimate,
    ClockParams,
    ClockStatus,
    KfBackend,
    SyncTable,
    empty_estimate,
    last_index_before,
    offset_var_after_ticks2,
    process_noise_ticks,
    trace_frame,
)
from workbench.clocks.history import (
    KEEP_TRACE,
    Rows,
    SyncBuffer,
    horizon_start,
    no_trace,
    too_old,
)
from workbench.clocks.noise import column_params, fixed_params
from workbench.model.constants import TICK_S
from workbench.model.errors import MethodError


@dataclass(frozen=True, slots=True)
class KfHistory:
    """Filter states at every SYNC of the table, every anchor.

    ``shift_ticks`` (K,): constant removed from each anchor's offsets (its first one), so
    states stay small; ``x_prior``/``x_post`` (n, K, 2), ``p_prior``/``p_post`` (n, K, 2, 2);
    ``innov_ticks``, ``innov_var_ticks2`` (n, K) NaN where no update; ``n_meas`` (n, K):
    SYNCs received up to and including each row (0 = filter not started); ``params`` (K,):
    each column's parameters (its Q and R).
    """

    shift_ticks: np.ndarray
    x_prior: np.ndarray
    p_prior: np.ndarray
    x_post: np.ndarray
    p_post: np.ndarray
    innov_ticks: np.ndarray
    innov_var_ticks2: np.ndarray
    n_meas: np.ndarray
    params: tuple[ClockParams, ...]


def centred_offsets(syncs: SyncTable) -> tuple[np.ndarray, np.ndarray]:
    """Return (z (n, K), shift (K,)): offsets minus each anchor's first measured offset."""
    z = syncs.offsets_ticks()
    heard = ~np.isnan(z)
    first = np.argmax(heard, axis=0)
    shift = np.where(heard.any(axis=0), z[first, np.arange(z.shape[1])], 0.0)
    return z - shift[None, :], shift


def initial_covariance(params: ClockParams) -> np.ndarray:
    """Return P0 (2, 2): one SYNC's offset variance, the crystal tolerance on the skew."""
    return np.diag([params.sync_var_ticks2, (params.init_skew_sigma_ppm * 1e-6) ** 2])


def run_filter(
    syncs: SyncTable, params: ClockParams, cols: Sequence[ClockParams] | None = None
) -> KfHistory:
    """Return the Kalman filter's history over the SYNC table, with the configured backend.

    ``cols`` (K,): each column's parameters; by default :func:`column_params` of ``params``.
    """
    per_col = tuple(cols) if cols is not None else column_params(syncs, params)
    if params.backend is KfBackend.FILTERPY:
        return _filter_filterpy(syncs, per_col)
    return _filter_numpy(syncs, per_col)


#: Filter components kept per step, in the order of the history arrays.
_COMPONENTS = ("x0", "x1", "p00", "p01", "p11")


def _filter_numpy(syncs: SyncTable, cols: tuple[ClockParams, ...]) -> KfHistory:
    """Return the filter history, one clock column after another (:func:`_filter_column`)."""
    run = KfFilter(cols)
    run.advance(syncs)
    return run.history()


#: One column's filter between steps: x0, x1, p00, p01, p11, started.
_ColumnState = tuple[float, float, float, float, float, bool]


class KfFilter:
    """The numpy-backend filter fed the SYNC table in consecutive row chunks.

    State per clock column: the filter (x, P, started), the shift of its offsets (its first
    measured one) and the SYNCs it has received; plus the last SYNC's TX time (the step to
    the next chunk's first row). The history of every row so far is kept (:meth:`history`):
    a reception maps from the last SYNC before it, however far back. Chunks give exactly
    the one-table result: every step is the same float operations in the same order.
    """

    def __init__(self, cols: tuple[ClockParams, ...]) -> None:
        k_count = len(cols)
        self.cols = cols
        self._shift = np.zeros(k_count)
        self._shifted = np.zeros(k_count, dtype=bool)
        self._state: list[_ColumnState] = []
        for c in cols:
            p0 = initial_covariance(c)
            self._state.append((0.0, 0.0, float(p0[0, 0]), 0.0, float(p0[1, 1]), False))
        self._last_tx: np.ndarray | None = None
        self._count = np.zeros(k_count, dtype=np.int64)
        self._x_prior, self._x_post = Rows((k_count, 2)), Rows((k_count, 2))
        self._p_prior, self._p_post = Rows((k_count, 2, 2)), Rows((k_count, 2, 2))
        self._innov, self._innov_var = Rows((k_count,)), Rows((k_count,))
        self._n_meas = Rows((k_count,), np.int64)

    def advance(self, chunk: SyncTable) -> None:
        """Run every column's filter over the next rows of the SYNC table."""
        z = chunk.offsets_ticks()
        n, k_count = z.shape
        if not n:
            return
        heard = ~np.isnan(z)
        new = ~self._shifted & heard.any(axis=0)
        first = np.argmax(heard, axis=0)
        self._shift[new] = z[first[new], np.flatnonzero(new)]
        self._shifted |= new
        z = z - self._shift[None, :]
        prepend = chunk.t_tx_ticks[:1] if self._last_tx is None else self._last_tx
        dts = np.diff(chunk.t_tx_ticks, prepend=prepend)
        self._last_tx = chunk.t_tx_ticks[-1:]
        prior, post = np.empty((5, n, k_count)), np.empty((5, n, k_count))
        innov, innov_var = np.empty((n, k_count)), np.empty((n, k_count))
        for k in range(k_count):
            q = process_noise_ticks(dts, self.cols[k])
            steps = (dts.tolist(), q[:, 0, 0].tolist(), q[:, 0, 1].tolist(), q[:, 1, 1].tolist())
            pr, po, y, s, self._state[k] = _filter_column(
                z[:, k].tolist(), steps, self.cols[k], self._state[k]
            )
            prior[:, :, k], post[:, :, k] = pr, po
            innov[:, k], innov_var[:, k] = y, s
        n_meas = self._count[None, :] + np.cumsum(heard, axis=0)
        self._count = n_meas[-1].copy()
        self._x_prior.append(_state(prior))
        self._p_prior.append(_cov(prior))
        self._x_post.append(_state(post))
        self._p_post.append(_cov(post))
        self._innov.append(innov)
        self._innov_var.append(innov_var)
        self._n_meas.append(n_meas)

    def widen(self, cols: tuple[ClockParams, ...], t_tx_ticks: np.ndarray) -> None:
        """Append the columns ``cols`` (not heard in the rows so far, whose TX times are
        ``t_tx_ticks``): each filter is predicted over those rows as if it had been there."""
        n = len(t_tx_ticks)
        dts = np.diff(t_tx_ticks, prepend=t_tx_ticks[:1])
        prior, post = np.empty((5, n, len(cols))), np.empty((5, n, len(cols)))
        innov, innov_var = np.empty((n, len(cols))), np.empty((n, len(cols)))
        for j, c in enumerate(cols):
            p0 = initial_covariance(c)
            state = (0.0, 0.0, float(p0[0, 0]), 0.0, float(p0[1, 1]), False)
            q = process_noise_ticks(dts, c)
            steps = (dts.tolist(), q[:, 0, 0].tolist(), q[:, 0, 1].tolist(), q[:, 1, 1].tolist())
            pr, po, y, s, state = _filter_column([math.nan] * n, steps, c, state)
            prior[:, :, j], post[:, :, j] = pr, po
            innov[:, j], innov_var[:, j] = y, s
            self._state.append(state)
        self.cols = self.cols + cols
        self._shift = np.append(self._shift, np.zeros(len(cols)))
        self._shifted = np.append(self._shifted, np.zeros(len(cols), dtype=bool))
        self._count = np.append(self._count, np.zeros(len(cols), dtype=np.int64))
        self._x_prior.widen(_state(prior))
        self._p_prior.widen(_cov(prior))
        self._x_post.widen(_state(post))
        self._p_post.widen(_cov(post))
        self._innov.widen(innov)
        self._innov_var.widen(innov_var)
        self._n_meas.widen(np.zeros((n, len(cols)), dtype=np.int64))

    def drop(self, m: int) -> None:
        """Let go of the history of the first ``m`` rows so far (the state is unchanged)."""
        for rows in (self._x_prior, self._p_prior, self._x_post, self._p_post, self._innov,
                     self._innov_var, self._n_meas):
            rows.drop(m)

    def history(self) -> KfHistory:
        """Return the history of every SYNC row so far (views: valid until the next chunk)."""
        return KfHistory(
            self._shift.copy(),
            self._x_prior.view,
            self._p_prior.view,
            self._x_post.view,
            self._p_post.view,
            self._innov.view,
            self._innov_var.view,
            self._n_meas.view,
            self.cols,
        )


class KfStream:
    """The causal Kalman clock fed in windows (:class:`workbench.clocks.history.ClockStream`).

    ``cols`` (K,): each column's parameters, given up front: a stream cannot identify the
    oscillators from a log it has not seen (``noise = "auto"`` needs them from elsewhere).
    Opened where :data:`~workbench.clocks.history.KEEP_TRACE` is False, it keeps only the
    SYNC rows later receptions can need: from ``KEEP_BEHIND_S`` of SYNC time before the row
    each window's earliest reception maps from (receptions come in time order,
    :func:`~workbench.clocks.history.horizon_start`); one older than that is a MethodError,
    and so is asking for the trace.
    """

    def __init__(
        self,
        params: ClockParams,
        cols: tuple[ClockParams, ...],
        anchors: tuple[str, ...],
        zeta_ticks: np.ndarray,
    ) -> None:
        self.params = params
        self.buffer = SyncBuffer(anchors, zeta_ticks)
        self.filter = KfFilter(cols)
        self.keep_trace = KEEP_TRACE.get()
        self.dropped = 0  # SYNC rows let go so far

    def advance(self, chunk: SyncTable) -> None:
        """Take the next rows of the SYNC table."""
        self.buffer.append(chunk)
        self.filter.advance(chunk)

    def estimate(self, query_ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (t_sync, var, status) (n, K) of receptions against the SYNCs so far."""
        syncs, hist = self.buffer.table, self.filter.history()
        rows = self._earliest(syncs, hist, query_ticks)
        out = self._map(syncs, hist, query_ticks, rows)
        if not self.keep_trace:
            self._prune(syncs, rows)
        return out

    def _map(self, syncs: SyncTable, hist: KfHistory, query_ticks: np.ndarray, rows: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return :meth:`estimate`'s mapping; ``rows`` (K,) :func:`earliest_rows`."""
        return causal_map(syncs, hist.x_post, hist.p_post, hist.n_meas, hist.shift_ticks,
                          query_ticks, self.params, hist.params)

    def _earliest(self, syncs: SyncTable, hist: KfHistory, query_ticks: np.ndarray
                  ) -> np.ndarray:
        """Return :func:`earliest_rows`; MethodError for a query that would map from a row
        let go."""
        rows = earliest_rows(syncs, hist, query_ticks)
        if self.dropped and ((rows < 0) & (hist.n_meas[0] > 0)).any():
            raise too_old()
        return rows

    def _prune(self, syncs: SyncTable, rows: np.ndarray) -> None:
        """Let go of the rows :func:`~workbench.clocks.history.horizon_start` of ``rows`` (K,)
        (the first one the queries mapped from) allows."""
        m = horizon_start(syncs.t_tx_ticks, rows)
        if m > 0:
            self.buffer.drop(m)
            self.filter.drop(m)
            self.dropped += m

    def widen(self, anchors: tuple[str, ...], zeta_ticks: np.ndarray,
              cols: tuple[ClockParams, ...] | None) -> None:
        """Take the columns appended to the table: ``cols`` every column's parameters (None:
        the fixed noise source's for the new ones)."""
        old = len(self.buffer.anchors)
        new = cols[old : len(anchors)] if cols is not None else (fixed_params(self.params),) * (
            len(anchors) - old)
        if len(new) != len(anchors) - old:
            raise MethodError(f"clock parameters for {len(cols or ())} columns; the table has "
                              f"{len(anchors)}")
        self.filter.widen(new, self.buffer.table.t_tx_ticks)
        self.buffer.widen(anchors, zeta_ticks)

    def trace(self) -> pd.DataFrame:
        """Return the clock trace of the SYNCs so far."""
        hist = self._whole()
        return kf_trace(self.buffer.table, hist, hist.x_post, hist.p_post)

    def _whole(self) -> KfHistory:
        """Return the history of every SYNC so far; MethodError once rows were let go."""
        if self.dropped:
            raise no_trace()
        return self.filter.history()


def earliest_rows(syncs: SyncTable, hist: KfHistory, query_ticks: np.ndarray) -> np.ndarray:
    """Return (K,) per column the SYNC row its earliest query ``query_ticks`` (n, K) maps
    from: the last started one before it by the filtered local times (-1: none; the row
    count where the column has no query)."""
    rows = np.full(query_ticks.shape[1], len(syncs.t_tx_ticks), dtype=np.int64)
    if not len(query_ticks) or not len(syncs.t_tx_ticks):
        return rows
    local = local_times_ticks(syncs, hist.x_post, hist.shift_ticks)
    for k in range(query_ticks.shape[1]):
        q = query_ticks[:, k]
        q = q[np.isfinite(q)]
        if len(q):
            rows[k] = last_started_before(local[:, k], hist.n_meas[:, k],
                                          q.min(keepdims=True))[0]
    return rows


def _filter_column(
    z: list[float],
    steps: tuple[list[float], list[float], list[float], list[float]],
    params: ClockParams,
    state: _ColumnState,
) -> tuple[list[list[float]], list[list[float]], list[float], list[float], _ColumnState]:
    """Return (prior, post, innovation, innovation variance, state) of one column's filter.

    ``z`` (n,) centred offsets (NaN: not heard); ``steps`` (dt, q00, q01, q11) per SYNC;
    ``state`` the filter before the first step (x = 0 and P0, not started, for a new one);
    prior and post are the five components of :data:`_COMPONENTS`, each (n,). Until its
    first SYNC the column is predicted from x = 0 and P0, then initialised on it; the
    update is the Joseph form (I - K H) P (I - K H)^T + K R K^T with H = [1, 0].
    """
    n, r_var = len(z), params.sync_var_ticks2
    p_init = initial_covariance(params)
    pi00, pi11 = float(p_init[0, 0]), float(p_init[1, 1])
    prior, post = [[0.0] * n for _ in _COMPONENTS], [[0.0] * n for _ in _COMPONENTS]
    a0, a1, a2, a3, a4 = prior  # locals: the loop runs once per SYNC and column
    b0, b1, b2, b3, b4 = post
    innov, innov_var = [math.nan] * n, [math.nan] * n
    x0, x1, p00, p01, p11, started = state
    for i, (dt, q00, q01, q11, zi) in enumerate(zip(*steps, z)):
        x0 = x0 + dt * x1
        p00, p01, p11 = p00 + 2.0 * dt * p01 + dt * dt * p11 + q00, p01 + dt * p11 + q01, p11 + q11
        a0[i], a1[i], a2[i], a3[i], a4[i] = x0, x1, p00, p01, p11
        if zi == zi and started:  # a SYNC heard (not NaN): update
            y, s = zi - x0, p00 + r_var
            k0, k1 = p00 / s, p01 / s
            x0, x1, a = x0 + k0 * y, x1 + k1 * y, 1.0 - k0
            p00, p01, p11 = (
                a * a * p00 + k0 * k0 * r_var,
                a * (p01 - k1 * p00) + k0 * k1 * r_var,
                p11 - 2.0 * k1 * p01 + k1 * k1 * (p00 + r_var),
            )
            innov[i], innov_var[i] = y, s
        elif zi == zi:  # the first SYNC heard: initialise on it
            x0, x1, p00, p01, p11, started = zi, 0.0, pi00, 0.0, pi11, True
        b0[i], b1[i], b2[i], b3[i], b4[i] = x0, x1, p00, p01, p11
    return prior, post, innov, innov_var, (x0, x1, p00, p01, p11, started)


def _state(h: np.ndarray) -> np.ndarray:
    """Return (n, K, 2) states from the component histories (5, n, K)."""
    return np.stack([h[0], h[1]], axis=-1)


def _cov(h: np.ndarray) -> np.ndarray:
    """Return (n, K, 2, 2) symmetric covariances from the component histories (5, n, K)."""
    row0 = np.stack([h[2], h[3]], axis=-1)
    row1 = np.stack([h[3], h[4]], axis=-1)
    return np.stack([row0, row1], axis=-2)


def _filter_filterpy(syncs: SyncTable, cols: tuple[ClockParams, ...]) -> KfHistory:
    """Return the filter history computed with filterpy's KalmanFilter, one anchor at a time."""
    from filterpy.kalman import KalmanFilter

    z, shift = centred_offsets(syncs)
    n, k_count = z.shape
    xa, xb = np.full((n, k_count, 2), np.nan), np.full((n, k_count, 2), np.nan)
    pa = np.tile(np.eye(2), (n, k_count, 1, 1))
    pb = pa.copy()
    innov, innov_var = np.full((n, k_count), np.nan), np.full((n, k_count), np.nan)
    dts = np.diff(syncs.t_tx_ticks, prepend=syncs.t_tx_ticks[:1])
    for k in range(k_count):
        heard = np.flatnonzero(~np.isnan(z[:, k]))
        if not len(heard):
            continue
        params = cols[k]
        qs = process_noise_ticks(dts, params)
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[params.sync_var_ticks2]])
        kf.x = np.array([[z[heard[0], k]], [0.0]])
        kf.P = initial_covariance(params)
        for i in range(heard[0], n):
            if i > heard[0]:
                kf.predict(F=np.array([[1.0, dts[i]], [0.0, 1.0]]), Q=qs[i])
            xa[i, k], pa[i, k] = kf.x[:, 0], kf.P
            if i > heard[0] and not np.isnan(z[i, k]):
                kf.update(np.array([[z[i, k]]]))
                innov[i, k], innov_var[i, k] = kf.y[0, 0], kf.S[0, 0]
            xb[i, k], pb[i, k] = kf.x[:, 0], kf.P
    n_meas = np.cumsum(~np.isnan(z), axis=0)
    return KfHistory(shift, xa, pa, xb, pb, innov, innov_var, n_meas, cols)


def local_times_ticks(syncs: SyncTable, hist_x: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Return (n, K): each anchor's local time of each SYNC according to states ``hist_x``."""
    arrival = syncs.t_tx_ticks[:, None] + syncs.zeta_ticks[None, :]
    return arrival + shift[None, :] + hist_x[:, :, 0]


def map_from_states(
    syncs: SyncTable,
    x: np.ndarray,
    p: np.ndarray,
    local: np.ndarray,
    j: np.ndarray,
    k: int,
    q: np.ndarray,
    params: ClockParams,
) -> tuple[np.ndarray, np.ndarray]:
    """Return (t_sync, var) of queries ``q`` of anchor ``k`` extrapolated from SYNC rows ``j``.

    tau = arrival_j + (q - local_j) / (1 + skew_j); the variance is the offset variance
    propagated over tau - arrival_j.
    """
    arrival = syncs.t_tx_ticks[j] + syncs.zeta_ticks[k]
    # take() on the anchor's column: numpy's slow path is fancy indexing with a scalar mixed in
    since = (q - local[:, k].take(j)) / (1.0 + x[:, k, 1].take(j))
    var = offset_var_after_ticks2(p[:, k].take(j, axis=0), since, params)
    return arrival + since, var


def last_started_before(local_k: np.ndarray, n_meas_k: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Return, per query, the last started SYNC row whose local time precedes it (-1: none)."""
    started = np.flatnonzero(n_meas_k > 0)
    if not len(started):
        return np.full(len(q), -1)
    pos = last_index_before(local_k[started], q)
    return np.where(pos >= 0, started[np.maximum(pos, 0)], -1)


def classify(n_meas_j: np.ndarray, since_ticks: np.ndarray, params: ClockParams) -> np.ndarray:
    """Return ClockStatus codes for queries with ``n_meas_j`` SYNCs received before them."""
    status = np.full(len(n_meas_j), ClockStatus.OK, dtype=np.int8)
    status[n_meas_j < params.min_syncs] = ClockStatus.NOT_READY
    stale = since_ticks > params.max_extrapolation_s / TICK_S
    status[(status == ClockStatus.OK) & stale] = ClockStatus.STALE
    return status


def causal_map(
    syncs: SyncTable,
    x: np.ndarray,
    p: np.ndarray,
    n_meas: np.ndarray,
    shift: np.ndarray,
    query_ticks: np.ndarray,
    params: ClockParams,
    cols: Sequence[ClockParams],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_sync, var, status) (n, K): each query mapped from the SYNC state before it.

    ``cols`` (K,): each column's parameters (its process noise over the extrapolation).
    """
    local = local_times_ticks(syncs, x, shift)
    t_out, v_out, s_out = empty_estimate(query_ticks.shape)
    for k in range(syncs.n_anchors):
        rows = np.flatnonzero(~np.isnan(query_ticks[:, k]))
        if not len(rows):
            continue
        q = query_ticks[rows, k]
        j = last_started_before(local[:, k], n_meas[:, k], q)
        jj = np.maximum(j, 0)
        t_sync, var = map_from_states(syncs, x, p, local, jj, k, q, cols[k])
        since = t_sync - (syncs.t_tx_ticks[jj] + syncs.zeta_ticks[k])
        status = classify(np.where(j >= 0, n_meas[:, k].take(jj), 0), since, params)
        ok = status == ClockStatus.OK
        # one write per column (a slice when every frame has a query); rows not OK stay NaN
        at = slice(None) if len(rows) == len(query_ticks) else rows
        t_out[at, k] = np.where(ok, t_sync, np.nan)
        v_out[at, k] = np.where(ok, var, np.nan)
        s_out[at, k] = status
    return t_out, v_out, s_out


def kalman(syncs: SyncTable, query_ticks: np.ndarray, params: ClockParams) -> ClockEstimate:
    """Return the receptions ``query_ticks`` (n, K) mapped with the causal Kalman clock."""
    hist = run_filter(syncs, params)
    t, v, s = causal_map(
        syncs,
        hist.x_post,
        hist.p_post,
        hist.n_meas,
        hist.shift_ticks,
        query_ticks,
        params,
        hist.params,
    )
    return ClockEstimate(t, v, s, kf_trace(syncs, hist, hist.x_post, hist.p_post))


def kf_trace(syncs: SyncTable, hist: KfHistory, x: np.ndarray, p: np.ndarray) -> pd.DataFrame:
    """Return the clock trace of states ``x``, ``p`` (filtered or smoothed) and the innovations."""
    z, _ = centred_offsets(syncs)
    return trace_frame(
        syncs,
        skew=x[:, :, 1],
        resid_ticks=z - x[:, :, 0],
        innov_ticks=hist.innov_ticks,
        sigma_offset_ticks=np.sqrt(np.maximum(p[:, :, 0, 0], 0.0)),
        sigma_skew=np.sqrt(np.maximum(p[:, :, 1, 1], 0.0)),
    )
