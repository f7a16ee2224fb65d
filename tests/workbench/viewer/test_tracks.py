"""The track entities: velocity arrows, and innovation and gate series per pair with rejections."""

from __future__ import annotations

import rerun as rr

from tests.workbench.pipelines.test_tdoa_meas import make_tdoa_log
from workbench.replay.run import replay
from workbench.viewer.trace import trace_of
from workbench.viewer.tracks import track_items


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
    assert track_items(trace_of(replay(lg, "tdoa-meas")), 0) == []
