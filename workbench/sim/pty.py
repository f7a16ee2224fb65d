"""Play simulated gateway streams on pseudo-terminals (or loopback TCP) in real time.

:func:`serve_pty` stands in for real hardware: one pseudo-terminal per
gateway, reachable through a stable symlink ``link_dir/<gateway>``, or one
loopback listening socket per gateway (``socket://127.0.0.1:PORT``). Chunks
are written at their stream times scaled by ``speed``; a disconnect closes the
port (the reader's next read fails), removes the symlink or the listener, and
when it ends opens a new pty (and repoints the symlink) or listens again.

No byte is lost silently:

* Playback starts only once every gateway has a reader attached (the pty's
  slave opened, or a TCP client accepted). After a disconnect, the gateway
  waits for its reader to come back; chunks due meanwhile are written late.
* A pty master's write blocks when the kernel buffer (about 20 KiB) is full,
  so a slow reader slows the playback of its gateway instead of losing data.
* Closing a pty master discards what its reader has not read yet, so before a
  disconnect (and before reporting the playback done) the server waits until
  the slave's input queue stays empty; over TCP, until the peer has
  acknowledged every byte (they then survive the close in the reader's
  kernel). Bytes still pending after ``drain_timeout_s`` are reported as
  ``bytes_unread``.
* A reader that opens the port with pyserial's default open flushes its input
  once (``tcflush`` on a tty, a read-and-discard on ``socket://``); the server
  waits ``settle_s`` after a reader appears before it writes, so nothing is
  queued at that moment.
"""

from __future__ import annotations

import enum
import fcntl
import logging
import os
import re
import select
import shutil
import socket
import struct
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Protocol

from workbench.model.errors import WorkbenchError
from workbench.sim.link import GatewayStream

log = logging.getLogger(__name__)

_NAME_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}\Z")
_POLL_S = 0.02


class ServeError(WorkbenchError):
    """A simulated port cannot be created (bad gateway name, unwritable link directory...)."""


class Transport(enum.StrEnum):
    """How simulated gateways are exposed to a recorder."""

    PTY = "pty"
    TCP = "tcp"


@dataclass(frozen=True, slots=True)
class GatewayReport:
    """What was actually delivered to one gateway's reader."""

    gateway: str
    #: What a reader opens: the stable symlink path, or ``socket://host:port``.
    url: str
    chunks_written: int
    #: Whole lines in the chunks written (GatewayStream.chunk_lines), duplicates included.
    lines_written: int
    bytes_written: int
    #: How many times a reader was attached (1 + reconnects seen by the server).
    connections: int
    #: Bytes a reader had not read when a disconnect closed its pty (lost; normally 0).
    bytes_unread: int
    #: True when every chunk of the stream was written.
    complete: bool
    #: (time.time_ns() after the write, cumulative bytes written), one per chunk.
    progress: list[tuple[int, int]] = field(repr=False)


@dataclass(frozen=True, slots=True)
class ServeReport:
    """Per-gateway delivery report of one :func:`serve_pty` run."""

    gateways: dict[str, GatewayReport]
    wall_s: float


class _Endpoint(Protocol):
    url: str

    def open(self) -> None: ...
    def wait_reader(self, stop: threading.Event) -> bool: ...
    def write(self, data: bytes, stop: threading.Event) -> bool: ...
    def drain(self, timeout_s: float) -> int: ...
    def close(self) -> None: ...


class _PtyEndpoint:
    """One gateway's pseudo-terminal behind a stable symlink."""

    def __init__(self, gateway: str, link_dir: Path, settle_s: float) -> None:
        self.link = link_dir / gateway
        self.url = str(self.link)
        self._settle_s = settle_s
        self._master = -1
        self._slave_name = ""

    def open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._slave_name = os.ttyname(slave)
        # Our own slave fd is closed so that the master reports POLLHUP until a reader opens it.
        os.close(slave)
        os.set_blocking(master, False)
        self._master = master
        tmp = self.link.with_name(f".{self.link.name}.tmp")
        tmp.unlink(missing_ok=True)
        os.symlink(self._slave_name, tmp)
        os.replace(tmp, self.link)
        log.info("gateway port %s -> %s", self.link, self._slave_name)

    def wait_reader(self, stop: threading.Event) -> bool:
        poller = select.poll()
        poller.register(self._master, select.POLLHUP)
        while not stop.is_set():
            events = poller.poll(_POLL_S * 1000)
            if not any(ev & select.POLLHUP for _, ev in events):
                return not stop.wait(self._settle_s)
            time.sleep(_POLL_S)
        return False

    def write(self, data: bytes, stop: threading.Event) -> bool:
        view = memoryview(data)
        poller = select.poll()
        poller.register(self._master, select.POLLOUT)
        while view:
            try:
                view = view[os.write(self._master, view) :]
            except BlockingIOError:
                if stop.is_set():
                    return False
                poller.poll(_POLL_S * 1000)
        return True

    def drain(self, timeout_s: float) -> int:
        fd = os.open(self._slave_name, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            deadline = time.monotonic() + timeout_s
            quiet_since = None
            while True:
                pending = _ioctl_int(fd, termios.FIONREAD)
                now = time.monotonic()
                if pending:
                    quiet_since = None
                elif quiet_since is None:
                    quiet_since = now
                # Bytes may sit in the tty's flip buffer that FIONREAD does not count:
                # an empty queue must stay empty for a while.
                if quiet_since is not None and now - quiet_since >= 0.05:
                    return 0
                if now >= deadline:
                    return pending
                time.sleep(0.005)
        finally:
            os.close(fd)

    def close(self) -> None:
        if self._master >= 0:
            os.close(self._master)
            self._master = -1
        self.link.unlink(missing_ok=True)


def _ioctl_int(fd: int, request: int) -> int:
    return int(struct.unpack("i", fcntl.ioctl(fd, request, b"\0\0\0\0"))[0])


class _TcpEndpoint:
    """One gateway on a loopback TCP port; a disconnect drops the client and stops listening."""

    def __init__(self, host: str, port: int, settle_s: float) -> None:
        self._host, self._port, self._settle_s = host, port, settle_s
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        self.url = ""

    def open(self) -> None:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self._host, self._port))
        listener.listen(1)
        listener.settimeout(_POLL_S)
        self._port = listener.getsockname()[1]
        self._listener = listener
        self.url = f"socket://{self._host}:{self._port}"

    def wait_reader(self, stop: threading.Event) -> bool:
        assert self._listener is not None
        while not stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            conn.settimeout(_POLL_S * 10)
            self._conn = conn
            return not stop.wait(self._settle_s)
        return False

    def write(self, data: bytes, stop: threading.Event) -> bool:
        assert self._conn is not None
        view = memoryview(data)
        while view:
            try:
                view = view[self._conn.send(view) :]
            except TimeoutError:
                if stop.is_set():
                    return False
            except OSError as err:
                log.warning("%s: client went away (%s), bytes may be lost", self.url, err)
                return False
        return True

    def drain(self, timeout_s: float) -> int:
        # Once the peer has acknowledged every byte (empty send queue: SIOCOUTQ, which is
        # TIOCOUTQ's number on Linux) the bytes sit in the reader's kernel and survive a close.
        if self._conn is None:
            return 0
        deadline = time.monotonic() + timeout_s
        while (pending := _ioctl_int(self._conn.fileno(), termios.TIOCOUTQ)) > 0:
            if time.monotonic() >= deadline:
                return pending
            time.sleep(0.005)
        return 0

    def close(self) -> None:
        for sock in (self._conn, self._listener):
            if sock is not None:
                sock.close()
        self._conn = self._listener = None


class _Player(threading.Thread):
    """Plays one gateway's stream on its endpoint, following the shared clock."""

    def __init__(
        self, gateway: str, stream: GatewayStream, endpoint: _Endpoint, clock: _Clock
    ) -> None:
        super().__init__(name=f"serve-{gateway}", daemon=True)
        self.gateway, self.stream, self.endpoint, self.clock = gateway, stream, endpoint, clock
        self.opened = threading.Event()
        self.attached = threading.Event()
        self.played = threading.Event()
        self.error: Exception | None = None
        self.chunks = self.lines = self.bytes = self.unread = self.connections = 0
        self.progress: list[tuple[int, int]] = []
        self.dump: BinaryIO | None = None

    def run(self) -> None:
        try:
            self._run()
        except Exception as err:  # noqa: BLE001 - re-raised by serve_pty in the caller's thread
            self.error = err
            self.clock.stop.set()
        finally:
            self.endpoint.close()
            if self.dump is not None:
                self.dump.close()

    def _run(self) -> None:
        stop = self.clock.stop
        self.endpoint.open()
        self.opened.set()
        if not self._attach() or not _wait(self.clock.started, stop):
            return
        pending = list(self.stream.disconnects)
        for k, (t_ns, data) in enumerate(self.stream.chunks):
            while pending and pending[0][0] <= t_ns:
                if not self._disconnect(*pending.pop(0)):
                    return
            if not self.clock.sleep_until(t_ns) or not self.endpoint.write(data, stop):
                return
            self._count(k, data)
        for start_ns, end_ns in pending:
            if not self._disconnect(start_ns, end_ns):
                return
        self.unread += self.endpoint.drain(self.clock.drain_timeout_s)
        self.played.set()
        _wait(self.clock.hold, stop)

    def _attach(self) -> bool:
        if not self.endpoint.wait_reader(self.clock.stop):
            return False
        self.connections += 1
        self.attached.set()
        return True

    def _disconnect(self, start_ns: int, end_ns: int) -> bool:
        if not self.clock.sleep_until(start_ns):
            return False
        self.unread += self.endpoint.drain(self.clock.drain_timeout_s)
        self.endpoint.close()
        log.info("%s: disconnected", self.gateway)
        if not self.clock.sleep_until(end_ns):
            return False
        self.endpoint.open()
        return self._attach()

    def _count(self, k: int, data: bytes) -> None:
        self.chunks += 1
        self.lines += int(self.stream.chunk_lines[k])
        self.bytes += len(data)
        self.progress.append((time.time_ns(), self.bytes))
        if self.dump is not None:
            self.dump.write(data)
            self.dump.flush()

    def report(self) -> GatewayReport:
        return GatewayReport(
            gateway=self.gateway,
            url=self.endpoint.url,
            chunks_written=self.chunks,
            lines_written=self.lines,
            bytes_written=self.bytes,
            connections=self.connections,
            bytes_unread=self.unread,
            complete=self.chunks == len(self.stream.chunks),
            progress=self.progress,
        )


class _Clock:
    """Maps stream time to wall time, scaled by speed, from the moment playback starts."""

    def __init__(self, t0_ns: int, speed: float, stop: threading.Event, hold: threading.Event):
        self.t0_ns, self.speed = t0_ns, speed
        self.stop, self.hold = stop, hold
        self.started = threading.Event()
        self.wall0 = 0.0
        self.drain_timeout_s = 5.0

    def start(self) -> None:
        self.wall0 = time.monotonic()
        self.started.set()

    def sleep_until(self, t_ns: int) -> bool:
        """Return False when stopped before stream time ``t_ns`` is reached."""
        delay = self.wall0 + (t_ns - self.t0_ns) / 1e9 / self.speed - time.monotonic()
        if delay > 0:
            return not self.stop.wait(delay)
        return not self.stop.is_set()


def serve_pty(
    streams: dict[str, GatewayStream],
    *,
    speed: float = 1.0,
    link_dir: Path | None = None,
    on_ready: Callable[[dict[str, str]], None] | None = None,
    on_played: Callable[[ServeReport], None] | None = None,
    transport: Transport = Transport.PTY,
    host: str = "127.0.0.1",
    dump_dir: Path | None = None,
    stop: threading.Event | None = None,
    hold: threading.Event | None = None,
    settle_s: float = 0.1,
    drain_timeout_s: float = 5.0,
) -> ServeReport:
    """Return what was delivered after playing every gateway's stream on its own port.

    streams : gateway name -> stream (from :func:`workbench.sim.link.deliver`).
    speed : stream seconds per wall second (10 plays a minute in 6 s).
    link_dir : where the ``<gateway>`` symlinks go (pty); a temporary directory
        when None, removed at the end.
    on_ready : called once with gateway -> URL when every port exists, before
        any reader is attached.
    on_played : called once with the report so far when every stream has been
        written and read (before ``hold`` is waited for).
    dump_dir : when given, ``<gateway>.bin`` there receives exactly the bytes written.
    stop : set it to end early (the report says what was written so far).
    hold : when given, ports stay open after playback until it is set, so a
        reader does not see a final disconnect.
    """
    if not speed > 0:
        raise ServeError(f"speed = {speed} must be > 0")
    stop = stop or threading.Event()
    hold = hold or _set_event()
    t0 = min((s.start_ns for s in streams.values()), default=0)
    clock = _Clock(t0, speed, stop, hold)
    clock.drain_timeout_s = drain_timeout_s
    made_dir = link_dir is None and transport is Transport.PTY
    base = _link_dir(link_dir, transport)
    players = [
        _Player(gw, s, _endpoint(gw, transport, base, host, settle_s), clock)
        for gw, s in streams.items()
    ]
    _prepare_dumps(players, dump_dir)
    wall_start = time.monotonic()
    try:
        for p in players:
            p.start()
        if _wait_all(players, "opened", stop) and on_ready is not None:
            on_ready({p.gateway: p.endpoint.url for p in players})
        if _wait_all(players, "attached", stop):
            clock.start()
        if _wait_all(players, "played", stop) and on_played is not None:
            on_played(_report(players, wall_start))
        for p in players:
            while p.is_alive():
                p.join(0.1)
    finally:
        stop.set()
        hold.set()
        for p in players:
            p.join()
        if made_dir:
            shutil.rmtree(base, ignore_errors=True)
    _raise_first_error(players)
    return _report(players, wall_start)


def _report(players: list[_Player], wall_start: float) -> ServeReport:
    return ServeReport({p.gateway: p.report() for p in players}, time.monotonic() - wall_start)


def _wait(event: threading.Event, stop: threading.Event) -> bool:
    """Return True once ``event`` is set, False if ``stop`` is set first."""
    while not event.wait(_POLL_S):
        if stop.is_set():
            return False
    return True


def _set_event() -> threading.Event:
    event = threading.Event()
    event.set()
    return event


def _link_dir(link_dir: Path | None, transport: Transport) -> Path:
    if transport is Transport.TCP:
        return Path(".")
    if link_dir is None:
        return Path(tempfile.mkdtemp(prefix="uwb-sim-"))
    try:
        link_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ServeError(f"cannot create link directory {link_dir}: {err.strerror}") from err
    if not os.access(link_dir, os.W_OK):
        raise ServeError(f"link directory {link_dir} is not writable")
    return link_dir


def _endpoint(
    gateway: str, transport: Transport, link_dir: Path, host: str, settle_s: float
) -> _Endpoint:
    if not _NAME_RE.match(gateway):
        raise ServeError(f"gateway name {gateway!r} is not 1-64 of [A-Za-z0-9_.-]")
    if transport is Transport.TCP:
        return _TcpEndpoint(host, 0, settle_s)
    return _PtyEndpoint(gateway, link_dir, settle_s)


def _prepare_dumps(players: list[_Player], dump_dir: Path | None) -> None:
    if dump_dir is None:
        return
    dump_dir.mkdir(parents=True, exist_ok=True)
    for p in players:
        p.dump = (dump_dir / f"{p.gateway}.bin").open("wb")


def _wait_all(players: list[_Player], what: str, stop: threading.Event) -> bool:
    """Return True once every player's ``what`` event is set, False if stopped first."""
    for p in players:
        event: threading.Event = getattr(p, what)
        while not event.wait(_POLL_S):
            if stop.is_set() or not p.is_alive():
                return False
    return True


def _raise_first_error(players: list[_Player]) -> None:
    for p in players:
        if isinstance(p.error, OSError):
            raise ServeError(f"gateway {p.gateway}: {p.error}") from p.error
        if p.error is not None:
            raise p.error
