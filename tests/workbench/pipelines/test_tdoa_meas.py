"""The measurement-layer pipeline on a seeded Crazyflie-like TDoA log with wrap outliers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import pytest

from tests.support.tdoa_synth import START_NS, survey_of
from workbench.model.errors import MethodError
from workbench.replay.run import replay

#: The Loco Positioning room of the Crazyflie recording (8 anchors, two heights).
LPS_ANCHORS = {
    "A0": (3.48, -2.80, 0.20),
    "A1": (-4.52, -2.83, 0.20),
    "A2": (-4.52, 4.14, 0.20),
    "A3": (3.09, 4.14, 0.20),
    "A4": (3.09, -3.08, 3.05),
    "A5": (-4.05, -3.08, 3.05),
    "A6": (-4.05, 3.68, 3.05),
    "A7": (3.09, 3.56, 3.05),
}
TAG_M = np.array([0.4, -0.3, 1.2])
SIGMA_M = 0.10


@dataclass(frozen=True)
class TdoaLog:
    tdoa: pd.DataFrame
    truth: pd.DataFrame
    survey: object
    rx: pd.DataFrame = field(default_factory=pd.DataFrame)
    tx: pd.DataFrame = field(default_factory=pd.DataFrame)


def make_tdoa_log(seed: int, n: int = 2000, outlier_prob: float = 0.02) -> tuple[TdoaLog, int]:
    """Return (a log of n samples at 180 Hz of consecutive anchor pairs, the number of outliers)."""
    rng = np.random.default_rng(seed)
    names = list(LPS_ANCHORS)
    pos = np.array([LPS_ANCHORS[a] for a in names])
    ia = rng.integers(0, 8, n)
    ib = (ia + rng.integers(1, 8, n)) % 8
    dist = np.linalg.norm(pos - TAG_M, axis=1)
    dd = dist[ib] - dist[ia] + rng.standard_normal(n) * SIGMA_M
    bad = rng.random(n) < outlier_prob
    dd[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(20, 60, bad.sum())  # wrap faults
    t_ns = START_NS + np.rint(np.arange(n) / 180.0 * 1e9).astype(np.int64)
    tdoa = pd.DataFrame(
        {
            "t_ns": t_ns,
            "tag": "T1",
            "anchor_a": np.array(names)[ia],
            "anchor_b": np.array(names)[ib],
            "ddiff_m": dd,
            "var_m2": SIGMA_M**2,
        }
    )
    truth = pd.DataFrame(
        {
            "t_ns": [t_ns[0] - 10**9, t_ns[-1] + 10**9],
            "tag": "T1",
            "x_m": TAG_M[0],
            "y_m": TAG_M[1],
            "z_m": TAG_M[2],
        }
    )
    sync = (0.0, 0.0, 3.0)
    return TdoaLog(tdoa, truth, survey_of(LPS_ANCHORS, sync, dims=3)), int(bad.sum())


def test_every_wrap_outlier_is_rejected_by_the_physical_gate() -> None:
    lg, n_bad = make_tdoa_log(1)
    r = replay(lg, "tdoa-meas")
    assert n_bad > 20
    assert r.counts["samples_gated_physical"] == n_bad  # 20-60 m exceeds every baseline (< 10 m)
    # the residual gate (4 sigma) may drop a few inliers on top: P(|z| > 4) is 6e-5 per sample,
    # but the score is of the fitted residual; allow 0.5 % of the samples
    assert r.counts["samples_gated_residual"] <= 0.005 * len(lg.tdoa)


def test_windowed_fixes_match_their_reported_covariance() -> None:
    # ~18 inlier samples per 100 ms window, sigma 0.1 m: each fix's covariance (J^T W J)^-1 is its
    # error's; over 110 fixes the RMSE's standard error is about 4 %; allow 20 % (robust loss).
    lg, _ = make_tdoa_log(2)
    est = replay(lg, "tdoa-meas").estimates
    ok = est["status"] == "ok"
    assert ok.iloc[:-1].all()  # the last window holds only the last few samples
    rmse = np.sqrt(np.mean(est["err_m"][ok] ** 2))
    reported = np.sqrt(np.mean((est["cov_xx_m2"] + est["cov_yy_m2"] + est["cov_zz_m2"])[ok]))
    assert rmse == pytest.approx(reported, rel=0.2)
    assert (est["seq"] == -1).all()
    m = replay(lg, "tdoa-meas").measurements
    used = m[~m["gated"]]
    distinct = (
        pd.concat(
            [
                used[["fix", "anchor_a"]].set_axis(["fix", "a"], axis=1),
                used[["fix", "anchor_b"]].set_axis(["fix", "a"], axis=1),
            ]
        )
        .astype({"a": str})
        .drop_duplicates()
        .groupby("fix")
        .size()
    )
    np.testing.assert_array_equal(est["n_anchors"].to_numpy(), distinct.to_numpy())


def test_without_gates_and_robust_loss_the_outliers_ruin_the_fixes() -> None:
    lg, _ = make_tdoa_log(3)
    good = replay(lg, "tdoa-meas").estimates
    bad = replay(
        lg,
        "tdoa-meas",
        config={"gating": {"physical": False, "residual_sigma": 0.0}, "solver": {"loss": "linear"}},
    ).estimates
    assert np.sqrt(np.nanmean(bad["err_m"] ** 2)) > 5 * np.sqrt(np.nanmean(good["err_m"] ** 2))


def test_each_sample_is_in_exactly_one_window() -> None:
    lg, _ = make_tdoa_log(4, n=500)
    r = replay(lg, "tdoa-meas")
    assert len(r.measurements) == 500
    assert r.estimates["t_ns"].is_monotonic_increasing


def test_a_log_without_tdoa_rows_is_refused() -> None:
    lg, _ = make_tdoa_log(5, n=10)
    empty = TdoaLog(lg.tdoa.iloc[:0], lg.truth, lg.survey)
    with pytest.raises(MethodError, match="tdoa-meas: the log has no tdoa rows"):
        replay(empty, "tdoa-meas")


def test_pairs_of_unsurveyed_anchors_are_counted_not_used() -> None:
    lg, _ = make_tdoa_log(6, n=300, outlier_prob=0.0)
    tdoa = lg.tdoa.copy()
    tdoa.loc[:9, "anchor_a"] = "A99"
    r = replay(TdoaLog(tdoa, lg.truth, lg.survey), "tdoa-meas")
    assert r.counts["tdoa_samples_unsurveyed"] == 10
    assert len(r.measurements) == 290
