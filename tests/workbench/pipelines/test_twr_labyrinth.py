"""The Labyrinth TWR dataset (real radios): importer, and twr-ekf against its ground truth."""

from __future__ import annotations

import logging
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.support.paths import REAL
from workbench.importers.labyrinth import import_labyrinth, read_labyrinth
from workbench.logformat.reader import read_log
from workbench.model.errors import ImportFormatError
from workbench.pipelines.calibrate import calibrate, log_start_ns
from workbench.pipelines.twr import run_twr, twr_methods
from workbench.replay.run import estimates_frame

DATA = REAL / "labyrinth-twr"
EKF = next(s for s in twr_methods() if s.name == "twr-ekf").params


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("lab") / "labyrinth.mcap"
    import_labyrinth(DATA, path)
    return read_log(path)


def _rmse(log_, survey, params, t_from_s: float = 0.0) -> tuple[float, int]:
    est = estimates_frame(run_twr(log_, params, survey), "twr-ekf", log_.truth)
    ok = (est["status"] == "ok") & (est["t_ns"] > log_start_ns(log_) + t_from_s * 1e9)
    return float(np.sqrt(np.mean(est.loc[ok, "err_m"] ** 2))), int(ok.sum())


def test_import_reads_every_range_truth_row_and_anchor(lab_log) -> None:
    assert len(lab_log.ranges) == 233 and len(lab_log.truth) == 233
    assert lab_log.survey.anchors == ["A105", "A107", "A108", "A109"]
    assert lab_log.survey.dimensions == 2
    assert lab_log.survey.node("A108").position_m == (2.385, 2.36, 0.0)
    assert (lab_log.ranges["var_m2"] == 0.01).all()
    assert lab_log.ranges["t_ns"].iloc[0] == round(0.127943992614746 * 1e9)


def test_twr_ekf_on_real_ranges_against_ground_truth(lab_log, caplog) -> None:
    # twr-ekf as registered (drone process noise, no calibration) on the whole run. Measured
    # 0.143 m over 231 fixes, against the 0.15 m target; the bound is that target.
    with caplog.at_level(logging.INFO, logger="workbench.pipelines.twr"):
        rmse, n = _rmse(lab_log, lab_log.survey, EKF)
    assert n >= 225 and rmse <= 0.15
    # The ranges run long: against the ground truth their median error is +0.104 m (mean
    # +0.118 m, pulled up by NLOS-like outliers). The filter's range-bias state must find it
    # within 3 of its own sigmas plus the median's standard error (0.0088 m = 1.2533 x
    # 0.107 m / sqrt(233)).
    found = re.search(r"range bias ([-+.0-9]+) \+- ([.0-9]+) m", caplog.text)
    assert found, caplog.text
    bias_m, sd_m = float(found[1]), float(found[2])
    assert abs(bias_m - 0.104) < 3 * np.hypot(sd_m, 0.0088)
    # Without the bias state every range pulls the track by the bias: measured 0.223 m.
    plain, _ = _rmse(lab_log, lab_log.survey, replace(EKF, range_bias_sigma_m=0.0))
    assert plain > 0.2


def test_calibration_fitted_on_one_half_holds_on_the_other(lab_log) -> None:
    # uwb-calibrate on the first 15 s, twr-ekf scored on the held-out last 15 s: measured
    # 0.155 m against 0.157 m uncalibrated on the same span (the online range bias already
    # takes the offset common to all anchors). The bounds are those figures plus 0.01 m.
    raw, n_late = _rmse(lab_log, lab_log.survey, EKF, t_from_s=15.0)
    cal = calibrate(lab_log, lab_log.survey, t_to_s=15.0).survey
    held_out, n_cal = _rmse(lab_log, cal, EKF, t_from_s=15.0)
    assert n_late >= 110 and n_cal >= 110
    assert raw <= 0.167 and held_out <= 0.165


def test_windowed_least_squares_on_real_ranges(lab_log) -> None:
    meas = next(s for s in twr_methods() if s.name == "twr-meas").params
    # One range per epoch at 7.8 Hz over 4 anchors: a 0.6 s window holds all four.
    est = estimates_frame(run_twr(lab_log, replace(meas, window_ms=600.0), lab_log.survey),
                          "twr-meas", lab_log.truth)
    ok = est["status"] == "ok"
    assert ok.sum() >= 220 and np.sqrt(np.mean(est.loc[ok, "err_m"] ** 2)) < 0.23


def test_importer_errors_name_the_file_and_line(tmp_path: Path) -> None:
    with pytest.raises(ImportFormatError, match="does not exist"):
        read_labyrinth(tmp_path)
    (tmp_path / "Indoor_UWB_Input.txt").write_text(
        "range2 0.1 2.0 0.01 0 0 105 0\nrange2 0.2 2.0 0.01 1 0 105 0\n")
    (tmp_path / "Indoor_UWB_GT.txt").write_text("point2 0.1 1 1 0 0 0 0\n")
    with pytest.raises(ImportFormatError, match=r"Indoor_UWB_Input.txt:2: anchor 105 moved"):
        read_labyrinth(tmp_path)
    (tmp_path / "Indoor_UWB_Input.txt").write_text("range2 0.1 two 0.01 0 0 105 0\n")
    with pytest.raises(ImportFormatError, match=r":1: expected numbers"):
        read_labyrinth(tmp_path)
    (tmp_path / "Indoor_UWB_Input.txt").write_text("odom2diff 0.1 0 0 0 0.3 0 0 0 0 0\n")
    with pytest.raises(ImportFormatError, match="no range2 lines"):
        read_labyrinth(tmp_path)
