"""replay() and uwb-replay on the simulator's samples and the Crazyflie recording.

The paper-room samples (data_samples/paper-tdoa-*.mcap) configure TCXO clocks
(h0 = 2e-19, h-2 = 2e-20) and 150 ps timestamps; from those the optimal causal clock
estimator's error, and with it the fixes' RMSE, follows (analyses.table2.table.causal_sigma_m:
the steady-state Kalman prediction of one anchor's clock plus its RANGE stamp, through
the TDoA CRB of the room). Over ~1100 fixes the RMSE's standard error is 2 %; the
simulator also has flicker FM, which the filter does not model, so the tolerance is
-10 % / +15 %.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analyses.table2.table import causal_sigma_m, experiment_of
from tests.support.paths import REAL, SAMPLES
from workbench.cli.replay import main
from workbench.clocks.base import ClockParams
from workbench.logformat.reader import Log, read_log
from workbench.model.errors import MethodError
from workbench.pipelines.output import (
    BASE_COLUMNS,
    COV_Z_COLUMNS,
    TAIL_COLUMNS,
    TRUTH_COLUMNS,
)
from workbench.replay.run import (
    EstimatesFormatError,
    replay,
    truth_at,
    write_estimates,
)
from workbench.solvers.crb import crb_tdoa

CRAZYFLIE = REAL / "crazyflie-log05"
FAST = {"solver": {"kind": "gn"}}


def _read(name: str) -> Log:
    path = SAMPLES / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_log(path)


@pytest.fixture(scope="module")
def paper100() -> Log:
    return _read("paper-tdoa-100ms.mcap")


@pytest.fixture(scope="module")
def paper500() -> Log:
    return _read("paper-tdoa-500ms.mcap")


def _rmse(est: pd.DataFrame) -> float:
    ok = est["status"] == "ok"
    return float(np.sqrt(np.mean(est["err_m"][ok] ** 2)))


def _causal_bound(lg: Log) -> float:
    exp = experiment_of(lg.scenario_toml, "sample")
    anchors = lg.survey.positions(lg.survey.anchors)
    p = lg.truth[["x_m", "y_m", "z_m"]].to_numpy().mean(axis=0)
    return float(crb_tdoa(anchors, p, causal_sigma_m(exp, ClockParams()), 2))


def test_estimates_table_has_the_documented_columns_in_2d(paper100: Log) -> None:
    est = replay(paper100, "tdoa-kf").estimates
    assert tuple(est.columns) == BASE_COLUMNS + TAIL_COLUMNS + TRUTH_COLUMNS
    assert est["z_m"].isna().all()
    assert set(est["status"].astype(str)) <= {"ok", "too_few_anchors", "clock_not_ready"}
    assert (est["method"] == "tdoa-kf").all() and (est["tag"] == "T1").all()
    assert est["t_ns"].is_monotonic_increasing
    ok = est["status"] == "ok"
    assert (est.loc[ok, "n_anchors"] == 3).all()


def test_estimates_table_has_z_covariances_in_3d() -> None:
    lg = _read("drone-flight.mcap")
    est = replay(lg, "tdoa-kf").estimates
    assert tuple(est.columns) == BASE_COLUMNS + COV_Z_COLUMNS + TAIL_COLUMNS + TRUTH_COLUMNS
    ok = est["status"] == "ok"
    assert ok.mean() > 0.85 and est.loc[ok, "z_m"].notna().all()
    assert (est.loc[ok, "cov_zz_m2"] > 0).all()
    assert set(est["tag"].astype(str)) == {"T1", "T2"}


def test_truth_is_interpolated_at_each_fix_per_tag() -> None:
    truth = pd.DataFrame(
        {
            "t_ns": [0, 10, 0, 10],
            "tag": ["T1", "T1", "T2", "T2"],
            "x_m": [0.0, 1.0, 5.0, 5.0],
            "y_m": [0.0, 2.0, 0.0, 0.0],
            "z_m": [0.0, 0.0, 0.0, 3.0],
        }
    )
    tags = np.array(["T1", "T2", "T1", "T3"])  # T3 has no truth
    p = truth_at(truth, np.array([5, 5, 20, 5]), tags)
    np.testing.assert_allclose(p[:2], [[0.5, 1.0, 0.0], [5.0, 0.0, 1.5]])
    assert np.isnan(p[2:]).all()  # no extrapolation past the truth, nothing for T3
    # the estimates table's categorical tag column gives the same positions
    same = truth_at(truth.iloc[::-1], np.array([5, 5, 20, 5]), pd.Categorical(tags))
    np.testing.assert_array_equal(same, p)


def test_kalman_fixes_reach_the_causal_bound_at_100_and_500_ms(
    paper100: Log, paper500: Log
) -> None:
    for lg in (paper100, paper500):
        ratio = _rmse(replay(lg, "tdoa-kf").estimates) / _causal_bound(lg)
        assert 0.9 < ratio < 1.15


def test_rts_at_500_ms_is_within_10_percent_of_itself_at_100_ms(
    paper100: Log, paper500: Log
) -> None:
    # the smoother uses the SYNC 1 ms after each RANGE: the SYNC interval hardly matters
    r100 = _rmse(replay(paper100, "tdoa-rts", config=FAST).estimates)
    r500 = _rmse(replay(paper500, "tdoa-rts", config=FAST).estimates)
    assert r500 < 1.10 * r100


def test_kalman_beats_two_sync_on_every_sample(paper100: Log, paper500: Log) -> None:
    for lg in (paper100, paper500):
        kf = _rmse(replay(lg, "tdoa-kf").estimates)
        two = _rmse(replay(lg, "tdoa", config=FAST).estimates)
        assert kf < 0.85 * two


def test_result_carries_clock_traces_and_measurements_for_plotting(paper100: Log) -> None:
    r = replay(paper100, "tdoa-kf")
    assert {
        "t_ns",
        "anchor",
        "skew_ppm",
        "offset_resid_ns",
        "sigma_offset_ns",
        "innovation_ns",
    } <= set(r.clock_traces.columns)
    assert set(r.clock_traces["anchor"].astype(str)) == {"A1", "A2", "A3"}
    m = r.measurements
    assert {"fix", "anchor_a", "anchor_b", "ddiff_m", "gated", "t_ns"} <= set(m.columns)
    assert m["fix"].max() < len(r.estimates)
    assert r.timings_s.keys() >= {"epochs", "clock", "solve"}


def test_progress_reports_the_solve_stage(paper100: Log) -> None:
    seen: list[tuple[str, int, int]] = []
    replay(paper100, "tdoa-kf", progress=lambda s, d, t: seen.append((s, d, t)))
    assert seen and seen[-1][0] == "solve" and seen[-1][1] == seen[-1][2]


def test_a_radio_method_on_a_twr_log_is_refused() -> None:
    lg = _read("paper-twr-calibration.mcap")
    with pytest.raises(MethodError, match="tdoa-kf: the log has no RX RANGE events"):
        replay(lg, "tdoa-kf")


def test_a_log_without_a_survey_needs_one_given(paper100: Log) -> None:
    class NoSurvey:
        rx, tx, tdoa, truth, survey = paper100.rx, paper100.tx, paper100.tdoa, paper100.truth, None

    with pytest.raises(MethodError, match="no survey attached"):
        replay(NoSurvey(), "tdoa-kf")
    assert len(replay(NoSurvey(), "tdoa-kf", survey=paper100.survey).estimates)


def test_crazyflie_wrap_outliers_are_rejected_and_the_tag_is_at_the_origin() -> None:
    from workbench.importers.crazyflie import read_crazyflie

    cf = read_crazyflie(CRAZYFLIE / "log05", CRAZYFLIE / "anchor_positions.yaml")
    r = replay(cf, "tdoa-meas")
    est = r.estimates
    ok = est["status"] == "ok"
    final = est.loc[ok, ["x_m", "y_m", "z_m"]].to_numpy()[-1]
    assert np.linalg.norm(final) < 0.4
    # gross outliers: samples more than 1 m from the truth's difference (the tag is static at 0)
    pos = {a: np.array(cf.survey.node(a).position_m) for a in cf.survey.anchors}
    true = np.array(
        [
            np.linalg.norm(pos[b]) - np.linalg.norm(pos[a])
            for a, b in zip(cf.tdoa["anchor_a"], cf.tdoa["anchor_b"])
        ]
    )
    gross = int((np.abs(cf.tdoa["ddiff_m"].to_numpy() - true) > 1.0).sum())
    rejected = r.counts["samples_gated_physical"] + r.counts["samples_gated_residual"]
    assert gross > 20 and rejected >= gross


def test_write_estimates_parquet_csv_and_a_bad_suffix(tmp_path: Path, paper100: Log) -> None:
    est = replay(paper100, "tdoa-kf").estimates
    back = pd.read_parquet(write_estimates(est, tmp_path / "e.parquet"))
    pd.testing.assert_frame_equal(back, est, check_categorical=False)
    csv = pd.read_csv(write_estimates(est, tmp_path / "e.csv"))
    assert list(csv.columns) == list(est.columns)
    with pytest.raises(EstimatesFormatError, match=r"must end in \.parquet or \.csv"):
        write_estimates(est, tmp_path / "e.xlsx")


# ------------------------------------------------------------------------- the command line


def test_cli_lists_one_line_per_method(capsys: pytest.CaptureFixture[str]) -> None:
    from workbench.pipelines.registry import METHODS

    assert main(["--list-methods"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == list(METHODS)


def test_cli_prints_a_summary_and_writes_estimates(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = SAMPLES / "paper-tdoa-100ms.mcap"
    out = tmp_path / "est.csv"
    assert main([str(log), "--method", "tdoa-kf", "--estimates", str(out)]) == 0
    text = capsys.readouterr().out
    for key in ("fixes", "update rate", "RMSE", "CEP50", "CEP95", "within 10 cm", "within 20 cm"):
        assert key in text
    est = pd.read_csv(out)
    assert len(est) > 1000
    found = re.search(r"update rate +([0-9.]+) Hz per tag", text)
    assert found is not None
    rate = float(found.group(1))
    span_s = (est["t_ns"].max() - est["t_ns"].min()) * 1e-9
    assert rate == pytest.approx((est["status"] == "ok").sum() / span_s, abs=0.05)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--method", "tdoa-nope"], "error: unknown method 'tdoa-nope'"),
        (["--method", "tdoa-kf", "--config", "{bad}"], "error: .*unknown key clock.h00"),
        (["--method", "tdoa-meas"], "error: tdoa-meas: the log has no tdoa rows"),
        (["--method", "tdoa-kf", "--estimates", "out.xlsx"], r"error: .*\.parquet or \.csv"),
        (["--method", "tdoa-kf", "--tag", "T7"], "error: tdoa-kf: tag 'T7' sent no RANGE"),
    ],
)
def test_cli_errors_are_one_line_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], match: str
) -> None:
    log = SAMPLES / "paper-tdoa-100ms.mcap"
    bad = tmp_path / "bad.toml"
    bad.write_text("[clock]\nh00 = 1\n")
    args = [str(bad) if a == "{bad}" else str(tmp_path / a) if a == "out.xlsx" else a for a in args]
    assert main([str(log), *args]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert re.match(match, err), err


def test_cli_missing_log_and_missing_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([str(tmp_path / "none.mcap"), "--method", "tdoa"]) == 1
    assert capsys.readouterr().err.startswith("error: ")
    assert main([]) == 1
    assert "give a LOG and --method" in capsys.readouterr().err


def test_summary_splits_a_3d_error_into_horizontal_and_vertical() -> None:
    from workbench.cli.replay import summary_text

    result = replay(_read("drone-flight.mcap"), "tdoa-kf")
    text = summary_text(result)
    value = {k: float(re.search(rf"{k}\s+([0-9.]+) m", text).group(1))  # type: ignore[union-attr]
             for k in ("RMSE", "RMSE x-y", "RMSE z")}
    # err_m is the 3-D error, so the mean squares add up (to the 3 decimals printed)
    assert value["RMSE"] ** 2 == pytest.approx(value["RMSE x-y"] ** 2 + value["RMSE z"] ** 2,
                                               abs=2e-3)
    assert "RMSE x-y" not in summary_text(replay(_read("paper-tdoa-100ms.mcap"), "tdoa-kf"))
