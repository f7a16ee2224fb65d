"""The TWR methods streamed (the log read in windows, every stage's state carried) give the
whole-log replay's estimates: on the bundled DS-TWR sample, on a seeded log with lost and
repeated lines, an anchor reboot and a gateway gap, and on the real Labyrinth ranges; and
twr-smooth as a fixed-lag smoother within its documented bound."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.paths import REAL, SAMPLES
from workbench.cli.replay import main as replay_main
from workbench.importers.labyrinth import import_labyrinth
from workbench.logformat.reader import read_log
from workbench.model.errors import MethodError
from workbench.replay.run import replay
from workbench.replay.stream import replay_stream
from workbench.sim.session import run as simulate

SAMPLE = SAMPLES / "paper-twr-calibration.mcap"
_STR = ("tag", "method", "status")

#: The sample's scenario cut to 40 s, with a second tag, an anchor reboot (A2 down 1.5 s),
#: 3 % lost and 1 % repeated lines (lost FINALs, POLLs and RESPs), and A3's gateway
#: disconnected for 3 s.
_FAULTS = """
[[tag]]
id = "T2"
trajectory = "waypoints"
points_m = [[4.5, 0.8], [1.0, 1.0], [2.5, 3.5]]
speed_m_s = 0.4
dwell_s = 3.0
loop = true

[[reboot]]
node = "A2"
at_s = 14.0
down_s = 1.5

[link]
lose_line_prob = 0.03
duplicate_line_prob = 0.01

[link.gateway.A3]
disconnects = [[24.0, 3.0]]
"""


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("faulty")
    text = SAMPLE.with_suffix(".toml").read_text()
    text = text.replace("duration_s = 330.0", "duration_s = 40.0")
    text = text.replace("dwell_s = 60.0", "dwell_s = 4.0") + _FAULTS
    scenario = folder / "faulty.toml"
    scenario.write_text(text)
    simulate(scenario, folder / "faulty.mcap")
    return folder / "faulty.mcap"


@pytest.fixture(scope="module")
def labyrinth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("lab") / "labyrinth.mcap"
    import_labyrinth(REAL / "labyrinth-twr", path)
    return path


def _streamed(path: Path, method: str, window_s: float, tmp_path: Path,
              config: dict | None = None) -> tuple[pd.DataFrame, dict[str, int]]:
    out = tmp_path / "fixes.parquet"
    got = replay_stream(path, method, config=config, estimates=out, window_s=window_s)
    table = pd.read_parquet(out)
    assert got.fixes == len(table)
    return table, got.counts


def _assert_same(got: pd.DataFrame, want: pd.DataFrame, atol_m: float = 0.0) -> float:
    """Assert equal tables (floats within ``atol_m``); return the largest float difference."""
    assert list(got.columns) == list(want.columns)
    worst = 0.0
    for col in want.columns:
        a, b = got[col].to_numpy(), want[col].to_numpy()
        if col in _STR:
            np.testing.assert_array_equal(a.astype(str), b.astype(str))
        elif atol_m == 0.0 or a.dtype.kind != "f":
            np.testing.assert_array_equal(a, b, err_msg=col)
        else:
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=col)
            worst = max(worst, float(np.nanmax(np.abs(a - b), initial=0.0)))
    assert worst <= atol_m
    return worst


#: The closed form (and twr-meas, which starts from it) multiplies each anchor pattern's
#: ranges by one pseudo-inverse: a window's shorter batch may round differently in BLAS,
#: by an ulp of the metres (measured 8.9e-16 m); every other method is bit for bit.
_ATOL_M = {"twr-closed": 1e-9, "twr-meas": 1e-9}


@pytest.mark.parametrize(("method", "window_s"), [("twr-closed", 5.0), ("twr-ekf", 4.0)])
def test_the_sample_streams_to_the_whole_log_estimates(
        tmp_path: Path, method: str, window_s: float) -> None:
    got, counts = _streamed(SAMPLE, method, window_s, tmp_path)
    whole = replay(read_log(SAMPLE), method)
    _assert_same(got, whole.estimates, _ATOL_M.get(method, 0.0))
    assert counts == whole.counts


@pytest.mark.parametrize(("method", "window_s"), [
    ("twr-closed", 0.5), ("twr-powell", 1.3), ("twr-bfgs", 1.1), ("twr-lsq", 2.0),
    ("twr-ekf", 0.5), ("twr-smooth", 0.9),  # the log is shorter than twr-smooth's lag
])
def test_streams_across_lost_lines_a_reboot_and_a_gap(
        tmp_path: Path, faulty: Path, method: str, window_s: float) -> None:
    log = read_log(faulty)
    finals = int((log.rx["frame"].astype(str) == "FINAL").sum())
    whole = replay(log, method)
    assert whole.counts["exchanges"] < finals  # lost POLLs and RESPs cost FINALs
    assert (log.boot["node"].astype(str) == "A2").sum() == 2  # the reboot
    assert set(whole.estimates["tag"].astype(str)) == {"T1", "T2"}
    got, counts = _streamed(faulty, method, window_s, tmp_path)
    _assert_same(got, whole.estimates, _ATOL_M.get(method, 0.0))
    assert counts == whole.counts


@pytest.mark.parametrize("method", ["twr-meas", "twr-ekf", "twr-lsq"])
def test_logged_ranges_stream_to_the_whole_log_estimates(
        tmp_path: Path, labyrinth: Path, method: str) -> None:
    got, counts = _streamed(labyrinth, method, 0.5, tmp_path)
    whole = replay(read_log(labyrinth), method)
    _assert_same(got, whole.estimates, _ATOL_M.get(method, 0.0))
    assert counts == whole.counts


def _largest_move_m(got: pd.DataFrame, want: pd.DataFrame) -> float:
    np.testing.assert_array_equal(got["t_ns"], want["t_ns"])
    np.testing.assert_array_equal(got["status"].astype(str), want["status"].astype(str))
    d = np.nan_to_num(got[["x_m", "y_m"]].to_numpy() - want[["x_m", "y_m"]].to_numpy())
    return float(np.hypot(d[:, 0], d[:, 1]).max())


def test_twr_smooth_streams_within_its_bound_at_the_default_lag(tmp_path: Path) -> None:
    # The 120 s default lag on the 330 s sample: measured 8.4e-4 m with 10 s windows (a 30 s
    # lag 5.2e-2 m, 60 s 1.9e-2 m), 4.9e-4 m with these 30 s ones (a lag of 120 to 150 s):
    # the tag's range bias, a state of long memory, carries the later ranges back.
    # docs/methods.md, "Incremental replay".
    got, _ = _streamed(SAMPLE, "twr-smooth", 30.0, tmp_path)
    move = _largest_move_m(got, replay(read_log(SAMPLE), "twr-smooth").estimates)
    assert 0 < move < 2e-3  # 0 would mean it smoothed the whole track


def test_twr_smooth_without_the_bias_state_needs_a_short_lag(
        tmp_path: Path, faulty: Path) -> None:
    # Position and velocity only: a 5 s lag gave 3.9e-6 m on this log (3 s: 2.4e-4 m).
    config = {"twr": {"range_bias_sigma_m": 0.0, "smooth_lag_s": 5.0}}
    got, _ = _streamed(faulty, "twr-smooth", 0.7, tmp_path, config)
    move = _largest_move_m(got, replay(read_log(faulty), "twr-smooth", config=config).estimates)
    assert 0 < move < 4e-5


def test_a_log_without_exchanges_is_refused_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tdoa = SAMPLES / "paper-tdoa-300ms.mcap"
    with pytest.raises(MethodError, match="no DS-TWR exchanges"):
        replay_stream(tdoa, "twr-ekf", config={"twr": {"source": "exchanges"}})
    with pytest.raises(MethodError, match="DS-TWR exchanges"):
        replay_stream(tdoa, "twr-ekf")
    assert replay_main([str(tdoa), "--method", "twr-lsq", "--stream", "5"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error:")


@pytest.mark.parametrize("stream", [[], ["--stream", "5"]])
def test_twr_meas_on_exchanges_says_it_reads_a_ranges_table(
        capsys: pytest.CaptureFixture[str], stream: list[str]) -> None:
    # the DS-TWR sample has exchanges and no ranges table: the one line says what is missing
    assert replay_main([str(SAMPLE), "--method", "twr-meas", "--no-rerun", *stream]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "twr-meas" in err and "no ranges table" in err


def test_the_command_streams_a_twr_method(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "f.parquet"
    assert replay_main([str(SAMPLE), "--method", "twr-ekf", "--stream", "30",
                        "--estimates", str(out)]) == 0
    assert "streamed" in capsys.readouterr().out
    assert len(pd.read_parquet(out)) == len(replay(read_log(SAMPLE), "twr-ekf").estimates)


def test_one_tag_streams_to_its_whole_log_estimates(tmp_path: Path, faulty: Path) -> None:
    out = tmp_path / "t2.parquet"
    replay_stream(faulty, "twr-lsq", tag="T2", estimates=out, window_s=0.8)
    whole = replay(read_log(faulty), "twr-lsq", tag="T2")
    _assert_same(pd.read_parquet(out), whole.estimates)
    assert set(whole.estimates["tag"].astype(str)) == {"T2"}
    with pytest.raises(MethodError, match="no ranges of tag 'T9'"):
        replay_stream(faulty, "twr-lsq", tag="T9", window_s=5.0)
