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
from workbench.model.constants import TICK_S


def lps_ratios(
    d_tx: np.ndarray, d_rx: np.ndarray, params: ClockParams
) -> tuple[np.ndarray, np.ndarray]:
    """Return (ratio, accepted) after each consecutive-SYNC candidate d_tx / d_rx (m - 1,).

    ``ratio`` is NaN until the first plausible candidate.
    """
    accept = params.lps_accept_ppm * 1e-6
    spec = params.lps_max_skew_ppm * 1e-6
    blend = params.lps_blend_old
    ratio, bucket = float("nan"), 0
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
    return out, ok


def lps(syncs: SyncTable, query_ticks: np.ndarray, params: ClockParams) -> ClockEstimate:
    """Return the receptions ``query_ticks`` (n, K) mapped with the LPS clock-ratio estimator."""
    t_out, v_out, s_out = empty_estimate(query_ticks.shape)
    n, k_count = syncs.rx_ticks.shape
    skew, innov = np.full((n, k_count), np.nan), np.full((n, k_count), np.nan)
    accepted = np.zeros((n, k_count), dtype=bool)
    r_var = params.sync_var_ticks2
    for k in range(k_count):
        idx = np.flatnonzero(~np.isnan(syncs.rx_ticks[:, k]))
        if len(idx) < 2:
            s_out[~np.isnan(query_ticks[:, k]), k] = ClockStatus.NOT_READY
            continue
        rx, tx = syncs.rx_ticks[idx, k], syncs.t_tx_ticks[idx]
        ratio, ok = lps_ratios(np.diff(tx), np.diff(rx), params)
        ratio = np.concatenate([[np.nan], ratio])  # the ratio in force after each SYNC
        ok = np.concatenate([[False], ok])
        skew[idx, k] = 1.0 / ratio - 1.0
        accepted[idx, k] = ok
        innov[idx[2:], k] = (tx[1:-1] + np.diff(rx)[1:] * ratio[1:-1]) - tx[2:]
        rows = np.flatnonzero(~np.isnan(query_ticks[:, k]))
        q = query_ticks[rows, k]
        j = last_index_before(rx, q)
        jj = np.maximum(j, 0)
        since = q - rx[jj]
        status = np.full(len(q), ClockStatus.OK, dtype=np.int8)
        status[(j < max(params.min_syncs, 2) - 1) | np.isnan(ratio[jj])] = ClockStatus.NOT_READY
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
    resid = np.where(np.isnan(syncs.rx_ticks), np.nan, 0.0)
    sigma = np.full((n, k_count), np.nan)
    trace = trace_frame(syncs, skew, resid, innov, sigma, sigma, accepted)
    return ClockEstimate(t_out, v_out, s_out, trace)
