"""Where fixes are published: the ``--mqtt mqtt://HOST[:PORT]/TOPIC[?qos=0|1]`` URL, and the
topic of each fix. Light on purpose (no paho), so a command line can check the URL before
anything heavy loads.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from urllib.parse import parse_qsl, urlsplit

from workbench.live.errors import MqttUrlError

DEFAULT_PORT = 1883
URL_FORM = "mqtt://HOST[:PORT]/TOPIC[?qos=0|1]"
# Characters that would split or widen a topic level: the separator, the wildcards, NUL.
_NOT_IN_LEVEL = re.compile(r"[/+#\x00]")


@dataclass(frozen=True, slots=True)
class MqttTarget:
    """A broker and a base topic: fixes go to ``TOPIC/<method>/<tag>`` with ``qos``."""

    host: str
    port: int
    topic: str
    qos: int = 0

    @property
    def url(self) -> str:
        """Return the target as a URL (without a default qos)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        query = f"?qos={self.qos}" if self.qos else ""
        return f"mqtt://{host}:{self.port}/{self.topic}{query}"


def _bad(url: str, why: str) -> MqttUrlError:
    """Return the error for a bad URL: what is wrong and the expected form."""
    return MqttUrlError(f"bad MQTT URL {url!r}: {why}; expected {URL_FORM}")


def _qos(url: str, query: str) -> int:
    """Return the qos of a URL's query string (0 without one)."""
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError as err:
        raise _bad(url, f"malformed query {query!r}") from err
    qos = 0
    for key, value in pairs:
        if key != "qos":
            raise _bad(url, f"unknown option {key!r} (only qos is known)")
        if value not in ("0", "1"):
            raise _bad(url, f"qos must be 0 or 1, got {value!r}")
        qos = int(value)
    return qos


def _topic(url: str, path: str) -> str:
    """Return the base topic of a URL's path (without the leading and trailing '/')."""
    topic = path.strip("/")
    if not topic:
        raise _bad(url, "no topic")
    if "+" in topic or "\x00" in topic:
        raise _bad(url, f"the topic {topic!r} has a wildcard (+) or NUL")
    return topic


def parse_mqtt_url(url: str) -> MqttTarget:
    """Return the MqttTarget of ``mqtt://HOST[:PORT]/TOPIC[?qos=0|1]`` (port 1883 by default).

    Raises MqttUrlError, naming what is wrong, for another scheme, credentials, no host,
    a bad port, no topic, a wildcard in the topic, or an unknown option.
    """
    parts = urlsplit(url.strip())
    scheme = parts.scheme.lower()
    if scheme == "mqtts":
        raise _bad(url, "TLS (mqtts://) is not supported")
    if scheme != "mqtt":
        raise _bad(url, f"the scheme must be mqtt://, not {scheme + '://' if scheme else 'none'}")
    if "@" in parts.netloc:
        raise _bad(url, "credentials in the URL are not supported")
    if not parts.hostname:
        raise _bad(url, "no host")
    try:
        port = parts.port
    except ValueError as err:
        raise _bad(url, "the port must be a number from 1 to 65535") from err
    if port == 0:
        raise _bad(url, "the port must be a number from 1 to 65535")
    if "#" in url:  # urlsplit would take it, and what follows, as a fragment
        raise _bad(url, "'#' is a wildcard, the topic must be plain")
    return MqttTarget(
        parts.hostname, port or DEFAULT_PORT, _topic(url, parts.path), _qos(url, parts.query)
    )


def topic_level(name: str) -> str:
    """Return ``name`` usable as one topic level: '/', '+', '#' and NUL become '_'."""
    return _NOT_IN_LEVEL.sub("_", name) or "_"


def fix_topic(target: MqttTarget, method: str, tag: str) -> str:
    """Return the topic of a fix of ``tag`` by ``method``: ``TOPIC/<method>/<tag>``."""
    return f"{target.topic}/{topic_level(method)}/{topic_level(tag)}"
