"""The IMM track (two CV models) against its single models on a manoeuvring tag, and its steps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from tests.workbench.tracks.test_tdoa_ekf import ANCHORS
from workbench.model.errors import MethodError, TrackError
from workbench.pipelines.track_params import TrackMode, TrackParams, validate_track
from workbench.tracks import imm
from workbench.tracks.motion import MotionModel
from workbench.tracks.tdoa_ekf import (
    FrameEpochs,
    Snapshots,
    TrackConfig,
    TrackResult,
    run_track,
)

SEEDS = 8
RATE_HZ, SIGMA_M, DURATION_S, CORNER_M = 25.0, 0.15, 40.0, 1.0
PSD_LOW, PSD_HIGH = 0.2, 20.0


def _rounded_rectangle(s_m: np.ndarray) -> np.ndarray:
    """Return (n, 2) points at arc length s_m on a 6 x 4 m rectangle with rounded corners."""
    w, h, r = 6.0, 4.0, CORNER_M
    legs = [w - 2 * r, np.pi / 2 * r, h - 2 * r, np.pi / 2 * r] * 2
    ends = np.cumsum(legs)
    s = np.mod(s_m, ends[-1])
    out = np.empty((len(s), 2))
    # straight legs start at the corner arcs' ends; each arc turns by 90 degrees left
    starts = [(3 + r, 3), (9, 3 + r), (9 - r, 7), (3, 7 - r)]
    centres = [(9 - r, 3 + r), (9 - r, 7 - r), (3 + r, 7 - r), (3 + r, 3 + r)]
    seg = np.searchsorted(ends, s, side="right")
    into = s - np.concatenate([[0.0], ends])[seg]
    for i in range(8):
        side, arc = i // 2, i % 2
        sel = seg == i
        heading = side * np.pi / 2
        if arc == 0:
            out[sel] = np.array(starts[side]) + into[sel, None] * [np.cos(heading),
                                                                   np.sin(heading)]
        else:
            a = heading - np.pi / 2 + into[sel] / r
            out[sel] = np.array(centres[side]) + r * np.stack([np.cos(a), np.sin(a)], -1)
    return out


def _manoeuvring(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (t (n,), truth (n, 3)): laps of the rounded rectangle at 1.5-3 m/s: straight
    runs, 90-degree turns at 2-9 m/s^2, and a step of 1 m/s in speed every 5 s."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, DURATION_S, 1 / RATE_HZ)
    burst = (np.mod(t, 10.0) > 5.0) * 1.0  # 5 s at v0, 5 s 1 m/s faster
    s = rng.uniform(0, 20) + rng.uniform(1.5, 2.0) * t + np.cumsum(burst) / RATE_HZ
    xy = _rounded_rectangle(s)
    return t, np.column_stack([xy, np.full(len(t), 1.2)])


def _frames(seed: int) -> tuple[FrameEpochs, Snapshots, np.ndarray]:
    """Return (frames (SEEDS tags, one per seed), snapshots, truth (SEEDS, n, 3))."""
    tracks = [_manoeuvring(seed * 100 + i) for i in range(SEEDS)]
    t = np.stack([tr[0] for tr in tracks])
    truth = np.stack([tr[1] for tr in tracks])
    rng = np.random.default_rng(seed)
    toa = (np.linalg.norm(truth[:, :, None, :] - ANCHORS, axis=-1)
           + rng.uniform(-50, 50, t.shape + (1,)) + SIGMA_M * rng.standard_normal(t.shape + (6,)))
    every = np.arange(0, t.shape[1], 5)  # snapshot fixes at 5 Hz, 0.2 m sigma per axis
    snaps = Snapshots(t[:, every], truth[:, every] + 0.1, np.full((SEEDS, len(every)), 0.04))
    return FrameEpochs(t, toa, np.full(toa.shape, SIGMA_M**2)), snaps, truth


STEADY = slice(int(2 * RATE_HZ), None)


def _rmse_per_tag(res: TrackResult, truth: np.ndarray) -> np.ndarray:
    err2 = ((res.x[:, STEADY, :3] - truth[:, STEADY]) ** 2).sum(-1)
    assert np.isfinite(err2).all()
    return np.sqrt(err2.mean(1))


def test_imm_beats_both_of_its_models_on_straight_runs_and_sharp_turns() -> None:
    frames, snaps, truth = _frames(1)
    # the IMM's two models are fixed-noise CVs (the IMM ignores the adaptive level)
    fixed = TrackConfig(nlos_sigma=0.0, adapt_tau_s=0.0)
    runs = [run_track(ANCHORS, frames, snaps, dims=3, cfg=replace(fixed, **kw))
            for kw in ({"psd": PSD_LOW}, {"psd": PSD_HIGH},
                       {"model": MotionModel.IMM, "imm_psd_low": PSD_LOW,
                        "imm_psd_high": PSD_HIGH})]
    low, high, both = (_rmse_per_tag(res, truth) for res in runs)
    assert both.max() < 1.5 * SIGMA_M
    for single in (low, high):
        # paired over the tags (independent seeds): better by more than 3 standard errors
        gain = single - both
        assert gain.mean() > 3 * gain.std(ddof=1) / np.sqrt(SEEDS), (low, high, both)
    # the manoeuvring model takes over in the turns: its probability where the truth turns
    # (|acceleration| over 1 m/s^2) against the straight runs, per tag
    acc = np.linalg.norm(np.gradient(np.gradient(truth, axis=1), axis=1), axis=-1) * RATE_HZ**2
    turning = acc[:, STEADY] > 1.0
    prob = runs[2].model_prob[:, STEADY, 1]
    for i in range(SEEDS):
        assert prob[i][turning[i]].mean() > 1.5 * prob[i][~turning[i]].mean()


def test_mixing_and_combination_keep_the_moments_of_a_two_model_mixture() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(2, 3, 4))
    a = rng.normal(size=(2, 3, 4, 4))
    p = a @ a.transpose(0, 1, 3, 2) + np.eye(4)
    mu = np.array([[0.7, 0.3], [0.5, 0.5], [0.01, 0.99]])
    xc, pc = imm.combine(mu, x, p)
    # the mixture's moments, one tag at a time
    for t in range(3):
        mean = mu[t, 0] * x[0, t] + mu[t, 1] * x[1, t]
        second = sum(mu[t, j] * (p[j, t] + np.outer(x[j, t], x[j, t])) for j in range(2))
        np.testing.assert_allclose(xc[t], mean, atol=1e-12)
        np.testing.assert_allclose(pc[t], second - np.outer(mean, mean), atol=1e-12)
    # no switching: each model starts from its own estimate
    c, x0, p0 = imm.mix(mu, x, p, np.tile(np.eye(2), (3, 1, 1)))
    np.testing.assert_allclose(c, mu, atol=1e-15)
    np.testing.assert_allclose(x0, x, atol=1e-12)
    np.testing.assert_allclose(p0, p, atol=1e-12)


def test_switching_matrix_is_the_exponential_of_the_chains_generator() -> None:
    dt = np.array([0.0, 0.02, 0.7, 1e3])
    pi = imm.transition_matrix(dt, 1.0, 4.0)
    generator = np.array([[-1.0, 1.0], [4.0, -4.0]])
    for d, got in zip(dt, pi):
        np.testing.assert_allclose(got, expm(generator * d), atol=1e-13)
    np.testing.assert_allclose(pi[-1], [[0.8, 0.2], [0.8, 0.2]], atol=1e-12)  # stationary


def test_a_smoothed_imm_track_is_refused() -> None:
    with pytest.raises(MethodError, match="imm.*no smoother"):
        validate_track(TrackParams(mode=TrackMode.SMOOTH, model=MotionModel.IMM), "variant.toml")


@pytest.mark.parametrize("field,value", [("imm_psd_low", 0.0), ("imm_psd_high", 0.0),
                                         ("imm_to_low_per_s", -1.0), ("imm_init_high", 1.0)])
def test_bad_imm_configuration_is_refused(field: str, value: float) -> None:
    with pytest.raises(TrackError, match=field):
        TrackConfig(model=MotionModel.IMM, **{field: value})
