"""The --mqtt URL and the fix topics: good URLs parse, each kind of bad one is a one-line error."""

from __future__ import annotations

import pytest

from workbench.live.errors import MqttUrlError
from workbench.live.mqtt import MqttOptions, open_mqtt_sink
from workbench.live.target import MqttTarget, fix_topic, parse_mqtt_url, topic_level
from workbench.model.errors import OutputOptionsError


@pytest.mark.parametrize(
    ("url", "target"),
    [
        ("mqtt://localhost/uwb", MqttTarget("localhost", 1883, "uwb", 0)),
        ("mqtt://10.0.0.5:1884/uwb", MqttTarget("10.0.0.5", 1884, "uwb", 0)),
        ("MQTT://Broker.Local/site/hall-3/", MqttTarget("broker.local", 1883, "site/hall-3", 0)),
        ("mqtt://[::1]:1883/uwb?qos=1", MqttTarget("::1", 1883, "uwb", 1)),
        ("mqtt://h/uwb?qos=0", MqttTarget("h", 1883, "uwb", 0)),
    ],
)
def test_good_urls_name_host_port_topic_and_qos(url: str, target: MqttTarget) -> None:
    assert parse_mqtt_url(url) == target


def test_a_target_prints_as_a_url_that_parses_back() -> None:
    for url in ("mqtt://localhost:1883/uwb", "mqtt://[::1]:1884/a/b?qos=1"):
        assert parse_mqtt_url(url).url == url
        assert parse_mqtt_url(parse_mqtt_url(url).url) == parse_mqtt_url(url)


@pytest.mark.parametrize(
    ("url", "why"),
    [
        ("tcp://localhost/uwb", "the scheme must be mqtt://, not tcp://"),
        ("localhost:1883/uwb", "the scheme must be mqtt://, not localhost://"),
        ("uwb", "the scheme must be mqtt://, not none"),
        ("mqtts://localhost/uwb", "TLS \\(mqtts://\\) is not supported"),
        ("mqtt://user:pw@localhost/uwb", "credentials in the URL are not supported"),
        ("mqtt:///uwb", "no host"),
        ("mqtt://localhost:port/uwb", "the port must be a number from 1 to 65535"),
        ("mqtt://localhost:70000/uwb", "the port must be a number from 1 to 65535"),
        ("mqtt://localhost:0/uwb", "the port must be a number from 1 to 65535"),
        ("mqtt://localhost", "no topic"),
        ("mqtt://localhost/", "no topic"),
        ("mqtt://localhost/uwb/#", "'#' is a wildcard, the topic must be plain"),
        ("mqtt://localhost/uwb/+/x", "the topic 'uwb/\\+/x' has a wildcard"),
        ("mqtt://localhost/uwb?qos=2", "qos must be 0 or 1, got '2'"),
        ("mqtt://localhost/uwb?retain=1", "unknown option 'retain'"),
        ("mqtt://localhost/uwb?qos", "malformed query"),
        ("mqtt://localhost/uwb#x", "'#' is a wildcard"),
    ],
)
def test_each_kind_of_bad_url_is_a_one_line_error_naming_it(url: str, why: str) -> None:
    with pytest.raises(MqttUrlError, match=f"bad MQTT URL .*: {why}.*; expected mqtt://") as err:
        parse_mqtt_url(url)
    assert "\n" not in str(err.value)


def test_an_unknown_host_is_an_error_at_open() -> None:
    with pytest.raises(MqttUrlError, match="unknown MQTT broker host 'no-such-broker.invalid'"):
        open_mqtt_sink("mqtt://no-such-broker.invalid/uwb")


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"capacity": 0}, "capacity and max_inflight must be >= 1"),
        ({"max_inflight": 0}, "capacity and max_inflight must be >= 1"),
        ({"reconnect_min_s": 0.0}, "reconnect delays must be 0 < min <= max"),
        ({"reconnect_min_s": 3.0, "reconnect_max_s": 1.0}, "reconnect delays must be 0 < min"),
        ({"keepalive_s": 0}, "keepalive_s must be >= 1"),
    ],
)
def test_out_of_range_options_are_refused(options: dict[str, float], match: str) -> None:
    with pytest.raises(OutputOptionsError, match=match):
        MqttOptions(**options)  # type: ignore[arg-type]


def test_fixes_go_to_topic_method_tag_with_unsafe_characters_replaced() -> None:
    target = parse_mqtt_url("mqtt://localhost/site/uwb")
    assert fix_topic(target, "tdoa-kf", "T1") == "site/uwb/tdoa-kf/T1"
    assert fix_topic(target, "tdoa-kf:wide", "a/b+c#") == "site/uwb/tdoa-kf:wide/a_b_c_"
    assert topic_level("") == "_"
