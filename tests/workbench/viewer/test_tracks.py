"""The track entities: velocity arrows, per-pair innovation and gate series with rejections, and
the snapshot fixes with their ellipses beside the track's."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import rerun as rr

from tests.support.tdoa_synth import SQUARE_ANCHORS, make_log
from tests.workbench.pipelines.test_tdoa_meas import make_tdoa_log
from tests.workbench.viewer.test_rerun_sink import _recording, _temporal, check_ellipses
from workbench.replay.run import replay
from workbench.viewer import blueprint as bp
from workbench.viewer.sink import log_replay
from workbench.viewer.trace import trace_of
from workbench.viewer.tracks import snapshot_rows, track_items

COV = ["cov_xx_m2", "cov_xy_m2", "cov_yy_m2"]


def test_a_track_gets_velocity_arrows_and_per_pair_series_with_rejections(tmp_path) -> None:
    lg, _ = make_tdoa_log(2, n=400)
    tr = trace_of(replay(lg, "tdoa-meas-track", config={"gating": {"physical": False}}))
    items = track_items(tr, 0)
    paths = [i.path for i in items]
    assert any(p.endswith("/T1/velocity") for p in paths)
    assert any("/innovation/A" in p for p in paths) and any("/gate/A" in p for p in paths)
    assert any(p.endswith("/rejected") for p in paths)  # the wrap outliers, gated by the EKF
    rec = rr.RecordingStream("test", recording_id="tracks")
    rec.save(tmp_path / "t.rrd")
    for item in items:
        item.send(rec)
    rec.flush()
    assert (tmp_path / "t.rrd").stat().st_size > 0


def test_snapshot_methods_get_no_track_entities() -> None:
    lg, _ = make_tdoa_log(2, n=400)
    result = replay(lg, "tdoa-meas")
    assert result.snapshots is None
    assert track_items(trace_of(result), 0) == []


def _line(t_s: np.ndarray) -> np.ndarray:
    return np.stack([1 + 0.8 * t_s, 2.5 + 0 * t_s, 0 * t_s], -1)  # 0.8 m/s across the room


@pytest.fixture(scope="module")
def raw_log():
    return make_log(5, anchors=SQUARE_ANCHORS, tags={"T1": _line}, sync_interval_s=0.05,
                    range_delay_s=0.049, duration_s=4.0, loss_prob=0.05)


def _ok(est: pd.DataFrame) -> pd.DataFrame:
    return est[est["status"] == "ok"].reset_index(drop=True)


@pytest.mark.parametrize(("track", "snapshot"), [("tdoa-smooth", "tdoa-rts"),
                                                 ("tdoa-track", "tdoa-kf")])
def test_a_track_keeps_the_snapshot_fixes_it_starts_from_beside_its_estimates(
        raw_log, track: str, snapshot: str) -> None:
    tracked, snap = replay(raw_log, track), replay(raw_log, snapshot)
    assert len(tracked.estimates) == len(snap.estimates)  # still one row per frame
    assert set(tracked.estimates.columns) >= set(snap.estimates.columns)
    kept, ok = tracked.snapshots, _ok(snap.estimates)
    assert kept is not None and len(kept) == len(ok) < len(snap.estimates)  # lost frames too
    np.testing.assert_array_equal(kept["t_ns"], ok["t_ns"])
    np.testing.assert_allclose(kept[["x_m", "y_m", "z_m", *COV]], ok[["x_m", "y_m", "z_m", *COV]])


def test_a_measurement_track_keeps_the_windowed_fixes() -> None:
    lg, _ = make_tdoa_log(2, n=600)
    kept = replay(lg, "tdoa-meas-smooth").snapshots
    ok = _ok(replay(lg, "tdoa-meas").estimates)
    assert kept is not None and len(kept) == len(ok) > 0
    np.testing.assert_allclose(kept[["x_m", "y_m", *COV]], ok[["x_m", "y_m", *COV]])


def test_snapshot_ellipses_are_their_95_percent_contours_beside_the_tracks(raw_log,
                                                                           tmp_path) -> None:
    result = replay(raw_log, "tdoa-smooth")
    log_replay(result, raw_log, rrd_path=tmp_path / "s.rrd")
    rec = _recording(tmp_path / "s.rrd")
    snap = result.snapshots
    assert snap is not None
    check_ellipses(rec, bp.plan_path(result.method, "T1", "snapshot_ellipse"),
                   snap[["x_m", "y_m"]].to_numpy(), snap[COV].to_numpy())
    t_snap, xy = _temporal(rec, bp.plan_path(result.method, "T1", "snapshot"),
                           "Points2D:positions")
    t_track, _ = _temporal(rec, bp.plan_path(result.method, "T1", "ellipse"),
                           "Ellipses2D:half_sizes")
    np.testing.assert_array_equal(t_snap, t_track)  # one row per track row, at the same cursor
    shown = np.array([p[0] for p in xy if p])
    np.testing.assert_allclose(shown, snap[["x_m", "y_m"]], atol=1e-5)
    assert sum(1 for p in xy if not p) == len(result.estimates) - len(snap)


def test_a_snapshot_fix_belongs_to_the_first_track_row_at_or_after_it() -> None:
    rows = snapshot_rows(np.array([10, 20, 30, 40]), np.array([5, 20, 21, 29, 41]))
    np.testing.assert_array_equal(rows, [0, 1, 3, -1])
