"""``uwb-live``: a recorded log through the live pipeline to a Rerun file; bad options are one
line. The fixes it publishes are the streamed replay's (the same stages, fed 50 ms windows)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.support.paths import SAMPLES
from workbench.cli.live import WINDOW_NS
from workbench.cli.live import main as live_main
from workbench.live.outputs import LiveOutputs
from workbench.logformat.stream import iter_windows
from workbench.replay.live import LivePipeline
from workbench.replay.stream import replay_stream
from workbench.sim.scenario import parse_scenario
from workbench.sim.session import deliver_world, write_log
from workbench.sim.world import simulate


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 12 s session of the paper room at 300 ms SYNCs (the sample, shortened)."""
    text = (SAMPLES / "paper-tdoa-300ms.toml").read_text(encoding="utf-8")
    short = re.sub(r"(?m)^duration_s = .*$", "duration_s = 12.0", text)
    assert short != text
    world = simulate(parse_scenario(short))
    path = tmp_path_factory.mktemp("live") / "short.mcap"
    write_log(path, world, deliver_world(world))
    return path


def test_a_log_played_live_to_a_rerun_file(tmp_path: Path, log_path: Path,
                                           capsys: pytest.CaptureFixture[str],
                                           caplog: pytest.LogCaptureFixture) -> None:
    rrd = tmp_path / "live.rrd"
    # as fast as it goes (2 s windows): a batch per method per window; a batch the viewer
    # sink could not keep up with is dropped and counted, every other one is sent,
    # including those without one good fix
    assert live_main([str(log_path), "--method", "tdoa,tdoa-lps", "--speed", "0",
                      "--rrd", str(rrd)]) == 0
    out = capsys.readouterr().out
    frames = replay_stream(log_path, "tdoa").fixes
    assert f"{2 * frames} fixes published" in out  # every frame, by two methods
    line = next(ln for ln in out.splitlines() if ln.startswith("rerun"))
    sent = int(line.split(": ", 1)[1].split(" sent")[0])
    dropped = int(line.split(" sent, ")[1].split(" dropped")[0])
    assert sent + dropped >= 2 * 6 and sent >= 6  # 12 s in 2 s windows, two methods
    assert " 0 pending" in line and rrd.stat().st_size > 20_000
    assert not [r for r in caplog.records if "could not be sent" in r.getMessage()]


@pytest.mark.parametrize("method", ["tdoa-kf", "tdoa-track"])
def test_the_live_pipeline_publishes_the_streamed_replays_fixes(tmp_path: Path, log_path: Path,
                                                                method: str) -> None:
    variant = {"clock": {"noise": "tcxo"}}
    replay_stream(log_path, method, config=variant, estimates=tmp_path / "s.parquet")
    want = pd.read_parquet(tmp_path / "s.parquet")
    assert (want["status"] == "ok").mean() > 0.8
    pipe = LivePipeline(read_survey_of(log_path), [method], LiveOutputs([]))
    pipe.keep = True
    for w in iter_windows(log_path, 10 * WINDOW_NS, tables={"rx", "tx", "boot"}):
        pipe.push(w.table("rx"), w.table("tx"), w.table("boot"), w.end_ns)
    pipe.close()
    got = pd.concat(pipe.estimates, ignore_index=True)
    np.testing.assert_array_equal(got["t_ns"], want["t_ns"])
    np.testing.assert_array_equal(got["x_m"], want["x_m"])
    np.testing.assert_array_equal(got["y_m"], want["y_m"])


def read_survey_of(path: Path):  # type: ignore[no-untyped-def]
    from workbench.logformat.reader import read_survey

    return read_survey(path)


@pytest.mark.parametrize(("args", "message"), [
    (["--method", "tdoa", "--speed", "-1"], "--speed must be >= 0"),
    (["--method", "tdoa-rts"], "cannot run live"),
    (["--method", "tdoa-smooth"], "cannot run live: the track smoother"),
    (["--method", "tdoa-meas-track"], "cannot stream: the stream reads radio events"),
    (["--method", "tdoa", "--mqtt", "mqtt://"], "mqtt"),
])
def test_bad_options_are_one_line_errors(args: list[str], message: str, log_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert live_main([str(log_path), *args]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
