"""The mismatched clock filter and smoother: exact at the true model, and what a wrong model costs.

With the model equal to the truth the actual variances are the Riccati and RTS bounds of
analyses/table2/bounds.py; with a wrong model they agree with a Monte Carlo of the
project's own Kalman and RTS clocks (workbench/clocks) on seeded series, within the Monte
Carlo's standard error; the fix RMSE with the claimed weights equal to the actual ones is
the weighted TDoA Cramer-Rao bound.
"""

from __future__ import annotations

import numpy as np
import pytest

from analyses.table2.bounds import clock_variances_ticks2
from analyses.table2.expected import (
    FixGeometry,
    SiteClocks,
    expected_ratios,
    identification_spread,
    true_models,
)
from analyses.table2.mismatch import (
    arrival_variances_m2,
    causal_mismatch_ticks2,
    fix_rmse_m,
    offline_mismatch_ticks2,
    own_clock,
)
from analyses.table2.sessions import session_draws
from workbench.clocks.base import ClockParams
from workbench.solvers.crb import crb_tdoa_weighted

TCXO = (1.2e-19, 1.2e-20)
CRYSTAL = (8.5e-18, 8.5e-19)


@pytest.mark.parametrize(
    ("noise", "sync_s", "lead_s"),
    [(TCXO, 0.1, 0.003), (TCXO, 0.5, 0.407), (CRYSTAL, 0.25, 0.105), (CRYSTAL, 0.5, 0.003)],
)
def test_true_model_gives_exactly_the_riccati_and_rts_bounds(
    noise: tuple[float, float], sync_s: float, lead_s: float
) -> None:
    causal, offline = clock_variances_ticks2(sync_s, lead_s, noise[0], noise[1], 150.0)
    t = own_clock(noise[0], noise[1], 150.0)
    act_c, claim_c = causal_mismatch_ticks2(sync_s, np.array([lead_s]), t, t)
    act_o, claim_o = offline_mismatch_ticks2(sync_s, np.array([lead_s]), t, t)
    assert act_c[0] == pytest.approx(causal, rel=1e-9)
    assert claim_c[0] == pytest.approx(causal, rel=1e-9)
    assert act_o[0] == pytest.approx(offline, rel=1e-8)
    assert claim_o[0] == pytest.approx(offline, rel=1e-8)


def test_a_wrong_model_costs_more_than_the_truth_in_both_directions() -> None:
    t = own_clock(*CRYSTAL, 150.0)
    leads = np.array([0.003, 0.203])
    best = causal_mismatch_ticks2(0.25, leads, t, t)[0]
    best_o = offline_mismatch_ticks2(0.25, leads, t, t)[0]
    for factor in (0.2, 5.0):
        wrong = own_clock(CRYSTAL[0] * factor, CRYSTAL[1] / factor, 150.0)
        assert np.all(causal_mismatch_ticks2(0.25, leads, t, wrong)[0] > best)
        assert np.all(offline_mismatch_ticks2(0.25, leads, t, wrong)[0] > best_o)


def _monte_carlo(
    offline: bool, wrong: ClockParams, seeds: int
) -> tuple[float, float, float, float]:
    """Return (predicted, bound, measured mean, its standard error) arrival variance, m^2.

    Three anchors with the crystal's noise, an ideal sync node, SYNC 250 ms, a RANGE 105 ms
    after each; the clocks run on ``wrong``; the middle SYNCs of each 60 s session (steady
    state) are averaged, one mean per anchor and seed.
    """
    site = SiteClocks(("A1", "A2", "A3"), ((CRYSTAL[0], 0.0, CRYSTAL[1]),) * 3, (0.0, 0.0, 0.0))
    leads = np.array([0.105])
    means = []
    for seed in range(seeds):
        d = session_draws(site, 0.25, 60.0, leads, seed, lambda _: (wrong,) * 3)[int(offline)]
        means.append(np.mean(d.error_m[0, 60:-60] ** 2, axis=0))
    m = np.concatenate(means)
    true = own_clock(*CRYSTAL, 150.0)
    pred, _ = arrival_variances_m2(0.25, leads, [true], [wrong], 150.0, offline)
    best, _ = arrival_variances_m2(0.25, leads, [true], [true], 150.0, offline)
    se = float(np.std(m, ddof=1) / np.sqrt(len(m)))
    return float(pred[0, 0]), float(best[0, 0]), float(np.mean(m)), se


@pytest.mark.parametrize(
    ("offline", "wrong"),
    [
        (False, own_clock(CRYSTAL[0] * 6.0, CRYSTAL[1] / 6.0, 150.0)),  # 1.33x the bound
        (True, own_clock(*CRYSTAL, 1000.0)),  # the smoother hardly minds Q: R 44x, 1.28x
    ],
)
def test_the_clocks_on_a_wrong_model_have_the_predicted_error(
    offline: bool, wrong: ClockParams
) -> None:
    pred, best, mean, se = _monte_carlo(offline, wrong, seeds=12)
    assert abs(mean - pred) < 3.0 * se
    assert pred - best > 4.0 * se  # the check has power: the bound itself would fail it


def test_fix_rmse_with_the_true_weights_is_the_weighted_crb() -> None:
    anchors = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0], [4.0, 6.5]])
    points = np.array([[3.0, 2.5], [5.0, 4.0]])
    var = np.array([[0.01, 0.02, 0.5, 0.015, 0.01], [0.012, 0.02, 0.4, 0.01, 0.011]])
    a3 = np.column_stack([anchors, np.zeros(5)])
    p3 = np.column_stack([points, np.zeros(2)])
    crb2 = [np.mean(np.asarray(crb_tdoa_weighted(a3, p3, np.sqrt(v), 2)) ** 2) for v in var]
    assert fix_rmse_m(anchors, points, var, var) == pytest.approx(np.sqrt(np.mean(crb2)), rel=1e-9)
    equal = np.full_like(var, 0.05)  # every anchor weighted alike: worse than the right weights
    assert fix_rmse_m(anchors, points, var, equal) > fix_rmse_m(anchors, points, var, var)


def test_the_true_model_expects_exactly_the_bound() -> None:
    site = SiteClocks(("A1", "A2", "A3", "A4"), ((*TCXO[:1], 0.0, TCXO[1]),) * 4, (0.0, 0.0, 0.0))
    anchors = np.array([[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0]])
    geo = FixGeometry(anchors, np.array([[3.0, 2.5]]), np.array([0.003]))
    (exp,) = expected_ratios(site, 0.25, 20.0, [geo], range(2), lambda _: true_models(site))
    assert np.allclose(exp.kf, 1.0) and np.allclose(exp.rts, 1.0)


def test_identification_spread_reports_figures_consistent_with_their_errors() -> None:
    # crystal anchors at 100 ms: h0 and h-2 are resolved after 60 s (docs/results.md)
    crystal = (CRYSTAL[0], 0.0, CRYSTAL[1])
    site = SiteClocks(("A1", "A2", "A3"), (crystal,) * 3, (TCXO[0], 0.0, TCXO[1]))
    for term in identification_spread(site, 0.1, 60.0, range(3)):
        res = ~term.bounded
        assert res.mean() > 0.5
        # a resolved figure within 4 of its own standard errors of the truth, in log ratio
        assert np.all(np.abs(np.log(term.ratio[res])) <= 4.0 * term.rel_se[res])
        assert np.all(term.ratio[term.bounded] >= 1.0)  # a bound holds the truth


def test_no_model_beats_the_truth() -> None:
    # the filter and the smoother on the true model are the best linear estimators: any other
    # model's actual variance is at least the bound (random models, factors 1/30-30)
    rng = np.random.default_rng(5)
    t = own_clock(*TCXO, 150.0)
    leads = np.array([0.003, 0.26])
    best_c = causal_mismatch_ticks2(0.3, leads, t, t)[0]
    best_o = offline_mismatch_ticks2(0.3, leads, t, t)[0]
    for f0, f2, fs in np.exp(rng.uniform(-3.4, 3.4, (8, 3))):
        m = own_clock(TCXO[0] * f0, TCXO[1] * f2, 150.0 * np.sqrt(fs))
        assert np.all(causal_mismatch_ticks2(0.3, leads, t, m)[0] >= best_c * (1 - 1e-9))
        assert np.all(offline_mismatch_ticks2(0.3, leads, t, m)[0] >= best_o * (1 - 1e-9))
