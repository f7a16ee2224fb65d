"""Seeded clock sessions through the Kalman and RTS clocks: the spread of one 60 s session.

The steady-state cost of :mod:`analyses.table2.expected` leaves out a session's start-up (the
first SYNCs, before the filter has the skew) and its finite length (a 60 s RMSE over clock
errors correlated across SYNCs). Here the whole clock layer runs on seeded series of a site
(:func:`workbench.clocks.kf.run_filter`, :func:`workbench.clocks.rts.smooth`, the identified
or the true per-anchor models), every RANGE reception is mapped, and the fixes are the
linearised weighted TDoA solutions with the clocks' own claimed variances: the spread of
RMSE / bound that one run of that length has. No radio: every anchor hears every frame.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from analyses.table2.expected import (
    GRID_S,
    Expected,
    FixGeometry,
    SiteClocks,
    fix_rmse_on,
    identified_models,
    true_models,
)
from workbench.clocks.base import ClockParams, ClockStatus, SyncTable
from workbench.clocks.kf import causal_map, run_filter
from workbench.clocks.rts import smooth, smoothed_map
from workbench.model.constants import TICK_M, TICK_S
from workbench.sim.clock import time_deviation_s


@dataclass(frozen=True, slots=True)
class SessionDraw:
    """One simulated session's clock errors: per lead, per SYNC, per anchor (m) and claims (m^2)."""

    error_m: np.ndarray
    claimed_m2: np.ndarray
    t_s: np.ndarray


def _session_clocks(
    site: SiteClocks, sync_s: float, duration_s: float, leads_s: np.ndarray, seed: int,
    sigma_ps: float,
) -> tuple[SyncTable, np.ndarray, np.ndarray, np.ndarray]:
    """Return (SYNC table, queries (L, n, K) anchor ticks, truths (L, n) sync ticks, times (L, n)).

    One query per lead after every SYNC; the truth is the sync node's reading at that instant.
    """
    rng = np.random.default_rng(seed)
    n_grid = int(round((duration_s + sync_s) / GRID_S)) + 1
    every = int(round(sync_s / GRID_S))
    idx = np.arange(0, n_grid - every, every)
    lead_idx = np.rint(np.asarray(leads_s) / GRID_S).astype(np.int64)
    xs = time_deviation_s(*site.sync_node, n_grid, GRID_S, rng)[0]
    xa = [time_deviation_s(*h, n_grid, GRID_S, rng)[0] for h in site.noise]
    t = np.arange(n_grid) * GRID_S
    sync_local = t + xs
    local = np.column_stack([t + x for x in xa])
    k = len(site.anchors)
    rx = local[idx] + rng.standard_normal((len(idx), k)) * sigma_ps * 1e-12
    q_at = idx[None, :] + lead_idx[:, None]  # (L, n)
    query = local[q_at] + rng.standard_normal(q_at.shape + (k,)) * sigma_ps * 1e-12
    table = SyncTable(
        anchors=site.anchors,
        t_tx_ticks=(sync_local[idx] - sync_local[idx[0]]) / TICK_S,
        rx_ticks=(rx - rx[0]) / TICK_S,
        zeta_ticks=np.zeros(k),
        t_ns=np.rint(t[idx] * 1e9).astype(np.int64),
    )
    queries = (query - rx[0]) / TICK_S
    truths = (sync_local[q_at] - sync_local[idx[0]]) / TICK_S
    return table, queries, truths, t[q_at]


def session_draws(
    site: SiteClocks,
    sync_s: float,
    duration_s: float,
    leads_s: np.ndarray,
    seed: int,
    models: Callable[[SyncTable], tuple[ClockParams, ...]],
    sigma_ps: float = 150.0,
) -> tuple[SessionDraw, SessionDraw]:
    """Return the clock errors of one seeded session, mapped by the Kalman and the RTS clock.

    ``models`` gives each column's parameters from the session's SYNC table (the identified
    ones, or the truth). Every anchor hears every SYNC; each RANGE reception gets one RX
    stamp of ``sigma_ps``. Entries the clock does not map (not ready) are NaN.
    """
    table, queries, truths, times = _session_clocks(
        site, sync_s, duration_s, leads_s, seed, sigma_ps
    )
    cols = models(table)
    params = ClockParams()
    hist = run_filter(table, params, cols)
    x_s, p_s = smooth(table, hist, params)
    rx = (sigma_ps * 1e-12 / TICK_S) ** 2
    out = []
    for offline in (False, True):
        err, var = np.empty(queries.shape), np.empty(queries.shape)
        for i, q in enumerate(queries):
            if offline:
                t_s, v, st = smoothed_map(table, hist, x_s, p_s, q, params)
            else:
                t_s, v, st = causal_map(
                    table, hist.x_post, hist.p_post, hist.n_meas, hist.shift_ticks, q, params,
                    cols,
                )
            ok = st == ClockStatus.OK
            err[i] = np.where(ok, t_s - truths[i][:, None], np.nan)
            var[i] = np.where(ok, v, np.nan)
        out.append(SessionDraw(err * TICK_M, (var + rx) * TICK_M**2, times))
    return out[0], out[1]


def session_rmse_m(
    draw: SessionDraw, anchors_m: np.ndarray, position: Callable[[np.ndarray], np.ndarray]
) -> float:
    """Return the RMSE, m, of the session's linearised weighted TDoA fixes (every anchor mapped).

    ``position`` maps times (n,) s to the tag's positions (n, D) m.
    """
    ok = np.all(np.isfinite(draw.error_m), axis=-1)
    e, v, t = draw.error_m[ok], draw.claimed_m2[ok], draw.t_s[ok]
    d = position(t)[:, None, :] - anchors_m[None, :, :]
    u = d / np.linalg.norm(d, axis=2, keepdims=True)
    a = np.concatenate([u, np.ones(u.shape[:2] + (1,))], axis=2)
    info = np.einsum("nki,nk,nkj->nij", a, 1.0 / v, a)
    rhs = np.einsum("nki,nk->ni", a, e / v)
    dx = np.linalg.solve(info, rhs[..., None])[..., 0][:, : anchors_m.shape[1]]
    return float(np.sqrt(np.mean(np.sum(dx**2, axis=1))))


def session_ratios(
    site: SiteClocks,
    sync_s: float,
    duration_s: float,
    geometries: Sequence[FixGeometry],
    tracks: Sequence[Callable[[np.ndarray], np.ndarray]],
    seeds: range,
    models: Callable[[SyncTable], tuple[ClockParams, ...]] = identified_models,
) -> list[Expected]:
    """Return, per tag (geometry and track), each seeded session's RMSE / steady-state bound.

    The sessions' own transient (the first SYNCs), their finite length and the
    identification's error are all in it: the spread a single run of that length has.
    """
    best = true_models(site)
    bounds = [
        [fix_rmse_on(site, best, sync_s, g, offline) for offline in (False, True)]
        for g in geometries
    ]
    leads = np.concatenate([g.leads_s for g in geometries])
    split = np.cumsum([len(g.leads_s) for g in geometries])[:-1]
    ratios = np.empty((len(geometries), 2, len(seeds)))
    for i, seed in enumerate(seeds):
        draws = session_draws(site, sync_s, duration_s, leads, seed, models)
        for o, d in enumerate(draws):
            parts = zip(
                np.split(d.error_m, split), np.split(d.claimed_m2, split), np.split(d.t_s, split)
            )
            for j, (e, v, t) in enumerate(parts):
                g = geometries[j]
                rmse = session_rmse_m(SessionDraw(e, v, t), g.anchors_m, tracks[j])
                ratios[j, o, i] = rmse / bounds[j][o]
    return [Expected(r[0], r[1]) for r in ratios]
