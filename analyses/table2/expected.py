"""The RMSE a clock model on identified noise must expect: the identification's own spread, costed.

Many seeded SYNC series of a site (the simulator's oscillators, :func:`workbench.sim.clock.
time_deviation_s`, on its 1 ms grid; one RX stamp per anchor and SYNC) are identified
exactly as a replay identifies them (:func:`workbench.clocks.noise.column_params` with
``noise = "auto"``); each draw's per-anchor model is costed with the mismatched filter and
smoother of :mod:`analyses.table2.mismatch` against the true noise. The ratio of the
resulting fix RMSE to the bound (the same computation with the true model) is what any
run on an estimate of that quality must expect: its mean and spread over the draws.
Identification only, no replay: a draw costs the identification and a few covariance
passes. :func:`identification_spread` gives the identified figures themselves over the same
draws: how often each is resolved, and how far from the truth.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from analyses.table2.mismatch import arrival_variances_m2, fix_rmse_m, own_clock
from workbench.clocks.base import ClockParams, SyncTable
from workbench.clocks.identify import identify_clocks
from workbench.clocks.noise import column_params
from workbench.model.constants import TICK_S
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
        bounds = self.ratio[self.bounded]
        held = np.mean(bounds >= 1.0) if len(bounds) else 1.0
        loose = f"{np.median(bounds):.2f}" if len(bounds) else "-"
        return (
            f"resolved {res.mean():4.0%}, within {within:g}x {inside.mean() if len(r) else 0:4.0%}"
            f" (sd of log ratio {sd:.2f}, median se {np.median(self.rel_se[res]):.2f});"
            f" bounds holding the truth {held:4.0%} of {len(bounds)}, median bound / truth {loose}"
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
