"""The two-filter smoother: the reversal of epochs, its equality with RTS on a linear track, and
a track that runs off at a corner."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from workbench.pipelines.tdoa_track import backward_track, smoothed
from workbench.pipelines.track_params import Smoother, TrackMode, TrackParams
from workbench.tracks.motion import MotionModel, transition
from workbench.tracks.rts import rts_smooth
from workbench.tracks.tdoa_ekf import FrameEpochs, Snapshots, run_track
from workbench.tracks.two_filter import backward_in_forward_order, reversed_epochs, two_filter

DT_S = 0.05
DIFFUSE_M2 = 1e8  # the priors: their weight in the fusion is 1e-8 relative to the data


def _filter(zs: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, ...]:
    """Return (x, p, x_pred, p_pred) of a 1-D CV Kalman filter from a diffuse prior."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.Q, kf.H, kf.R = f, q, np.array([[1.0, 0.0]]), np.array([[0.04]])
    kf.x, kf.P = np.zeros(2), np.eye(2) * DIFFUSE_M2
    out: list[list[np.ndarray]] = [[], [], [], []]
    for z in zs:
        kf.predict()
        out[2].append(kf.x.copy())
        out[3].append(kf.P.copy())
        kf.update(z)
        out[0].append(kf.x.copy())
        out[1].append(kf.P.copy())
    return tuple(np.array(o)[None] for o in out)


def test_two_filter_equals_rts_on_a_linear_track_with_diffuse_priors() -> None:
    rng = np.random.default_rng(5)
    f, q = transition(np.array([DT_S]), 1, MotionModel.CV, 0.8)
    n = 200
    zs = np.cumsum(rng.normal(0, 0.05, n)) + rng.normal(0, 0.2, n)
    xf, pf, xp, pp = _filter(zs, f[0], q[0])
    # reversed time: the state is (p, -v); a wrong sign would fail the velocity below
    xb, pb, xbp, pbp = _filter(zs[::-1], f[0], q[0])
    t_s = np.arange(n)[None] * DT_S
    no = np.zeros((1, n), bool)
    back = backward_in_forward_order(xb, pb, xbp, pbp, ~no, no, t_s, dims=1)
    xs, ps = two_filter(xf, pf, xp, pp, ~no, no, back)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.F, kf.Q = f[0], q[0]
    ref_x, _, _, _ = kf.rts_smoother(xf[0], pf[0])
    np.testing.assert_allclose(xs[0], ref_x, atol=1e-6)
    # covariances against rts.py's PSD form: filterpy's P + J (P_s - P_p) J^T cancels digits
    # at the first steps, where the velocity variance is still the prior's 1e8
    _, ref_p = rts_smooth(xf, pf, xp, pp, np.tile(f, (1, n, 1, 1)), np.tile(q, (1, n, 1, 1)), no)
    np.testing.assert_allclose(ps[0], ref_p[0], atol=1e-6)


def test_reversing_keeps_padding_in_place_and_twice_is_the_identity() -> None:
    t_s = np.array([[0.0, 0.1, 0.3, np.nan], [0.0, 0.2, 0.4, 0.5]])
    xyz = np.arange(8.0).reshape(2, 4, 1)
    snaps = Snapshots(t_s, xyz, np.ones((2, 4)))
    r = reversed_epochs(snaps, 0.5)
    np.testing.assert_allclose(r.t_s, [[0.2, 0.4, 0.5, np.nan], [0.0, 0.1, 0.3, 0.5]])
    np.testing.assert_array_equal(r.xyz_m[..., 0], [[2, 1, 0, 3], [7, 6, 5, 4]])
    back = reversed_epochs(r, 0.5)
    np.testing.assert_allclose(back.t_s, t_s)
    np.testing.assert_array_equal(back.xyz_m, xyz)


ANCHORS = np.array([[0, 0, 0.3], [12, 0, 3.5], [12, 10, 0.3], [0, 10, 3.5], [6, 0, 2],
                    [6, 10, 2.0]])
SIGMA_M = 0.05
CORNER_S = 3.0


def _corner(seed: int) -> tuple[FrameEpochs, Snapshots, np.ndarray, np.ndarray]:
    """Return (frames, snapshot fixes, truth (E, 3), the poor window (E,)): 25 Hz frames of a
    tag at 2 m/s along x that turns onto y at 3 s; for 0.75 s either side of the corner it is
    heard by the three anchors of the y = 0 wall only, one of them 0.5 m late (NLOS), and
    there is no snapshot fix (a corner by a pillar, docs/results.md "Tracks")."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 5.0, 0.04)
    truth = np.stack([np.where(t < CORNER_S, 2 + 2 * t, 8.0),
                      np.where(t < CORNER_S, 3.0, 3 + 2 * (t - CORNER_S)), 1.2 + 0 * t], -1)
    noise = SIGMA_M * rng.standard_normal((len(t), len(ANCHORS)))
    emit = rng.uniform(0, 100, (len(t), 1))  # each frame's unknown emission time x c
    toa = np.linalg.norm(truth[:, None] - ANCHORS[None], axis=-1) + noise + emit
    poor = np.abs(t - CORNER_S) < 0.75
    toa[np.ix_(poor, [2, 3, 5])] = np.nan
    toa[poor, 4] += 0.5
    frames = FrameEpochs(t[None], toa[None], np.full((1,) + toa.shape, SIGMA_M**2))
    good = ~poor
    fixes = truth[good] + 0.1 * rng.standard_normal((good.sum(), 3))
    snaps = Snapshots(t[good][None], fixes[None], np.full((1, good.sum()), 0.01))
    return frames, snaps, truth, poor


def test_two_filter_smoother_repairs_a_track_that_runs_off_at_a_corner() -> None:
    params = TrackParams(mode=TrackMode.SMOOTH, smoother=Smoother.TWO_FILTER)
    cfg = params.filter_config()
    bounds = (ANCHORS.min(0) - 2.0, ANCHORS.max(0) + 2.0)
    for seed in range(4):
        frames, snaps, truth, poor = _corner(seed)
        res = run_track(ANCHORS, frames, snaps, dims=3, cfg=cfg, bounds_m=bounds)
        back = backward_track(ANCHORS, frames, snaps, 3, params, bounds)
        assert back is not None
        rts, _ = smoothed(res, 3, cfg)
        both, _ = two_filter(res.x, res.p, res.x_pred, res.p_pred, res.live,
                             res.segment | ~res.live, back)
        near = np.convolve(poor, np.ones(51), "same") > 0  # the corner and 1 s either side
        rts_m, both_m = (float(np.sqrt(np.mean(np.sum((x[0, near, :3] - truth[near]) ** 2, -1))))
                         for x in (rts, both))
        assert rts_m > 1.0  # the run-off happens, and the RTS smoother keeps it
        assert both_m < 0.7 * rts_m  # measured 0.34-0.53 of it over these seeds
        steady = ~near & (np.arange(len(poor)) > 25)
        err = np.linalg.norm(both[0, steady, :3] - truth[steady], axis=-1)
        assert np.sqrt(np.mean(err**2)) < 3 * SIGMA_M  # and away from it the track is good


def test_the_backward_filter_starts_past_the_measurements_of_its_fix() -> None:
    # the last frame's fix is made of the last frame: the backward filter starts from it one
    # frame on, so no measurement is in both its start and the forward posterior it meets
    params = TrackParams(mode=TrackMode.SMOOTH, smoother=Smoother.TWO_FILTER)
    bounds = (ANCHORS.min(0) - 2.0, ANCHORS.max(0) + 2.0)
    frames, snaps, _, _ = _corner(0)
    res = run_track(ANCHORS, frames, snaps, dims=3, cfg=params.filter_config(), bounds_m=bounds)
    back = backward_track(ANCHORS, frames, snaps, 3, params, bounds)
    assert back is not None
    assert not back.live[0, -1] and back.live[0, -2] and back.boundary[0, -2]
    np.testing.assert_allclose(back.x_pred[0, -2, :3], snaps.xyz_m[0, -1])
    x, p = two_filter(res.x, res.p, res.x_pred, res.p_pred, res.live, res.segment | ~res.live,
                      back)
    np.testing.assert_array_equal(x[0, -1], res.x[0, -1])
    np.testing.assert_array_equal(p[0, -1], res.p[0, -1])
