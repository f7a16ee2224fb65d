"""A streamed replay's clocks keep only the SYNCs later receptions can need: with the
horizon shortened to 1 s, far less than the logs, they let most SYNC rows go and the
estimates are still bit for bit those of the whole log (the Kalman, two-SYNC and LPS
clocks) or of the stream that keeps every SYNC (the smoothing clock, a fixed lag of its
own)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.stream_logs import TDOA_SAMPLES, faulty_log
from workbench.clocks import history
from workbench.clocks.history import SyncBuffer
from workbench.logformat.reader import read_log
from workbench.replay.run import replay
from workbench.replay.stream import replay_stream

SAMPLES = Path(__file__).resolve().parents[3] / "data_samples"


@pytest.fixture(scope="module")
def faulty(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Return the path of the log with an anchor and a sync-node reboot and lost lines."""
    folder = tmp_path_factory.mktemp("faulty")
    faulty_log(folder, 40.0)
    return folder / "faulty.mcap"


@pytest.fixture
def dropped(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Return the list of SYNC rows let go by each drop, the horizon set to 1 s."""
    monkeypatch.setattr(history, "KEEP_BEHIND_S", 1.0)
    seen: list[int] = []
    drop = SyncBuffer.drop

    def spy(self: SyncBuffer, m: int) -> None:
        seen.append(m)
        drop(self, m)

    monkeypatch.setattr(SyncBuffer, "drop", spy)
    return seen


def _assert_same(got: pd.DataFrame, want: pd.DataFrame) -> None:
    assert list(got.columns) == list(want.columns) and len(got) == len(want)
    for col in want.columns:
        a, b = got[col].to_numpy(), want[col].to_numpy()
        if col in ("tag", "method", "status"):
            a, b = a.astype(str), b.astype(str)
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("name", "method", "window_s"), [
    ("drone-flight", "tdoa-kf", 4.0),  # noise = "auto": identified in a first pass
    ("paper-tdoa-500ms", "tdoa-track", 5.0),
])
def test_a_pruned_kalman_clock_gives_the_whole_log_estimates(
        tmp_path: Path, dropped: list[int], name: str, method: str, window_s: float) -> None:
    path = SAMPLES / f"{name}.mcap"
    replay_stream(path, method, estimates=tmp_path / "f.parquet", window_s=window_s)
    log = read_log(path)
    assert sum(dropped) > len(log.tx) // 2  # most of the SYNC rows (the log's TX lines)
    _assert_same(pd.read_parquet(tmp_path / "f.parquet"), replay(log, method).estimates)


@pytest.mark.parametrize("method", ["tdoa", "tdoa-lps"])
@pytest.mark.parametrize("name", [*TDOA_SAMPLES, "faulty"])
def test_pruned_two_sync_and_lps_clocks_give_the_whole_log_estimates(
        tmp_path: Path, dropped: list[int], faulty: Path, name: str, method: str) -> None:
    # drone-flight has an anchor that never hears a SYNC; the faulty log an anchor restart
    # (a clock column more), a second time base and lost SYNC lines
    path = faulty if name == "faulty" else SAMPLES / f"{name}.mcap"
    window_s = 3.0 if name in ("faulty", "drone-flight") else 10.0  # the paper logs are long
    replay_stream(path, method, estimates=tmp_path / "f.parquet", window_s=window_s)
    log = read_log(path)
    assert sum(dropped) > len(log.tx) // 2
    _assert_same(pd.read_parquet(tmp_path / "f.parquet"), replay(log, method).estimates)


def test_a_pruned_smoothing_clock_gives_the_stream_that_keeps_every_sync(
        tmp_path: Path, dropped: list[int], monkeypatch: pytest.MonkeyPatch) -> None:
    path = SAMPLES / "drone-flight.mcap"
    replay_stream(path, "tdoa-smooth", estimates=tmp_path / "p.parquet", window_s=10.0)
    assert dropped
    monkeypatch.setattr(history, "KEEP_BEHIND_S", 1e9)  # keeps every row
    dropped.clear()
    replay_stream(path, "tdoa-smooth", estimates=tmp_path / "k.parquet", window_s=10.0)
    assert not dropped
    _assert_same(pd.read_parquet(tmp_path / "p.parquet"), pd.read_parquet(tmp_path / "k.parquet"))


@pytest.mark.parametrize("method", ["tdoa-kf", "tdoa"])
def test_the_live_pipelines_clocks_are_pruned_too(dropped: list[int], method: str) -> None:
    from workbench.live.outputs import LiveOutputs
    from workbench.logformat.reader import read_survey
    from workbench.logformat.stream import iter_windows
    from workbench.replay.live import LivePipeline

    path = SAMPLES / "drone-flight.mcap"
    pipe = LivePipeline(read_survey(path), [method], LiveOutputs([]))  # kf: the TCXO preset
    pipe.keep = True
    for w in iter_windows(path, 500_000_000, tables={"rx", "tx", "boot"}):
        pipe.push(w.table("rx"), w.table("tx"), w.table("boot"), w.end_ns)
    pipe.close()
    log = read_log(path)
    assert sum(dropped) > len(log.tx) // 2
    got = pd.concat(pipe.estimates, ignore_index=True)
    want = replay(log, method, config={"clock": {"noise": "tcxo"}}).estimates
    for col in ("t_ns", "x_m", "y_m", "z_m"):
        np.testing.assert_array_equal(got[col].to_numpy(), want[col].to_numpy())
