"""Range calibration: the paper's regression recovers configured biases and slopes."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.twr_synth import TwrWorld, as_log, generate, survey_of, write_log
from workbench.cli.calibrate import main
from workbench.logformat.reader import read_log
from workbench.measurements.calibration import (
    correct_ranges,
    fit_line,
    positions_from_stations,
    read_stations,
)
from workbench.model.errors import CalibrationError
from workbench.model.survey import load_survey
from workbench.pipelines.calibrate import calibrate, log_start_ns

ROOM = {"A1": (5.2, 4.3, 0.0), "A2": (0.0, 0.0, 0.0), "A3": (0.0, 4.3, 0.0)}
BIAS = {"A1": 0.12, "A2": -0.05, "A3": 0.30}
SCALE = {"A1": 1.02, "A2": 0.97, "A3": 1.0}
STATIONS = [(0.5, 0.5), (1.0, 3.5), (2.6, 2.1), (4.5, 1.0), (4.6, 3.8)]
STATION_S = 3.0  # each station is held 3 s: 30 rounds at 10 Hz


def _path(station_s: float):
    def path(t_s: np.ndarray) -> np.ndarray:
        k = np.minimum((t_s // station_s).astype(int), len(STATIONS) - 1)
        return np.column_stack([np.array(STATIONS)[k], np.zeros(len(t_s))])
    return path


def _world() -> TwrWorld:
    return TwrWorld(anchors=ROOM, sigma_ts_s=150e-12, bias_m=BIAS, scale=SCALE,
                    skew_ppm={"T1": 8.0, "A1": -11.0, "A2": 4.0, "A3": 15.0})


def _tables(station_s: float = STATION_S):
    return generate(_world(), _path(station_s), n_rounds=int(len(STATIONS) * station_s / 0.1),
                    seed=21)


def _stations_frame(t_shift_s: float) -> pd.DataFrame:
    # Inner windows of each station, in seconds after the log's first row.
    rows = [(k * STATION_S + 0.1 - t_shift_s, (k + 1) * STATION_S - 0.1 - t_shift_s, x, y, 0.0)
            for k, (x, y) in enumerate(STATIONS)]
    return pd.DataFrame(rows, columns=["t_from_s", "t_to_s", "x_m", "y_m", "z_m"])


def _assert_recovered(fits: dict) -> None:
    # Standard errors of the regression from its residuals, n ~ 140 ranges per anchor over
    # distances spread by metres; a 4.5-se miss has probability 7e-6 per parameter. The
    # residual spread must match the ADS range noise: to first order tof = (2 resp_rx -
    # poll_tx - 2 resp_tx + poll_rx + final_rx - final_tx) / 4, and only the three RX stamps
    # are noisy (TX times are exact), variance (4 + 1 + 1)/16 sigma_ts^2: 0.612 * 150 ps * c
    # = 2.75 cm (tick rounding adds 1.2 mm in quadrature).
    for anchor, fit in fits.items():
        x = np.array([np.linalg.norm(np.subtract(s, ROOM[anchor][:2])) for s in STATIONS])
        n_per = fit.n / len(STATIONS)
        sxx = n_per * np.sum((x - x.mean()) ** 2)
        se_scale = fit.residual_std_m / np.sqrt(sxx)
        se_bias = fit.residual_std_m * np.sqrt(1 / fit.n + x.mean() ** 2 / sxx)
        assert abs(fit.scale - SCALE[anchor]) < 4.5 * se_scale, anchor
        assert abs(fit.bias_m - BIAS[anchor]) < 4.5 * se_bias, anchor
        assert fit.residual_std_m == pytest.approx(0.0275, rel=0.15)
        assert fit.slope_fitted


def test_calibration_from_truth_recovers_bias_and_scale() -> None:
    world = _world()
    tables = _tables()
    result = calibrate(as_log(tables, survey_of(world)), survey_of(world))
    assert sorted(result.fits) == ["A1", "A2", "A3"]
    _assert_recovered(result.fits)
    for anchor in ROOM:
        node = result.survey.node(anchor)
        assert (node.range_bias_m, node.range_scale) == (result.fits[anchor].bias_m,
                                                         result.fits[anchor].scale)


def test_calibration_from_stations_matches_calibration_from_truth() -> None:
    world = _world()
    tables = _tables()
    log_ = as_log(tables, survey_of(world))
    log_no_truth = as_log(replace(tables, truth=tables.truth.iloc[:0]), survey_of(world))
    shift = (log_start_ns(log_no_truth) - 1_700_000_000_000_000_000) * 1e-9
    from_stations = calibrate(log_no_truth, survey_of(world), stations=_stations_frame(shift))
    _assert_recovered(from_stations.fits)
    from_truth = calibrate(log_, survey_of(world))
    for a in ROOM:  # the inner windows drop a few ranges; the fits agree within their noise
        assert from_stations.fits[a].bias_m == pytest.approx(from_truth.fits[a].bias_m, abs=0.02)


def test_correction_convention_inverts_the_model() -> None:
    world = _world()
    tables = _tables()
    log_ = as_log(tables, survey_of(world))
    result = calibrate(log_, survey_of(world))
    summary = result.summary
    assert set(summary.columns) == {"anchor", "true_m", "n", "min_m", "q1_m", "median_m",
                                    "q3_m", "max_m"}
    assert (summary["q1_m"] <= summary["median_m"]).all()
    assert (summary["median_m"] <= summary["q3_m"]).all()
    ranges = pd.DataFrame({"t_ns": [0, 1], "tag": ["T1", "T1"], "anchor": ["A1", "A9"],
                           "range_m": [3.0, 3.0], "var_m2": [0.01, 0.01]})
    out = correct_ranges(ranges, result.survey)
    f = result.fits["A1"]
    assert out["range_m"].tolist() == [(3.0 - f.bias_m) / f.scale, 3.0]
    assert out["var_m2"].iloc[0] == pytest.approx(0.01 / f.scale**2)


def test_one_distance_fits_the_bias_only() -> None:
    fit = fit_line(np.full(10, 2.0), np.full(10, 2.1) + np.linspace(-0.01, 0.01, 10), "A1")
    assert not fit.slope_fitted and fit.scale == 1.0 and fit.bias_m == pytest.approx(0.1)


def test_too_few_ranges_and_missing_truth_are_errors() -> None:
    with pytest.raises(CalibrationError, match="anchor A1: 2 ranges with truth"):
        fit_line(np.array([1.0, 2.0]), np.array([1.0, 2.0]), "A1")
    world = _world()
    tables = generate(world, _path(STATION_S), n_rounds=5, seed=1)
    no_truth = replace(tables, truth=tables.truth.iloc[:0])
    with pytest.raises(CalibrationError, match="no truth table; give the stations"):
        calibrate(as_log(no_truth, survey_of(world)), survey_of(world))


def test_stations_file_is_read_and_checked(tmp_path: Path) -> None:
    good = tmp_path / "st.csv"
    good.write_text("t_from_s,t_to_s,x_m,y_m\n0,2,1.0,2.0\n3,4,2.0,1.0,0.5\n")
    st = read_stations(good)
    assert st.to_numpy().tolist() == [[0, 2, 1.0, 2.0, 0.0], [3, 4, 2.0, 1.0, 0.5]]
    pos = positions_from_stations(np.array([1, 2.5, 3.5]) * 1e9, st, 0)
    assert np.isnan(pos[1]).all() and pos[2].tolist() == [2.0, 1.0, 0.5]
    bad = tmp_path / "bad.csv"
    bad.write_text("0,2,1.0\n")
    with pytest.raises(CalibrationError, match="row 2 must be t_from_s,t_to_s,x_m,y_m"):
        read_stations(bad)
    backwards = tmp_path / "back.csv"
    backwards.write_text("2,1,1.0,1.0\n")
    with pytest.raises(CalibrationError, match="t_from_s must be below t_to_s"):
        read_stations(backwards)
    overlap = pd.DataFrame([[0, 2, 0, 0, 0], [1, 3, 1, 1, 0]],
                           columns=["t_from_s", "t_to_s", "x_m", "y_m", "z_m"])
    with pytest.raises(CalibrationError, match="overlap"):
        positions_from_stations(np.array([0]), overlap, 0)
    with pytest.raises(CalibrationError, match="cannot read stations file"):
        read_stations(tmp_path / "none.csv")


def test_uwb_calibrate_writes_the_fitted_survey(tmp_path: Path, capsys) -> None:
    world = _world()
    log_path, site, out = tmp_path / "cal.mcap", tmp_path / "site.toml", tmp_path / "cal.toml"
    write_log(log_path, _tables(station_s=1.0), survey_of(world))
    site.write_text(survey_of(world).to_toml())
    assert main([str(log_path), "--survey", str(site), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "range_bias_m" in text and "median_m" in text and "#" in text
    # The command writes what the library finds on the log as read back from the file.
    expected = calibrate(read_log(log_path), survey_of(world)).fits
    calibrated = load_survey(out)
    for a in ROOM:
        node = calibrated.node(a)
        assert (node.range_bias_m, node.range_scale) == (expected[a].bias_m, expected[a].scale)
        assert node.position_m == ROOM[a]


def test_uwb_calibrate_errors_are_one_line(tmp_path: Path, capsys) -> None:
    assert main([str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o.toml")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
