"""Accuracy tables over a corpus: aggregation against numpy, replays, failures, outputs and
pictures."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analyses.compare.report import write_report
from analyses.compare.run import (
    POOLED,
    CompareError,
    LogResult,
    MethodRun,
    Window,
    assemble,
    build_runs,
    compare,
    evaluate_log,
    metrics_table,
    track_distances_m,
    track_table,
    window_log,
)
from analyses.metrics.accuracy import summarize
from tests.support.paths import SAMPLES
from workbench.cli.compare import main, tables_text
from workbench.logformat.reader import read_log
from workbench.model.errors import MethodError
from workbench.replay.run import replay

SAMPLES = SAMPLES
PAPER = SAMPLES / "paper-tdoa-100ms.mcap"
DRONE = SAMPLES / "drone-flight.mcap"
FAST = ["tdoa-kf", "tdoa-chan"]  # batched / closed-form solvers: a 20 s window in < 1 s


def _fixes(err: np.ndarray, ok: np.ndarray, tags: list[str], dt_ms: float = 100.0,
           resid: np.ndarray | None = None) -> pd.DataFrame:
    n = len(err)
    t_ns = (1_700_000_000_000_000_000 + np.arange(n) * dt_ms * 1e6).astype(np.int64)
    xy = np.arange(n, dtype=float)
    return pd.DataFrame({
        "t_ns": t_ns, "tag": np.resize(np.array(tags), n), "seq": np.arange(n, dtype=np.int64),
        "ok": ok, "x_m": xy, "y_m": xy, "z_m": np.full(n, np.nan),
        "err_m": np.where(ok, err, np.nan),
        "residual_rms_m": np.where(ok, np.arange(n) * 0.01 if resid is None else resid, np.nan),
        "truth_x_m": xy, "truth_y_m": xy,
    })


def _log(name: str, *runs: MethodRun) -> LogResult:
    return LogResult(name, name, "", 2, (), runs, ())


def test_aggregation_matches_numpy_on_known_arrays() -> None:
    e1 = np.array([0.05, 0.12, 0.30, 0.08, 0.02, 0.19, 0.50, 0.11, 0.09, 0.21])
    ok1 = np.array([1, 1, 0, 1, 1, 1, 1, 0, 1, 1], dtype=bool)
    e2 = np.array([0.25, 0.01, 0.15, 0.07, 0.40, 0.18])
    ok2 = np.array([1, 1, 1, 0, 1, 1], dtype=bool)
    ok3 = np.array([1, 0, 1, 1], dtype=bool)
    r1 = MethodRun("A", "tdoa", "", 0.4, _fixes(e1, ok1, ["T1"]))
    r2 = MethodRun("A", "tdoa", "", 0.3, _fixes(e2, ok2, ["T1", "T2"], dt_ms=50.0))
    r3 = MethodRun("A", "tdoa", "", 0.1, _fixes(np.full(4, np.nan), ok3, ["T1"]))  # no truth
    table = metrics_table([_log("one", r1), _log("two", r2), _log("three", r3)], ["A"])

    row = table[table["log"] == "one"].iloc[0]
    got = e1[ok1]
    assert row["frames"] == 10 and row["fixes"] == 8
    assert row["availability_pct"] == pytest.approx(80.0)
    assert row["update_rate_hz"] == pytest.approx(8 / 0.9)  # 8 fixes over 9 x 100 ms, one tag
    assert row["time_per_fix_ms"] == pytest.approx(400.0 / 8)
    assert row["rmse_m"] == pytest.approx(np.sqrt(np.mean(got**2)))
    assert row["mean_m"] == pytest.approx(got.mean())
    assert row["cep50_m"] == pytest.approx(np.median(got))
    assert row["cep95_m"] == pytest.approx(np.percentile(got, 95))
    assert row["max_m"] == pytest.approx(got.max())
    assert row["within_10cm_pct"] == pytest.approx(100 * np.sum(got <= 0.10) / 10)
    assert row["within_20cm_pct"] == pytest.approx(100 * np.sum(got <= 0.20) / 10)
    assert row["residual_median_m"] == pytest.approx(np.median((np.arange(10) * 0.01)[ok1]))

    assert table[table["log"] == "three"].iloc[0][["rmse_m", "cep95_m"]].isna().all()
    pooled = table[table["log"] == POOLED].iloc[0]
    both = np.concatenate([e1[ok1], e2[ok2]])
    assert pooled["frames"] == 20 and pooled["fixes"] == 8 + 5 + 3
    assert pooled["availability_pct"] == pytest.approx(100 * 16 / 20)
    # per-tag time: 0.9 s x 1 tag, 0.25 s x 2 tags, 0.3 s x 1 tag
    assert pooled["update_rate_hz"] == pytest.approx(16 / (0.9 + 0.5 + 0.3))
    assert pooled["time_per_fix_ms"] == pytest.approx(800.0 / 16)
    assert pooled["rmse_m"] == pytest.approx(np.sqrt(np.mean(both**2)))  # logs with truth only
    assert pooled["cep95_m"] == pytest.approx(np.percentile(both, 95))
    assert pooled["within_10cm_pct"] == pytest.approx(100 * np.sum(both <= 0.10) / 16)


def test_a_track_is_zero_distance_from_itself_and_distances_pair_by_frame() -> None:
    a = _fixes(np.zeros(6), np.ones(6, dtype=bool), ["T1"])
    b = a.copy()
    b["x_m"] = b["x_m"] + 0.3
    b["y_m"] = b["y_m"] - 0.4
    b.loc[2, "ok"] = False
    np.testing.assert_allclose(track_distances_m(a, a, 2), np.zeros(6))
    np.testing.assert_allclose(track_distances_m(a, b, 2), np.full(5, 0.5))
    row = track_table([_log("x", MethodRun("A", "m", "", 1.0, a), MethodRun("B", "m", "", 1.0, b))])
    assert row.iloc[0]["pairs"] == 5 and row.iloc[0]["rms_m"] == pytest.approx(0.5)


def test_runs_are_defaults_then_variants_each_with_a_distinct_label(tmp_path: Path) -> None:
    named = tmp_path / "slow-q.toml"
    named.write_text('name = "slow-q"\nmethod = "tdoa-kf"\n[clock]\nh0 = 2e-21\n')
    anon = tmp_path / "wide.toml"
    anon.write_text("[solver]\nbounds_margin_m = 3.0\n")
    runs = build_runs(["tdoa-kf", "tdoa-chan"], [named, anon])
    assert [r.label for r in runs] == ["tdoa-kf", "tdoa-chan", "tdoa-kf:slow-q",
                                      "tdoa-kf:wide", "tdoa-chan:wide"]
    assert runs[2].config.clock.h0 == 2e-21 and runs[2].source == str(named)
    assert runs[4].config.solver.bounds_margin_m == 3.0


def test_bad_runs_and_windows_are_refused() -> None:
    with pytest.raises(MethodError, match="unknown method 'nope'"):
        build_runs(["nope"])
    with pytest.raises(CompareError, match="nothing to run"):
        build_runs([])
    with pytest.raises(CompareError, match="START:END"):
        Window.parse("10")
    with pytest.raises(CompareError, match="0 <= START < END"):
        Window.parse("20:10")
    with pytest.raises(CompareError, match="given twice"):
        compare([PAPER, PAPER], build_runs(["tdoa-chan"]))
    assert Window.parse("5:") == Window(5.0, math.inf)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory):
    """Two sample logs (20 s each) and a file that is not a log, with two fast methods."""
    garbage = tmp_path_factory.mktemp("logs") / "garbage.mcap"
    garbage.write_bytes(b"this is not an MCAP file\n" * 10)
    return compare([PAPER, garbage, DRONE], build_runs(FAST), window=Window(0.0, 20.0), jobs=1)


def test_the_table_equals_a_direct_replay_of_the_same_window(corpus) -> None:
    lg = read_log(PAPER, tables={"rx", "tx", "boot", "truth"})
    t0 = int(lg.rx["t_ns"].min())
    cut = {name: t[(t["t_ns"] >= t0) & (t["t_ns"] < t0 + 20_000_000_000)]
           for name, t in (("rx", lg.rx), ("tx", lg.tx), ("boot", lg.boot), ("truth", lg.truth))}
    est = replay(dataclasses.replace(lg, **cut), "tdoa-kf").estimates
    ok = (est["status"] == "ok").to_numpy()
    want = summarize(np.where(ok, est["err_m"].to_numpy(), np.nan))
    row = corpus.table.set_index(["log", "method"]).loc[(PAPER.name, "tdoa-kf")]
    assert row["frames"] == len(est) and row["fixes"] == ok.sum()
    assert row["availability_pct"] == pytest.approx(100 * ok.mean())
    for col, value in (("rmse_m", want.rmse_m), ("cep50_m", want.cep50_m),
                       ("cep95_m", want.cep95_m), ("within_20cm_pct", want.pct_within_20cm)):
        assert row[col] == pytest.approx(value)
    # the paper room's tag reports RANGE every 100 ms: about 10 fixes/s at this availability
    assert row["update_rate_hz"] == pytest.approx(10 * ok.mean(), rel=0.05)


def test_a_corrupt_log_in_the_corpus_is_reported_and_skipped(corpus) -> None:
    assert [r.name for r in corpus.results] == [PAPER.name, "garbage.mcap", DRONE.name]
    (failure,) = corpus.failures
    assert failure.log == "garbage.mcap" and failure.label == ""
    assert "not an MCAP file" in failure.error
    logs = set(corpus.table["log"])
    assert logs == {PAPER.name, DRONE.name, POOLED}
    assert len(corpus.table) == 3 * len(FAST)


def test_a_log_without_truth_compares_methods_against_each_other(tmp_path: Path) -> None:
    lg = read_log(DRONE, tables={"rx", "tx", "boot"})  # truth left out
    lg = window_log(lg, Window(0.0, 10.0))
    runs, failures = evaluate_log(lg, DRONE.name, build_runs(FAST))
    assert not failures and not any(r.has_truth for r in runs)
    result = assemble([LogResult(DRONE.name, str(DRONE), "", 3, (), tuple(runs), ())],
                      build_runs(FAST))
    rows = result.table[result.table["log"] == DRONE.name]
    assert rows["rmse_m"].isna().all() and (rows["residual_median_m"] > 0).all()
    (track,) = result.tracks.itertuples()
    a, b = (r.fixes[r.fixes["ok"]].set_index(["tag", "seq", "t_ns"]) for r in runs)
    common = a.index.intersection(b.index)
    direct = np.linalg.norm(a.loc[common, ["x_m", "y_m", "z_m"]].to_numpy()
                            - b.loc[common, ["x_m", "y_m", "z_m"]].to_numpy(), axis=1)
    assert track.pairs == len(common) > 100
    assert track.rms_m == pytest.approx(np.sqrt(np.mean(direct**2)))
    assert track.median_m == pytest.approx(np.median(direct))
    text = tables_text(result)
    assert "without truth: distance to the first method's track" in text
    last = text.splitlines()[-1].split()
    assert last[:3] == ["tdoa-chan", "tdoa-kf", str(len(common))]
    index = write_report(result, tmp_path / "report")
    assert "| drone-flight.mcap | tdoa-chan | tdoa-kf |" in index.read_text()
    assert (tmp_path / "report" / "drone-flight-map.png").read_bytes()[:4] == b"\x89PNG"


def test_the_report_embeds_every_picture_beside_its_table(corpus, tmp_path: Path) -> None:
    index = write_report(corpus, tmp_path / "report")
    text = index.read_text()
    pngs = sorted(p.name for p in index.parent.glob("*.png"))
    stems = [Path(PAPER.name).stem, Path(DRONE.name).stem]
    assert pngs == sorted(["pooled-cdf.png", *(f"{s}-{k}.png" for s in stems
                                               for k in ("cdf", "time", "map"))])
    for name in pngs:
        assert f"]({name})" in text
        assert (index.parent / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| paper-tdoa-100ms.mcap | tdoa-kf |" in text
    assert "skipped log: " in text and "garbage.mcap" in text


def test_cli_prints_tables_and_writes_csv_markdown_json(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x00" * 64)
    rc = main([str(PAPER), str(bad), "--method", "tdoa-chan", "--window", "0:10", "--jobs", "1",
               "--out", str(tmp_path / "out")])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "== paper-tdoa-100ms.mcap ==" in out and "== pooled ==" in out and "CEP95 m" in out
    assert "skipped: bad.mcap: " in err and "not an MCAP file" in err
    csv = pd.read_csv(tmp_path / "out" / "metrics.csv")
    assert list(csv["log"]) == [PAPER.name, POOLED]
    data = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert data["runs"][0]["method"] == "tdoa-chan" and data["failures"][0]["log"] == "bad.mcap"
    assert data["rows"][0]["fixes"] == csv["fixes"][0]
    md = (tmp_path / "out" / "metrics.md").read_text()
    assert "| paper-tdoa-100ms.mcap | tdoa-chan |" in md


@pytest.mark.parametrize(("args", "message"), [
    (["--method", "nope"], "error: unknown method 'nope'"),
    (["--method", "tdoa-chan", "--window", "9"], "error: window '9' must be START:END"),
    (["--method", "tdoa-chan", "--scheduler", "localhost"], "error: scheduler 'localhost' must"),
    (["--method", "tdoa-chan", "--baseline", "/nonexistent/b.json"], "error: baseline"),
])
def test_cli_refuses_bad_input_with_one_line_and_status_2(args: list[str], message: str,
                                                           capsys) -> None:
    assert main([str(PAPER), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1


def test_cli_fails_when_no_log_could_be_replayed(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"nothing")
    assert main([str(bad), "--method", "tdoa-chan", "--jobs", "1"]) == 2
    assert "error: no log could be replayed" in capsys.readouterr().err
