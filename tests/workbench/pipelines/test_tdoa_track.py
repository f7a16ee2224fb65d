"""The track methods on seeded logs with known truth: tdoa-track/-smooth, the measurement layer,
twr-smooth on real data, the fixed output rate and bad [track] values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.support.paths import REAL
from tests.support.tdoa_synth import SQUARE_ANCHORS, make_log
from tests.workbench.pipelines.test_tdoa_meas import TAG_M, make_tdoa_log
from workbench.importers.labyrinth import import_labyrinth
from workbench.logformat.reader import read_log
from workbench.model.errors import MethodError
from workbench.pipelines.output import VELOCITY_COLUMNS
from workbench.replay.run import replay


def _circle(t_s: np.ndarray) -> np.ndarray:
    w = 1.5 / 1.8  # 1.5 m/s on a 1.8 m radius
    return np.stack([3 + 1.8 * np.cos(w * t_s), 2.5 + 1.8 * np.sin(w * t_s), 0 * t_s], -1)


@pytest.fixture(scope="module")
def moving():
    # 50 ms SYNCs, one RANGE 49 ms after each: a 20 Hz tag at 1.5 m/s in a 6 m x 5 m room
    return make_log(7, anchors=SQUARE_ANCHORS, tags={"T1": _circle}, sync_interval_s=0.05,
                    range_delay_s=0.049, duration_s=20.0, loss_prob=0.02)


def _rmse(result) -> float:
    e = result.estimates
    ok = (e["status"] == "ok") & (e["t_ns"] > e["t_ns"].min() + 2e9)  # after start-up
    return float(np.sqrt(np.mean(e.loc[ok, "err_m"] ** 2)))


def test_track_beats_the_snapshot_fixes_of_the_same_clock(moving) -> None:
    kf, track = _rmse(replay(moving, "tdoa-kf")), _rmse(replay(moving, "tdoa-track"))
    rts, smooth = _rmse(replay(moving, "tdoa-rts")), _rmse(replay(moving, "tdoa-smooth"))
    assert track < 0.8 * kf
    assert smooth < 0.6 * rts


def test_imm_track_beats_the_snapshot_fixes_and_its_smoother_is_refused(moving) -> None:
    imm = {"track": {"model": "imm"}}
    kf, track = _rmse(replay(moving, "tdoa-kf")), _rmse(replay(moving, "tdoa-track", config=imm))
    assert track < 0.8 * kf
    with pytest.raises(MethodError, match="imm.*no smoother"):
        replay(moving, "tdoa-smooth", config=imm)


def test_track_estimates_carry_velocity_and_a_fixed_rate_on_request(moving) -> None:
    r = replay(moving, "tdoa-smooth", config={"track": {"rate_hz": 10.0}})
    e = r.estimates
    assert set(VELOCITY_COLUMNS) <= set(e.columns)
    step = np.diff(e["t_ns"].to_numpy())
    np.testing.assert_allclose(step, 1e8, atol=2)
    ok = e[(e["status"] == "ok") & (e["t_ns"] > e["t_ns"].min() + 2e9)]
    speed = np.hypot(ok["vx_mps"], ok["vy_mps"])
    assert abs(float(speed.median()) - 1.5) < 0.1
    assert len(r.measurements) and {"gated", "residual_m"} <= set(r.measurements.columns)


def test_meas_track_rejects_wrap_outliers_and_holds_a_static_tag() -> None:
    lg, n_bad = make_tdoa_log(3)
    for method in ("tdoa-meas-track", "tdoa-meas-smooth"):
        r = replay(lg, method)
        e = r.estimates[r.estimates["status"] == "ok"]
        final = e[["x_m", "y_m", "z_m"]].to_numpy()[-1]
        # a static tag after 2000 samples of 0.1 m: well within 0.1 m
        assert np.linalg.norm(final - TAG_M) < 0.1
        assert r.counts["samples_gated_physical"] == n_bad


def _last_ok(result) -> np.ndarray:
    e = result.estimates
    cols = ["x_m", "y_m", "z_m", *(c for c in e.columns if c.startswith("cov_"))]
    return e.loc[e["status"] == "ok", cols].to_numpy()[-1]


def test_smoothed_last_epoch_is_the_causal_one(moving) -> None:
    # No measurement follows the last epoch, so the smoothed state there is the causal one,
    # covariance included. A backward filter started from a snapshot fix of the samples the
    # forward filter already used counts them twice there: a different state and a smaller
    # covariance than the data support (0.297 -> 0.341 m on log05's final fix).
    causal = {"track": {"mode": "filter"}}  # the same method (clock model), not smoothed
    lg, _ = make_tdoa_log(3, n=1998)  # ends on a full 100 ms window: 18 samples at 180 Hz
    for data, method in ((lg, "tdoa-meas-smooth"), (moving, "tdoa-smooth")):
        np.testing.assert_allclose(_last_ok(replay(data, method)),
                                   _last_ok(replay(data, method, config=causal)),
                                   rtol=1e-9, atol=1e-12)


def test_crazyflie_log05_final_fix_is_near_the_origin(tmp_path: Path) -> None:
    from workbench.importers.crazyflie import import_crazyflie

    data = REAL / "crazyflie-log05"
    out = tmp_path / "cf.mcap"
    import_crazyflie(data / "log05", data / "anchor_positions.yaml", out)
    cf05 = read_log(out)
    for method in ("tdoa-meas-track", "tdoa-meas-smooth"):
        r = replay(cf05, method)
        e = r.estimates[r.estimates["status"] == "ok"]
        assert np.linalg.norm(e[["x_m", "y_m", "z_m"]].to_numpy()[-1]) < 0.30


def test_twr_smooth_beats_twr_ekf_on_the_labyrinth(tmp_path: Path) -> None:
    path = tmp_path / "lab.mcap"
    import_labyrinth(REAL / "labyrinth-twr", path)
    lab = read_log(path)
    assert _rmse(replay(lab, "twr-smooth")) < 0.8 * _rmse(replay(lab, "twr-ekf"))


@pytest.mark.parametrize("key,value,match", [
    ("rate_hz", -1.0, "track.rate_hz"),
    ("psd", 0.0, "psd"),
    ("model", "kalman", "track.model"),
    ("colour", 1, "track.colour"),
    ("adapt_min", 2.0, "adapt_min"),
    ("adapt_tau_s", -0.5, "adapt_tau_s"),
    ("smoother", "forward-backward", "track.smoother.*rts, two-filter"),
])
def test_bad_track_values_are_refused(key: str, value: object, match: str) -> None:
    lg, _ = make_tdoa_log(1, n=50)
    with pytest.raises(MethodError, match=match):
        replay(lg, "tdoa-meas-track", config={"track": {key: value}})
