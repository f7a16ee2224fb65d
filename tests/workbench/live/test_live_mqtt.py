"""The MQTT sink against a real broker (amqtt, started by the test on a free loopback port).

A paho subscriber receives what LiveOutputs publishes; the broker is killed and restarted
mid-stream (publishing never waits, what could not be sent is counted, the client
reconnects by itself), and started late; a stalled server that reads nothing shows that
what the sink holds stays bounded.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

from tests.support.broker import Broker, StalledBroker, Subscriber, running_broker
from tests.support.estimates import seeded_estimates
from workbench.live.fixes import fix_messages
from workbench.live.mqtt import MqttFixSink, MqttOptions, open_mqtt_sink
from workbench.live.outputs import LiveOutputs

FAST = MqttOptions(reconnect_min_s=0.1, reconnect_max_s=0.2, keepalive_s=5)
#: A publish of 10 fixes costs under 1 ms, but the GIL is shared with the outbox's and
#: paho's threads on a loaded 2-core machine; waiting on the broker would cost seconds.
PUT_BUDGET_S = 0.2
#: Longer than any publish of one batch takes unless it waits on the broker.
NEVER_WAITS_S = 2.0


@pytest.fixture
def broker(tmp_path: Path) -> Iterator[Broker]:
    with running_broker(tmp_path) as b:
        yield b


@pytest.fixture
def subscriber(broker: Broker) -> Iterator[Subscriber]:
    sub = Subscriber(broker.port)
    sub.wait_subscribed()
    yield sub
    sub.close()


def _until(condition: object, timeout_s: float = 10.0) -> bool:
    """Return whether ``condition()`` came true within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():  # type: ignore[operator]
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _connected(sink: MqttFixSink) -> MqttFixSink:
    assert _until(lambda: sink.publisher.connected), "the sink did not connect"
    return sink


def _publish_timed(out: LiveOutputs, batches: list[pd.DataFrame], gap_s: float = 0.0) -> float:
    """Return the longest publish call over ``batches``."""
    worst = 0.0
    for b in batches:
        t = time.perf_counter()
        out.publish(b)
        worst = max(worst, time.perf_counter() - t)
        time.sleep(gap_s)
    return worst


def _batches(est: pd.DataFrame, size: int) -> list[pd.DataFrame]:
    return [est.iloc[i : i + size] for i in range(0, len(est), size)]


@pytest.mark.parametrize("qos", [0, 1])
def test_a_subscriber_receives_exactly_the_published_fixes(
    broker: Broker, subscriber: Subscriber, qos: int
) -> None:
    est = seeded_estimates(300, velocity=True, seed=11)
    sink = _connected(open_mqtt_sink(f"{broker.url}?qos={qos}", FAST))
    with LiveOutputs([sink]) as out:
        for b in _batches(est, 10):
            out.publish(b)
        got = subscriber.wait_count(len(est))
        counts = out.close()
    assert len(got) == len(est)
    # one topic per (method, tag), and each tag's fixes arrive in the order published
    want = fix_messages(est)
    for tag in ("T1", "T2", "T3"):
        assert [m for t, m in got if t == f"uwb/tdoa-kf/{tag}"] == [
            m for m in want if m["tag"] == tag
        ]
    assert [(c.sent, c.dropped, c.pending) for c in counts] == [(300, 0, 0)]


def test_a_killed_broker_costs_fixes_not_time_and_the_sink_reconnects_by_itself(
    broker: Broker, subscriber: Subscriber
) -> None:
    est = seeded_estimates(600, seed=12)
    before, during, after = est.iloc[:100], est.iloc[100:400], est.iloc[400:]
    sink = _connected(open_mqtt_sink(broker.url, FAST))
    out = LiveOutputs([sink])
    out.publish(before)
    assert len(subscriber.wait_count(100)) == 100

    broker.kill()
    assert _until(lambda: not sink.publisher.connected, 5), "the loss was not noticed"
    worst_down = _publish_timed(out, _batches(during, 10), gap_s=0.01)
    down = out.counts()[0]
    assert down.dropped > 0 and not down.connected

    broker.start()  # the same port
    assert _until(lambda: sink.publisher.connected), "the sink did not reconnect by itself"
    subscriber.wait_subscribed()
    worst_up = _publish_timed(out, _batches(after, 10))
    got = subscriber.wait_count(100 + len(after))
    final = out.close()[0]

    assert max(worst_down, worst_up) < PUT_BUDGET_S
    assert sink.publisher.connects == 2
    assert [m for _, m in got[100:]] == fix_messages(after)  # everything after the restart
    assert final.sent + final.dropped == len(est) and final.pending == 0
    assert final.sent == len(got) and final.dropped == len(during)


def test_a_broker_that_is_not_up_yet_is_waited_for(tmp_path: Path) -> None:
    broker = Broker(tmp_path)
    est = seeded_estimates(40, seed=13)
    sink = open_mqtt_sink(broker.url, FAST)  # nothing listens yet: not an error
    try:
        out = LiveOutputs([sink])
        assert _publish_timed(out, _batches(est.iloc[:20], 5)) < PUT_BUDGET_S
        assert _until(lambda: out.counts()[0].dropped == 20, 5)
        broker.start()
        sub = Subscriber(broker.port)
        sub.wait_subscribed()
        _connected(sink)
        out.publish(est.iloc[20:])
        got = sub.wait_count(20)
        sub.close()
        assert [m for _, m in got] == fix_messages(est.iloc[20:])
        c = out.close()[0]
        assert (c.sent, c.dropped) == (20, 20)
    finally:
        sink.close(0)
        broker.stop()


def test_a_broker_that_reads_nothing_bounds_what_is_held_and_counts_every_fix() -> None:
    stalled = StalledBroker()
    est = seeded_estimates(20_000, seed=14)
    opts = MqttOptions(capacity=200, max_inflight=100, reconnect_min_s=0.1, reconnect_max_s=0.2)
    sink = _connected(open_mqtt_sink(stalled.url, opts))
    out = LiveOutputs([sink])
    worst, held = 0.0, 0
    try:
        for b in _batches(est, 500):
            worst = max(worst, _publish_timed(out, [b], gap_s=0.01))
            held = max(held, sink.publisher.inflight)
            assert out.counts()[0].pending <= opts.capacity + 1  # + the one in the worker's hand
        c = out.counts()[0]
        assert sink.publisher.connected
        assert held == opts.max_inflight  # the socket is full: paho holds no more than this
        assert c.dropped > len(est) // 2
        t = time.monotonic()
        c = out.close(timeout_s=0.5)[0]
        assert time.monotonic() - t < 3
    finally:
        stalled.close()
    # A publish that waited on this broker, which never reads, would not return at all; the
    # caller's thread only encodes its batch (500 fixes: 4-10 ms, benchmarks/bench_live.py).
    # 2 s keeps that apart from the scheduling stalls of a busy test machine (0.63 s seen
    # under a full test run; the speed itself is the benchmark's to measure).
    assert worst < NEVER_WAITS_S
    assert c.sent + c.dropped == len(est) and c.pending == 0


def test_fixes_offered_after_close_are_counted_as_dropped(broker: Broker) -> None:
    sink = _connected(open_mqtt_sink(broker.url, FAST))
    out = LiveOutputs([sink])
    out.close()
    out.publish(seeded_estimates(7))
    c = out.counts()[0]
    assert (c.sent, c.dropped, c.pending) == (0, 7, 0)
