"""A track run over consecutive pieces of its epochs with the carried state is the track run
over all of them at once, bit for bit: frames (CV, CA, IMM) and logged samples, through
losses, gaps and padding."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from tests.workbench.tracks.test_kernel import _frame_stream
from tests.workbench.tracks.test_tdoa_ekf import ANCHORS, _pair_stream
from workbench.model.errors import TrackError
from workbench.tracks.motion import MotionModel, order
from workbench.tracks.tdoa_ekf import (
    FrameEpochs,
    PairEpochs,
    Snapshots,
    TrackCarry,
    TrackConfig,
    TrackResult,
    run_track,
)

CUTS = (1, 97, 98, 301, 555)  # pieces of one epoch, of none and of hundreds


def _faulty_frames() -> tuple[FrameEpochs, Snapshots]:
    epochs, snaps, _ = _frame_stream(14)
    t = epochs.t_s.copy()
    t[:, 300:] += 3.0  # a gap over max_dt_s restarts the velocity
    t[1, -100:] = np.nan  # the second tag's frames end early (padding)
    toa = epochs.toa_m.copy()
    toa[0, 200:220] += np.array([0, 3.0, 0, -3.0, 0, 3.0])  # rejected in a row: lost
    xyz = snaps.xyz_m.copy()
    xyz[0, 0] += 6.0  # starts 6 m off
    return FrameEpochs(t, toa, epochs.var_m2), Snapshots(t[:, ::5], xyz, snaps.var_m2)


def _pieces(epochs: FrameEpochs | PairEpochs, snaps: Snapshots, cfg: TrackConfig
            ) -> TrackResult:
    """Return the track run piece by piece (CUTS), the pieces' results joined."""
    carry = TrackCarry.start(len(epochs.t_s), order(cfg.model) * 3, cfg)
    bounds = (np.array([-1.0, -1.0, -1.0]), np.array([13.0, 11.0, 5.0]))
    edges = [0, *CUTS, epochs.t_s.shape[1]]
    parts = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        piece = type(epochs)(*(getattr(epochs, f.name)[:, lo:hi] for f in fields(epochs)))
        parts.append(run_track(ANCHORS, piece, snaps, cfg=cfg, bounds_m=bounds, carry=carry))
    joined = {}
    for f in fields(TrackResult):
        values = [getattr(p, f.name) for p in parts]
        joined[f.name] = sum(values) if f.name == "lost" else np.concatenate(values, axis=1)
    return TrackResult(**joined)


def _whole(epochs: FrameEpochs | PairEpochs, snaps: Snapshots, cfg: TrackConfig
           ) -> TrackResult:
    bounds = (np.array([-1.0, -1.0, -1.0]), np.array([13.0, 11.0, 5.0]))
    return run_track(ANCHORS, epochs, snaps, cfg=cfg, bounds_m=bounds)


def _assert_equal(a: TrackResult, b: TrackResult) -> None:
    for f in fields(TrackResult):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


@pytest.mark.parametrize("cfg", [
    TrackConfig(),
    TrackConfig(model=MotionModel.CA, psd=20.0, adapt_tau_s=0.3),
    TrackConfig(model=MotionModel.IMM, imm_psd_low=0.5, imm_psd_high=30.0, damping_s=2.0),
], ids=["cv", "ca", "imm"])
def test_frames_in_pieces_with_the_carry_give_the_one_run(cfg: TrackConfig) -> None:
    epochs, snaps = _faulty_frames()
    whole = _whole(epochs, snaps, cfg)
    assert whole.lost[0] >= 1 and whole.segment.sum() >= 3  # the carry crosses losses
    _assert_equal(_pieces(epochs, snaps, cfg), whole)


def test_logged_samples_in_pieces_with_the_carry_give_the_one_run() -> None:
    epochs, snaps, _, _ = _pair_stream(11, tags=2, n=1500)
    _assert_equal(_pieces(epochs, snaps, TrackConfig()), _whole(epochs, snaps, TrackConfig()))


def test_a_carry_of_other_tags_or_for_the_numpy_loop_is_refused() -> None:
    epochs, snaps = _faulty_frames()
    with pytest.raises(TrackError, match="carry of shape"):
        run_track(ANCHORS, epochs, snaps, carry=TrackCarry.start(3, 6, TrackConfig()))
    with pytest.raises(TrackError, match="compiled loop"):
        run_track(ANCHORS, epochs, snaps, compiled=False,
                  carry=TrackCarry.start(2, 6, TrackConfig()))
