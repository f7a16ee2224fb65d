"""End to end: simulated gateways on real ptys / sockets -> uwb-record subprocess -> MCAP."""

from __future__ import annotations

import subprocess
import threading
import time
import warnings
from itertools import groupby
from pathlib import Path

import numpy as np
import pytest

from tests.support.gateway_lines import (
    RECORDER,
    NodeLines,
    expected_counts,
    node_lines,
    run_recording,
    stream_of,
)
from workbench.gateway.ingest import GatewayIngest
from workbench.logformat.reader import iter_raw, read_log
from workbench.logformat.recover import recover
from workbench.sim.link import GatewayStream, LinkConfig
from workbench.sim.pty import ServeReport, Transport, serve_pty

FAULTS = LinkConfig(
    garble_byte_prob=1e-3,
    drop_byte_prob=5e-4,
    lose_line_prob=0.01,
    duplicate_line_prob=0.02,
    half_line_prob=0.01,
    noise_burst_rate_hz=3.0,
    noise_burst_bytes=(1, 300),
    disconnects=((4.0, 1.0),),
    disconnect_cut_prob=1.0,
)
_COUNTS = ("lines_ok", "duplicates", "bad_version", "unknown_kind", "bad_field", "lseq_gaps",
           "lines_lost", "reboots")


def _raw(path: Path, gateway: str) -> list[tuple[int, bytes]]:
    return [(c.connection, c.data) for c in iter_raw(path, gateway)]


def _offline_stats(chunks: list[tuple[int, bytes]]) -> dict[str, int]:
    """Return the counters of a fresh ingest fed each connection's bytes in one piece."""
    ingest = GatewayIngest("offline", "")
    for k, (_conn, group) in enumerate(groupby(chunks, key=lambda c: c[0])):
        if k:
            ingest.disconnected(0)
            ingest.reconnected(0)
        ingest.feed(0, b"".join(data for _, data in group))
    s = ingest.stats
    return {f: getattr(s, f) for f in (*_COUNTS, "bad_crc", "bad_syntax", "too_long", "bytes")}


def _last_status(path: Path) -> dict[str, dict[str, int]]:
    status = read_log(path, tables={"status"}).status
    last = status.groupby("gateway", observed=True).tail(1)
    return {str(r["gateway"]): r for r in last.to_dict("records")}


def _check_gateway(path: Path, gw: str, nl: NodeLines, s: GatewayStream, n_disc: int) -> None:
    chunks = _raw(path, gw)
    # The raw channel holds exactly the bytes the simulator wrote, in order.
    assert b"".join(data for _, data in chunks) == s.payload()
    assert sorted({c for c, _ in chunks}) == list(range(1, n_disc + 2))
    status = _last_status(path)[gw]
    expected = expected_counts(nl, s.intact_copies)
    assert {f: int(status[f]) for f in _COUNTS} == {f: expected[f] for f in _COUNTS}
    assert status["too_long"] >= expected["too_long"] > 0
    assert status["reconnects"] == n_disc and bool(status["connected"])
    # Counters do not depend on how reads cut the stream: same as one big feed per connection.
    offline = _offline_stats(chunks)
    assert {f: int(status[f]) for f in offline if f != "bytes"} == {
        f: v for f, v in offline.items() if f != "bytes"}


@pytest.mark.parametrize("transport", [Transport.PTY, Transport.TCP])
def test_recording_holds_exactly_the_bytes_sent_and_counts_every_fault(
    tmp_path: Path, transport: Transport
) -> None:
    nodes = {
        "g1": node_lines("A1", (5000, 3000), 1000.0, foreign_every=97),
        "g2": node_lines("S0", (4000, 4000), 1000.0, foreign_every=89),
    }
    streams = {gw: stream_of(nl, FAULTS, seed) for seed, (gw, nl) in enumerate(nodes.items())}
    out = tmp_path / "session.mcap"
    session = run_recording(streams, out, transport=transport, args=())
    assert session.returncode == 0, session.stderr
    for gw, nl in nodes.items():
        _check_gateway(out, gw, nl, streams[gw], n_disc=1)
    log = read_log(out)
    assert not log.truncated and set(log.gateways) == {"g1", "g2"}
    # Node identity comes from the lines: g1 carries A1 and g2 carries S0.
    for gw, node in (("g1", "A1"), ("g2", "S0")):
        rows = sum(int((t["gateway"] == gw).sum()) for t in (log.rx, log.tx, log.hb, log.boot))
        assert rows == _last_status(out)[gw]["lines_ok"]
        assert set(log.hb.loc[log.hb["gateway"] == gw, "node"]) == {node}
    # The summary on stdout has a row per gateway: label, accepted lines, ..., reconnects.
    rows = {r[0]: r for r in (x.split() for x in session.stdout.splitlines()) if r}
    for gw in ("g1", "g2"):
        assert rows[gw][1] == str(_last_status(out)[gw]["lines_ok"])
    assert "lost (" in session.stderr and "is back" in session.stderr


def test_sigkill_then_recover_keeps_all_but_the_last_second(tmp_path: Path) -> None:
    nl = node_lines("A1", (8000,), 1000.0)  # 8 s of stream, 4 s of wall time at speed 2
    s = stream_of(nl, LinkConfig(), 0)
    half = s.n_bytes // 2
    out, dump = tmp_path / "killed.mcap", tmp_path / "dump"
    session = run_recording({"g1": s}, out, speed=2.0, dump_dir=dump,
                            kill_when=lambda d: (d / "g1.bin").stat().st_size >= half)
    assert session.killed_at_ns
    fixed = tmp_path / "fixed.mcap"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # reading the broken file warns that it is cut
        rep = recover(out, fixed)
    assert rep.messages > 0
    got = b"".join(data for _, data in _raw(fixed, "g1"))
    sent = (dump / "g1.bin").read_bytes()
    assert sent.startswith(got)
    # Flushes every 0.5 s: everything sent more than 1 s before the kill was on disk.
    progress = session.report.gateways["g1"].progress
    before = [b for t, b in progress if t <= session.killed_at_ns - 1_000_000_000]
    assert before and len(got) >= before[-1]
    assert not read_log(fixed).truncated


def test_port_missing_at_start_is_waited_for(tmp_path: Path) -> None:
    links = tmp_path / "links"
    out = tmp_path / "late.mcap"
    proc = subprocess.Popen([*RECORDER, "--out", str(out), "--port", str(links / "g1")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    s = stream_of(node_lines("A1", (2000,), 1000.0), LinkConfig(), 0)
    hold = threading.Event()

    def played(_report: ServeReport) -> None:
        proc.terminate()
        proc.wait(timeout=20)
        hold.set()

    deadline = time.monotonic() + 20
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # the output appears once the port was tried (and found missing)
    time.sleep(0.3)
    serve_pty({"g1": s}, speed=4.0, link_dir=links, on_played=played, hold=hold)
    stdout, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 0, stderr
    assert stderr.startswith(
        f"warning: gateway g1: port {links / 'g1'} not available (No such file or directory)")
    assert "is available" in stderr
    assert b"".join(d for _, d in _raw(out, "g1")) == s.payload()
    assert "g1" in stdout


def test_disk_full_is_a_clear_error_and_the_file_is_recoverable(tmp_path: Path) -> None:
    s = stream_of(node_lines("A1", (30000,), 2000.0), LinkConfig(), 0)
    out, dump = tmp_path / "full.mcap", tmp_path / "dump"
    session = run_recording({"g1": s}, out, dump_dir=dump, fsize_limit=200_000)
    assert session.returncode == 1
    err = session.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot write log")
    assert "File too large" in err[0] and "Traceback" not in session.stderr
    fixed = tmp_path / "fixed.mcap"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        recover(out, fixed)
    got = b"".join(d for _, d in _raw(fixed, "g1"))
    assert len(got) > 50_000 and (dump / "g1.bin").read_bytes().startswith(got)


def test_duration_ends_the_recording_by_itself(tmp_path: Path) -> None:
    s = stream_of(node_lines("A1", (60000,), 1000.0), LinkConfig(), 0)  # a minute of stream
    out = tmp_path / "short.mcap"
    session = run_recording({"g1": s}, out, speed=1.0, args=("--quiet", "--duration", "1.5"),
                            dump_dir=tmp_path / "dump", kill_when=lambda d: False, timeout_s=15)
    assert session.returncode == 0 and session.stdout == "" and session.stderr == ""
    got = b"".join(d for _, d in _raw(out, "g1"))
    assert 0 < len(got) < s.n_bytes and s.payload().startswith(got)
    assert np.isclose(len(got) / s.n_bytes * 60.0, 1.5, atol=1.0)
