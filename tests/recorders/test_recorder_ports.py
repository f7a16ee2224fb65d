"""Tests of port naming, opening, error classification, lossless reads and chunk coalescing."""

from __future__ import annotations

import os
import socket
import threading
import tty
from pathlib import Path

import pytest
import serial

from recorders.errors import PortError
from recorders.ports import (
    Chunk,
    LinkChange,
    OpenFailure,
    PortSpec,
    classify,
    describe,
    open_port,
    parse_port_args,
)
from recorders.session import coalesce


def test_gateway_labels_come_from_the_url_or_an_explicit_label() -> None:
    specs = parse_port_args([
        "/dev/ttyACM0", "links/A1", "north=/dev/ttyUSB3", "socket://10.0.0.5:4001",
        "rfc2217://gw.lab:2217", "loop://", "spy:///dev/ttyUSB9?file=x.txt",
    ])
    assert specs == [
        PortSpec("ttyACM0", "/dev/ttyACM0"), PortSpec("A1", "links/A1"),
        PortSpec("north", "/dev/ttyUSB3"), PortSpec("10.0.0.5-4001", "socket://10.0.0.5:4001"),
        PortSpec("gw.lab-2217", "rfc2217://gw.lab:2217"), PortSpec("gw5", "loop://"),
        PortSpec("gw6", "spy:///dev/ttyUSB9?file=x.txt"),
    ]


def test_duplicate_ports_and_colliding_labels_are_errors() -> None:
    with pytest.raises(PortError, match="given twice"):
        parse_port_args(["/dev/ttyACM0", "/dev/ttyACM0"])
    with pytest.raises(PortError, match="would both be gateway 'ttyUSB0'.*LABEL=URL"):
        parse_port_args(["/a/ttyUSB0", "/b/ttyUSB0"])
    with pytest.raises(PortError, match="empty"):
        parse_port_args([" "])


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("foo://bar", "bad port URL 'foo://bar'.*protocol 'foo' not known"),
        ("socket://localhost", r"expected socket://HOST:PORT"),
        ("rfc2217://:99", r"expected rfc2217://HOST:PORT"),
    ],
)
def test_hopeless_urls_raise_port_error(url: str, match: str) -> None:
    with pytest.raises(PortError, match=match):
        open_port(url)


def test_a_directory_is_not_a_port(tmp_path: Path) -> None:
    with pytest.raises(PortError, match="is a directory"):
        open_port(str(tmp_path))


def test_missing_ports_are_retried_and_impossible_ones_are_not(tmp_path: Path) -> None:
    with pytest.raises(OSError) as missing:
        open_port(str(tmp_path / "ttyACM7"))
    assert classify(missing.value) is OpenFailure.MISSING
    assert describe(missing.value) == "No such file or directory"
    plain = tmp_path / "notatty"
    plain.write_bytes(b"")
    with pytest.raises(OSError) as not_tty:
        open_port(str(plain))
    assert classify(not_tty.value) is OpenFailure.FATAL
    assert describe(not_tty.value) == "Inappropriate ioctl for device"
    with socket.socket() as s:  # a port nobody listens on: refused now, maybe later
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(OSError) as refused:
        open_port(f"socket://127.0.0.1:{port}")
    assert classify(refused.value) is OpenFailure.MISSING
    assert describe(refused.value) == "Connection refused"


def test_opening_a_pty_keeps_bytes_that_were_already_queued() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    try:
        os.write(master, b"$early\r\n")
        ser = open_port(name)
        assert ser.read(8) == b"$early\r\n"
        ser.close()
        # pyserial's own open flushes the input queue: those bytes would be lost.
        os.write(master, b"$early\r\n")
        plain = serial.Serial(name, timeout=0.2)
        assert plain.read(8) == b""
        plain.close()
    finally:
        os.close(slave)
        os.close(master)


def test_socket_reads_return_every_byte_sent_before_the_peer_closes() -> None:
    payload = bytes(range(256)) * 400  # 100 KiB, then an immediate close
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def serve() -> None:
        conn, _ = listener.accept()
        conn.sendall(payload)
        conn.close()

    server = threading.Thread(target=serve)
    server.start()
    ser = open_port(f"socket://127.0.0.1:{port}")
    got = bytearray()
    with pytest.raises(serial.SerialException, match="socket disconnected"):
        while True:
            got += ser.read(1 << 16)
    server.join()
    listener.close()
    ser.close()
    assert bytes(got) == payload


def test_coalesce_merges_one_gateways_queued_reads_within_the_window() -> None:
    items: list[object] = [
        Chunk("a", 100, b"1"), Chunk("b", 101, b"x"), Chunk("a", 150, b"2"),
        Chunk("a", 400, b"3"),  # more than 250 ns after the run's first read
        LinkChange("a", 401, False, "gone"), Chunk("a", 402, b"4"), Chunk("b", 340, b"y"),
    ]
    out = coalesce(items, window_ns=250)
    assert out == [
        Chunk("a", 150, b"12"), Chunk("a", 400, b"3"), LinkChange("a", 401, False, "gone"),
        Chunk("b", 340, b"xy"), Chunk("a", 402, b"4"),
    ]
    # Across gateways the order may change; each gateway's bytes and events keep theirs.
    for gw in ("a", "b"):
        mine = [i for i in out if getattr(i, "gateway", None) == gw]
        assert b"".join(i.data for i in mine if isinstance(i, Chunk)) == b"".join(
            i.data for i in items if isinstance(i, Chunk) and i.gateway == gw)
    assert coalesce([Chunk("a", 1, b"z")], 250) == [Chunk("a", 1, b"z")]
