"""Position-error metrics against numpy on known arrays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from analyses.metrics.accuracy import (
    ErrorSummary,
    ErrorTally,
    MetricsError,
    availability,
    cep_m,
    max_m,
    mean_m,
    median_m,
    pct_within,
    position_errors_m,
    rmse_m,
    summarize,
)


def test_errors_are_horizontal_in_2d_and_spatial_in_3d() -> None:
    est = np.array([[3.0, 4.0, 100.0], [1.0, 1.0, np.nan], [0.0, 0.0, 2.0]])
    truth = np.zeros((3, 3))
    np.testing.assert_allclose(position_errors_m(est, truth, 2), [5.0, np.sqrt(2), 0.0])
    got3 = position_errors_m(est, truth, 3)
    np.testing.assert_allclose(got3[[0, 2]], [np.sqrt(25 + 100**2), 2.0])
    assert np.isnan(got3[1])


def test_statistics_match_numpy_on_a_known_array() -> None:
    err = np.array([0.05, 0.10, 0.15, 0.30, np.nan, 0.02, 0.25, np.nan])
    ok = err[np.isfinite(err)]
    assert rmse_m(err) == pytest.approx(np.sqrt(np.mean(ok**2)))
    assert mean_m(err) == pytest.approx(ok.mean())
    assert median_m(err) == pytest.approx(np.median(ok))
    assert cep_m(err, 95) == pytest.approx(np.percentile(ok, 95))
    assert max_m(err) == 0.30
    # within: 0.05, 0.10, 0.02 of all 8 (the two missing fixes count as outside)
    assert pct_within(err, 0.10) == pytest.approx(100 * 3 / 8)
    assert availability(err) == pytest.approx(6 / 8)


def test_hand_computed_summary() -> None:
    err = np.array([0.1, 0.2, 0.3, 0.4])
    s = summarize(err)
    assert s == ErrorSummary(
        n=4, n_valid=4, availability=1.0, rmse_m=pytest.approx(np.sqrt(0.3 / 4)),
        mean_m=pytest.approx(0.25), cep50_m=pytest.approx(0.25), cep95_m=pytest.approx(0.385),
        max_m=0.4, pct_within_10cm=25.0, pct_within_20cm=50.0,
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.n = 5  # type: ignore[misc]


def test_rayleigh_errors_have_the_known_quantiles() -> None:
    # 2-D Gaussian errors with sigma per axis: the radius is Rayleigh, CEP50 = sigma sqrt(2 ln 2),
    # CEP95 = sigma sqrt(2 ln 20), RMSE = sigma sqrt(2). With 200k samples the quantile estimates
    # have relative standard errors near 0.2 %, so 1 % is over 4 sigma.
    rng = np.random.default_rng(1)
    sigma = 0.07
    xy = rng.normal(0.0, sigma, (200_000, 3))
    err = position_errors_m(xy, np.zeros_like(xy), 2)
    s = summarize(err)
    assert s.cep50_m == pytest.approx(sigma * np.sqrt(2 * np.log(2)), rel=0.01)
    assert s.cep95_m == pytest.approx(sigma * np.sqrt(2 * np.log(20)), rel=0.01)
    assert s.rmse_m == pytest.approx(sigma * np.sqrt(2), rel=0.01)
    within = 100 * (1 - np.exp(-(0.1**2) / (2 * sigma**2)))
    assert s.pct_within_10cm == pytest.approx(within, abs=0.5)


def test_empty_and_all_missing_give_nan_not_errors() -> None:
    for err in (np.array([]), np.array([np.nan, np.nan])):
        s = summarize(err)
        assert s.n_valid == 0
        assert np.isnan(s.rmse_m) and np.isnan(s.cep95_m) and np.isnan(s.max_m)
    assert summarize(np.array([np.nan, np.nan])).pct_within_20cm == 0.0
    assert summarize(np.array([np.nan])).availability == 0.0


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: position_errors_m(np.zeros((2, 3)), np.zeros((3, 3)), 2), "must both be"),
        (lambda: position_errors_m(np.zeros((2, 3)), np.zeros((2, 3)), 4), "dims must be"),
        (lambda: rmse_m(np.array([0.1, -0.2])), "errors must be >= 0"),
        (lambda: cep_m(np.array([0.1]), 120), "pct must be in 0..100"),
    ],
)
def test_bad_inputs_raise(call, match: str) -> None:
    with pytest.raises(MetricsError, match=match):
        call()


def test_the_running_tally_gives_the_summary_in_batches() -> None:
    rng = np.random.default_rng(7)
    err = np.linalg.norm(rng.normal(0.0, 0.15, (50_000, 3)), axis=1)  # Maxwell errors, m
    err[::97] = np.nan  # missing fixes
    err[5] = 0.0  # below the bins' span
    err[6] = 3e4  # above it
    tally = ErrorTally(exact_max=20_000)  # kept exactly for the first batches, then binned
    for piece in np.array_split(err, 37):
        tally.add(piece)
    tally.add(np.array([]))
    want = summarize(err)
    assert tally.n == want.n_valid
    assert tally.rmse_m() == pytest.approx(want.rmse_m, rel=1e-12)
    assert (tally.smallest, tally.largest) == (0.0, want.max_m)
    for pct in (1, 50, 95, 99.9):  # bins 0.1 % wide: within 0.05 %, or a neighbouring value
        assert tally.cep_m(pct) == pytest.approx(cep_m(err, pct), rel=1e-3)
    assert tally.cep_m(100) == want.max_m and tally.cep_m(0) == 0.0
    whole = ErrorTally(exact_max=0)
    whole.add(err)
    np.testing.assert_array_equal(whole.counts, tally.counts)


def test_the_tally_is_exact_while_it_keeps_the_errors() -> None:
    rng = np.random.default_rng(8)
    err = np.linalg.norm(rng.normal(0.0, 0.15, (30_000, 3)), axis=1)
    err[::89] = np.nan
    tally = ErrorTally(exact_max=err.size)
    for piece in np.array_split(err, 23):
        tally.add(piece)
    want = summarize(err)
    assert tally.rmse_m() == want.rmse_m
    assert [tally.cep_m(p) for p in (50, 95)] == [want.cep50_m, want.cep95_m]


def test_an_empty_tally_and_a_bad_percentile() -> None:
    tally = ErrorTally()
    tally.add(np.array([np.nan]))
    assert tally.n == 0 and np.isnan(tally.rmse_m()) and np.isnan(tally.cep_m(50))
    with pytest.raises(MetricsError, match="pct must be in 0..100"):
        tally.cep_m(101)
    with pytest.raises(MetricsError, match="errors must be >= 0"):
        tally.add(np.array([-1.0]))
