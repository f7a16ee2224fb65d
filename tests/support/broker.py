"""A real MQTT broker for tests: amqtt (pure Python, from pip) in a subprocess on loopback.

``running_broker(tmp_path)`` starts one on a free port and stops it afterwards; ``kill``
and ``start`` stop and restart it on the same port, as a broker crash would. A subprocess
rather than a thread: amqtt's in-process shutdown can hang (shared/ECOSYSTEM.md).
A ``Subscriber`` collects what arrives, reconnecting like a real client.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt

HOST = "127.0.0.1"
_CONFIG = """\
listeners:
  default:
    type: tcp
    bind: {host}:{port}
plugins:
  amqtt.plugins.authentication.AnonymousAuthPlugin:
    allow_anonymous: true
"""


def free_port() -> int:
    """Return a TCP port on loopback that nothing listens on (now)."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def _amqtt() -> str:
    """Return the amqtt console script of this environment."""
    beside = Path(sys.executable).parent / "amqtt"
    found = str(beside) if beside.exists() else shutil.which("amqtt")
    if found is None:
        raise RuntimeError("amqtt is not installed: pip install -e '.[test]'")
    return found


def accepts(port: int) -> bool:
    """Return whether something accepts TCP connections on loopback ``port``."""
    try:
        socket.create_connection((HOST, port), timeout=0.2).close()
    except OSError:
        return False
    return True


class Broker:
    """An amqtt broker process on ``HOST:port``; its output goes to ``workdir/broker.log``."""

    def __init__(self, workdir: Path, port: int | None = None) -> None:
        self.port = port or free_port()
        self.workdir = workdir
        self.config = workdir / "broker.yaml"
        self.config.write_text(_CONFIG.format(host=HOST, port=self.port))
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        """Return the broker's mqtt:// URL with the base topic ``uwb``."""
        return f"mqtt://{HOST}:{self.port}/uwb"

    def start(self, timeout_s: float = 15.0) -> None:
        """Start the broker and return once it accepts connections."""
        with open(self.workdir / "broker.log", "ab") as out:
            self._proc = subprocess.Popen(
                [_amqtt(), "-c", str(self.config)], stdout=out, stderr=subprocess.STDOUT
            )
        deadline = time.monotonic() + timeout_s
        while not accepts(self.port):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                log = (self.workdir / "broker.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"amqtt did not start on port {self.port}:\n{log}")
            time.sleep(0.05)

    def kill(self) -> None:
        """Kill the broker at once (SIGKILL), as a crash would, and wait until it is gone."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.send_signal(signal.SIGKILL)
            self._proc.wait(10)
        self._proc = None

    def stop(self) -> None:
        """Stop the broker (SIGTERM, then SIGKILL after 5 s)."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5)
        self._proc = None


@contextmanager
def running_broker(workdir: Path) -> Iterator[Broker]:
    """Yield a started Broker; stop it afterwards whatever happened."""
    broker = Broker(workdir)
    broker.start()
    try:
        yield broker
    finally:
        broker.stop()


class StalledBroker:
    """A TCP server that accepts one MQTT client, acknowledges it, then reads nothing more.

    Its receive buffer is small, so the client's socket soon stops taking bytes: what a
    broker that hangs, or a link that stalls, does to a publisher.
    """

    def __init__(self) -> None:
        self._server = socket.socket()
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self._server.bind((HOST, 0))
        self._server.listen(1)
        self.port = int(self._server.getsockname()[1])
        self._conns: list[socket.socket] = []
        threading.Thread(target=self._serve, daemon=True).start()

    @property
    def url(self) -> str:
        """Return the server's mqtt:// URL with the base topic ``uwb``."""
        return f"mqtt://{HOST}:{self.port}/uwb"

    def close(self) -> None:
        """Close the server and the connection it holds."""
        for s in (self._server, *self._conns):
            s.close()

    def _serve(self) -> None:
        try:
            conn, _ = self._server.accept()
        except OSError:  # closed before a client came
            return
        self._conns.append(conn)
        conn.recv(4096)  # the CONNECT packet: the client sends nothing else before CONNACK
        conn.sendall(b"\x20\x02\x00\x00")  # CONNACK: accepted, no session present


class Subscriber:
    """A paho client subscribed to ``topic`` that keeps every message, reconnecting itself."""

    def __init__(self, port: int, topic: str = "uwb/#") -> None:
        self.messages: list[tuple[str, dict[str, Any]]] = []
        self._lock = threading.Lock()
        self._subscribed = threading.Event()
        self._topic = topic
        self._client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2)
        self._client.reconnect_delay_set(0.1, 0.2)  # type: ignore[arg-type]
        self._client.on_connect = self._on_connect
        self._client.on_subscribe = self._on_subscribe
        self._client.on_message = self._on_message
        self._client.connect_async(HOST, port, keepalive=5)
        self._client.loop_start()

    def wait_subscribed(self, timeout_s: float = 10.0) -> None:
        """Return once the broker has granted the subscription; else AssertionError."""
        assert self._subscribed.wait(timeout_s), "the subscriber did not get its subscription"
        self._subscribed.clear()

    def wait_count(self, n: int, timeout_s: float = 10.0) -> list[tuple[str, dict[str, Any]]]:
        """Return the messages once at least ``n`` arrived, or what arrived by the timeout."""
        deadline = time.monotonic() + timeout_s
        while len(self.messages) < n and time.monotonic() < deadline:
            time.sleep(0.02)
        with self._lock:
            return list(self.messages)

    def close(self) -> None:
        """Disconnect and stop the network thread."""
        self._client.disconnect()
        self._client.loop_stop()

    def _on_connect(self, client: mqtt.Client, *_: Any) -> None:
        client.subscribe(self._topic, qos=1)

    def _on_subscribe(self, *_: Any) -> None:
        self._subscribed.set()

    def _on_message(self, client: mqtt.Client, userdata: Any, msg: mqtt.MQTTMessage) -> None:
        with self._lock:
            self.messages.append((msg.topic, json.loads(msg.payload, parse_constant=_no_nan)))


def _no_nan(name: str) -> Any:
    """Refuse NaN and Infinity, which strict JSON has not (json.loads would accept them)."""
    raise ValueError(f"not strict JSON: {name}")
