"""The RMSE a clock model on identified noise must expect: the identification's own spread, costed.

Many seeded SYNC series of a site (the simulator's oscillators, :func:`workbench.sim.clock.
time_deviation_s`, on its 1 ms grid; one RX stamp per anchor and SYNC) are identified
exactly as a replay identifies them (:func:`workbench.clocks.noise.column_params` with
``noise = "auto"``); each draw's per-anchor model is costed with the mismatched filter and
smoother of :mod:`analyses.table2.mismatch` against the true noise. The ratio of the
resulting fix RMSE to the bound (the same computation with the true model) is what any
run on an estimate of that quality must expect: its mean and spread over the draws.
Identification only, no replay: a draw costs the identification and a few covariance
passes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from analyses.table2.mismatch import arrival_variances_m2, fix_rmse_m, own_clock
from workbench.clocks.base import ClockParams, ClockStatus, SyncTable
from workbench.clocks.identify import identify_clocks
from workbench.clocks.kf import causal_map, run_filter
from workbench.clocks.noise import column_params
from workbench.clocks.rts import smooth, smoothed_map
from workbench.model.constants import TICK_M, TICK_S
from workbench.sim.clock import time_deviation_s

#: The simulator's oscillator grid, s.
GRID_S = 1e-3


@dataclass(frozen=True, slots=True)
class SiteClocks:
    """A site's clocks: (h0, h-1, h-2) per anchor (in order) and of the sync node."""

    anchors: tuple[str, ...]
    noise: tuple[tuple[float, float, float], ...]
    sync_node: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Expected:
    """RMSE / bound of each draw (D,), causal (kf) and offline (rts)."""

    kf: np.ndarray
    rts: np.ndarray

    def text(self) -> str:
        """Return 'mean +- sd (5-95 %: lo-hi)' of both."""
        return "   ".join(
            f"{name} {np.mean(r):.3f} +- {np.std(r, ddof=1):.3f} "
            f"(90 %: {np.quantile(r, 0.05):.2f}-{np.quantile(r, 0.95):.2f})"
            for name, r in (("kf", self.kf), ("rts", self.rts))
        )


def sync_series(
    site: SiteClocks, sync_s: float, duration_s: float, seed: int, sigma_ps: float = 150.0
) -> SyncTable:
    """Return a seeded SYNC table of the site: every anchor hears every SYNC."""
    rng = np.random.default_rng(seed)
    n_grid = int(round(duration_s / GRID_S)) + 1
    every = int(round(sync_s / GRID_S))
    idx = np.arange(0, n_grid, every)
    t = idx * GRID_S

    def phase(h: tuple[float, float, float]) -> np.ndarray:
        return time_deviation_s(h[0], h[1], h[2], n_grid, GRID_S, rng)[0][idx]

    tx = t + phase(site.sync_node)
    rx = np.column_stack([t + phase(h) for h in site.noise])
    rx = rx + rng.standard_normal(rx.shape) * sigma_ps * 1e-12
    return SyncTable(
        anchors=site.anchors,
        t_tx_ticks=(tx - tx[0]) / TICK_S,
        rx_ticks=(rx - rx[0]) / TICK_S,
        zeta_ticks=np.zeros(len(site.anchors)),
        t_ns=np.rint(t * 1e9).astype(np.int64),
    )


def identified_models(table: SyncTable) -> tuple[ClockParams, ...]:
    """Return the per-anchor filter parameters a replay with ``noise = "auto"`` would use."""
    return column_params(table, ClockParams())


@dataclass(frozen=True, slots=True)
class FixGeometry:
    """Where the fixes are: anchors (K, D) m, tag points (n, D) m, leads after a SYNC (L,) s."""

    anchors_m: np.ndarray
    points_m: np.ndarray
    leads_s: np.ndarray


def fix_rmse_on(
    site: SiteClocks,
    models: Sequence[ClockParams],
    sync_s: float,
    geometry: FixGeometry,
    offline: bool,
    sigma_ps: float = 150.0,
) -> float:
    """Return the fix RMSE, m, of clocks run on ``models`` (per anchor) at the site's true noise."""
    true = [own_clock(h[0], h[2], sigma_ps) for h in site.noise]
    g = geometry
    act, claim = arrival_variances_m2(sync_s, g.leads_s, true, list(models), sigma_ps, offline)
    return fix_rmse_m(g.anchors_m, g.points_m, act, claim)


def true_models(site: SiteClocks, sigma_ps: float = 150.0) -> tuple[ClockParams, ...]:
    """Return each anchor's own true clock: the models of the bound."""
    return tuple(own_clock(h[0], h[2], sigma_ps) for h in site.noise)


def expected_ratios(
    site: SiteClocks,
    sync_s: float,
    duration_s: float,
    geometries: Sequence[FixGeometry],
    seeds: range,
    identify: Callable[[SyncTable], tuple[ClockParams, ...]] = identified_models,
) -> list[Expected]:
    """Return, per geometry, the RMSE / bound of every seed's identified models."""
    best = true_models(site)
    bounds = [
        [fix_rmse_on(site, best, sync_s, g, offline) for offline in (False, True)]
        for g in geometries
    ]
    ratios = np.empty((len(geometries), 2, len(seeds)))
    for i, seed in enumerate(seeds):
        models = identify(sync_series(site, sync_s, duration_s, seed))
        for j, g in enumerate(geometries):
            for o, offline in enumerate((False, True)):
                rmse = fix_rmse_on(site, models, sync_s, g, offline)
                ratios[j, o, i] = rmse / bounds[j][o]
    return [Expected(r[0], r[1]) for r in ratios]


def site_clocks(noise: Mapping[str, tuple[float, float, float]], sync_node: str) -> SiteClocks:
    """Return the SiteClocks of a mapping node -> (h0, h-1, h-2), the sync node named."""
    anchors = tuple(n for n in noise if n != sync_node)
    return SiteClocks(anchors, tuple(noise[a] for a in anchors), noise[sync_node])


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


@dataclass(frozen=True, slots=True)
class Spread:
    """Identified / true of one term over draws and anchors: value, bounded flag, se / value."""

    ratio: np.ndarray
    bounded: np.ndarray
    rel_se: np.ndarray

    def text(self, within: float) -> str:
        """Return the share resolved, the share of those within ``within``x, their spread, and
        the share of the bounds that hold the truth."""
        res = ~self.bounded
        r = self.ratio[res]
        inside = np.abs(np.log(r)) <= np.log(within)
        sd = np.std(np.log(r), ddof=1) if len(r) > 1 else float("nan")
        held = np.mean(self.ratio[self.bounded] >= 1.0) if self.bounded.any() else 1.0
        return (
            f"resolved {res.mean():4.0%}, within {within:g}x {inside.mean() if len(r) else 0:4.0%}"
            f" (sd of log ratio {sd:.2f}, median se {np.median(self.rel_se[res]):.2f});"
            f" bounds holding the truth {held:4.0%}"
        )


def identification_spread(
    site: SiteClocks, sync_s: float, duration_s: float, seeds: range
) -> tuple[Spread, Spread]:
    """Return the (h0, h-2) identified / true of every anchor over seeded SYNC series."""
    out: list[list[tuple[float, bool, float]]] = [[], []]
    for seed in seeds:
        ident = identify_clocks(sync_series(site, sync_s, duration_s, seed))
        for noise, truth in zip(ident.columns, site.noise):
            for i, (fig, true) in enumerate(((noise.h0, truth[0]), (noise.hm2, truth[2]))):
                out[i].append((fig.value / true, fig.upper_bound, fig.se / fig.value))
    h0, hm2 = (np.array(o) for o in out)
    return (
        Spread(h0[:, 0], h0[:, 1].astype(bool), h0[:, 2]),
        Spread(hm2[:, 0], hm2[:, 1].astype(bool), hm2[:, 2]),
    )
