"""twr-ekf: a constant-velocity EKF tracks a moving tag from single ranges, gating outliers."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.model.errors import TwrError
from workbench.tracks.twr_ekf import EkfConfig, run_ekf

ANCHORS = np.array([[5.2, 4.3, 0.0], [0.0, 0.0, 0.0], [0.0, 4.3, 0.0], [5.2, 0.0, 0.0]])
SIGMA = 0.05
N, DT_S = 1200, 0.025  # one range every 25 ms, round robin: each anchor at 10 Hz, 30 s


def _circle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (t_ns, anchor index, true xy) of a tag circling at 0.5 m/s, radius 1 m."""
    t = np.arange(N) * DT_S
    ang = t * 0.5 / 1.0
    xy = np.column_stack([2.6 + np.cos(ang), 2.15 + np.sin(ang)])
    return (t * 1e9).astype(np.int64), np.arange(N) % 4, xy


def _ranges(idx: np.ndarray, xy: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.linalg.norm(xy - ANCHORS[idx, :2], axis=1) + rng.normal(0.0, SIGMA, len(idx))


def _one_round_bound_m(xy: np.ndarray) -> float:
    """Return the RMS Cramer-Rao bound of a fix from one round (4 ranges) along the path.

    sigma sqrt(trace((J^T J)^-1)), J the unit vectors from the anchors (RADIO.md). The
    filter fuses each round with every earlier one through a motion model that covers the
    path's 0.25 m/s^2 centripetal acceleration, so it must do at least this well.
    """
    u = xy[:, None, :] - ANCHORS[None, :, :2]
    u /= np.linalg.norm(u, axis=2, keepdims=True)
    fim = np.einsum("nki,nkj->nij", u, u) / SIGMA**2
    return float(np.sqrt(np.mean(np.trace(np.linalg.inv(fim), axis1=1, axis2=2))))


def _track(r: np.ndarray, start_xy: np.ndarray, cfg: EkfConfig | None = None):
    t, idx, _ = _circle()
    x0 = np.array([start_xy[0], start_xy[1], 0.0])
    return run_ekf(ANCHORS, t, idx, r, np.full(N, SIGMA**2), x0, dims=2, cfg=cfg)


def _run(r: np.ndarray, start_xy: np.ndarray, cfg: EkfConfig | None = None):
    return _track(r, start_xy, cfg).fixes


def _rmse(fb, xy: np.ndarray, rows: np.ndarray) -> float:
    err = fb.xyz_m[rows, :2] - xy[rows]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def test_ekf_tracks_a_moving_tag_from_single_ranges() -> None:
    _, idx, xy = _circle()
    fb = _run(_ranges(idx, xy, 1), xy[0] + [0.1, -0.1])
    assert fb.ok.all() and (fb.n_meas == 1).all()
    settled = slice(100, None)  # after 2.5 s, ten rounds
    err = fb.xyz_m[settled, :2] - xy[settled]
    rmse = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    assert rmse <= _one_round_bound_m(xy)  # about 0.044 against 0.051
    # The filter's covariance must describe its errors: the mean NEES of a consistent
    # 2-D filter is 2; the random-acceleration model over-covers a steady circle, so it is
    # somewhat lower. Either way it must not be overconfident (> 2 d) or vacuous (< d / 4).
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(fb.cov_m2[settled, :2, :2]), err)
    assert 0.5 < nees.mean() < 4.0


def test_ekf_gates_outliers_and_keeps_its_accuracy() -> None:
    _, idx, xy = _circle()
    rng = np.random.default_rng(7)
    outlier = rng.random(N) < 0.05
    outlier[:40] = False
    r = _ranges(idx, xy, 2) + outlier * rng.uniform(0.5, 2.0, N)  # NLOS-like positive bias
    fb = _run(r, xy[0])
    # A 0.5 m outlier is 10 sigma of a range, and the prediction adds a few cm: the 4-sigma
    # gate must reject every one, and nearly no good range (4 sigma: 6e-5 each).
    assert (fb.status[outlier] == "residual_gate").all()
    assert (fb.status[~outlier] == "ok").mean() > 0.995
    settled = np.arange(N) >= 100
    err = fb.xyz_m[settled & fb.ok, :2] - xy[settled & fb.ok]
    assert np.sqrt(np.mean(np.sum(err**2, axis=1))) <= _one_round_bound_m(xy)


def test_a_lost_filter_reopens_after_a_run_of_gated_ranges() -> None:
    _, idx, xy = _circle()
    cfg = EkfConfig(init_pos_sigma_m=0.05, reset_after=6)
    fb = _run(_ranges(idx, xy, 3), xy[0] + [2.0, 1.5], cfg)
    # Started 2.5 m off and sure of it, every range is gated until the sixth; then the
    # position covariance reopens and the filter converges.
    assert (fb.status[:6] == "residual_gate").all()
    err = np.linalg.norm(fb.xyz_m[200:, :2] - xy[200:], axis=1)
    assert fb.ok[200:].all() and np.sqrt(np.mean(err**2)) <= _one_round_bound_m(xy)


def test_ekf_estimates_the_tag_range_bias_every_range_carries() -> None:
    # A tag's antenna-delay error adds the same offset to its range to every anchor.
    _, idx, xy = _circle()
    bias_m = 0.12
    r = _ranges(idx, xy, 4) + bias_m
    track = _track(r, xy[0])
    settled = np.arange(100, N)
    # The filter must find the bias within 3 of its own sigmas, and be sure of it: four
    # anchors around the tag make a common offset observable, like a GNSS clock bias.
    sd = track.range_bias_sigma_m[-1]
    assert sd < SIGMA / 2 and abs(track.range_bias_m[-1] - bias_m) < 3 * sd
    assert _rmse(track.fixes, xy, settled) <= _one_round_bound_m(xy)
    # Without the bias state the same ranges pull every fix: the error is several times the
    # bound (the bias is 2.4 sigma of a range, on every range).
    plain = _run(r, xy[0], EkfConfig(range_bias_sigma_m=0.0))
    assert _rmse(plain, xy, settled[plain.ok[settled]]) > 1.5 * _one_round_bound_m(xy)


def test_huber_weight_bounds_the_pull_of_ranges_inside_the_gate() -> None:
    # NLOS-like positive errors of 2-3.5 sigma pass the 4-sigma gate; Huber's weight takes
    # them at reduced gain, so the track stays closer to the truth than at full weight.
    _, idx, xy = _circle()
    rng = np.random.default_rng(11)
    nlos = rng.random(N) < 0.15
    r = _ranges(idx, xy, 5) + nlos * rng.uniform(2.0, 3.5, N) * SIGMA
    settled = np.arange(100, N)
    robust = _run(r, xy[0], EkfConfig(range_bias_sigma_m=0.0))
    full = _run(r, xy[0], EkfConfig(range_bias_sigma_m=0.0, huber_k=0.0))
    assert _rmse(robust, xy, settled[robust.ok[settled]]) < _rmse(
        full, xy, settled[full.ok[settled]])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"range_bias_sigma_m": -0.1}, "range_bias_sigma_m must be a number >= 0"),
    ({"huber_k": float("nan")}, "huber_k must be a number >= 0"),
    ({"accel_psd_m2_s3": 0.0}, "accel_psd_m2_s3 must be a positive"),
    ({"gate_sigma": -1.0}, "gate_sigma must be a positive"),
    ({"reset_after": 0}, "reset_after must be >= 1"),
])
def test_bad_config_is_refused(kwargs: dict, message: str) -> None:
    with pytest.raises(TwrError, match=message):
        EkfConfig(**kwargs)


def test_non_finite_start_is_refused() -> None:
    with pytest.raises(TwrError, match="start position"):
        run_ekf(ANCHORS, np.array([0]), np.array([0]), np.array([1.0]), np.array([0.01]),
                np.array([np.nan, 0.0, 0.0]))
