"""The MQTT sink: each fix as one JSON message to ``TOPIC/<method>/<tag>`` (docs/recording.md).

paho-mqtt runs its network thread (``loop_start``) and reconnects by itself with a
doubling delay (``reconnect_delay_set``); the first connection is made on that thread
too, so a broker that is not up yet is waited for, not an error. Nothing here waits for
the broker on the caller's thread:

* ``MqttFixSink.offer`` encodes the batch and puts it in a bounded drop-oldest outbox.
* The outbox's worker calls ``MqttPublisher.publish``. While disconnected that refuses
  the message at once (paho would hold QoS 0 messages nowhere, and QoS 1 ones without
  bound). While connected it waits only when ``max_inflight`` messages are still in
  paho's buffers (a broker that reads slowly); meanwhile the outbox evicts the oldest.
* Messages paho had accepted but could not write before the connection broke are
  counted as lost when paho reports them so (at the reconnect, or at close).
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass

import paho.mqtt.client as mqtt
import pandas as pd

from workbench.live.errors import MqttUrlError
from workbench.live.fixes import EncodedFix, encode_fixes
from workbench.live.target import MqttTarget, fix_topic, parse_mqtt_url
from workbench.model.errors import OutputOptionsError
from workbench.model.outbox import DEFAULT_CAPACITY, Outbox
from workbench.model.sinks import SinkCounts

log = logging.getLogger(__name__)

#: Messages accepted by paho but not yet written to the socket, at most.
DEFAULT_MAX_INFLIGHT = 1000
#: Reconnect delays: the first retry after this long, doubling up to the maximum, s.
DEFAULT_RECONNECT_MIN_S = 0.5
DEFAULT_RECONNECT_MAX_S = 5.0
#: MQTT keep-alive, s: a silent broker is noticed after about 1.5 times this.
DEFAULT_KEEPALIVE_S = 15
#: A broker that cannot be reached is logged at most this often, s.
_LOG_EVERY_S = 10.0
_WAIT_STEP_S = 0.05


@dataclass(frozen=True, slots=True)
class MqttOptions:
    """How an MQTT sink queues and connects.

    ``capacity``: fixes kept pending in the outbox at most (the oldest are dropped beyond
    it); ``max_inflight``: messages handed to paho but not yet written to the socket, at
    most; ``reconnect_min_s``/``reconnect_max_s``: the first retry after a lost or failed
    connection, doubling up to the maximum; ``keepalive_s``: the MQTT keep-alive.
    """

    capacity: int = DEFAULT_CAPACITY
    max_inflight: int = DEFAULT_MAX_INFLIGHT
    reconnect_min_s: float = DEFAULT_RECONNECT_MIN_S
    reconnect_max_s: float = DEFAULT_RECONNECT_MAX_S
    keepalive_s: int = DEFAULT_KEEPALIVE_S

    def __post_init__(self) -> None:
        if self.capacity < 1 or self.max_inflight < 1:
            raise OutputOptionsError(
                f"capacity and max_inflight must be >= 1, got {self.capacity}, {self.max_inflight}"
            )
        if not 0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise OutputOptionsError(
                "reconnect delays must be 0 < min <= max, got "
                f"{self.reconnect_min_s}, {self.reconnect_max_s}"
            )
        if self.keepalive_s < 1:
            raise OutputOptionsError(f"keepalive_s must be >= 1, got {self.keepalive_s}")


def resolve_target(target: MqttTarget) -> None:
    """Return if the broker's host name resolves; else MqttUrlError naming it."""
    try:
        socket.getaddrinfo(target.host, target.port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as err:
        raise MqttUrlError(
            f"unknown MQTT broker host {target.host!r} in {target.url}: check the name"
        ) from err


class MqttPublisher:
    """A paho client that publishes without waiting for the broker; see the module doc.

    ``publish`` runs on one thread at a time (the outbox's worker).
    """

    def __init__(self, target: MqttTarget, options: MqttOptions | None = None) -> None:
        opts = options or MqttOptions()
        self.target = target
        self._max_inflight = opts.max_inflight
        self._keepalive_s = opts.keepalive_s
        self._inflight: deque[mqtt.MQTTMessageInfo] = deque()
        self._cond = threading.Condition()
        self._connected = threading.Event()
        self._closing = False
        self._lost = 0
        self._connects = 0
        self._last_fail_log = -_LOG_EVERY_S
        client_id = f"uwb-workbench-{os.getpid()}-{secrets.token_hex(3)}"
        self._client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, protocol=mqtt.MQTTv311
        )
        # paho's delays are whole seconds in its signature but are used as floats
        self._client.reconnect_delay_set(opts.reconnect_min_s, opts.reconnect_max_s)  # type: ignore[arg-type]
        self._client.max_queued_messages_set(opts.max_inflight)  # bounds paho's QoS 1 store
        self._client.on_connect = self._on_connect
        self._client.on_connect_fail = self._on_connect_fail
        self._client.on_disconnect = self._on_disconnect
        self._client.on_publish = self._on_publish

    def start(self) -> None:
        """Start the network thread, which connects (and reconnects) in the background."""
        self._client.connect_async(self.target.host, self.target.port, self._keepalive_s)
        self._client.loop_start()

    @property
    def connected(self) -> bool:
        """Return whether the broker has accepted the connection and it is not known lost."""
        return self._connected.is_set()

    @property
    def connects(self) -> int:
        """Return how many times the broker accepted a connection (1 + reconnects)."""
        return self._connects

    @property
    def inflight(self) -> int:
        """Return the messages handed to paho and not yet known written or lost."""
        with self._cond:
            self._reap()
            return len(self._inflight)

    @property
    def lost(self) -> int:
        """Return the messages paho accepted but reported undelivered (connection broke)."""
        with self._cond:
            self._reap()
            return self._lost

    def publish(self, topic: str, payload: bytes) -> bool:
        """Return whether the message was handed to paho; False at once while disconnected.

        Waits (on the calling worker thread only) while ``max_inflight`` messages are not
        yet written to the socket.
        """
        with self._cond:
            self._reap()
            while len(self._inflight) >= self._max_inflight:
                if self._closing or not self._connected.is_set():
                    return False
                self._cond.wait(_WAIT_STEP_S)
                self._reap()
        if self._closing or not self._connected.is_set():
            return False
        info = self._client.publish(topic, payload, qos=self.target.qos)
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            return False
        with self._cond:
            self._inflight.append(info)
        return True

    def close(self, timeout_s: float) -> None:
        """Disconnect after waiting at most ``timeout_s`` for the messages still in paho.

        A broker that takes nothing by then has its connection cut rather than closed
        (paho's network thread would wait for the keep-alive to give up).
        """
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            self._closing = True
            self._reap()
            while self._inflight and self._connected.is_set() and time.monotonic() < deadline:
                self._cond.wait(_WAIT_STEP_S)
                self._reap()
            stalled = bool(self._inflight)
            self._lost += len(self._inflight)  # never written: they die with the client
            self._inflight.clear()
        self._client.disconnect()
        sock = self._client.socket()
        if stalled and isinstance(sock, socket.socket):
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes the network thread, which then stops
            except OSError:
                pass  # already closed
        self._client.loop_stop()
        self._connected.clear()

    def _reap(self) -> None:
        """Drop the resolved messages from the head of the in-flight queue (lock held)."""
        while self._inflight:
            info = self._inflight[0]
            try:
                # rc turns to MQTT_ERR_CONN_LOST when paho discards a QoS 0 message at reconnect
                done = info.rc == mqtt.MQTT_ERR_SUCCESS and info.is_published()
                lost = info.rc != mqtt.MQTT_ERR_SUCCESS
            except (RuntimeError, ValueError):  # is_published raises for a failed message
                done, lost = False, True
            if not (done or lost):
                return
            self._inflight.popleft()
            self._lost += lost

    # ------------------------------------------------------------ paho callbacks (its thread)

    def _on_connect(
        self,
        client: mqtt.Client,
        userdata: object,
        flags: mqtt.ConnectFlags,
        reason: mqtt.ReasonCode,
        properties: mqtt.Properties | None,
    ) -> None:
        if reason.is_failure:
            self._log_fail(f"refused the connection: {reason}")
            return
        self._connects += 1
        self._connected.set()
        again = "reconnected to" if self._connects > 1 else "connected to"
        log.info("mqtt: %s %s:%d", again, self.target.host, self.target.port)

    def _on_connect_fail(self, client: mqtt.Client, userdata: object) -> None:
        self._log_fail("is not reachable; retrying")

    def _on_disconnect(
        self,
        client: mqtt.Client,
        userdata: object,
        flags: mqtt.DisconnectFlags,
        reason: mqtt.ReasonCode,
        properties: mqtt.Properties | None,
    ) -> None:
        was = self._connected.is_set()
        self._connected.clear()
        with self._cond:
            self._cond.notify_all()
        if was and not self._closing:
            log.warning(
                "mqtt: connection to %s:%d lost (%s); reconnecting",
                self.target.host,
                self.target.port,
                reason,
            )

    def _on_publish(
        self,
        client: mqtt.Client,
        userdata: object,
        mid: int,
        reason: mqtt.ReasonCode,
        properties: mqtt.Properties,
    ) -> None:
        with self._cond:
            self._cond.notify_all()

    def _log_fail(self, what: str) -> None:
        """Log that the broker could not be reached, at most every _LOG_EVERY_S."""
        now = time.monotonic()
        if now - self._last_fail_log >= _LOG_EVERY_S:
            self._last_fail_log = now
            log.warning("mqtt: the broker %s:%d %s", self.target.host, self.target.port, what)


class MqttFixSink:
    """A FixSink (workbench.live.outputs) publishing each fix to ``TOPIC/<method>/<tag>``.

    Call ``start`` (``open_mqtt_sink`` does).
    """

    def __init__(self, target: MqttTarget, options: MqttOptions | None = None) -> None:
        opts = options or MqttOptions()
        self.target = target
        self._publisher = MqttPublisher(target, opts)
        self._topics: dict[tuple[str, str], str] = {}
        self._outbox: Outbox[tuple[str, bytes]] = Outbox(
            self._send, capacity=opts.capacity, name=self.name
        )

    @property
    def name(self) -> str:
        """Return the target's URL."""
        return self.target.url

    @property
    def publisher(self) -> MqttPublisher:
        """Return the publisher (its connection state and counters)."""
        return self._publisher

    def start(self) -> MqttFixSink:
        """Return self after starting the connection in the background."""
        self._publisher.start()
        return self

    def offer(self, estimates: pd.DataFrame) -> None:
        """Queue a message per row of ``estimates``; never waits for the broker.

        Raises FixTableError for a batch without the estimates columns.
        """
        self.offer_encoded(encode_fixes(estimates))

    def offer_encoded(self, fixes: list[EncodedFix]) -> None:
        """Queue fixes already encoded (``encode_fixes``); never waits for the broker."""
        self._outbox.put_many((self._topic(f.method, f.tag), f.payload) for f in fixes)

    def counts(self) -> SinkCounts:
        """Return the counters now: sent, dropped (all causes), pending, connected."""
        box = self._outbox.counts()
        lost = self._publisher.lost
        return SinkCounts(
            self.name, box.sent - lost, box.dropped + lost, box.pending, self._publisher.connected
        )

    def close(self, timeout_s: float = 2.0) -> SinkCounts:
        """Return the final counters after sending for at most ``timeout_s``, then disconnecting."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        self._outbox.close(timeout_s)
        self._publisher.close(deadline - time.monotonic())
        self._outbox.join(1.0)  # a publish still waiting has been refused by the close
        return self.counts()

    def _topic(self, method: str, tag: str) -> str:
        """Return the topic of a (method, tag), built once."""
        key = (method, tag)
        topic = self._topics.get(key)
        if topic is None:
            topic = self._topics[key] = fix_topic(self.target, method, tag)
        return topic

    def _send(self, message: tuple[str, bytes]) -> bool:
        return self._publisher.publish(*message)


def open_mqtt_sink(url: str, options: MqttOptions | None = None) -> MqttFixSink:
    """Return a started MqttFixSink for ``mqtt://HOST[:PORT]/TOPIC[?qos=0|1]``.

    Raises MqttUrlError for a bad URL or a host name that does not resolve;
    a broker that is down is not an error (it is waited for, and fixes are dropped and
    counted meanwhile).
    """
    target = parse_mqtt_url(url)
    resolve_target(target)
    return MqttFixSink(target, options).start()
