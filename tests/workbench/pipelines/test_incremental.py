"""The stages after epoch assembly in host-time windows give the whole-log replay's fixes,
bit for bit: every bundled TDoA sample and simulated logs with faults, several window sizes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.support.stream_logs import TDOA_SAMPLES, faulty_log, tdoa_samples
from workbench.clocks.base import NoiseSource
from workbench.clocks.noise import column_params
from workbench.epochs.assembly import assemble_epochs
from workbench.logformat.reader import Log
from workbench.model.errors import MethodError
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.incremental import run_windowed
from workbench.pipelines.output import PipelineOutput
from workbench.pipelines.registry import get_method
from workbench.pipelines.tdoa_raw import run_radio

SAMPLES = Path(__file__).resolve().parents[3] / "data_samples"
METHODS = ("tdoa", "tdoa-kf", "tdoa-lps", "tdoa-chan")


def _config(method: str) -> MethodConfig:
    """Return the method's defaults with the TCXO noise preset (a stream cannot identify it)."""
    cfg = get_method(method).config
    return replace(cfg, clock=replace(cfg.clock, noise=NoiseSource.TCXO))


def _assert_same(whole: PipelineOutput, windowed: PipelineOutput) -> None:
    f, g = whole.fixes, windowed.fixes
    np.testing.assert_array_equal(whole.t_ns, windowed.t_ns)
    np.testing.assert_array_equal(whole.tag, windowed.tag)
    np.testing.assert_array_equal(f.status, g.status)
    np.testing.assert_array_equal(f.xyz_m, g.xyz_m)  # NaN where NaN, else bit for bit
    np.testing.assert_array_equal(f.cov_m2, g.cov_m2)
    np.testing.assert_array_equal(f.residual_rms_m, g.residual_rms_m)
    np.testing.assert_array_equal(f.n_meas, g.n_meas)
    np.testing.assert_array_equal(whole.n_anchors, windowed.n_anchors)
    assert whole.measurements.equals(windowed.measurements)
    assert whole.clock_traces.equals(windowed.clock_traces)
    assert whole.counts == windowed.counts


def _check(log: Log, method: str, window_s: float) -> PipelineOutput:
    assert log.survey is not None
    cfg = _config(method)
    whole = run_radio(log.rx, log.tx, log.survey, cfg, boot=log.boot)
    windowed = run_windowed(log.rx, log.tx, log.survey, cfg, window_s, boot=log.boot)
    _assert_same(whole, windowed)
    return whole


@pytest.fixture(scope="module")
def samples() -> dict[str, Log]:
    return tdoa_samples()


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> Log:
    return faulty_log(tmp_path_factory.mktemp("faulty"), 40.0)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", TDOA_SAMPLES)
def test_seven_second_windows_give_the_whole_log_fixes_on_every_sample(
    samples: dict[str, Log], name: str, method: str
) -> None:
    out = _check(samples[name], method, 7.0)
    assert (out.fixes.status == "ok").mean() > 0.9


@pytest.mark.parametrize("name", TDOA_SAMPLES)
def test_one_second_windows_give_the_whole_log_fixes_on_every_sample(
    samples: dict[str, Log], name: str
) -> None:
    _check(samples[name], "tdoa-kf", 1.0)


@pytest.mark.parametrize("method", ["tdoa", "tdoa-lps"])
def test_quarter_second_windows_give_the_whole_log_fixes(
    samples: dict[str, Log], method: str
) -> None:
    _check(samples["paper-tdoa-300ms"], method, 0.25)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("window_s", [0.25, 7.0])
def test_windows_give_the_whole_log_fixes_across_reboots_wraps_and_lost_lines(
    faulty: Log, method: str, window_s: float
) -> None:
    out = _check(faulty, method, window_s)
    assert out.counts["sync_clock_segments"] == 2
    assert out.counts["clock_columns"] > 3  # A2's second power-up is a clock column of its own
    assert "clock_not_ready" in set(out.fixes.status)  # the reboots cost frames


def test_one_frame_or_sync_per_window_gives_the_whole_log_fixes(faulty: Log) -> None:
    # SYNCs 100 ms apart and one frame per SYNC: a 20 ms window holds at most one of each
    _check(faulty, "tdoa-kf", 0.02)


def test_identified_noise_given_to_the_stream_gives_the_auto_replay(faulty: Log) -> None:
    assert faulty.survey is not None
    cfg = get_method("tdoa-kf").config  # noise = "auto"
    parts, _ = assemble_epochs(faulty.rx, faulty.tx, faulty.survey, cfg.epochs,
                               boot=faulty.boot, nlos_gap_db=cfg.gating.nlos_gap_db)
    whole = run_radio(faulty.rx, faulty.tx, faulty.survey, cfg, boot=faulty.boot)
    assert len(parts) == 2  # one identification per time base: run the first alone
    first = whole.t_ns < parts[1].frames.t_ns[0]
    cols = column_params(parts[0].syncs, cfg.clock)
    windowed = run_windowed(faulty.rx, faulty.tx, faulty.survey, cfg, 1.0, boot=faulty.boot,
                            cols=[cols, cols])
    np.testing.assert_array_equal(whole.fixes.xyz_m[first], windowed.fixes.xyz_m[first])


def test_auto_noise_without_given_parameters_is_refused(faulty: Log) -> None:
    assert faulty.survey is not None
    with pytest.raises(MethodError, match='noise = "auto"'):
        run_windowed(faulty.rx, faulty.tx, faulty.survey, get_method("tdoa-kf").config, 1.0,
                     boot=faulty.boot)


@pytest.mark.parametrize(("name", "window_s"), [("drone-flight", 5.0), ("faulty", 1.0)])
def test_the_smoothing_clock_in_windows_is_the_whole_log_one_within_10_micrometres(
    samples: dict[str, Log], faulty: Log, name: str, window_s: float
) -> None:
    # a fixed-lag smoother with the default 10 s lag misses only the SYNCs more than 10 s
    # after a reception; with the TCXO preset their weight is below 1e-5 m here (measured:
    # 5.7e-6 m on the drone flight; with its identified oscillators 1.6e-7 m at 10 s,
    # 4e-5 m at 5 s, 9e-3 m at 2 s: docs/methods.md, "Incremental replay")
    log = faulty if name == "faulty" else samples[name]
    assert log.survey is not None
    cfg = _config("tdoa-rts")
    whole = run_radio(log.rx, log.tx, log.survey, cfg, boot=log.boot)
    windowed = run_windowed(log.rx, log.tx, log.survey, cfg, window_s, boot=log.boot)
    np.testing.assert_array_equal(whole.t_ns, windowed.t_ns)
    np.testing.assert_array_equal(whole.fixes.status, windowed.fixes.status)
    d = np.nan_to_num(whole.fixes.xyz_m - windowed.fixes.xyz_m)
    assert np.abs(d).max() < 1e-5, np.abs(d).max()
    assert whole.counts == windowed.counts


def test_a_window_must_be_positive(faulty: Log) -> None:
    assert faulty.survey is not None
    with pytest.raises(MethodError, match="must be positive"):
        run_windowed(faulty.rx, faulty.tx, faulty.survey, _config("tdoa"), 0.0)
