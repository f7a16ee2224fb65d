"""Tests of the uwb-record command line: one-line errors, recover, and a short session."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.gateway_lines import RECORDER, node_lines
from workbench.cli.record import main
from workbench.logformat.reader import iter_raw, read_log


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture()
def pty_path() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    tty.setraw(slave)
    yield master, os.ttyname(slave)
    os.close(slave)
    os.close(master)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--port", "foo://x"], "error: bad port URL 'foo://x': invalid URL, protocol 'foo'"),
        (["--port", "socket://localhost"], "error: bad port URL .* expected socket://HOST:PORT"),
        (["--port", "{tmp}"], "error: port .* is a directory, not a serial device"),
        (["--port", "{tmp}/plain"], "error: cannot open port .*: Inappropriate ioctl"),
        (["--port", "a=/dev/x", "--port", "a=/dev/y"], "error: ports .* would both be gateway 'a'"),
        (["--port", "/dev/x", "--duration", "-1"], "error: --duration -1.0 must be > 0"),
        (["--port", "/dev/x", "--survey", "{tmp}/none.toml"], "error: .*none.toml"),
    ],
)
def test_bad_ports_and_options_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], match: str
) -> None:
    (tmp_path / "plain").write_bytes(b"")
    argv = ["--out", str(tmp_path / "o.mcap"), *(a.format(tmp=tmp_path) for a in args)]
    assert main(argv) == 1
    assert re.match(match, _one_error_line(capsys))
    assert not (tmp_path / "o.mcap").exists()


@pytest.mark.parametrize(
    ("out", "match"),
    [
        ("{tmp}/missing/o.mcap", "error: cannot write .*: directory .*missing does not exist"),
        ("{tmp}", "error: cannot write .*: it is a directory"),
        ("{tmp}/exists.mcap", "error: .*exists.mcap exists; choose another --out or pass --force"),
        ("/proc/uwb.mcap", "error: cannot create log /proc/uwb.mcap: "),
    ],
)
def test_unwritable_outputs_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], pty_path: tuple[int, str], out: str,
    match: str,
) -> None:
    (tmp_path / "exists.mcap").write_bytes(b"keep")
    assert main(["--out", out.format(tmp=tmp_path), "--port", pty_path[1]]) == 1
    assert re.match(match, _one_error_line(capsys))
    assert (tmp_path / "exists.mcap").read_bytes() == b"keep"


def test_the_console_command_prints_one_line_and_exits_non_zero(tmp_path: Path) -> None:
    proc = subprocess.run([*RECORDER, "--out", str(tmp_path / "o.mcap"), "--port", str(tmp_path)],
                          capture_output=True, text=True, timeout=30, check=False)
    assert proc.returncode == 1 and proc.stdout == ""
    assert proc.stderr == f"error: port {tmp_path} is a directory, not a serial device\n"


def test_a_short_session_then_recover_of_its_truncated_copy(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], pty_path: tuple[int, str]
) -> None:
    master, name = pty_path
    nl = node_lines("A1", (500,), 1000.0)
    payload = b"".join(nl.lines)
    out = tmp_path / "s.mcap"
    writer = threading.Timer(0.5, lambda: os.write(master, payload))
    writer.start()
    assert main(["--out", str(out), "--port", f"bench={name}", "--duration", "1.5"]) == 0
    writer.join()
    summary = capsys.readouterr().out
    row = next(r for r in (x.split() for x in summary.splitlines()) if r[:1] == ["bench"])
    assert row[1] == "500" and row[-1] == name
    assert b"".join(c.data for c in iter_raw(out, "bench")) == payload
    # A copy cut in the middle (as after a crash) is rewritten into a complete file.
    broken, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    data = out.read_bytes()
    broken.write_bytes(data[: len(data) * 2 // 3])
    assert main(["recover", str(broken), str(fixed)]) == 0
    said = capsys.readouterr().out
    assert said.startswith("recovered ") and "the source was cut" in said
    log = read_log(fixed)
    assert not log.truncated and log.gateways == {"bench": name}
    assert main(["recover", str(out), str(tmp_path / "again.mcap")]) == 0
    assert "the source was complete" in capsys.readouterr().out


def test_recover_of_a_missing_file_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["recover", str(tmp_path / "none.mcap"), str(tmp_path / "f.mcap")]) == 1
    assert _one_error_line(capsys) == f"error: log {tmp_path / 'none.mcap'} does not exist"


def test_sigint_ends_a_session_cleanly(tmp_path: Path, pty_path: tuple[int, str]) -> None:
    out = tmp_path / "int.mcap"
    proc = subprocess.Popen([*RECORDER, "--out", str(out), "--port", f"ptyname={pty_path[1]}",
                             "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    os.write(pty_path[0], b"".join(node_lines("A1", (50,), 1000.0).lines))
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 0 and stderr == "" and stdout == ""
    status = read_log(out).status
    assert int(status["lines_ok"].iloc[-1]) == 50 and set(status["gateway"]) == {"ptyname"}


def test_a_port_that_never_opened_fails_the_session_but_the_log_is_valid(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing, out = tmp_path / "nonexistent", tmp_path / "x.mcap"
    assert main(["--out", str(out), "--port", str(missing), "--duration", "1"]) == 3
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"warning: gateway nonexistent: port {missing} not available (No such file or "
        "directory); retrying",
        f"error: port never opened during the session: nonexistent ({missing}: No such file "
        f"or directory); {out} is written and valid but holds nothing from it; check the port "
        "name, or pass --allow-absent if a port may stay unplugged",
    ]
    log = read_log(out)
    assert not log.truncated and log.gateways == {"nonexistent": str(missing)}
    assert set(log.status["gateway"]) == {"nonexistent"}
    assert (log.status["lines_ok"] == 0).all() and len(log.rx) == 0
    assert not log.status["connected"].any()  # its status never claims an open port


@pytest.mark.parametrize(("extra", "status"), [([], 3), (["--allow-absent"], 0)])
def test_an_absent_port_beside_a_good_one_loses_none_of_the_good_ones_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], pty_path: tuple[int, str],
    extra: list[str], status: int,
) -> None:
    master, name = pty_path
    payload = b"".join(node_lines("A1", (500,), 1000.0).lines)
    out, gone = tmp_path / "s.mcap", tmp_path / "gone"
    writer = threading.Timer(0.5, lambda: os.write(master, payload))
    writer.start()
    argv = ["--out", str(out), "--port", f"good={name}", "--port", str(gone), "--duration", "1.5"]
    assert main([*argv, *extra]) == status
    writer.join()
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if line.startswith("error: ")]
    assert errors == ([] if extra else [
        f"error: port never opened during the session: gone ({gone}: No such file or "
        f"directory); {out} is written and valid but holds nothing from it; check the port "
        "name, or pass --allow-absent if a port may stay unplugged"])
    assert b"".join(c.data for c in iter_raw(out, "good")) == payload
    log = read_log(out)
    assert not log.truncated and log.gateways == {"good": name, "gone": str(gone)}
    last = log.status.groupby("gateway", observed=True).tail(1).set_index("gateway")
    assert int(last.loc["good", "lines_ok"]) == 500 and int(last.loc["gone", "lines_ok"]) == 0


def test_a_port_lost_after_it_opened_is_a_warning_not_a_failure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    lines = node_lines("A1", (100,), 1000.0).lines

    def write_then_hang_up() -> None:
        os.write(master, b"".join(lines))
        time.sleep(0.3)
        os.close(master)  # the far end goes away for good: reads fail, reopening fails

    hang_up = threading.Timer(0.3, write_then_hang_up)
    hang_up.start()
    try:
        assert main(["--out", str(tmp_path / "lost.mcap"), "--port", f"g={name}",
                     "--duration", "1.5"]) == 0
    finally:
        hang_up.join()
        os.close(slave)
    err = capsys.readouterr().err
    assert f"warning: gateway g: port {name} lost (" in err and "error:" not in err
    last = read_log(tmp_path / "lost.mcap").status.iloc[-1]
    assert int(last["lines_ok"]) == 100 and not bool(last["connected"])
