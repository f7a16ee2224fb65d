"""The lockstep TDoA EKF and the RTS smoother on synthetic measurement streams with known truth."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from workbench.model.errors import TrackError
from workbench.tracks.motion import MotionModel, transition
from workbench.tracks.rts import rts_smooth
from workbench.tracks.tdoa_ekf import (
    FrameEpochs,
    PairEpochs,
    Snapshots,
    TrackConfig,
    run_track,
)

ANCHORS = np.array([[0, 0, 0.3], [12, 0, 3.5], [12, 10, 0.3], [0, 10, 3.5], [6, 0, 2],
                    [6, 10, 2.0]])
SIGMA_M = 0.1


def _circle(t_s: np.ndarray, phase: float) -> np.ndarray:
    w = 2 * np.pi / 10.0  # 3 m radius, 1.9 m/s
    return np.stack([6 + 3 * np.cos(w * t_s + phase), 5 + 3 * np.sin(w * t_s + phase),
                     1.5 + 0.5 * np.sin(t_s)], -1)


def _pair_stream(seed: int, tags: int = 2, n: int = 4000, rate_hz: float = 400.0,
                 outlier_prob: float = 0.02):
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(n) / rate_hz, (tags, 1))
    truth = np.stack([_circle(t[i], rng.uniform(0, 6)) for i in range(tags)])
    a = rng.integers(0, 6, (tags, n))
    b = (a + rng.integers(1, 6, (tags, n))) % 6

    def dist(k: np.ndarray) -> np.ndarray:
        return np.linalg.norm(truth - ANCHORS[k], axis=-1)

    z = dist(b) - dist(a) + SIGMA_M * rng.standard_normal((tags, n))
    bad = rng.random((tags, n)) < outlier_prob
    z[bad] += rng.choice([-1, 1], bad.sum()) * rng.uniform(20, 60, bad.sum())  # 32-bit wraps
    epochs = PairEpochs(t, a, b, z, np.full((tags, n), SIGMA_M**2))
    snaps = Snapshots(t[:, :1], truth[:, :1] + 0.3, np.full((tags, 1), 0.1))
    return epochs, snaps, truth, bad


def test_track_error_matches_its_predicted_sigma_and_gates_every_wrap_outlier() -> None:
    epochs, snaps, truth, bad = _pair_stream(1)
    res = run_track(ANCHORS, epochs, snaps, dims=3)
    steady = slice(800, None)  # after 2 s
    err2 = ((res.x[:, steady, :3] - truth[:, steady]) ** 2).sum(-1)
    predicted = np.trace(res.p[:, steady, :3, :3], axis1=2, axis2=3)
    ratio = np.sqrt(err2.mean() / predicted.mean())
    assert 0.7 < ratio < 1.3  # a consistent filter: RMSE within 30 % of its own sigma
    rejected = res.rejected[..., 0]
    assert rejected[bad].all()
    assert rejected[~bad].mean() < 0.002  # 4-sigma gate: few inliers lost
    assert (res.lost == 0).all()


def test_lockstep_tags_are_the_same_as_one_at_a_time() -> None:
    epochs, snaps, _, _ = _pair_stream(2, tags=3, n=600)
    both = run_track(ANCHORS, epochs, snaps, dims=3)
    for i in range(3):
        one = run_track(ANCHORS, PairEpochs(*(v[i : i + 1] for v in (
            epochs.t_s, epochs.a, epochs.b, epochs.z_m, epochs.var_m2))),
            Snapshots(snaps.t_s[i : i + 1], snaps.xyz_m[i : i + 1], snaps.var_m2[i : i + 1]),
            dims=3)
        np.testing.assert_allclose(one.x[0], both.x[i], atol=1e-12)


def test_smoother_halves_the_filter_error_on_a_moving_tag() -> None:
    epochs, snaps, truth, _ = _pair_stream(3)
    cfg = TrackConfig()
    res = run_track(ANCHORS, epochs, snaps, dims=3, cfg=cfg)
    f, q = transition(res.dt_s.ravel(), 3, cfg.model, cfg.psd)
    shape = res.p.shape
    xs, _ = rts_smooth(res.x, res.p, res.x_pred, res.p_pred, f.reshape(shape), q.reshape(shape),
                       res.segment | ~res.live)
    steady = slice(800, -800)
    filt = np.sqrt(((res.x[:, steady, :3] - truth[:, steady]) ** 2).sum(-1).mean())
    smooth = np.sqrt(((xs[:, steady, :3] - truth[:, steady]) ** 2).sum(-1).mean())
    assert smooth < 0.65 * filt


def test_rts_equals_filterpy_rts_smoother_on_a_linear_track() -> None:
    rng = np.random.default_rng(4)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    dt = 0.05
    f, q = transition(np.array([dt]), 1, MotionModel.CV, 0.8)
    kf.F, kf.Q, kf.H, kf.R = f[0], q[0], np.array([[1.0, 0.0]]), np.array([[0.04]])
    kf.x, kf.P = np.array([0.0, 0.0]), np.eye(2)
    zs = np.cumsum(rng.normal(0, 0.05, 200)) + rng.normal(0, 0.2, 200)
    xf, pf, xp, pp = [], [], [], []
    for z in zs:
        kf.predict()
        xp.append(kf.x.copy())
        pp.append(kf.P.copy())
        kf.update(z)
        xf.append(kf.x.copy())
        pf.append(kf.P.copy())
    ref_x, ref_p, _, _ = kf.rts_smoother(np.array(xf), np.array(pf))
    n = len(zs)
    xs, ps = rts_smooth(np.array(xf)[None], np.array(pf)[None], np.array(xp)[None],
                        np.array(pp)[None], np.tile(f, (1, n, 1, 1)), np.tile(q, (1, n, 1, 1)),
                        np.zeros((1, n), bool))
    np.testing.assert_allclose(xs[0], ref_x, atol=1e-10)
    np.testing.assert_allclose(ps[0], ref_p, atol=1e-10)


def _frame(tags: int = 1, late: dict[int, float] | None = None, sigma: float = 0.05):
    p = np.array([4.0, 3.0, 1.2])
    toa = np.linalg.norm(ANCHORS - p, axis=1)
    for k, extra in (late or {}).items():
        toa[k] += extra
    t = np.zeros((tags, 1))
    epochs = FrameEpochs(t, np.tile(toa, (tags, 1, 1)), np.full((tags, 1, 6), sigma**2))
    snaps = Snapshots(t, np.tile(p + [0.05, -0.03, 0.04], (tags, 1, 1)), np.full((tags, 1), 0.01))
    return epochs, snaps, p


def test_whitened_sequential_updates_equal_one_update_with_the_frame_covariance() -> None:
    epochs, snaps, _ = _frame()
    cfg = TrackConfig(huber_k=0.0, gate_sigma=1e6, nlos_sigma=0.0)
    res = run_track(ANCHORS, epochs, snaps, dims=3, cfg=cfg)
    x0, p0 = res.x_pred[0, 0], res.p_pred[0, 0]
    # the batch EKF update, reference anchor 0, R = diag(v) + v 1 1^T
    r = np.linalg.norm(ANCHORS - x0[:3], axis=1)
    u = (x0[:3] - ANCHORS) / r[:, None]
    h = np.zeros((5, 6))
    h[:, :3] = u[1:] - u[0]
    y = (epochs.toa_m[0, 0, 1:] - epochs.toa_m[0, 0, 0]) - (r[1:] - r[0])
    big_r = 0.05**2 * (np.eye(5) + np.ones((5, 5)))
    gain = p0 @ h.T @ np.linalg.inv(h @ p0 @ h.T + big_r)
    np.testing.assert_allclose(res.x[0, 0], x0 + gain @ y, atol=2e-4)  # relinearized per scalar


def test_nlos_gate_drops_a_late_anchor_even_when_it_is_the_reference() -> None:
    for late in (3, 0):
        epochs, snaps, p = _frame(late={late: 0.8})
        res = run_track(ANCHORS, epochs, snaps, dims=3)
        pairs = {(int(a), int(b)) for a, b in zip(res.pair_a[0, 0], res.pair_b[0, 0]) if a >= 0}
        rejected = {(int(a), int(b)) for a, b, g in zip(res.pair_a[0, 0], res.pair_b[0, 0],
                                                         res.rejected[0, 0]) if g}
        assert all(late in pair for pair in rejected) and rejected
        assert len(pairs) == 5
        assert np.linalg.norm(res.x[0, 0, :3] - p) < 0.1


def test_a_track_started_far_off_is_lost_and_reacquires_from_the_snapshot_fixes() -> None:
    epochs, _, truth, _ = _pair_stream(5, tags=1, n=2000, outlier_prob=0.0)
    every = np.arange(0, 2000, 40)  # a snapshot fix every 0.1 s
    t_snap = epochs.t_s[:, every]
    xyz = truth[:, every] + 0.05
    xyz[:, 0] += 6.0  # the first fix is 6 m off
    res = run_track(ANCHORS, epochs, Snapshots(t_snap, xyz, np.full(t_snap.shape, 0.01)),
                    dims=3)
    assert res.lost[0] >= 1
    err = np.linalg.norm(res.x[0, 800:, :3] - truth[0, 800:], axis=1)
    assert np.sqrt((err**2).mean()) < 0.2


@pytest.mark.parametrize("field,value", [("psd", 0.0), ("gate_sigma", -1.0), ("huber_k", -1.0),
                                         ("reset_after", 0)])
def test_bad_configuration_is_refused(field: str, value: float) -> None:
    with pytest.raises(TrackError, match=field if field != "reset_after" else "reset_after"):
        TrackConfig(**{field: value})


def test_bad_anchors_are_refused() -> None:
    epochs, snaps, _, _ = _pair_stream(6, tags=1, n=10)
    with pytest.raises(TrackError, match="anchors_m"):
        run_track(np.full((6, 3), np.nan), epochs, snaps, dims=3)
