"""LiveOutputs: one batch to every sink, their counters in order, closed on leaving."""

from __future__ import annotations

import logging

import pandas as pd
import pytest

from tests.support.estimates import seeded_estimates
from workbench.live.errors import FixTableError
from workbench.live.mqtt import MqttFixSink
from workbench.live.outputs import LiveOutputs
from workbench.live.target import parse_mqtt_url
from workbench.model.sinks import SinkCounts


class ListSink:
    """A FixSink keeping every batch it is offered."""

    def __init__(self, name: str) -> None:
        self._name = name
        self.batches: list[pd.DataFrame] = []
        self.closed_with: float | None = None

    @property
    def name(self) -> str:
        return self._name

    def offer(self, estimates: pd.DataFrame) -> None:
        self.batches.append(estimates)

    def counts(self) -> SinkCounts:
        return SinkCounts(self._name, sum(map(len, self.batches)), 0, 0, True)

    def close(self, timeout_s: float) -> SinkCounts:
        self.closed_with = timeout_s
        return self.counts()


def test_each_batch_goes_to_every_sink_and_counts_come_in_sink_order() -> None:
    a, b = ListSink("a"), ListSink("b")
    est = seeded_estimates(9)
    out = LiveOutputs([a, b])
    out.publish(est.iloc[:4])
    out.publish(est.iloc[4:])
    out.publish(est.iloc[:0])  # an empty batch reaches no sink
    assert [len(x) for x in a.batches] == [len(x) for x in b.batches] == [4, 5]
    assert [(c.name, c.sent) for c in out.counts()] == [("a", 9), ("b", 9)]
    assert out.close(timeout_s=1.5)[1].sent == 9
    assert a.closed_with == b.closed_with == 1.5


def test_leaving_the_with_block_closes_the_sinks_and_logs_their_summary(
    caplog: pytest.LogCaptureFixture,
) -> None:
    a = ListSink("mqtt://h:1883/uwb")
    with caplog.at_level(logging.INFO), LiveOutputs([a]) as out:
        out.publish(seeded_estimates(3))
    assert a.closed_with is not None
    assert "mqtt://h:1883/uwb: 3 sent, 0 dropped, 0 pending (connected)" in caplog.text


def test_no_sinks_is_allowed_and_does_nothing() -> None:
    with LiveOutputs([]) as out:
        out.publish(seeded_estimates(3))
        assert out.counts() == ()


def test_a_batch_without_the_estimates_columns_is_refused_by_the_mqtt_sink() -> None:
    sink = MqttFixSink(parse_mqtt_url("mqtt://127.0.0.1:1/uwb"))  # never started
    with pytest.raises(FixTableError, match="lack the estimates column"):
        LiveOutputs([sink]).publish(pd.DataFrame({"t_ns": [1]}))
    assert sink.counts().pending == 0
