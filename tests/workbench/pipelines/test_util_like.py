"""tdoa-meas-track and tdoa-meas-smooth on the UTIL-like synthetic flight of
tests/support/util_like_synth.py (8 anchors in 3-D, 400 Hz random pairs, NLOS and gross
outliers, a drone climbing and sinking at up to 1.5 m/s)."""

from __future__ import annotations

import numpy as np

from tests.support.util_like_synth import SIGMA_M, score, session
from workbench.pipelines.meas_stream import run_meas_track
from workbench.pipelines.registry import get_method
from workbench.pipelines.tdoa_meas import run_measurements


def test_track_and_smoother_beat_the_snapshot_fixes_and_one_sample_sigma() -> None:
    tdoa, survey, t_s, truth = session(5)
    snap = run_measurements(tdoa, survey, get_method("tdoa-meas").config)
    track = run_meas_track(tdoa, survey, get_method("tdoa-meas-track").config)
    smooth = run_meas_track(tdoa, survey, get_method("tdoa-meas-smooth").config)
    r_snap, r_track, r_smooth = (score(o.t_ns, o.fixes.xyz_m, o.fixes.ok, t_s, truth)[0]
                                 for o in (snap, track, smooth))
    assert r_smooth < r_track < r_snap
    # hundreds of samples per second: the causal track is well inside one sample's sigma
    assert r_track < 0.75 * SIGMA_M
    assert track.counts["track_lost"] == 0
    assert np.all(track.fixes.ok[track.t_ns * 1e-9 > 1.0])
