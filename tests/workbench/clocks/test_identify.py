"""Oscillator identification from SYNCs: against the generator's truth, robust to lost, NLOS-biased
and rebooted clocks, one bad crystal kept to its own anchor, and the preset fallback warning.

Tolerances come from the estimator's own standard error (the weighted fit's, which the
number of SYNCs sets): a resolved coefficient must be within 4 of them of the truth (in
log ratio, se / value), and a truth must not exceed a reported upper bound in these seeded
cases; each bound is a one-sided 95 % limit, so over many series the count that fails is
held to the binomial spread of that level.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from clock_synth import oscillator
from scipy.special import chdtri
from scipy.stats import binom

from workbench.clocks.base import ClockParams, NoiseSource, SyncTable
from workbench.clocks.identify import BOUND_LEVEL, NoiseFigure, chi2_quantile, identify_clocks
from workbench.clocks.noise import column_params
from workbench.model.constants import TICK_S

TCXO = (2e-19, 2e-20)


def _syncs(
    seed: int,
    noise: list[tuple[float, float]],
    *,
    n_sync: int = 3000,
    interval_s: float = 0.1,
    sigma_ps: float = 150.0,
    sync_noise: tuple[float, float] = TCXO,
) -> SyncTable:
    """Return a SYNC table: sync node and anchors with the given (h0, h-2), exact TX stamps."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_sync) * interval_s + 1.0
    s_read = oscillator(rng, t, -3e-6, *sync_noise)
    rx = np.empty((n_sync, len(noise)))
    for k, (h0, hm2) in enumerate(noise):
        a_read = oscillator(rng, t, (5.0 + 3 * k) * 1e-6, h0, hm2)
        rx[:, k] = a_read + rng.standard_normal(n_sync) * sigma_ps * 1e-12
    return SyncTable(
        anchors=tuple(f"A{k}" for k in range(len(noise))),
        t_tx_ticks=(s_read - s_read[0]) / TICK_S,
        rx_ticks=(rx - rx[0]) / TICK_S,
        zeta_ticks=np.zeros(len(noise)),
        t_ns=(t * 1e9).astype(np.int64),
    )


def _agrees(fig: NoiseFigure, truth: float) -> bool:
    """Return whether a figure is consistent with the truth (4 standard errors, or a bound)."""
    if fig.upper_bound:
        return truth <= fig.value
    return abs(math.log(fig.value / truth)) <= 4.0 * fig.se / fig.value


def test_identified_noise_matches_the_generator_on_a_mixed_site() -> None:
    # three TCXOs and one crystal with 100x their variances (10x the Allan deviation)
    noise = [TCXO, TCXO, (2e-17, 2e-18), TCXO]
    ident = identify_clocks(_syncs(1, noise))
    for n, (h0, hm2) in zip(ident.columns, noise):
        assert n.identified
        assert _agrees(n.h0, h0), (n.anchor, n.h0, h0)
        assert _agrees(n.hm2, hm2), (n.anchor, n.hm2, hm2)
        assert _agrees(n.sigma_ts_ps, 150.0), (n.anchor, n.sigma_ts_ps)
    # the bad crystal's random-walk FM is resolved and far above the others'
    bad, good = ident.columns[2].hm2, ident.columns[0].hm2
    assert not bad.upper_bound and bad.value > 20 * good.value
    assert ident.common is not None and _agrees(ident.common.hm2, TCXO[1])


def test_a_bad_crystal_gets_its_own_q_and_leaves_the_others_alone() -> None:
    noise = [TCXO, TCXO, (2e-17, 2e-18), TCXO]
    mixed = column_params(_syncs(2, noise), ClockParams())
    alone = column_params(_syncs(2, [TCXO] * 4), ClockParams())
    assert mixed[2].hm2 > 20 * mixed[0].hm2
    for k in (0, 1, 3):
        # the good anchors' figures stay within their own estimator's scatter (factor 2)
        assert 0.5 < mixed[k].hm2 / alone[k].hm2 < 2.0
        assert mixed[k].clock_pair_factor == 1.0


def test_lost_syncs_are_gaps_not_errors() -> None:
    noise = [TCXO] * 3
    s = _syncs(3, noise)
    rng = np.random.default_rng(30)
    rx = s.rx_ticks.copy()
    rx[rng.random(rx.shape) < 0.2] = np.nan
    ident = identify_clocks(SyncTable(s.anchors, s.t_tx_ticks, rx, s.zeta_ticks, s.t_ns))
    for n in ident.columns:
        assert n.n_syncs < 0.85 * 3000
        assert _agrees(n.hm2, TCXO[1]) and _agrees(n.h0, TCXO[0])


def test_nlos_biased_syncs_are_gated_out() -> None:
    # 3 % of receptions late by a lognormal NLOS delay of mean 0.3 m (1 ns)
    noise = [TCXO] * 3
    s = _syncs(4, noise)
    rng = np.random.default_rng(40)
    late = rng.random(s.rx_ticks.shape) < 0.03
    bias_s = rng.lognormal(math.log(1e-9), 0.5, s.rx_ticks.shape)
    rx = s.rx_ticks + np.where(late, bias_s / TICK_S, 0.0)
    ident = identify_clocks(SyncTable(s.anchors, s.t_tx_ticks, rx, s.zeta_ticks, s.t_ns))
    for n in ident.columns:
        assert n.n_syncs < 3000 - 40  # most of the late ones dropped
        assert _agrees(n.sigma_ts_ps, 150.0), n.sigma_ts_ps
        assert _agrees(n.hm2, TCXO[1])


def test_a_column_with_too_few_syncs_falls_back_to_the_preset_with_a_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    s = _syncs(5, [TCXO] * 3, n_sync=600)
    rx = s.rx_ticks.copy()
    rx[20:, 1] = np.nan  # A1 heard only the first 20 SYNCs
    table = SyncTable(s.anchors, s.t_tx_ticks, rx, s.zeta_ticks, s.t_ns)
    with caplog.at_level(logging.WARNING, logger="workbench.clocks.noise"):
        cols = column_params(table, ClockParams())
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "A1" in warnings[0] and "\n" not in warnings[0]
    assert cols[1].noise is NoiseSource.AUTO and cols[1].h0 == 2e-19
    assert cols[1].clock_pair_factor == 2.0  # the preset's pair convention
    assert cols[0].clock_pair_factor == 1.0  # identified


def test_fixed_sources_give_every_column_the_same_figures() -> None:
    s = _syncs(6, [TCXO] * 3, n_sync=200)
    tcxo = column_params(s, ClockParams(noise=NoiseSource.TCXO))
    crystal = column_params(s, ClockParams(noise=NoiseSource.CRYSTAL))
    manual = column_params(s, ClockParams(noise=NoiseSource.MANUAL, h0=1e-18, hm2=3e-20))
    assert {c.h0 for c in tcxo} == {2e-19} and {c.hm2 for c in crystal} == {5e-19}
    assert {(c.h0, c.hm2) for c in manual} == {(1e-18, 3e-20)}


def test_irregular_syncs_are_not_identified() -> None:
    s = _syncs(7, [TCXO] * 3, n_sync=300)
    rng = np.random.default_rng(70)
    t = np.cumsum(rng.uniform(0.05, 0.15, 300)) / TICK_S
    ident = identify_clocks(SyncTable(s.anchors, t - t[0], s.rx_ticks, s.zeta_ticks, s.t_ns))
    assert not any(n.identified for n in ident.columns)


def test_the_whittle_stage_reports_errors_that_match_its_scatter() -> None:
    # 16 seeds of one TCXO anchor (the sync node near-ideal, so its own part is the table):
    # if the reported standard errors are right, the standardized errors are N(0, 1) and
    # their RMS over 16 seeds lies in [0.5, 1.55] with probability 0.998 (chi-square, 16 dof)
    z: dict[str, list[float]] = {"h0": [], "hm2": []}
    for seed in range(16):
        s = _syncs(200 + seed, [TCXO], n_sync=1500, sync_noise=(1e-30, 1e-32))
        n = identify_clocks(s).columns[0]
        for name, fig, truth in (("h0", n.h0, TCXO[0]), ("hm2", n.hm2, TCXO[1])):
            assert not fig.upper_bound
            z[name].append((fig.value - truth) / fig.se)
    for name, values in z.items():
        rms = float(np.sqrt(np.mean(np.square(values))))
        assert 0.5 <= rms <= 1.55, (name, rms, values)


def test_upper_bounds_hold_the_truth_at_their_stated_level() -> None:
    # 15 s of crystals (1.7x the simulator's) at 100 ms: random-walk FM has barely shown, so
    # it is nearly always a bound. Each bound is a one-sided limit at BOUND_LEVEL (or wider),
    # so the count that fails is at most Binomial(n, 1 - BOUND_LEVEL): it stays under that
    # distribution's 99.9th percentile. (Here 2 of the anchors' 82 fail; the Gaussian limits
    # before failed 10 of them.)
    crystal = (8.5e-18, 8.5e-19)
    held: list[bool] = []
    for seed in range(20):
        ident = identify_clocks(_syncs(300 + seed, [crystal] * 4, n_sync=150))
        own = [
            (f, truth)
            for n in ident.columns
            for f, truth in ((n.h0, crystal[0]), (n.hm2, crystal[1]))
        ]
        assert ident.common is not None
        sync = ((ident.common.h0, TCXO[0]), (ident.common.hm2, TCXO[1]))
        held += [truth <= f.value for f, truth in (*own, *sync) if f.upper_bound]
    n = len(held)
    assert n >= 60  # the premise: most of these terms are bounds
    assert held.count(False) <= binom.ppf(0.999, n, 1.0 - BOUND_LEVEL), (held.count(False), n)


def test_the_chi_square_quantiles_match_scipys() -> None:
    # exact (series) to 30 degrees of freedom, the closed form above it within 1.2e-4
    dof = np.concatenate([np.linspace(1.0, 30.0, 59), [31.0, 100.0, 1e3, 1e6]])
    got = chi2_quantile(0.05, dof)
    want = chdtri(dof, 0.95)
    exact = dof <= 30.0
    assert np.allclose(got[exact], want[exact], rtol=1e-6)
    assert np.all(np.abs(got[~exact] / want[~exact] - 1.0) < 1.2e-4)
