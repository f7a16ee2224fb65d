"""Tests of serve_pty: real pseudo-terminals and loopback sockets read with pyserial."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from workbench.gateway.codec import format_payload
from workbench.sim.link import GatewayStream, LinkConfig, deliver
from workbench.sim.pty import ServeError, ServeReport, Transport, serve_pty

START_NS = 1_700_000_000_000_000_000


def _stream(n: int, cfg: LinkConfig, node: str = "A1", rate_hz: float = 2000.0) -> GatewayStream:
    t = START_NS + np.arange(n, dtype=np.int64) * round(1e9 / rate_hz)
    lines = [format_payload(node, i, "HB", [str(i), "30.0", "1", "0"]) for i in range(n)]
    return deliver(t, lines, cfg, np.random.default_rng(1), start_ns=START_NS)


class _Reader(threading.Thread):
    """Reads a pty with pyserial's ordinary open (which flushes) or a plain TCP socket,
    reconnecting until told to stop."""

    def __init__(self, url: str, delay_s: float = 0.0) -> None:
        super().__init__(daemon=True)
        self.url, self.delay_s = url, delay_s
        self.data = bytearray()
        self.errors = 0
        self.stop = threading.Event()

    def run(self) -> None:
        self.stop.wait(self.delay_s)
        read = self._read_socket if self.url.startswith("socket://") else self._read_tty
        while not self.stop.is_set():
            try:
                read()
            except (OSError, serial.SerialException):
                time.sleep(0.01)

    def _read_tty(self) -> None:
        ser = serial.serial_for_url(self.url, timeout=0.05)
        try:
            while not self.stop.is_set():
                self.data += ser.read(max(1, ser.in_waiting))
        except serial.SerialException:
            self.errors += 1
        finally:
            ser.close()

    def _read_socket(self) -> None:
        host, port = self.url.removeprefix("socket://").split(":")
        with socket.create_connection((host, int(port)), timeout=0.05) as sock:
            while not self.stop.is_set():
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    self.errors += 1
                    return
                self.data += data


def _serve(streams: dict[str, GatewayStream], transport: Transport = Transport.PTY,
           delay_s: float = 0.0, **kw: object) -> tuple[ServeReport, dict[str, _Reader]]:
    """Return the report and the readers after playing ``streams`` to pyserial readers."""
    readers: dict[str, _Reader] = {}
    hold = threading.Event()

    def ready(urls: dict[str, str]) -> None:
        for gw, url in urls.items():
            readers[gw] = _Reader(url, delay_s)
            readers[gw].start()

    def played(_report: ServeReport) -> None:
        # Every byte was written and the pty queues drained: the readers hold it all.
        time.sleep(0.1)
        hold.set()

    report = serve_pty(streams, speed=4.0, on_ready=ready, on_played=played, hold=hold,
                       transport=transport, **kw)
    for gw, r in readers.items():
        # Over TCP the last bytes may still be in the reader's kernel: let it read them.
        deadline = time.monotonic() + 5.0
        while len(r.data) < streams[gw].n_bytes and time.monotonic() < deadline:
            time.sleep(0.01)
        r.stop.set()
        r.join()
    return report, readers


def test_pty_reader_receives_every_byte_in_order(tmp_path: Path) -> None:
    streams = {"A1": _stream(4000, LinkConfig()), "A2": _stream(3000, LinkConfig(), "A2")}
    report, readers = _serve(streams, dump_dir=tmp_path)
    for gw, s in streams.items():
        rep = report.gateways[gw]
        assert bytes(readers[gw].data) == s.payload()
        assert (tmp_path / f"{gw}.bin").read_bytes() == s.payload()
        assert rep.complete and rep.connections == 1 and rep.bytes_unread == 0
        assert rep.bytes_written == s.n_bytes and rep.lines_written == s.n_lines
        assert rep.chunks_written == len(s.chunks) == len(rep.progress)
    # 2 s of stream at speed 4 take at least 0.5 s of wall time.
    assert report.wall_s >= 0.5


@pytest.mark.parametrize("transport", [Transport.PTY, Transport.TCP])
def test_disconnect_fails_the_reader_and_the_port_comes_back(transport: Transport) -> None:
    cfg = LinkConfig(disconnects=((0.8, 0.6),), disconnect_cut_prob=0.0)
    s = _stream(4000, cfg)  # 2 s; lines in [0.8, 1.4) s are lost on the link
    report, readers = _serve({"A1": s}, transport)
    rep = report.gateways["A1"]
    assert readers["A1"].errors >= 1
    assert rep.connections == 2 and rep.complete and rep.bytes_unread == 0
    assert bytes(readers["A1"].data) == s.payload()
    assert s.injected["lines_lost_disconnected"] == 1200


def test_pty_symlink_lives_in_link_dir_while_serving(tmp_path: Path) -> None:
    seen: dict[str, str] = {}

    def ready(urls: dict[str, str]) -> None:
        seen.update(urls)
        seen["target"] = os.readlink(urls["A1"])
        stop.set()

    stop = threading.Event()
    report = serve_pty({"A1": _stream(100, LinkConfig())}, link_dir=tmp_path, on_ready=ready,
                       stop=stop)
    assert seen["A1"] == str(tmp_path / "A1") and seen["target"].startswith("/dev/pts/")
    assert not (tmp_path / "A1").exists()  # removed when the port closed
    assert not report.gateways["A1"].complete and report.gateways["A1"].bytes_written == 0


def test_playback_waits_for_a_late_reader_and_loses_nothing() -> None:
    s = _stream(2000, LinkConfig())
    report, readers = _serve({"A1": s}, delay_s=0.6)
    assert bytes(readers["A1"].data) == s.payload()
    # 1 s of stream at speed 4 after a 0.6 s wait for the reader.
    assert report.wall_s >= 0.6 + 0.25


def test_stop_ends_playback_early_and_reports_what_was_written() -> None:
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    report = serve_pty({"A1": _stream(1000, LinkConfig())}, stop=stop)  # nobody reads
    rep = report.gateways["A1"]
    assert not rep.complete and rep.bytes_written == 0 and rep.connections == 0


def test_bad_arguments_raise_serve_error() -> None:
    with pytest.raises(ServeError, match="gateway name 'a/b'"):
        serve_pty({"a/b": _stream(10, LinkConfig())})
    with pytest.raises(ServeError, match="speed = 0"):
        serve_pty({"A1": _stream(10, LinkConfig())}, speed=0)
