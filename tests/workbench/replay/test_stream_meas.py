"""The measurement-layer methods streamed over the logged tdoa table, window by window, give
the whole-log replay's estimates: tdoa-meas and tdoa-meas-track bit for bit, the fixed-lag
tdoa-meas-smooth within a tested bound; on the imported Crazyflie recording and on a seeded
log with faults (a gap, a tag that stops, wrap outliers, unsurveyed anchors)."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.util_like_synth import ANCHORS, SIGMA_M, flight
from workbench.cli.replay import main as replay_main
from workbench.logformat.reader import read_log
from workbench.logformat.writer import LogWriter
from workbench.model.errors import MethodError
from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode
from workbench.pipelines.meas_stream import MeasStream
from workbench.pipelines.output import concat_outputs
from workbench.pipelines.registry import get_method
from workbench.pipelines.tdoa_meas import run_measurements
from workbench.replay.run import ReplayResult, replay
from workbench.replay.stream import StreamedReplay, replay_stream

ROOT = Path(__file__).resolve().parents[3]
CRAZYFLIE = ROOT / "data_samples" / "real" / "crazyflie-log05"
T0_NS = 1_735_732_800_000_000_000  # 2025-01-01T12:00:00Z
#: The streamed smoother's largest position difference from the whole-log one at the
#: default 5 s lag, m: measured 1.7e-6 m on these logs with 0.5-2 s windows (the backward
#: pass from 5 s later has forgotten the end of the log up to that), a factor 6 above it.
SMOOTH_MAX_DIFF_M = 1e-5


def _faulty_tdoa(seed: int) -> tuple[pd.DataFrame, Survey]:
    """Return a seeded tdoa table of two tags and its survey: cf1 at 100 Hz for 12 s with
    a 1.5 s gap from 4 s, cf2 at 80 Hz stopping at 6.3 s; 1 % of samples 40 m off (a
    timestamp wrap), 0.5 % naming an anchor the survey lacks."""
    rng = np.random.default_rng(seed)
    names = np.array([f"A{i}" for i in range(8)])
    parts = []
    for tag, rate_hz, stop_s, gap_s in (("cf1", 100.0, 12.0, (4.0, 5.5)), ("cf2", 80.0, 6.3, None)):
        t = np.arange(0.013, stop_s, 1 / rate_hz)
        t = t + rng.uniform(0, 1e-4, len(t))
        if gap_s is not None:
            t = t[(t < gap_s[0]) | (t >= gap_s[1])]
        p = flight(t + (7.0 if tag == "cf2" else 0.0))
        a = rng.integers(0, 8, len(t))
        b = (a + rng.integers(1, 8, len(t))) % 8
        z = (np.linalg.norm(p - ANCHORS[b], axis=1) - np.linalg.norm(p - ANCHORS[a], axis=1)
             + SIGMA_M * rng.standard_normal(len(t)))
        z[rng.random(len(t)) < 0.01] += 40.0
        anchor_b = names[b].astype(object)
        anchor_b[rng.random(len(t)) < 0.005] = "A9"
        parts.append(pd.DataFrame({"t_ns": T0_NS + np.round(t * 1e9).astype(np.int64),
                                   "tag": tag, "anchor_a": names[a], "anchor_b": anchor_b,
                                   "ddiff_m": z, "var_m2": SIGMA_M**2}))
    tdoa = pd.concat(parts).sort_values("t_ns", kind="stable").reset_index(drop=True)
    survey = Survey("faulty", "room", 3, tuple(
        SurveyNode(n, Role.ANCHOR, tuple(map(float, q))) for n, q in zip(names, ANCHORS)))
    return tdoa, survey


@cache
def _log(name: str, folder: Path) -> Path:
    path = folder / f"{name}.mcap"
    if name == "crazyflie":
        from workbench.importers.crazyflie import import_crazyflie

        import_crazyflie(CRAZYFLIE / "log05", CRAZYFLIE / "anchor_positions.yaml", path)
    else:
        tdoa, survey = _faulty_tdoa(3)
        with LogWriter(path, survey=survey, source="seeded faults") as w:
            w.write_tdoa(tdoa)
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("meas")


@cache
def _whole(path: Path, method: str) -> ReplayResult:
    return replay(read_log(path), method)


def _streamed(path: Path, method: str, window_s: float, out: Path
              ) -> tuple[StreamedReplay, pd.DataFrame]:
    got = replay_stream(path, method, estimates=out, window_s=window_s)
    table = pd.read_parquet(out)
    if method != "tdoa-meas":  # a track's rows: per window by tag, the whole log's by tag
        table = table.sort_values("tag", kind="stable").reset_index(drop=True)
    return got, table


@pytest.mark.parametrize(("name", "method", "window_s"), [
    ("crazyflie", "tdoa-meas", 0.5),
    ("crazyflie", "tdoa-meas-track", 1.7),
    ("faulty", "tdoa-meas", 1.7),
    ("faulty", "tdoa-meas-track", 0.5),
])
def test_streamed_measurement_methods_write_the_whole_log_estimates(
        logs: Path, tmp_path: Path, name: str, method: str, window_s: float) -> None:
    path = _log(name, logs)
    whole = _whole(path, method)
    want = whole.estimates
    got, table = _streamed(path, method, window_s, tmp_path / "fixes.parquet")
    assert got.fixes == len(want) and got.ok == int((want["status"] == "ok").sum())
    plain = dict.fromkeys(("tag", "method", "status"), str)
    pd.testing.assert_frame_equal(table.astype(plain), want.astype(plain), check_exact=True)
    assert got.counts == whole.counts


def test_the_faulty_log_crosses_what_it_should(logs: Path) -> None:
    counts = _whole(_log("faulty", logs), "tdoa-meas-track").counts
    assert counts["tdoa_samples_unsurveyed"] > 0 and counts["samples_gated_physical"] > 0
    assert counts["track_lost"] >= 1  # the gap of cf1


@pytest.mark.parametrize(("name", "window_s"), [("crazyflie", 0.5), ("faulty", 2.0)])
def test_the_streamed_smoother_stays_within_its_bound_of_the_whole_log_one(
        logs: Path, tmp_path: Path, name: str, window_s: float) -> None:
    path = _log(name, logs)
    want = _whole(path, "tdoa-meas-smooth").estimates
    _, table = _streamed(path, "tdoa-meas-smooth", window_s, tmp_path / "s.parquet")
    np.testing.assert_array_equal(table["t_ns"], want["t_ns"])
    np.testing.assert_array_equal(table["status"].astype(str), want["status"].astype(str))
    xyz = ["x_m", "y_m", "z_m"]
    d = np.sqrt(((table[xyz].to_numpy() - want[xyz].to_numpy()) ** 2).sum(axis=1))
    ok = (want["status"] == "ok").to_numpy()
    assert np.isfinite(d[ok]).all() and d[ok].max() <= SMOOTH_MAX_DIFF_M
    assert d[ok].max() > 0  # a fixed lag: not the whole-log pass


def test_a_radio_log_is_refused_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    log = ROOT / "data_samples" / "paper-tdoa-300ms.mcap"
    with pytest.raises(MethodError, match="no tdoa rows"):
        replay_stream(log, "tdoa-meas")
    assert replay_main([str(log), "--method", "tdoa-meas-smooth", "--stream", "5"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no tdoa rows" in err


def test_a_tag_without_samples_is_refused(logs: Path) -> None:
    with pytest.raises(MethodError, match="tag 'nope' has no tdoa rows; tags: cf1, cf2"):
        replay_stream(_log("faulty", logs), "tdoa-meas-track", tag="nope", window_s=2.0)


def test_one_tag_streams_as_it_replays_whole(logs: Path, tmp_path: Path) -> None:
    path = _log("faulty", logs)
    want = replay(read_log(path), "tdoa-meas", tag="cf2").estimates
    replay_stream(path, "tdoa-meas", tag="cf2", estimates=tmp_path / "f.parquet", window_s=1.0)
    table = pd.read_parquet(tmp_path / "f.parquet")
    assert set(table["tag"]) == {"cf2"}
    np.testing.assert_array_equal(table["x_m"], want["x_m"])


def test_the_windowed_fixes_fed_in_pieces_equal_the_whole_table_details_and_all() -> None:
    tdoa, survey = _faulty_tdoa(5)
    cfg = get_method("tdoa-meas").config
    want = run_measurements(tdoa, survey, cfg)
    stream = MeasStream(survey, cfg)
    t = tdoa["t_ns"].to_numpy()
    pieces = []
    for end in range(int(t[0]) + 300_000_000, int(t[-1]) + 300_000_000, 300_000_000):
        pieces += stream.feed(tdoa[(t >= end - 300_000_000) & (t < end)], end)
    pieces += stream.flush()
    got = concat_outputs(pieces, survey.dimensions)
    np.testing.assert_array_equal(got.t_ns, want.t_ns)
    np.testing.assert_array_equal(got.fixes.xyz_m, want.fixes.xyz_m)
    np.testing.assert_array_equal(got.fixes.cov_m2, want.fixes.cov_m2)
    np.testing.assert_array_equal(got.fixes.status, want.fixes.status)
    pd.testing.assert_frame_equal(got.measurements.reset_index(drop=True),
                                  want.measurements.reset_index(drop=True))
    assert stream.counts == want.counts
