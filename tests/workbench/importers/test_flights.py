"""Crazyflie flights from a uSD log and from a UTIL CSV: tables, truth, lever arm, equivalence."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support import crazyflie_synth as cs
from workbench.cli.importing import main as import_main
from workbench.cli.log import main as log_main
from workbench.importers.crazyflie import read_crazyflie
from workbench.importers.flight import T0_NS, rotate
from workbench.importers.usdlog import parse_usd_log
from workbench.importers.util import read_util
from workbench.logformat.reader import read_log
from workbench.logformat.schema import TABLES
from workbench.model.errors import ImportFormatError
from workbench.replay.run import replay

LEVER = ",".join(repr(v) for v in cs.LEVER_ARM_M)


def _write(tmp_path: Path, streams: dict[str, cs.EventStream], name: str = "flight") -> Path:
    path = tmp_path / name
    path.write_bytes(cs.usd_bytes(streams))
    return path


@pytest.fixture(scope="module")
def streams() -> dict[str, cs.EventStream]:
    return cs.make_flight(1, duration_s=3.0)


@pytest.fixture()
def files(tmp_path: Path, streams: dict[str, cs.EventStream]) -> dict[str, Path]:
    survey = tmp_path / "anchor_const1_survey.txt"
    survey.write_text(cs.util_survey_text())
    csv = tmp_path / "flight.csv"
    csv.write_bytes(cs.util_csv({k: v for k, v in streams.items()
                                 if k not in ("estYawError", "estDistance")}))
    return {"usd": _write(tmp_path, streams), "csv": csv, "survey": survey}


def _start_us(streams: dict[str, cs.EventStream]) -> int:
    return min(int(s.timestamp_us.min()) for s in streams.values())


def test_every_event_type_becomes_its_table(files: dict[str, Path],
                                             streams: dict[str, cs.EventStream]) -> None:
    cf = read_crazyflie(files["usd"], files["survey"])
    stored, start = cs.as_stored(streams), _start_us(streams)
    tdoa = stored["estTDOA"]
    np.testing.assert_array_equal(cf.tdoa["t_ns"], T0_NS + (tdoa.timestamp_us - start) * 1000)
    assert list(cf.tdoa["anchor_a"]) == [f"A{i}" for i in tdoa.values["idA"].astype(int)]
    assert list(cf.tdoa["anchor_b"]) == [f"A{i}" for i in tdoa.values["idB"].astype(int)]
    np.testing.assert_array_equal(cf.tdoa["ddiff_m"], tdoa.values["distanceDiff"])
    assert cf.truth_source == "estPose"  # auto: no lhPosition, so the motion-capture pose
    pose = stored["estPose"]
    np.testing.assert_array_equal(cf.truth[["x_m", "y_m", "z_m"]].to_numpy(),
                                  np.stack([pose.values[f"locSrv.{a}"] for a in "xyz"], 1))
    assert cf.truth["t_ns"].iloc[0] == T0_NS  # the pose is the log's first event
    np.testing.assert_array_equal(cf.ranges["range_m"], stored["estDistance"].values["distance"])
    assert set(cf.sensors) == {"accel", "gyro", "tof", "flow", "baro"}
    np.testing.assert_array_equal(cf.sensors["accel"]["az_g"], stored["estAcceleration"]
                                  .values["acc.z"])
    np.testing.assert_array_equal(cf.sensors["tof"]["range_m"],
                                  stored["estTOF"].values["range.zrange"] / 1000)  # mm -> m
    np.testing.assert_array_equal(cf.sensors["flow"]["dy_px"],
                                  stored["estFlow"].values["motion.deltaY"])
    assert cf.usd.count("estYawError") > 0  # decoded, but no table takes it


def test_tdoa3_pairs_import_like_tdoa2(tmp_path: Path) -> None:
    streams = cs.make_flight(2, duration_s=1.0, mode="tdoa3", extra=False)
    (tmp_path / "a.yaml").write_text(cs.anchors_yaml())
    cf = read_crazyflie(_write(tmp_path, streams), tmp_path / "a.yaml")
    pairs = set(zip(cf.tdoa["anchor_a"], cf.tdoa["anchor_b"]))
    assert len(pairs) > 8  # random pairs, not only the eight TDoA2 neighbours
    np.testing.assert_array_equal(cf.tdoa["ddiff_m"],
                                  cs.as_stored(streams)["estTDOA"].values["distanceDiff"])


def test_the_usd_log_and_the_csv_of_a_flight_give_the_same_tables(
    files: dict[str, Path], tmp_path: Path
) -> None:
    a, b = tmp_path / "usd.mcap", tmp_path / "csv.mcap"
    lever = f"--lever-arm={LEVER}"
    assert import_main(["crazyflie", str(files["usd"]), str(files["survey"]), "--out", str(a),
                        lever]) == 0
    assert import_main(["util", str(files["csv"]), str(files["survey"]), "--out", str(b),
                        lever]) == 0
    usd, csv = read_log(a), read_log(b)
    assert len(usd.tdoa) > 1000 and len(usd.accel) > 2000
    for table in TABLES:
        if table in ("ranges", "truth"):
            continue  # the CSV has no estDistance; the truth is compared below
        pd.testing.assert_frame_equal(usd.table(table), csv.table(table), check_exact=True)
    pd.testing.assert_frame_equal(usd.truth.drop(columns=["x_m", "y_m", "z_m"]),
                                  csv.truth.drop(columns=["x_m", "y_m", "z_m"]))
    cols = ["x_m", "y_m", "z_m"]
    assert np.max(np.abs(usd.truth[cols].to_numpy() - csv.truth[cols].to_numpy())) < 1e-3
    assert usd.survey is not None and csv.survey is not None
    assert usd.survey.anchors == csv.survey.anchors == [f"A{i}" for i in range(8)]


def test_the_lever_arm_puts_the_truth_on_the_antenna(files: dict[str, Path],
                                                      streams: dict[str, cs.EventStream]) -> None:
    flight = read_util(files["csv"], files["survey"], lever_arm_m=cs.LEVER_ARM_M)
    t_s = (flight.truth["t_ns"].to_numpy() - T0_NS) / 1e9
    t_s += (_start_us(streams) - cs.BOOT_US) / 1e6  # the synthetic clock counts from boot
    # float32 storage of the pose: a few micrometres
    want = cs.antenna_m(t_s)
    np.testing.assert_allclose(flight.truth[["x_m", "y_m", "z_m"]].to_numpy(), want, atol=1e-5)
    body = read_util(files["csv"], files["survey"]).truth[["x_m", "y_m", "z_m"]].to_numpy()
    moved = np.linalg.norm(want - body, axis=1)
    np.testing.assert_allclose(moved, np.linalg.norm(cs.LEVER_ARM_M), atol=1e-5)


def test_rotate_turns_a_body_vector_by_a_known_quaternion() -> None:
    half = np.sqrt(0.5)
    q = np.array([[0.0, 0.0, half, half],    # 90 degrees about z
                  [half, 0.0, 0.0, half],    # 90 degrees about x
                  [0.0, 0.0, 0.0, 1.0]])     # identity
    got = rotate(q, np.array([1.0, 0.0, 0.5]))
    np.testing.assert_allclose(got, [[0.0, 1.0, 0.5], [1.0, -0.5, 0.0], [1.0, 0.0, 0.5]],
                               atol=1e-12)


def _with(streams: dict[str, cs.EventStream], **more: cs.EventStream) -> dict[str, cs.EventStream]:
    out = {k: v for k, v in streams.items() if k != "estPose"}
    out.update(more)
    return out


def _position(streams: dict[str, cs.EventStream], names: list[str]) -> cs.EventStream:
    pose = streams["estPose"]
    values = {n: pose.values[f"locSrv.{n.rsplit('.', 1)[-1]}"] for n in names}
    return cs.EventStream([n + "(f)" for n in names], pose.timestamp_us, values)


def test_truth_choices(files: dict[str, Path], streams: dict[str, cs.EventStream],
                       tmp_path: Path) -> None:
    lh = _position(streams, ["x", "y", "z"])
    both = _write(tmp_path, {**streams, "lhPosition": lh}, "both")
    assert read_crazyflie(both, files["survey"]).truth_source == "lhPosition"  # auto: first
    assert read_crazyflie(both, files["survey"], truth="mocap").truth_source == "estPose"
    only_position = _write(tmp_path, _with(streams, estPosition=_position(
        streams, ["locSrv.x", "locSrv.y", "locSrv.z"])), "position")
    assert read_crazyflie(only_position, files["survey"],
                          truth="mocap").truth_source == "estPosition"
    with pytest.raises(ImportFormatError, match=r"no lhPosition\(x, y, z\) events to import"):
        read_crazyflie(files["usd"], files["survey"], truth="lighthouse")
    with pytest.warns(UserWarning, match="--truth none: no truth table"):
        cf = read_crazyflie(files["usd"], files["survey"], truth="none")
    assert cf.truth.empty and cf.truth_source is None
    no_truth = _write(tmp_path, _with(streams), "none")
    with pytest.warns(UserWarning, match="no lhPosition.*estPose.*estPosition.*no truth table"):
        assert read_crazyflie(no_truth, files["survey"]).truth.empty


@pytest.mark.parametrize(("truth", "match"), [
    ("lighthouse", "the lhPosition truth has no quaternion"),
    ("mocap", "the estPosition truth has no quaternion"),
    ("none", "--lever-arm needs a truth pose with a quaternion, and no truth is imported"),
])
def test_a_lever_arm_without_a_quaternion_is_an_error(
    truth: str, match: str, files: dict[str, Path], streams: dict[str, cs.EventStream],
    tmp_path: Path
) -> None:
    xyz = _position(streams, ["locSrv.x", "locSrv.y", "locSrv.z"])
    path = _write(tmp_path, _with(streams, estPosition=xyz, lhPosition=_position(
        streams, ["x", "y", "z"])))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ImportFormatError, match=match):
            read_crazyflie(path, files["survey"], truth=truth, lever_arm_m=cs.LEVER_ARM_M)


def test_variables_are_found_with_or_without_their_group(
    files: dict[str, Path], streams: dict[str, cs.EventStream], tmp_path: Path
) -> None:
    pose = streams["estPose"]
    short = cs.EventStream([v.replace("locSrv.", "") for v in pose.variables], pose.timestamp_us,
                           {k.replace("locSrv.", ""): v for k, v in pose.values.items()})
    want = read_crazyflie(files["usd"], files["survey"], lever_arm_m=cs.LEVER_ARM_M).truth
    got = read_crazyflie(_write(tmp_path, _with(streams, estPose=short), "short"),
                         files["survey"], lever_arm_m=cs.LEVER_ARM_M).truth
    pd.testing.assert_frame_equal(got, want)
    # The estimator's own estimate beside the mocap pose: locSrv is the truth, by name.
    extra = cs.EventStream(pose.variables + ["stateEstimate.x(f)"], pose.timestamp_us,
                           {**pose.values, "stateEstimate.x": pose.values["locSrv.x"] + 1.0})
    got = read_crazyflie(_write(tmp_path, _with(streams, estPose=extra), "extra"),
                         files["survey"], lever_arm_m=cs.LEVER_ARM_M).truth
    pd.testing.assert_frame_equal(got, want)
    two = cs.EventStream(["ext.x(f)", "stateEstimate.x(f)", "locSrv.y(f)", "locSrv.z(f)"],
                         pose.timestamp_us, {"ext.x": pose.values["locSrv.x"],
                                             "stateEstimate.x": pose.values["locSrv.x"],
                                             "locSrv.y": pose.values["locSrv.y"],
                                             "locSrv.z": pose.values["locSrv.z"]})
    with pytest.raises(ImportFormatError, match=r"estPose has several x variables "
                                                r"\(ext.x, stateEstimate.x\)"):
        read_crazyflie(_write(tmp_path, _with(streams, estPose=two), "two"), files["survey"])


def test_an_anchor_id_the_survey_lacks_is_an_error(files: dict[str, Path],
                                                   streams: dict[str, cs.EventStream],
                                                   tmp_path: Path) -> None:
    tdoa = streams["estTDOA"]
    ids = tdoa.values["idB"].copy()
    ids[17] = 9
    bad = cs.EventStream(tdoa.variables, tdoa.timestamp_us, {**tdoa.values, "idB": ids})
    path = _write(tmp_path, {**streams, "estTDOA": bad}, "bad")
    with pytest.raises(ImportFormatError, match=r"bad: a TDoA sample names anchor id\(s\) \[9\] "
                                                r"that the survey lacks"):
        read_crazyflie(path, files["survey"])


def test_a_truncated_log_imports_up_to_the_cut(files: dict[str, Path], tmp_path: Path) -> None:
    data = files["usd"].read_bytes()
    cut = tmp_path / "cut"
    cut.write_bytes(data[: len(data) * 2 // 3])
    full = read_crazyflie(files["usd"], files["survey"])
    with pytest.warns(UserWarning, match="cut: truncated"):
        part = read_crazyflie(cut, files["survey"])
    assert 0.5 * len(full.tdoa) < len(part.tdoa) < 0.8 * len(full.tdoa)
    pd.testing.assert_frame_equal(part.tdoa, full.tdoa.iloc[: len(part.tdoa)])
    pd.testing.assert_frame_equal(part.truth, full.truth.iloc[: len(part.truth)])


def test_a_log_without_estTDOA_is_refused(files: dict[str, Path],
                                          streams: dict[str, cs.EventStream],
                                          tmp_path: Path) -> None:
    path = _write(tmp_path, {k: v for k, v in streams.items() if k != "estTDOA"})
    with pytest.raises(ImportFormatError, match=r"no estTDOA\(idA, idB, distanceDiff\) events"):
        read_crazyflie(path, files["survey"])


@pytest.mark.parametrize(("args", "match"), [
    (["--lever-arm", "1,2"], "--lever-arm must be three numbers"),
    (["--tag", "no spaces"], "--tag must be 1-8 letters"),
    (["--truth", "lighthouse"], r"no lhPosition\(x, y, z\) events"),
])
def test_the_command_line_prints_one_line_errors(
    args: list[str], match: str, files: dict[str, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "o.mcap"
    assert import_main(["crazyflie", str(files["usd"]), str(files["survey"]), "--out",
                        str(out), *args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert re.search(match, err[0])


def test_a_negative_lever_arm_may_follow_the_option_as_its_own_word(
    files: dict[str, Path], tmp_path: Path
) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for out, lever in ((a, ["--lever-arm", LEVER]), (b, [f"--lever-arm={LEVER}"])):
        assert LEVER.startswith("-")
        assert import_main(["util", str(files["csv"]), str(files["survey"]), "--out", str(out),
                            *lever]) == 0
    pd.testing.assert_frame_equal(read_log(a).truth, read_log(b).truth)


def test_the_command_line_names_a_missing_file(files: dict[str, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert import_main(["util", str(tmp_path / "nope.csv"), str(files["survey"]), "--out",
                        str(tmp_path / "o.mcap")]) == 1
    assert capsys.readouterr().err == f"error: {tmp_path / 'nope.csv'} does not exist\n"


def test_the_imported_log_lists_its_sensors(files: dict[str, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o.mcap"
    assert import_main(["crazyflie", str(files["usd"]), str(files["survey"]), "--out",
                        str(out), "--tag", "cf7"]) == 0
    said = capsys.readouterr().out
    assert "TDoA measurements" in said and "truth rows (estPose)" in said
    assert "sensors: accel 3000, gyro 3000, tof 120, flow 300, baro 150" in said
    assert log_main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "truth      300 rows, tags cf7" in info
    assert "sensors    accel 3000 (" in info and "baro 150 (" in info
    # the nodes come from the measurements: the anchors the TDoA samples name, the tag
    count, *rows = info.split("nodes      ")[1].split("\nrows")[0].splitlines()
    roles = dict(row.split(None, 1) for row in rows)
    tdoa = read_log(out).tdoa
    anchors = {*tdoa["anchor_a"].astype(str), *tdoa["anchor_b"].astype(str)}
    assert int(count) == len(roles) == len(anchors) + 1
    assert roles == {"cf7": "tag (measurements)", **dict.fromkeys(anchors, "anchor (survey)")}


def test_tdoa_meas_replays_an_imported_flight_to_its_noise(tmp_path: Path) -> None:
    # 20 s at 400 Hz, TDoA2, 5 cm noise. Each 100 ms window's fix has the covariance the
    # solver reports, computed with the importer's 0.15 m; scaled to the true 5 cm it is
    # the fix's noise. On top, a fix lags the antenna, which moves during the window: the
    # fix is a least-squares average of the window (centre 50 ms before its time stamp).
    sigma = 0.05
    streams = cs.make_flight(7, duration_s=20.0, sigma_m=sigma, extra=False)
    usd = _write(tmp_path, streams)
    (tmp_path / "s.txt").write_text(cs.util_survey_text())
    out = tmp_path / "f.mcap"
    assert import_main(["crazyflie", str(usd), str(tmp_path / "s.txt"), "--out", str(out),
                        f"--lever-arm={LEVER}"]) == 0
    est = replay(read_log(out), "tdoa-meas").estimates
    ok = est[est["status"] == "ok"].iloc[:-1]  # the last window is partial
    assert len(ok) >= 195
    noise = (ok["cov_xx_m2"] + ok["cov_yy_m2"] + ok["cov_zz_m2"]) * (sigma / 0.15) ** 2
    t_s = (ok["t_ns"].to_numpy() - T0_NS) / 1e9 + (_start_us(streams) - cs.BOOT_US) / 1e6
    lag = np.linalg.norm(cs.antenna_m(t_s) - cs.antenna_m(t_s - 0.05), axis=1)
    expected = np.sqrt(np.mean(noise + lag**2))
    rmse = np.sqrt(np.mean(ok["err_m"] ** 2))
    # 200 fixes: the RMSE's standard error is about 5 %; allow three of them.
    assert 0.85 * expected < rmse < 1.15 * expected, (rmse, expected)
    assert rmse < 0.1


def test_parse_usd_log_of_the_synthetic_flight_is_exact(streams: dict[str, cs.EventStream]) -> None:
    usd = parse_usd_log(cs.usd_bytes(streams))
    for name, s in cs.as_stored(streams).items():
        np.testing.assert_array_equal(usd.events[name]["timestamp_us"], s.timestamp_us)
        for var, values in s.values.items():
            np.testing.assert_array_equal(usd.events[name][var], values)
    assert usd.truncated is None and usd.start_us == _start_us(streams)


@pytest.mark.parametrize("blank", [b"\x00", b"\xff"])
def test_a_cut_log_followed_by_blank_bytes_reads_with_a_warning(
    blank: bytes, files: dict[str, Path], tmp_path: Path
) -> None:
    data = files["usd"].read_bytes()
    keep = cs.usd_layout(cs.make_flight(1, duration_s=3.0))[2][1000]  # after event 1000
    path = tmp_path / "blank"
    path.write_bytes(data[:keep] + blank * 4096)
    with pytest.warns(UserWarning, match="4096 bytes of 0x.. padding after the last event"):
        usd = parse_usd_log(path.read_bytes())
    assert sum(usd.count(t.name) for t in usd.types) == 1001
