"""End to end, live: simulated gateways on ptys -> ``uwb-record --live tdoa-kf --mqtt`` ->
a real broker (amqtt, started here) -> a subscriber. The fixes it receives are an offline
replay's of the recorded log; a broker killed mid-session costs fixes, never a line."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from tests.support.broker import Subscriber, running_broker
from tests.support.paths import SAMPLES
from workbench.logformat.reader import iter_raw, read_log
from workbench.replay.run import replay
from workbench.sim.pty import serve_pty
from workbench.sim.scenario import parse_scenario
from workbench.sim.session import deliver_world
from workbench.sim.world import simulate

RECORD = [sys.executable, "-m", "workbench.cli.record"]
SESSION_S = 8.0


def _world(tmp_path: Path) -> tuple[object, Path]:
    text = (SAMPLES / "paper-tdoa-100ms.toml").read_text(encoding="utf-8")
    text = text.replace("duration_s = 120.0", f"duration_s = {SESSION_S}")
    sc = parse_scenario(text)
    survey = tmp_path / "site.toml"
    survey.write_text(sc.survey.to_toml(), encoding="utf-8")
    return simulate(sc), survey


def _record(tmp_path: Path, broker_url: str, during: object = None) -> tuple[
        subprocess.CompletedProcess[str], Path]:
    """Serve the session in real time to a live recorder; ``during(t_s, recorder)`` runs
    meanwhile (``recorder``: its Popen, None before it started)."""
    world, survey = _world(tmp_path)
    streams = deliver_world(world)  # type: ignore[arg-type]
    out = tmp_path / "live.mcap"
    procs: list[subprocess.Popen[str]] = []
    hold, stop = threading.Event(), threading.Event()

    def ready(urls: dict[str, str]) -> None:
        cmd = [*RECORD, "--out", str(out), "--survey", str(survey), "--live", "tdoa-kf",
               "--mqtt", broker_url]
        for gw, url in urls.items():
            cmd += ["--port", f"{gw}={url}"]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))

    def played(_report: object) -> None:
        procs[0].send_signal(2)  # Ctrl-C: end the session properly
        procs[0].wait(timeout=60)
        hold.set()

    server = threading.Thread(target=lambda: serve_pty(
        streams, speed=1.0, on_ready=ready, on_played=played, hold=hold, stop=stop))
    server.start()
    if during is not None:
        started = time.monotonic()
        while server.is_alive() and time.monotonic() - started < SESSION_S + 30:
            during(time.monotonic() - started, procs[0] if procs else None)  # type: ignore[operator]
            time.sleep(0.05)
    server.join(timeout=SESSION_S + 60)
    stop.set()
    stdout, stderr = procs[0].communicate(timeout=30)
    return subprocess.CompletedProcess(procs[0].args, procs[0].returncode, stdout, stderr), out


def _offline(out: Path) -> dict[tuple[str, int], np.ndarray]:
    est = replay(read_log(out), "tdoa-kf", config={"clock": {"noise": "tcxo"}}).estimates
    ok = est[est["status"] == "ok"]
    return {(str(t), int(n)): np.array([x, y])
            for t, n, x, y in zip(ok["tag"], ok["t_ns"], ok["x_m"], ok["y_m"])}


def test_live_fixes_over_mqtt_are_the_offline_replays(tmp_path: Path) -> None:
    with running_broker(tmp_path) as broker:
        sub = Subscriber(broker.port, "uwb/#")
        sub.wait_subscribed()
        done, out = _record(tmp_path, broker.url)
        time.sleep(0.5)
        got = list(sub.messages)
        sub.close()
    assert done.returncode == 0, done.stderr
    assert "live tdoa-kf" in done.stdout and ", 0 dropped" in done.stdout
    offline = _offline(out)
    live = {(m["tag"], m["t_ns"]): np.array(m["position_m"][:2], dtype=float)
            for topic, m in got if m["status"] == "ok" and topic == f"uwb/tdoa-kf/{m['tag']}"}
    assert len(offline) > 0.8 * SESSION_S * 10  # the tag sends 10 frames a second
    assert live.keys() == offline.keys()  # the same frames
    worst = max(float(np.linalg.norm(live[k] - offline[k])) for k in offline)
    assert worst < 1e-3


def test_a_killed_broker_loses_no_recorded_line_and_counts_the_dropped_fixes(
        tmp_path: Path) -> None:
    with running_broker(tmp_path) as broker:
        state = {"killed": False, "restarted": False}

        def during(t_s: float, _recorder: object) -> None:
            if t_s > 3.0 and not state["killed"]:
                broker.kill()
                state["killed"] = True
            elif t_s > 5.0 and not state["restarted"]:
                broker.start()
                state["restarted"] = True

        done, out = _record(tmp_path, broker.url, during)
    assert done.returncode == 0, done.stderr
    summary = done.stdout
    line = next(ln for ln in summary.splitlines() if "dropped" in ln and "mqtt" in ln)
    dropped = int(line.split(" dropped")[0].rsplit(" ", 1)[-1])
    assert dropped > 0  # about 2 s of fixes while the broker was down
    # every byte the gateways sent is in the log, the live output notwithstanding
    _assert_every_byte_recorded(tmp_path, out)


def _assert_every_byte_recorded(tmp_path: Path, out: Path) -> None:
    world, _ = _world(tmp_path)
    streams = deliver_world(world)  # type: ignore[arg-type]
    for gw, s in streams.items():
        assert b"".join(c.data for c in iter_raw(out, gw)) == s.payload()


def test_a_killed_live_process_is_one_line_and_the_recording_goes_on(tmp_path: Path) -> None:
    killed: list[int] = []

    def during(t_s: float, recorder: subprocess.Popen[str] | None) -> None:
        recording = (tmp_path / "live.mcap").exists()  # the live process is running
        if t_s > 3.0 and recording and recorder is not None and not killed:
            for child in psutil.Process(recorder.pid).children():
                if any("spawn_main" in a for a in child.cmdline()):  # the live process
                    child.kill()
                    killed.append(child.pid)

    with running_broker(tmp_path) as broker:
        done, out = _record(tmp_path, broker.url, during)
    assert killed and done.returncode == 0, done.stderr
    errors = [ln for ln in done.stderr.splitlines() if ln.startswith("error")]
    assert errors == [f"error: live output stopped: the live process ended (exit code "
                      f"{-signal.SIGKILL}); the recording goes on"], done.stderr
    assert "live output stopped: the live process ended" in done.stdout  # the summary
    _assert_every_byte_recorded(tmp_path, out)


@pytest.mark.parametrize(("args", "message"), [
    (["--live", "tdoa-kf"], "--live needs --survey"),
    (["--mqtt", "mqtt://127.0.0.1/uwb"], "add --live METHOD"),
    (["--live", "tdoa-rts", "--survey", "{survey}"], "cannot run live"),
    (["--live", "tdoa-kf", "--survey", "{survey}", "--mqtt", "http://x/y"], "mqtt"),
])
def test_bad_live_options_are_one_line_errors(tmp_path: Path, args: list[str],
                                              message: str) -> None:
    _, survey = _world(tmp_path)
    cmd = [*RECORD, "--out", str(tmp_path / "x.mcap"), "--port", "socket://127.0.0.1:9",
           *[a.format(survey=survey) for a in args]]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert done.stderr.count("\n") == 1 and message in done.stderr, done.stderr
    assert not (tmp_path / "x.mcap").exists()
