"""Seeded clocks for the clock-model tests: a sync node and K anchors with known time bases.

Each oscillator has a constant rate error plus the two-state noise model of RADIO.md
(white FM h0, random-walk FM h-2), sampled exactly on the event grid. A SYNC leaves
the sync node at true time t_i; anchor k reads its own clock at t_i + zeta_k (plus
timestamp noise). A query is a reception at anchor k at a true time; its truth is
the sync node's clock reading at that instant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from workbench.clocks.base import SyncTable
from workbench.model.constants import TICK_S


@dataclass(frozen=True)
class SynthClocks:
    """A generated SYNC table, queries (n, K) in anchor ticks, and their true sync-node times."""

    syncs: SyncTable
    query_ticks: np.ndarray
    truth_ticks: np.ndarray


def oscillator(
    rng: np.random.Generator, t_s: np.ndarray, skew: float, h0: float, hm2: float
) -> np.ndarray:
    """Return the clock reading (seconds) at sorted true times ``t_s`` of one oscillator."""
    q1, q2 = h0 / 2.0, 2.0 * math.pi**2 * hm2
    dt = np.diff(t_s, prepend=t_s[0])
    w_y = rng.standard_normal(len(dt)) * np.sqrt(q2 * dt)
    # phase increment given the frequency increment: cov (q2 dt^2/2), var q1 dt + q2 dt^3/3
    cond_mean = np.where(dt > 0, w_y * (dt / 2.0), 0.0)
    cond_var = q1 * dt + q2 * dt**3 / 3.0 - q2 * dt**3 / 4.0
    y = np.cumsum(w_y) - w_y  # frequency at the start of each step
    w_phi = cond_mean + rng.standard_normal(len(dt)) * np.sqrt(np.maximum(cond_var, 0.0))
    phase = np.cumsum(y * dt + w_phi)
    return t_s * (1.0 + skew) + phase


def make_clocks(
    seed: int,
    *,
    n_sync: int = 400,
    interval_s: float = 0.1,
    query_delay_s: float = 0.099,
    skews_ppm: tuple[float, ...] = (12.0, -7.5, 3.25),
    sync_skew_ppm: float = -4.0,
    h0: float = 2e-19,
    hm2: float = 2e-20,
    sigma_ts_ps: float = 150.0,
    sigma_tx_ps: float | None = None,
    zeta_m: tuple[float, ...] = (3.0, 4.5, 6.1),
    flight_m: tuple[float, ...] = (2.0, 5.0, 3.3),
    drift_ppm_per_s: float = 0.0,
    miss_prob: float = 0.0,
) -> SynthClocks:
    """Return SYNCs every ``interval_s`` and one query per anchor ``query_delay_s`` after each.

    TX stamps get ``sigma_tx_ps`` of noise (default: the same as RX stamps).
    """
    rng = np.random.default_rng(seed)
    c = 299_702_547.0
    k_count = len(skews_ppm)
    t_sync = np.arange(n_sync) * interval_s + 1.0
    zeta_s = np.asarray(zeta_m) / c
    flight_s = np.asarray(flight_m) / c
    sig = sigma_ts_ps * 1e-12
    times = [t_sync]
    for k in range(k_count):
        times += [t_sync + zeta_s[k], t_sync + query_delay_s + flight_s[k]]
    grid = np.unique(np.concatenate(times))
    s_read = oscillator(rng, grid, sync_skew_ppm * 1e-6, h0, hm2)
    sig_tx = sig if sigma_tx_ps is None else sigma_tx_ps * 1e-12
    tx = np.interp(t_sync, grid, s_read) + rng.standard_normal(n_sync) * sig_tx
    rx = np.empty((n_sync, k_count))
    query = np.empty((n_sync, k_count))
    truth = np.empty((n_sync, k_count))
    for k in range(k_count):
        a_read = oscillator(rng, grid, skews_ppm[k] * 1e-6, h0, hm2)
        a_read = a_read + 0.5 * drift_ppm_per_s * 1e-6 * grid**2
        rx[:, k] = np.interp(t_sync + zeta_s[k], grid, a_read) + rng.standard_normal(n_sync) * sig
        t_q = t_sync + query_delay_s + flight_s[k]
        query[:, k] = np.interp(t_q, grid, a_read) + rng.standard_normal(n_sync) * sig
        truth[:, k] = np.interp(t_q, grid, s_read)
    miss = rng.random(rx.shape) < miss_prob
    miss[:3] = False
    rx[miss] = np.nan
    origin = np.floor(rx[0] / TICK_S)
    t0 = np.floor(tx[0] / TICK_S)
    syncs = SyncTable(
        anchors=tuple(f"A{k}" for k in range(k_count)),
        t_tx_ticks=tx / TICK_S - t0,
        rx_ticks=rx / TICK_S - origin,
        zeta_ticks=zeta_s / TICK_S,
        t_ns=(t_sync * 1e9).astype(np.int64),
    )
    return SynthClocks(syncs, query / TICK_S - origin, truth / TICK_S - t0)
