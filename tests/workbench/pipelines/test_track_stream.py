"""tdoa-track in host-time windows gives the whole-log track bit for bit (per frame, and on
the whole-log rate grid), on every bundled TDoA sample and across an anchor reboot, a
sync-node reboot and lost lines, for windows of 0.137 s to 7 s; tdoa-smooth as a fixed-lag
smoother (RTS, and the default two-filter smoother) stays within its documented bound of the
whole-log smoother and holds only the lag's worth of track."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.stream_logs import TDOA_SAMPLES, faulty_log, tdoa_samples
from workbench.clocks.base import NoiseSource
from workbench.epochs.assembly import EpochStream, stream_windows
from workbench.logformat.reader import Log
from workbench.model.errors import MethodError
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.incremental import StreamSolver, run_windowed
from workbench.pipelines.output import PipelineOutput, StageTimer
from workbench.pipelines.registry import configure, get_method
from workbench.pipelines.tdoa_track import run_radio_track
from workbench.pipelines.track_params import Smoother
from workbench.tracks.motion import MotionModel

SAMPLES = Path(__file__).resolve().parents[3] / "data_samples"
#: The fixed-lag smoother's largest difference from the whole-log one. Measured with the
#: default 5 s lag: 6.6e-7 m (drone flight), 2.2e-7 m (paper 500 ms), 3e-9 m (paper 300 ms),
#: 3e-14 m (the faulty log), windows of 0.137 s to 7 s. The difference falls about 30x per
#: second of lag (1 s: 2.3e-2 m, 2 s: 9.4e-4 m, 3 s: 2.7e-5 m on the drone flight), so the
#: bound, 15x the largest measured, is what about 0.8 s less lag would give.
SMOOTH_BOUND_M = 1e-5
#: The fixed-lag two-filter smoother's (the backward filter run from the newest epoch over
#: the held ones): measured with the default 5 s lag, windows of 0.5 s to 7 s, 2.6e-4 m
#: (paper 500 ms; 2.0e-4 m in 3 s windows), 1.2e-5 m (drone flight), 1.6e-5 m (paper
#: 300 ms), 4.8e-7 m (paper 100 ms), 2.8e-7 m (the faulty log, 0.137 s). It falls about 6x
#: per second of lag on the paper 500 ms log (2 s: 5.1e-2 m, 10 s: 5.4e-8 m), so the bound,
#: 4x the largest measured, is what about 0.8 s less lag would give.
TWO_FILTER_BOUND_M = 1e-3
BOUNDS_M = {Smoother.RTS: SMOOTH_BOUND_M, Smoother.TWO_FILTER: TWO_FILTER_BOUND_M}


def _config(method: str, **track: object) -> MethodConfig:
    """Return the method's defaults with the TCXO noise preset (a stream cannot identify it)."""
    cfg = get_method(method).config  # the smoother a stream runs: a fixed-lag RTS
    track = {"smoother": Smoother.RTS, **track}
    return replace(cfg, clock=replace(cfg.clock, noise=NoiseSource.TCXO),
                   track=replace(cfg.track, **track))  # type: ignore[arg-type]


def _by_tag_time(out: PipelineOutput) -> np.ndarray:
    """Return the rows of a rate output by tag, then time (the whole log writes tag by tag,
    a stream window by window)."""
    return np.lexsort((out.t_ns, out.tag.astype(str)))


def _details(out: PipelineOutput) -> pd.DataFrame:
    """Return the measurement details keyed by their output row's tag and time."""
    m = out.measurements
    fix = m["fix"].to_numpy()
    keyed = m.drop(columns="fix").assign(tag=out.tag[fix].astype(str), t_ns=out.t_ns[fix])
    return keyed.sort_values(["tag", "t_ns"], kind="stable").reset_index(drop=True)


def _assert_same(whole: PipelineOutput, windowed: PipelineOutput, at_rate: bool) -> None:
    a = _by_tag_time(whole) if at_rate else slice(None)
    b = _by_tag_time(windowed) if at_rate else slice(None)
    np.testing.assert_array_equal(whole.t_ns[a], windowed.t_ns[b])
    np.testing.assert_array_equal(whole.tag[a], windowed.tag[b])
    f, g = whole.fixes, windowed.fixes
    np.testing.assert_array_equal(f.status[a], g.status[b])
    np.testing.assert_array_equal(f.xyz_m[a], g.xyz_m[b])  # NaN where NaN, else bit for bit
    np.testing.assert_array_equal(f.cov_m2[a], g.cov_m2[b])
    assert whole.velocity_mps is not None and windowed.velocity_mps is not None
    np.testing.assert_array_equal(whole.velocity_mps[a], windowed.velocity_mps[b])
    np.testing.assert_array_equal(f.residual_rms_m[a], g.residual_rms_m[b])
    np.testing.assert_array_equal(f.n_meas[a], g.n_meas[b])
    if at_rate:
        pd.testing.assert_frame_equal(_details(whole), _details(windowed))
    else:
        assert whole.measurements.equals(windowed.measurements)
    assert whole.clock_traces.equals(windowed.clock_traces)
    assert whole.counts == windowed.counts


def _runs(log: Log, window_s: float, cfg: MethodConfig) -> tuple[PipelineOutput, PipelineOutput]:
    """Return the whole-log track and the track in windows of ``window_s``."""
    assert log.survey is not None
    return (run_radio_track(log.rx, log.tx, log.survey, cfg, boot=log.boot),
            run_windowed(log.rx, log.tx, log.survey, cfg, window_s, boot=log.boot))


def _check(log: Log, window_s: float, method: str = "tdoa-track", **track: object
           ) -> PipelineOutput:
    cfg = _config(method, **track)
    whole, windowed = _runs(log, window_s, cfg)
    _assert_same(whole, windowed, cfg.track.rate_hz > 0)
    return whole


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Log]:
    """Every bundled TDoA sample, and 30 s of the faulty session as "faulty"."""
    return {**tdoa_samples(), "faulty": faulty_log(tmp_path_factory.mktemp("faulty"), 30.0)}


@pytest.mark.parametrize("name", TDOA_SAMPLES)
def test_seven_second_windows_give_the_whole_log_track_on_every_sample(
        logs: dict[str, Log], name: str) -> None:
    out = _check(logs[name], 7.0)
    assert (out.fixes.status == "ok").mean() > 0.9


@pytest.mark.parametrize("window_s", [0.137, 7.0])
def test_windows_give_the_whole_log_track_across_reboots_and_lost_lines(
        logs: dict[str, Log], window_s: float) -> None:
    out = _check(logs["faulty"], window_s)
    assert out.counts["sync_clock_segments"] == 2  # two tracks: one per time base
    assert out.counts["clock_columns"] > 3  # A2's second power-up: a column more mid-track
    assert (out.fixes.status == "ok").mean() > 0.9


def test_a_rate_grid_in_short_windows_is_the_whole_log_grid(logs: dict[str, Log]) -> None:
    out = _check(logs["faulty"], 0.137, rate_hz=10.0)
    assert len(out.t_ns) > 250 and len(out.measurements) > 0


def test_a_fast_rate_grid_is_the_whole_log_grid_on_the_drone_flight(
        logs: dict[str, Log]) -> None:
    out = _check(logs["drone-flight"], 7.0, rate_hz=50.0)
    assert (np.diff(out.t_ns[out.tag == out.tag[0]]) > 0).all()


def test_the_imm_track_streams_as_the_whole_log_one(logs: dict[str, Log]) -> None:
    _check(logs["paper-tdoa-300ms"], 3.0, model=MotionModel.IMM)


def _smooth_difference(log: Log, window_s: float, smoother: Smoother) -> float:
    whole, windowed = _runs(log, window_s, _config("tdoa-smooth", smoother=smoother))
    np.testing.assert_array_equal(whole.t_ns, windowed.t_ns)
    np.testing.assert_array_equal(whole.tag, windowed.tag)
    np.testing.assert_array_equal(whole.fixes.status, windowed.fixes.status)
    assert whole.counts == windowed.counts
    d = np.nan_to_num(whole.fixes.xyz_m - windowed.fixes.xyz_m)
    return float(np.sqrt((d * d).sum(1)).max())


@pytest.mark.parametrize("smoother", [Smoother.RTS, Smoother.TWO_FILTER])
@pytest.mark.parametrize(("name", "window_s"), [("drone-flight", 7.0),
                                                ("paper-tdoa-500ms", 3.0)])
def test_the_fixed_lag_smoother_stays_within_its_bound(
        logs: dict[str, Log], name: str, window_s: float, smoother: Smoother) -> None:
    d = _smooth_difference(logs[name], window_s, smoother)
    assert 0 < d < BOUNDS_M[smoother]  # 0 would mean it smoothed the whole track


@pytest.mark.parametrize("smoother", [Smoother.RTS, Smoother.TWO_FILTER])
def test_the_fixed_lag_smoother_in_short_windows_across_reboots(
        logs: dict[str, Log], smoother: Smoother) -> None:
    assert _smooth_difference(logs["faulty"], 0.137, smoother) < BOUNDS_M[smoother]


def test_the_fixed_lag_two_filter_smoother_on_a_rate_grid(logs: dict[str, Log]) -> None:
    cfg = _config("tdoa-smooth", smoother=Smoother.TWO_FILTER, rate_hz=10.0)
    whole, windowed = _runs(logs["faulty"], 0.137, cfg)
    a, b = _by_tag_time(whole), _by_tag_time(windowed)
    np.testing.assert_array_equal(whole.t_ns[a], windowed.t_ns[b])
    np.testing.assert_array_equal(whole.fixes.status[a], windowed.fixes.status[b])
    pd.testing.assert_frame_equal(_details(whole), _details(windowed))
    d = np.nan_to_num(whole.fixes.xyz_m[a] - windowed.fixes.xyz_m[b])
    assert 0 < np.sqrt((d * d).sum(1)).max() < TWO_FILTER_BOUND_M


@pytest.mark.parametrize("smoother", [Smoother.RTS, Smoother.TWO_FILTER])
def test_the_smoother_holds_only_the_lags_worth_of_track(
        logs: dict[str, Log], smoother: Smoother) -> None:
    log = logs["drone-flight"]
    assert log.survey is not None
    cfg = _config("tdoa-smooth", smoother=smoother)
    window_s, lag_s = 2.0, cfg.track.smooth_lag_s
    stream = EpochStream(log.survey, cfg.epochs, None, cfg.gating.nlos_gap_db)
    solver = StreamSolver(log.survey, cfg)
    assert solver.track is not None
    spans, out = [], 0
    for rx, tx, boot, end in stream_windows(log.rx, log.tx, log.boot, int(window_s * 1e9)):
        out += sum(len(o.t_ns) for o in solver.take(stream.push(rx, tx, boot, end), StageTimer()))
        for run in solver.track.runs.values():
            if run.held is not None and len(run.held):
                spans.append(float(np.ptp(run.held.t_s)))
    assert out > 0 and spans
    # held: the epochs of the lag, of the window that brought the newest and of the smoothing
    # clock's own lag (frames come in up to [clock] smooth_lag_s late, in bursts)
    assert max(spans) <= lag_s + window_s + 0.5
    assert max(spans) >= lag_s - 0.5


@pytest.mark.parametrize("lag", [0.0, -1.0, float("nan")])
def test_a_smoothing_lag_that_is_not_positive_is_refused(lag: float) -> None:
    with pytest.raises(MethodError, match="track.smooth_lag_s must be > 0"):
        configure(get_method("tdoa-smooth"), {"track": {"smooth_lag_s": lag}})
