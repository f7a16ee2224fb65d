"""A streamed replay (chunks read in windows, estimates written by row group) gives the
whole-log replay's estimates, bit for bit, with identified clocks too; what cannot stream
is refused with one line."""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rerun.chunk import RrdReader

from tests.support.stream_logs import faulty_log
from workbench.cli.replay import main as replay_main
from workbench.logformat.reader import read_log
from workbench.model.errors import MethodError
from workbench.replay.run import replay
from workbench.replay.stream import _ParquetOut, replay_stream

SAMPLES = Path(__file__).resolve().parents[3] / "data_samples"


@pytest.mark.parametrize(("name", "method", "window_s"), [
    ("drone-flight", "tdoa-kf", 4.0),  # noise = "auto": identified in a first pass
    ("paper-tdoa-300ms", "tdoa-lps", 7.0),
    ("paper-tdoa-100ms", "tdoa-chan", 30.0),
    ("drone-flight", "tdoa-track", 4.0),  # the track carried across windows
    ("paper-tdoa-500ms", "tdoa-track", 30.0),
])
def test_a_streamed_replay_writes_the_whole_log_estimates(
        tmp_path: Path, name: str, method: str, window_s: float) -> None:
    path = SAMPLES / f"{name}.mcap"
    out = tmp_path / "fixes.parquet"
    got = replay_stream(path, method, estimates=out, window_s=window_s)
    want = replay(read_log(path), method).estimates
    table = pd.read_parquet(out)
    assert list(table.columns) == list(want.columns)
    assert got.fixes == len(want) and got.ok == int((want["status"] == "ok").sum())
    for col in want.columns:
        a, b = table[col].to_numpy(), want[col].to_numpy()
        if col in ("tag", "method", "status"):
            np.testing.assert_array_equal(a.astype(str), b.astype(str))
        else:
            np.testing.assert_array_equal(a, b)
    err = want["err_m"][want["status"] == "ok"].to_numpy()
    err = err[np.isfinite(err)]
    assert got.errors.n == err.size and got.errors.largest == err.max()
    assert got.errors.rmse_m() == pytest.approx(np.sqrt(np.mean(err * err)), rel=1e-12)
    for pct in (50, 95):  # the tally's bins are 0.1 % wide: within 0.05 % and a neighbour
        assert got.errors.cep_m(pct) == pytest.approx(np.percentile(err, pct), rel=1e-3)


@pytest.mark.parametrize("window_s", [1.0, 7.0])
def test_identified_clocks_stream_in_one_pass_across_reboots(tmp_path: Path,
                                                            window_s: float) -> None:
    # noise = "auto" over two sync-node time bases and an anchor's second power-up (a
    # clock column of its own): the windows wait on disk until the log's SYNCs are read
    log = faulty_log(tmp_path, 40.0)
    path = tmp_path / "faulty.mcap"
    got = replay_stream(path, "tdoa-kf", estimates=tmp_path / "f.parquet", window_s=window_s)
    want = replay(log, "tdoa-kf").estimates
    assert got.counts["sync_clock_segments"] == 2 and got.counts["clock_columns"] > 3
    table = pd.read_parquet(tmp_path / "f.parquet")
    pd.testing.assert_frame_equal(table.drop(columns=["tag", "method", "status"]),
                                  want.drop(columns=["tag", "method", "status"]))
    np.testing.assert_array_equal(table["status"].astype(str), want["status"].astype(str))


def test_a_stream_without_room_for_its_windows_says_so(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "gone"))
    with pytest.raises(MethodError, match="set TMPDIR") as err:
        replay_stream(SAMPLES / "drone-flight.mcap", "tdoa-kf", window_s=4.0)
    assert "\n" not in str(err.value)


def test_a_streamed_csv_matches_the_parquet(tmp_path: Path) -> None:
    path = SAMPLES / "paper-tdoa-500ms.mcap"
    replay_stream(path, "tdoa", estimates=tmp_path / "a.parquet", window_s=5.0)
    replay_stream(path, "tdoa", estimates=tmp_path / "a.csv", window_s=5.0)
    a, b = pd.read_parquet(tmp_path / "a.parquet"), pd.read_csv(tmp_path / "a.csv")
    np.testing.assert_allclose(a["x_m"], b["x_m"], rtol=1e-15, atol=0)  # CSV: repr round trip
    assert (a["status"].astype(str).to_numpy() == b["status"].to_numpy()).all()


@pytest.mark.parametrize("method", ["tdoa-meas-track", "tdoa-meas"])
def test_methods_that_need_the_whole_log_are_refused(method: str) -> None:
    with pytest.raises(MethodError, match="cannot stream"):
        replay_stream(SAMPLES / "paper-tdoa-300ms.mcap", method)


def test_the_command_streams_to_a_rerun_file(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    log = SAMPLES / "paper-tdoa-300ms.mcap"
    rrd = tmp_path / "s.rrd"
    assert replay_main([str(log), "--method", "tdoa-kf,tdoa-track", "--stream", "5",
                        "--rrd", str(rrd)]) == 0
    out = capsys.readouterr().out
    assert "streamed" in out and "peak RSS" in out and "RMSE" in out and f"rerun -> {rrd}" in out
    rows: dict[str, int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(rrd)
        for chunk in reader.stream():
            n = chunk.to_record_batch().num_rows
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + n
        # the second method's entities came after the first blueprint: it was sent again
        assert len(reader.blueprints()) >= 2
    for method in ("tdoa-kf", "tdoa-track"):
        est = replay(read_log(log), method).estimates
        # the log's 5 s windows, and what its end hands out
        windows = int(np.ptp(est["t_ns"].to_numpy()) // 5e9) + 3
        for tag, n in est.groupby("tag", observed=True).size().items():
            # one row per fix, and at most one more per window (each batch's first row)
            assert n <= rows[f"/{method}/plan/{tag}/fix"] <= n + windows


def test_the_streamed_summary_is_the_whole_replays(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # every line of the whole-log summary (rejections, update rate, gating, errors, the
    # within and x-y / z lines, the identified clocks), with the stream's own line beside
    log = str(SAMPLES / "drone-flight.mcap")
    for method in ("tdoa-kf", "tdoa-smooth"):
        assert replay_main([log, "--method", method, "--rrd", str(tmp_path / "w.rrd")]) == 0
        whole = [ln for ln in capsys.readouterr().out.splitlines()
                 if not ln.startswith("rerun ->")]
        assert replay_main([log, "--method", method, "--stream", "10"]) == 0
        streamed = capsys.readouterr().out.splitlines()
        assert [ln for ln in streamed if not ln.startswith("streamed")] == whole
        assert any(ln.startswith("within 10 cm") for ln in whole)
        assert any(ln.startswith("A4 #2") for ln in whole)  # the identified clocks too


def test_the_smoothing_clock_streams_as_a_fixed_lag_smoother(tmp_path: Path) -> None:
    path = SAMPLES / "drone-flight.mcap"  # noise = "auto": identified in the first pass
    replay_stream(path, "tdoa-rts", estimates=tmp_path / "r.parquet", window_s=10.0)
    got, want = pd.read_parquet(tmp_path / "r.parquet"), replay(read_log(path), "tdoa-rts")
    np.testing.assert_array_equal(got["status"].astype(str), want.estimates["status"].astype(str))
    d = np.nan_to_num(got[["x_m", "y_m", "z_m"]].to_numpy() -
                      want.estimates[["x_m", "y_m", "z_m"]].to_numpy())
    assert np.abs(d).max() < 1e-6
    _same_truth(got, want.estimates)


def _same_truth(got: pd.DataFrame, want: pd.DataFrame) -> None:
    """The streamed fixes have the whole-log replay's truth: a fixed-lag fix handed out
    long after its frame still finds the truth samples around it."""
    truth = ["truth_x_m", "truth_y_m", "truth_z_m"]
    np.testing.assert_array_equal(got[truth].to_numpy(), want[truth].to_numpy())
    assert want["err_m"].notna().sum() > 0.9 * len(want)


def test_a_stream_on_worker_processes_gives_the_same_estimates(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # each window's solve in chunks of 16 frames on two processes; the identification's
    # fallback warning (A3 hears no SYNC) reaches the log
    path = SAMPLES / "drone-flight.mcap"
    config = {"solver": {"chunk": 16, "workers": 2}}
    with caplog.at_level("WARNING"):
        replay_stream(path, "tdoa-kf", config=config, estimates=tmp_path / "f.parquet",
                      window_s=4.0)
    assert any("A3" in r.getMessage() for r in caplog.records)
    got, want = pd.read_parquet(tmp_path / "f.parquet"), replay(read_log(path), "tdoa-kf")
    pd.testing.assert_frame_equal(got.drop(columns=["tag", "method", "status"]),
                                  want.estimates.drop(columns=["tag", "method", "status"]))
    np.testing.assert_array_equal(got["status"].astype(str), want.estimates["status"].astype(str))


#: Per smoother, the largest coordinate difference measured on the drone flight (10 s
#: windows, the default 5 s lag) and the bound: the RTS 3e-9 m; the two-filter smoother
#: 9.7e-7 m (2 s lag: 5.0e-3 m, 10 s: 1.0e-10 m, about 17x per second of lag), bound 10x
#: it, what about 0.8 s less lag would give. docs/methods.md, "Incremental replay".
SMOOTHERS = [("rts", 1e-5), ("two-filter", 1e-5)]


@pytest.mark.parametrize(("smoother", "bound_m"), SMOOTHERS)
def test_the_track_smoother_streams_as_a_fixed_lag_smoother(
        tmp_path: Path, smoother: str, bound_m: float) -> None:
    path = SAMPLES / "drone-flight.mcap"  # both lags: the clock's 10 s, the track's 5 s
    config = {"track": {"smoother": smoother}}
    replay_stream(path, "tdoa-smooth", config=config, estimates=tmp_path / "s.parquet",
                  window_s=10.0)
    got = pd.read_parquet(tmp_path / "s.parquet")
    want = replay(read_log(path), "tdoa-smooth", config=config)
    np.testing.assert_array_equal(got["t_ns"], want.estimates["t_ns"])
    np.testing.assert_array_equal(got["tag"].astype(str), want.estimates["tag"].astype(str))
    np.testing.assert_array_equal(got["status"].astype(str), want.estimates["status"].astype(str))
    d = np.nan_to_num(got[["x_m", "y_m", "z_m"]].to_numpy() -
                      want.estimates[["x_m", "y_m", "z_m"]].to_numpy())
    assert 0 < np.abs(d).max() < bound_m  # 0 would mean it smoothed the whole track
    _same_truth(got, want.estimates)


def test_estimates_parquet_holds_the_plain_strings_of_each_row_group(tmp_path: Path) -> None:
    def frame(tags: list[str | None], status: list[str]) -> pd.DataFrame:
        n = len(tags)
        return pd.DataFrame({"t_ns": np.arange(n, dtype=np.int64),
                             "tag": pd.Categorical(tags), "method": pd.Categorical(["m"] * n),
                             "x_m": np.linspace(0.0, 1.0, n), "status": pd.Categorical(status)})

    # A missing tag takes the astype(str) path, whatever pandas makes of it there; the
    # other row groups go to Arrow as codes and categories.
    frames = [frame(["T2", "T1", "T2"], ["ok", "ok", "few"]), frame(["T1", None], ["ok", "ok"]),
              frame(["T3"], ["far"])]
    out = _ParquetOut(tmp_path / "e.parquet")
    for f in frames:
        out.write(f)
    out.close()
    want = pd.concat([f.astype(dict.fromkeys(("tag", "method", "status"), str)) for f in frames],
                     ignore_index=True)
    got = pd.read_parquet(tmp_path / "e.parquet")
    assert got["tag"].tolist()[:4] == ["T2", "T1", "T2", "T1"] and got["tag"].iloc[5] == "T3"
    pd.testing.assert_frame_equal(got, want, check_dtype=False, check_exact=True)
