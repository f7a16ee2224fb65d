"""Serial ports: naming gateways, opening pyserial URLs, and one reader thread per port.

A reader thread does chunked reads (never ``readline``: pyserial reads one
byte per system call there), stamps each chunk with the host receive time
(``time.time_ns()`` right after the read returns) and hands it to the writer
through a queue. When the port fails it reports a disconnect and reopens it
with exponential backoff; a port missing at start is retried the same way.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import logging
import os
import queue
import re
import select
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import serial
from serial import rfc2217
from serial.urlhandler import protocol_socket

from recorders.errors import PortError

log = logging.getLogger(__name__)

#: Gateways talk 921600 8N1 (PROTOCOL.md); irrelevant on USB-CDC and ptys.
BAUD = 921600
#: A read returns at least this often, so stop requests are seen promptly.
READ_TIMEOUT_S = 0.1
#: Chunk size for transports whose ``in_waiting`` is not a byte count (socket://).
SOCKET_READ_BYTES = 1 << 16

_LABEL_RE = re.compile(r"[A-Za-z0-9_.-]{1,32}\Z")
_MISSING_ERRNOS = {
    errno.ENOENT, errno.ENODEV, errno.ENXIO, errno.EIO, errno.EBUSY, errno.EAGAIN,
    errno.ECONNREFUSED, errno.ECONNRESET, errno.ECONNABORTED, errno.EHOSTUNREACH,
    errno.ENETUNREACH, errno.ETIMEDOUT, errno.EHOSTDOWN,
}


@dataclass(frozen=True, slots=True)
class PortSpec:
    """One gateway to record: its stable label and the pyserial URL or device path."""

    gateway: str
    url: str


def parse_port_args(args: list[str]) -> list[PortSpec]:
    """Return one spec per ``--port`` argument (``URL`` or ``LABEL=URL``); labels are unique.

    Without a label, a device path is named by its basename (``/dev/ttyACM0`` ->
    ``ttyACM0``, a symlink ``links/A1`` -> ``A1``), a network URL by host and
    port (``socket://10.0.0.5:4001`` -> ``10.0.0.5-4001``), anything else
    ``gw<index>``. The node identity comes from the lines, never from the label.
    """
    specs: list[PortSpec] = []
    for index, arg in enumerate(args):
        label, sep, url = arg.partition("=")
        if not (sep and _LABEL_RE.match(label) and url):
            label, url = _default_label(arg, index), arg
        if not url.strip():
            raise PortError("a --port argument is empty")
        specs.append(PortSpec(label, url))
    _check_unique(specs)
    return specs


def _default_label(url: str, index: int) -> str:
    if "://" not in url:
        name = Path(url).name
        return name if _LABEL_RE.match(name) else f"gw{index}"
    parts = urlsplit(url)
    if parts.scheme in ("socket", "rfc2217") and parts.hostname:
        label = f"{parts.hostname}-{parts.port}" if parts.port else parts.hostname
        if _LABEL_RE.match(label):
            return label
    return f"gw{index}"


def _check_unique(specs: list[PortSpec]) -> None:
    seen: dict[str, PortSpec] = {}
    for spec in specs:
        other = seen.get(spec.gateway)
        if other is not None:
            if other.url == spec.url:
                raise PortError(f"port {spec.url} is given twice")
            raise PortError(
                f"ports {other.url} and {spec.url} would both be gateway {spec.gateway!r};"
                " name them with --port LABEL=URL"
            )
        seen[spec.gateway] = spec


class _KeepInputOnOpen:
    """Mixin: open() keeps bytes already queued instead of flushing them.

    pyserial flushes the input at open (tcflush on a tty, read-and-discard on
    socket://, a purge request over rfc2217); for a recorder that must not
    lose what a gateway sent, those bytes are data, not noise.
    """

    _keep_input = False

    def open(self) -> None:
        self._keep_input = True
        try:
            super().open()  # type: ignore[misc]
        finally:
            self._keep_input = False

    def reset_input_buffer(self) -> None:
        if not self._keep_input:
            super().reset_input_buffer()  # type: ignore[misc]

    def _reset_input_buffer(self) -> None:
        if not self._keep_input:
            super()._reset_input_buffer()  # type: ignore[misc]


class _DeviceSerial(_KeepInputOnOpen, serial.Serial):  # type: ignore[misc]
    """A local device (tty, pty, USB-CDC)."""


class _SocketSerial(_KeepInputOnOpen, protocol_socket.Serial):  # type: ignore[misc]
    """A raw TCP gateway, ``socket://host:port``."""

    def read(self, size: int = 1) -> bytes:
        """Return what one receive yields (at most ``size`` bytes, b"" after the timeout).

        pyserial's own read gathers up to ``size`` bytes over several receives
        and drops them when the peer closes in between; here bytes that
        arrived before a close are always returned before the error.
        """
        if not self.is_open:
            raise serial.PortNotOpenError()
        return self._receive(size, self._timeout)

    def read_now(self, size: int = SOCKET_READ_BYTES) -> bytes:
        """Return the bytes already received (b"" when none), without waiting."""
        return self._receive(size, 0.0)

    def _receive(self, size: int, timeout_s: float | None) -> bytes:
        ready, _, _ = select.select([self._socket], [], [], timeout_s)
        if not ready:
            return b""
        try:
            data = self._socket.recv(size)
        except BlockingIOError:
            return b""
        except OSError as err:
            raise serial.SerialException(f"read failed: {err}") from err
        if not data:
            raise serial.SerialException("socket disconnected")
        return bytes(data)


class _Rfc2217Serial(_KeepInputOnOpen, rfc2217.Serial):  # type: ignore[misc]
    """A remote serial port behind ser2net or another RFC 2217 server."""


_BY_SCHEME: dict[str, type[serial.SerialBase]] = {
    "socket": _SocketSerial,
    "rfc2217": _Rfc2217Serial,
}


class OpenFailure(enum.Enum):
    """Why a port did not open: worth retrying (missing for now) or never going to work."""

    MISSING = "missing"
    FATAL = "fatal"


def open_port(url: str) -> serial.SerialBase:
    """Return the open port at ``url`` (device path or pyserial URL).

    Raises PortError for what can never work (unknown URL scheme, a directory,
    not a tty, permission denied) and OSError (or SerialException) otherwise.
    """
    scheme = url.partition("://")[0] if "://" in url else ""
    if not scheme:
        if os.path.isdir(url):
            raise PortError(f"port {url} is a directory, not a serial device")
        ser: serial.SerialBase = _DeviceSerial()
    elif scheme in _BY_SCHEME:
        _check_network_url(url)
        ser = _BY_SCHEME[scheme]()
    else:
        try:
            ser = serial.serial_for_url(url, do_not_open=True)
        except ValueError as err:
            raise PortError(f"bad port URL {url!r}: {err}") from err
    ser.port = url
    ser.baudrate = BAUD
    ser.timeout = READ_TIMEOUT_S
    ser.open()
    return ser


def _check_network_url(url: str) -> None:
    parts = urlsplit(url)
    if parts.scheme not in ("socket", "rfc2217"):
        return
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise PortError(f"bad port URL {url!r}: expected {parts.scheme}://HOST:PORT")


def classify(err: BaseException) -> OpenFailure:
    """Return whether an open error is worth retrying (the device may come back)."""
    if isinstance(err, PortError):
        return OpenFailure.FATAL
    for cause in _chain(err):
        if isinstance(cause, socket.gaierror):
            return OpenFailure.FATAL
        if isinstance(cause, (TimeoutError, ConnectionError)):
            return OpenFailure.MISSING
        code = getattr(cause, "errno", None)
        if code is None and cause.args and isinstance(cause.args[0], int):
            code = cause.args[0]  # termios.error carries (errno, text) as args
        if isinstance(code, int):
            return OpenFailure.MISSING if code in _MISSING_ERRNOS else OpenFailure.FATAL
    return OpenFailure.FATAL


def _chain(err: BaseException) -> list[BaseException]:
    out: list[BaseException] = []
    cur: BaseException | None = err
    while cur is not None and cur not in out:
        out.append(cur)
        cur = cur.__cause__ or cur.__context__
    return out


def describe(err: BaseException) -> str:
    """Return a short, one-line reason for a port error (the innermost system error's text)."""
    for cause in reversed(_chain(err)):
        if isinstance(cause, serial.SerialException):
            continue
        if isinstance(cause, OSError) and cause.strerror:
            return cause.strerror
        if len(cause.args) == 2 and isinstance(cause.args[0], int):
            return str(cause.args[1])  # termios.error: (errno, text)
    text = " ".join(str(err).split())
    if text.startswith("device reports readiness to read but returned no data"):
        return "device disconnected"  # pyserial's text for a pty or USB device gone away
    return text or type(err).__name__


@dataclass(frozen=True, slots=True)
class Chunk:
    """Bytes read from a gateway, stamped with the host receive time."""

    gateway: str
    t_ns: int
    data: bytes


@dataclass(frozen=True, slots=True)
class Idle:
    """A read of a gateway that found nothing until ``t_ns``: every byte it sent before
    then has been queued (a live pipeline's watermark for a quiet gateway)."""

    gateway: str
    t_ns: int


@dataclass(frozen=True, slots=True)
class LinkChange:
    """A gateway's port went away (``up`` False, with a reason) or came back."""

    gateway: str
    t_ns: int
    up: bool
    reason: str = ""


class PortState(enum.StrEnum):
    """What a reader thread is doing, for the status display."""

    WAITING = "waiting"  # never opened yet
    CONNECTED = "connected"
    RECONNECTING = "reconnecting"
    STOPPED = "stopped"


class Backoff:
    """Exponential retry delays: first, 2x each time, capped; reset after a success."""

    def __init__(self, first_s: float = 0.05, cap_s: float = 1.0) -> None:
        self.first_s, self.cap_s = first_s, cap_s
        self.next_s = first_s

    def delay(self) -> float:
        """Return the delay before the next attempt, and grow it."""
        d = self.next_s
        self.next_s = min(self.cap_s, self.next_s * 2)
        return d

    def reset(self) -> None:
        """Start over at the first delay."""
        self.next_s = self.first_s


class PortReader(threading.Thread):
    """Reads one port until stopped, surviving disconnects; puts Chunk / LinkChange on ``out``."""

    def __init__(
        self,
        spec: PortSpec,
        out: queue.Queue[Chunk | LinkChange | Idle],
        stop: threading.Event,
        first: serial.SerialBase | None = None,
        backoff: Backoff | None = None,
        first_error: str = "",
        idle_s: float | None = None,
    ) -> None:
        super().__init__(name=f"read-{spec.gateway}", daemon=True)
        self.spec, self.out, self.stop = spec, out, stop
        self.backoff = backoff or Backoff()
        self.state = PortState.CONNECTED if first is not None else PortState.WAITING
        self.last_data_s = time.monotonic()  # monotonic time of the last byte (or of opening)
        self.last_error = first_error  # why ``first`` is None (already warned about)
        self.connections = 0 if first is None else 1
        self._ser = first
        self._warned = bool(first_error)
        #: live: reads time out after this and put an :class:`Idle` (None: no Idle items)
        self.idle_s = idle_s

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                if self._ser is None and not self._reopen():
                    break
                assert self._ser is not None
                reason = self._pump(self._ser)
                self._close()
                if reason is None:
                    break
                self.last_error = reason
                self.state = PortState.RECONNECTING
                log.warning("gateway %s: port %s lost (%s); reconnecting",
                            self.spec.gateway, self.spec.url, reason)
                self.out.put(LinkChange(self.spec.gateway, time.time_ns(), False, reason))
        finally:
            self._close()
            self.state = PortState.STOPPED

    def _reopen(self) -> bool:
        """Return True once the port is open again, False when stopped first."""
        while not self.stop.is_set():
            try:
                self._ser = open_port(self.spec.url)
            except (OSError, serial.SerialException, PortError) as err:
                self._note_failure(err)
                self.stop.wait(self.backoff.delay())
                continue
            self.backoff.reset()
            self.connections += 1
            self.last_data_s = time.monotonic()
            if self.state is PortState.RECONNECTING:
                self.out.put(LinkChange(self.spec.gateway, time.time_ns(), True))
                log.warning("gateway %s: port %s is back", self.spec.gateway, self.spec.url)
            elif self._warned:
                log.warning("gateway %s: port %s is available", self.spec.gateway, self.spec.url)
            self.state = PortState.CONNECTED
            self._warned = False
            return True
        return False

    def _note_failure(self, err: BaseException) -> None:
        self.last_error = describe(err)
        if not self._warned:
            log.warning("gateway %s: port %s not available (%s); retrying",
                        self.spec.gateway, self.spec.url, self.last_error)
            self._warned = True

    def _pump(self, ser: serial.SerialBase) -> str | None:
        """Return why the port failed, or None when stopped; forwards every byte read."""
        by_socket = isinstance(ser, protocol_socket.Serial)
        put, gateway, idle = self.out.put, self.spec.gateway, self.idle_s is not None
        try:
            if self.idle_s is not None:
                ser.timeout = self.idle_s
            while not self.stop.is_set():
                size = SOCKET_READ_BYTES if by_socket else max(1, ser.in_waiting)
                data = ser.read(size)
                if data:
                    put(Chunk(gateway, time.time_ns(), data))
                    self.last_data_s = time.monotonic()
                elif idle:
                    put(Idle(gateway, time.time_ns()))
            self._drain(ser, by_socket)
        except (OSError, serial.SerialException) as err:
            return describe(err)
        return None

    def _drain(self, ser: serial.SerialBase, by_socket: bool) -> None:
        """Forward what the kernel already holds when a stop is requested."""
        gateway = self.spec.gateway
        if isinstance(ser, _SocketSerial):
            while data := ser.read_now():
                self.out.put(Chunk(gateway, time.time_ns(), data))
        elif not by_socket:
            while (waiting := ser.in_waiting) > 0:
                self.out.put(Chunk(gateway, time.time_ns(), ser.read(waiting)))

    def _close(self) -> None:
        if self._ser is not None:
            with contextlib.suppress(OSError, serial.SerialException):
                self._ser.close()
            self._ser = None
