"""Adaptive process noise: the capped chi-square mean, the level's direction on a manoeuvring
tag with a nominal noise too low and too high, and the smoother on the filter's Q sequence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from tests.workbench.tracks.test_imm import SEEDS, STEADY, _frames, _rmse_per_tag
from tests.workbench.tracks.test_tdoa_ekf import ANCHORS, _pair_stream
from workbench.model.errors import TrackError
from workbench.pipelines.tdoa_track import smoothed
from workbench.tracks import adaptive
from workbench.tracks.tdoa_ekf import TrackConfig, run_track


@pytest.mark.parametrize("gate", [1.345, 2.0, 4.0])
def test_capped_chi_square_mean_is_the_sample_mean(gate: float) -> None:
    n = 400_000
    z2 = np.random.default_rng(1).standard_normal(n) ** 2
    sample = np.minimum(z2, gate**2)
    # four standard errors of the sample mean (the capped variable's sd is at most sqrt(2))
    assert abs(sample.mean() - adaptive.capped_chi2_mean(gate)) < 4 * sample.std() / np.sqrt(n)


@pytest.mark.parametrize("psd,rises", [(0.05, True), (50.0, False)])
def test_level_moves_toward_the_manoeuvres_and_beats_the_fixed_level(psd: float,
                                                                     rises: bool) -> None:
    # the manoeuvring tag of test_imm: a single CV fits it best near psd 0.5 (results.md)
    frames, snaps, truth = _frames(1)
    cfg = TrackConfig(nlos_sigma=0.0, psd=psd)
    adapt = run_track(ANCHORS, frames, snaps, dims=3, cfg=cfg)
    fixed = run_track(ANCHORS, frames, snaps, dims=3, cfg=TrackConfig(nlos_sigma=0.0, psd=psd,
                                                                      adapt_tau_s=0.0))
    level = np.median(adapt.q_scale[:, STEADY], axis=1)
    assert (level > 1.0).all() if rises else (level < 1.0).all()
    gain = _rmse_per_tag(fixed, truth) - _rmse_per_tag(adapt, truth)
    # paired over the tags (independent seeds): better by more than 3 standard errors
    assert gain.mean() > 3 * gain.std(ddof=1) / np.sqrt(SEEDS)


def test_smoother_uses_the_process_noise_sequence_the_filter_used() -> None:
    epochs, snaps, _, _ = _pair_stream(21, tags=1, n=1200, outlier_prob=0.0)
    cfg = TrackConfig()
    res = run_track(ANCHORS, epochs, snaps, dims=3, cfg=cfg)
    assert res.segment.sum() == 1 and np.ptp(res.q_scale[res.live]) > 0.1
    f, q = cfg.transition(res.dt_s[0], 3, res.q_scale[0])
    # the filter predicted with the recorded level: P_k|k-1 = F P_k-1 F^T + lambda_k Q_k
    pred = f[1:] @ res.p[0, :-1] @ f[1:].transpose(0, 2, 1) + q[1:]
    np.testing.assert_allclose(res.p_pred[0, 1:], pred, rtol=0, atol=1e-12)
    kf = KalmanFilter(dim_x=6, dim_z=1)
    ref_x, ref_p, _, _ = kf.rts_smoother(res.x[0], res.p[0], Fs=list(f), Qs=list(q))
    xs, ps = smoothed(res, 3, cfg)
    np.testing.assert_allclose(xs[0], ref_x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ps[0], ref_p, rtol=0, atol=1e-9)
    # and not the nominal Q: the gain uses the filter's predictions either way, but the
    # smoothed covariance, (I - J F) P (I - J F)^T + J (Q + P_next) J^T, takes Q itself
    nominal = replace(res, q_scale=np.ones_like(res.q_scale))
    assert np.abs(smoothed(nominal, 3, cfg)[1] - ps).max() > 1e3 * 1e-9


@pytest.mark.parametrize("kw", [{"adapt_min": 0.0}, {"adapt_min": 1.5}, {"adapt_max": 0.5},
                                {"adapt_tau_s": -1.0}, {"adapt_max": float("nan")}])
def test_bad_adaptive_bounds_are_refused(kw: dict[str, float]) -> None:
    with pytest.raises(TrackError, match="adapt_"):
        TrackConfig(**kw)
