"""Benchmark: the live output's cost per fix, and its throughput to a local MQTT broker.

Prints (figures, not assertions):

* encoding: microseconds per fix for ``fix_messages`` (the dicts) and ``encode_fixes``
  (dicts + JSON) with the standard library and, when installed, orjson;
* the outbox alone: messages/s from ``put_many`` to a sink that takes everything;
* the MQTT sink to a server that discards what it reads (the client's own ceiling), and
  to amqtt on loopback (the broker the tests use, started here in a subprocess):
  messages/s written to the broker's socket, and at a recorder's pace (500 fixes/s)
  with a subscriber counting what it receives; each time the caller's ``publish`` time
  per batch of 10.

amqtt is a pure-Python broker and is slower than mosquitto; the rate it reaches is a
lower bound for production. Run: python benchmarks/bench_live.py [--fixes 20000]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

# The broker fixture and the seeded tables live with the tests; run from the repository root.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support.broker import Subscriber, running_broker  # noqa: E402
from tests.support.estimates import seeded_estimates  # noqa: E402
from workbench.live import fixes  # noqa: E402
from workbench.live.mqtt import MqttOptions, open_mqtt_sink  # noqa: E402
from workbench.live.outputs import LiveOutputs  # noqa: E402
from workbench.model.outbox import Outbox  # noqa: E402

BATCH = 10  # fixes per publish: a gateway batch of 10 tags


def _best_us(fn: object, n: int, repeat: int = 3) -> float:
    """Return the best of ``repeat`` runs of ``fn()``, in microseconds per fix."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t)
    return best / n * 1e6


def bench_encoding(n: int) -> None:
    est = seeded_estimates(n, velocity=True, seed=1)
    print(f"encoding {n} fixes (3-D, with velocity), best of 3:")
    us = _best_us(lambda: fixes.fix_messages(est), n)
    print(f"  fix_messages (dicts)           {us:6.2f} µs/fix")
    orjson = fixes.orjson
    if orjson is not None:
        us = _best_us(lambda: fixes.encode_fixes(est), n)
        print(f"  encode_fixes, orjson {orjson.__version__:9s} {us:6.2f} µs/fix")
    fixes.orjson = None
    try:
        us = _best_us(lambda: fixes.encode_fixes(est), n)
        print(f"  encode_fixes, json (stdlib)    {us:6.2f} µs/fix")
    finally:
        fixes.orjson = orjson
    small = [est.iloc[i : i + BATCH] for i in range(0, min(n, 2000), BATCH)]
    us = _best_us(lambda: [fixes.encode_fixes(b) for b in small], len(small) * BATCH)
    print(f"  encode_fixes in batches of {BATCH}   {us:6.2f} µs/fix (the live path's batch size)")
    size = statistics.mean(len(f.payload) for f in fixes.encode_fixes(est.iloc[:1000]))
    print(f"  message size                   {size:6.0f} bytes")


def bench_outbox(n: int) -> None:
    box: Outbox[int] = Outbox(lambda m: True, capacity=n)
    t = time.perf_counter()
    for i in range(0, n, BATCH):
        box.put_many(range(i, i + BATCH))
    put_s = time.perf_counter() - t
    c = box.close(timeout_s=60)
    total_s = time.perf_counter() - t
    print(f"outbox to a sink that takes everything, {n} messages in batches of {BATCH}:")
    rate = c.sent / total_s
    print(f"  put_many {put_s / n * 1e6:.2f} µs/message; drained at {rate:,.0f} messages/s")


def _stream(url: str, n: int, subscriber: Subscriber | None, pace_s: float = 0.0) -> None:
    """Publish ``n`` fixes in batches of BATCH (``pace_s`` apart) and print the figures."""
    est = seeded_estimates(n, seed=2)
    batches = [est.iloc[i : i + BATCH] for i in range(0, n, BATCH)]
    sink = open_mqtt_sink(url, MqttOptions(capacity=n))  # nothing evicted: measure the rate
    while not sink.publisher.connected:
        time.sleep(0.01)
    out = LiveOutputs([sink])
    calls = []
    t = time.perf_counter()
    for k, b in enumerate(batches):
        t1 = time.perf_counter()
        out.publish(b)
        calls.append(time.perf_counter() - t1)
        if pace_s:
            time.sleep(max(0.0, t + (k + 1) * pace_s - time.perf_counter()))
    while (c := out.counts()[0]).pending:
        time.sleep(0.005)
    sent_s = time.perf_counter() - t
    received = ""
    if subscriber is not None:
        got = subscriber.wait_count(c.sent, timeout_s=120)
        received = f"; received {len(got)} at {len(got) / (time.perf_counter() - t):,.0f}/s"
    out.close()
    calls_us = sorted(x * 1e6 for x in calls)
    p50, p99 = calls_us[len(calls_us) // 2], calls_us[int(len(calls_us) * 0.99)]
    print(f"  sent {c.sent} at {c.sent / sent_s:,.0f} messages/s, dropped {c.dropped}{received}")
    print(
        f"  publish() of a batch of {BATCH}: p50 {p50:.0f} µs, p99 {p99:.0f} µs, "
        f"max {calls_us[-1]:.0f} µs"
    )


class DiscardServer:
    """A TCP server that acknowledges one MQTT CONNECT, then reads and discards everything.

    What the client side manages when the broker costs nothing.
    """

    def __init__(self) -> None:
        self._server = socket.socket()
        self._server.bind(("127.0.0.1", 0))
        self._server.listen(1)
        self.url = f"mqtt://127.0.0.1:{self._server.getsockname()[1]}/uwb"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        conn, _ = self._server.accept()
        conn.recv(4096)
        conn.sendall(b"\x20\x02\x00\x00")  # CONNACK: accepted
        while conn.recv(1 << 20):
            pass


def bench_mqtt(n: int) -> None:
    print(f"MQTT sink (QoS 0) to a server that discards what it reads, {n} fixes (client ceiling):")
    _stream(DiscardServer().url, n, None)
    with tempfile.TemporaryDirectory() as tmp, running_broker(Path(tmp)) as broker:
        print(f"MQTT sink (QoS 0) to amqtt on loopback, {n} fixes as fast as they go:")
        _stream(broker.url, n, None)
        paced = min(n, 5000)
        sub = Subscriber(broker.port, "paced/#")  # not the backlog of the run above
        sub.wait_subscribed()
        print(f"{paced} fixes at 500/s (10 tags at 50 Hz), one subscriber receiving them:")
        _stream(broker.url.replace("/uwb", "/paced"), paced, sub, pace_s=BATCH / 500)
        sub.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=20000, help="fixes per measurement")
    args = ap.parse_args()
    bench_encoding(args.fixes)
    bench_outbox(args.fixes * 10)
    bench_mqtt(args.fixes)


if __name__ == "__main__":
    main()
