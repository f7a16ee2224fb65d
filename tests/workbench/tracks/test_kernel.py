"""The compiled loops of the TDoA EKF (logged samples, frames) against the numpy reference, and
what importing costs."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from tests.workbench.tracks.test_tdoa_ekf import ANCHORS, _circle, _pair_stream
from workbench.tracks.motion import MotionModel
from workbench.tracks.tdoa_ekf import (
    FrameEpochs,
    PairEpochs,
    Snapshots,
    TrackConfig,
    TrackResult,
    run_track,
)

CONFIGS = {
    "cv": TrackConfig(),
    "ca": TrackConfig(model=MotionModel.CA, psd=20.0, vertical_psd_ratio=0.5),
    "cv-undamped-isotropic": TrackConfig(vertical_psd_ratio=1.0, vertical_damping_s=0.0),
    "damped-vertical": TrackConfig(damping_s=3.0, vertical_damping_s=1.0, vertical_psd_ratio=0.2),
    "no-huber-no-snapshot-gate": TrackConfig(huber_k=0.0, snapshot_gate_sigma=0.0),
    "no-nlos-gate": TrackConfig(nlos_sigma=0.0),
    "fixed-noise": TrackConfig(adapt_tau_s=0.0),
    "adaptive-fast-wide": TrackConfig(adapt_tau_s=0.1, adapt_min=0.02, adapt_max=50.0, psd=2.0),
    "adaptive-ca": TrackConfig(model=MotionModel.CA, psd=20.0, adapt_tau_s=0.3),
}


def _assert_same(a: TrackResult, b: TrackResult) -> None:
    for name in a.__dataclass_fields__:
        u, v = getattr(a, name), getattr(b, name)
        if u.dtype.kind == "f":
            np.testing.assert_allclose(u, v, rtol=0, atol=1e-12, err_msg=name)
        else:
            np.testing.assert_array_equal(u, v, err_msg=name)


def _check_scale(res: TrackResult, cfg: TrackConfig) -> None:
    """The adaptive configurations do move the process noise (else the comparison is idle)."""
    scale = res.q_scale[res.live]
    if cfg.adaptive:
        assert np.ptp(scale) > 0.1
    else:
        np.testing.assert_array_equal(scale, 1.0)


@pytest.mark.parametrize("name", CONFIGS)
def test_compiled_loop_equals_the_numpy_loop(name: str) -> None:
    epochs, snaps, _, _ = _pair_stream(11, tags=2, n=1500)
    cfg = CONFIGS[name]
    compiled = run_track(ANCHORS, epochs, snaps, cfg=cfg, compiled=True)
    _check_scale(compiled, cfg)
    _assert_same(compiled, run_track(ANCHORS, epochs, snaps, cfg=cfg, compiled=False))


def test_compiled_loop_equals_the_numpy_loop_through_loss_gaps_and_padding() -> None:
    epochs, _, truth, _ = _pair_stream(12, tags=2, n=1500)
    t = epochs.t_s.copy()
    t[:, 700:] += 3.0  # a gap over max_dt_s restarts the velocity
    t[1, -200:] = np.nan  # the second tag's epochs end early (padding)
    every = np.arange(0, 1500, 40)
    xyz = truth[:, every] + 0.05
    xyz[0, 0] += 6.0  # starts 6 m off: lost, then reacquired
    snaps = Snapshots(t[:, every], xyz, np.full((2, len(every)), 0.01))
    a = epochs.a.copy()
    a[0, 100:110] = -1  # unusable samples
    pairs = PairEpochs(t, a, epochs.b, epochs.z_m, epochs.var_m2)
    bounds = (np.array([-1.0, -1.0, -1.0]), np.array([13.0, 11.0, 5.0]))
    compiled = run_track(ANCHORS, pairs, snaps, bounds_m=bounds, compiled=True)
    assert compiled.lost[0] >= 1 and compiled.segment.sum() >= 3
    _assert_same(compiled, run_track(ANCHORS, pairs, snaps, bounds_m=bounds, compiled=False))


def _frame_stream(seed: int, tags: int = 2, n: int = 600, rate_hz: float = 50.0):
    """Return (FrameEpochs, Snapshots, truth (T, n, 3)): frames of the 6 anchors with a
    per-frame transmit offset, 3-8 cm noise, missed receptions, late (NLOS) anchors and
    gross errors."""
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(n) / rate_hz, (tags, 1))
    truth = np.stack([_circle(t[i], rng.uniform(0, 6)) for i in range(tags)])
    sigma = rng.uniform(0.03, 0.08, (tags, n, 6))
    toa = (np.linalg.norm(truth[:, :, None, :] - ANCHORS, axis=-1)
           + rng.uniform(-50, 50, (tags, n, 1)) + sigma * rng.standard_normal((tags, n, 6)))
    late = rng.random((tags, n, 6)) < 0.05
    toa[late] += rng.exponential(0.8, late.sum())
    gross = rng.random((tags, n, 6)) < 0.01
    toa[gross] += rng.uniform(-5, 5, gross.sum())
    toa[rng.random((tags, n, 6)) < 0.1] = np.nan
    every = np.arange(0, n, 5)
    snaps = Snapshots(t[:, every], truth[:, every] + 0.05, np.full((tags, len(every)), 0.01))
    return FrameEpochs(t, toa, sigma**2), snaps, truth


@pytest.mark.parametrize("name", CONFIGS)
def test_compiled_frame_loop_equals_the_numpy_loop(name: str) -> None:
    epochs, snaps, _ = _frame_stream(13)
    cfg = CONFIGS[name]
    compiled = run_track(ANCHORS, epochs, snaps, cfg=cfg, compiled=True)
    assert compiled.rejected.any() and (compiled.pair_a >= 0).sum() > 4 * compiled.live.sum()
    _check_scale(compiled, cfg)
    _assert_same(compiled, run_track(ANCHORS, epochs, snaps, cfg=cfg, compiled=False))


def test_compiled_frame_loop_equals_the_numpy_loop_through_loss_gaps_and_padding() -> None:
    epochs, snaps, _ = _frame_stream(14)
    t = epochs.t_s.copy()
    t[:, 300:] += 3.0  # a gap over max_dt_s restarts the velocity
    t[1, -100:] = np.nan  # the second tag's frames end early (padding)
    toa = epochs.toa_m.copy()
    toa[0, 50:60, 1:] = np.nan  # one anchor heard: no pairs
    toa[0, 200:220] += np.array([0, 3.0, 0, -3.0, 0, 3.0])  # rejected frames in a row: lost
    xyz = snaps.xyz_m.copy()
    xyz[0, 0] += 6.0  # starts 6 m off
    snaps = Snapshots(t[:, ::5], xyz, snaps.var_m2)
    frames = FrameEpochs(t, toa, epochs.var_m2)
    bounds = (np.array([-1.0, -1.0, -1.0]), np.array([13.0, 11.0, 5.0]))
    compiled = run_track(ANCHORS, frames, snaps, bounds_m=bounds, compiled=True)
    assert compiled.lost[0] >= 2 and compiled.segment.sum() >= 4
    _assert_same(compiled, run_track(ANCHORS, frames, snaps, bounds_m=bounds, compiled=False))


@pytest.mark.parametrize("gaps", [False, True])
def test_compiled_imm_frame_loop_equals_the_numpy_loop(gaps: bool) -> None:
    epochs, snaps, _ = _frame_stream(15)
    cfg = TrackConfig(model=MotionModel.IMM, imm_psd_low=0.5, imm_psd_high=30.0,
                      vertical_psd_ratio=0.3, damping_s=2.0)
    if gaps:
        t = epochs.t_s.copy()
        t[:, 300:] += 3.0
        t[1, -100:] = np.nan
        toa = epochs.toa_m.copy()
        toa[0, 200:220] += np.array([0, 3.0, 0, -3.0, 0, 3.0])
        epochs = FrameEpochs(t, toa, epochs.var_m2)
        xyz = snaps.xyz_m.copy()
        xyz[0, 0] += 6.0  # starts 6 m off: lost, then reacquired
        snaps = Snapshots(t[:, ::5], xyz, snaps.var_m2)
    compiled = run_track(ANCHORS, epochs, snaps, cfg=cfg, compiled=True)
    assert np.nanmax(compiled.model_prob[..., 1]) > 0.5 > np.nanmin(compiled.model_prob[..., 1])
    assert not gaps or compiled.lost[0] >= 1
    _assert_same(compiled, run_track(ANCHORS, epochs, snaps, cfg=cfg, compiled=False))


def test_importing_the_pipelines_does_not_import_numba() -> None:
    code = ("import sys, workbench.pipelines.tdoa_track, workbench.tracks.tdoa_ekf; "
            "sys.exit('numba' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0
