"""Forward-TDoA pipelines end to end on seeded logs, against truth and the noise-derived bound.

The generator's clocks have no oscillator noise, so the configured timestamp noise
(sigma = 150 ps = 4.5 cm per stamp, SYNC TX stamps exact) sets every error:

* two-SYNC: an anchor's arrival error is n_i (1 + a) - n_(i-1) a + n_range with a = 0.99 the
  extrapolation ratio, so sigma_eff = sigma sqrt((1 + a)^2 + a^2 + 1) = 2.44 sigma;
* Kalman / RTS on noise-free oscillators: the clock converges, leaving the RANGE stamp: sigma;

and with three anchors in 2-D the fix is exactly determined, so its RMSE is the TDoA CRB
with that per-arrival sigma. Over 500+ fixes the RMSE's relative standard error is about
3 %; the tolerances allow 4 of them (12 %).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from tests.support.tdoa_synth import START_NS, SynthLog, make_log
from workbench.model.constants import C_AIR_M_S
from workbench.replay.run import replay
from workbench.solvers.crb import crb_tdoa

SIGMA_M = 150e-12 * C_AIR_M_S
#: The generator's clocks: no oscillator noise, exact TX stamps (R = one RX stamp).
IDEAL = {
    "clock": {"h0": 0.0, "hm2": 0.0, "sync_var_factor": 1.0},
    "epochs": {"power_bias_correction": False},
}
TOL = 0.12


def _rmse(est: pd.DataFrame, skip: int = 0) -> float:
    ok = (est["status"] == "ok").to_numpy().copy()
    ok[:skip] = False
    return float(np.sqrt(np.mean(est["err_m"].to_numpy()[ok] ** 2)))


def _crb(lg: SynthLog, sigma_m: float, est: pd.DataFrame | None = None) -> float:
    anchors = lg.survey.positions(lg.survey.anchors)
    if est is None:
        return float(crb_tdoa(anchors, np.array([0.0, 2.0, 0.0]), sigma_m, 2))
    ok = (est["status"] == "ok").to_numpy()
    p = est[["truth_x_m", "truth_y_m", "truth_z_m"]].to_numpy()[ok]
    return float(np.sqrt(np.mean(crb_tdoa(anchors, p, sigma_m, 2) ** 2)))


@pytest.fixture(scope="module")
def log60() -> SynthLog:
    return make_log(21, duration_s=60.0)


def test_two_sync_error_is_the_crb_of_its_extrapolated_clock(log60: SynthLog) -> None:
    est = replay(log60, "tdoa-kf", config={**IDEAL, "clock_model": "two-sync"}).estimates
    a = 0.099 / 0.1
    bound = _crb(log60, SIGMA_M * math.sqrt((1 + a) ** 2 + a**2 + 1))
    assert _rmse(est) == pytest.approx(bound, rel=TOL)
    ok = est["status"] == "ok"
    reported = np.sqrt(np.mean((est["cov_xx_m2"] + est["cov_yy_m2"])[ok]))
    assert reported == pytest.approx(bound, rel=0.03)  # the covariance is the model's, not sampled


def test_kalman_clock_leaves_only_the_range_stamps(log60: SynthLog) -> None:
    est = replay(log60, "tdoa-kf", config=IDEAL).estimates
    assert _rmse(est, skip=100) == pytest.approx(_crb(log60, SIGMA_M), rel=TOL)


def test_rts_clock_leaves_only_the_range_stamps(log60: SynthLog) -> None:
    est = replay(log60, "tdoa-rts", config={**IDEAL, "solver": {"kind": "gn"}}).estimates
    assert _rmse(est, skip=100) == pytest.approx(_crb(log60, SIGMA_M), rel=TOL)


def test_lps_clock_is_about_as_good_as_two_sync(log60: SynthLog) -> None:
    # the LPS ratio is 0.9 of the last two-SYNC ratio: its error is within a few % of two-SYNC's
    lps = replay(log60, "tdoa-lps", config={**IDEAL, "solver": {"kind": "gn"}}).estimates
    two = replay(log60, "tdoa", config={**IDEAL, "solver": {"kind": "gn"}}).estimates
    assert _rmse(lps, skip=10) == pytest.approx(_rmse(two, skip=10), rel=TOL)


def test_trf_and_batched_gauss_newton_give_the_same_fixes() -> None:
    lg = make_log(22, duration_s=6.0)
    trf = replay(lg, "tdoa-kf-trf", config=IDEAL).estimates
    gn = replay(lg, "tdoa-kf", config=IDEAL).estimates
    assert (trf["status"] == gn["status"]).all()
    d = np.hypot(trf["x_m"] - gn["x_m"], trf["y_m"] - gn["y_m"])
    assert np.nanmax(d) < 1e-3


def test_chan_equals_least_squares_with_three_anchors(log60: SynthLog) -> None:
    # three anchors in 2-D: both solve the same two equations exactly
    chan = replay(log60, "tdoa-chan", config=IDEAL).estimates
    gn = replay(log60, "tdoa-kf", config=IDEAL).estimates
    d = np.hypot(chan["x_m"] - gn["x_m"], chan["y_m"] - gn["y_m"])
    assert np.nanmax(d) < 1e-3


def test_a_moving_tag_is_tracked_against_interpolated_truth() -> None:
    def circle(t: np.ndarray) -> np.ndarray:
        w = 2 * np.pi / 10.0
        return np.column_stack([2.5 + 1.5 * np.cos(w * t), 2.2 + 1.5 * np.sin(w * t), 0 * t])

    lg = make_log(23, duration_s=60.0, tags={"T1": circle})
    est = replay(lg, "tdoa-kf", config=IDEAL).estimates
    ok = est["status"] == "ok"
    assert ok.mean() > 0.99
    # host time is 1-3 ms after the true time: at 0.94 m/s that adds about 2 mm, far inside TOL
    assert _rmse(est, skip=100) == pytest.approx(_crb(lg, SIGMA_M, est[100:]), rel=TOL)


def test_an_anchor_reboot_costs_two_syncs_then_fixes_recover() -> None:
    lg = make_log(24, duration_s=30.0, reboots={"B": 15.02})
    est = replay(lg, "tdoa-kf", config=IDEAL).estimates
    t_s = (est["t_ns"] - START_NS).to_numpy() * 1e-9  # true time + 1-3 ms of latency
    status = est["status"].astype(str).to_numpy()
    # RANGEs at 15.049 and 15.149 s: B's new clock has 0 and 1 SYNCs (at 15.05 s); 2 are needed
    gap = (t_s > 15.03) & (t_s < 15.2)
    assert gap.sum() == 2
    assert set(status[gap]) == {"clock_not_ready"}
    after = t_s > 20.0
    err = est["err_m"].to_numpy()
    assert (status[after] == "ok").all()
    assert np.sqrt(np.mean(err[after] ** 2)) < 2 * _crb(lg, SIGMA_M)


def test_a_sync_node_reboot_starts_a_new_time_base() -> None:
    lg = make_log(25, duration_s=30.0, reboots={"S": 15.02})
    r = replay(lg, "tdoa-kf", config=IDEAL)
    assert r.counts["sync_clock_segments"] == 2
    est = r.estimates
    t_s = (est["t_ns"] - START_NS).to_numpy() * 1e-9
    after = t_s > 20.0
    assert (est["status"].astype(str).to_numpy()[after] == "ok").all()
    assert np.sqrt(np.mean(est["err_m"].to_numpy()[after] ** 2)) < 2 * _crb(lg, SIGMA_M)


def test_lost_receptions_reject_frames_with_a_reason() -> None:
    lg = make_log(26, duration_s=20.0, loss_prob=0.1)
    est = replay(lg, "tdoa-kf", config=IDEAL).estimates
    status = est["status"].astype(str)
    assert {"ok", "too_few_anchors"} <= set(status)
    # a frame needs all three anchors: P(ok) = 0.9^3 = 0.73 (binomial sd 1.8 % over 200 frames)
    assert (status == "ok").mean() == pytest.approx(0.9**3, abs=0.08)
