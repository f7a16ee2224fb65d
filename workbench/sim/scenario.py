"""The simulator's scenario file (TOML): survey, tags, protocol, radio model, link faults.

The format is documented in docs/simulator.md. Every error is a
:class:`~workbench.model.errors.ScenarioError` whose message names the dotted key
(``radio.clock.h0``, ``tag[1].speed_m_s``).
"""

from __future__ import annotations

import datetime as dt
import enum
import itertools
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from workbench.model.errors import ScenarioError, SurveyError
from workbench.model.events import Role
from workbench.model.survey import Survey, load_survey, parse_survey
from workbench.sim.link import LinkConfig
from workbench.sim.radio_config import RadioConfig, parse_radio
from workbench.sim.tables import Table
from workbench.sim.trajectory import Trajectory, parse_trajectory

#: Default host-time epoch of a simulated session (world time 0).
DEFAULT_START_UTC = "2025-01-01T12:00:00Z"
_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,8}\Z")
_HEADER_RE = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\-\"]+)\s*\]\]?\s*(#.*)?$")


class ProtocolKind(enum.StrEnum):
    """The ranging protocol the world runs."""

    TDOA_FORWARD = "tdoa-forward"
    TDOA_PERIODIC = "tdoa-periodic"
    TWR = "twr"


@dataclass(frozen=True, slots=True)
class ProtocolConfig:
    """Who sends what when (docs/simulator.md, ``[protocol]``)."""

    kind: ProtocolKind
    sync_node: str | None
    anchors: tuple[str, ...]
    sync_interval_ms: float = 100.0
    range_delay_ms: float = 1.0
    slot_ms: float = 2.0
    rate_hz: float | None = None
    reply_delay_us: float = 500.0
    range_reply_delay_us: float = 500.0
    heartbeat_s: float = 1.0
    report_delay_us: float = 100.0
    fw: str = "sim-1.0"


@dataclass(frozen=True, slots=True)
class TagSpec:
    """One tag: its id, where it goes, and its own rate and slot when they differ."""

    id: str
    trajectory: Trajectory
    rate_hz: float | None = None
    slot: int = 0


@dataclass(frozen=True, slots=True)
class HostConfig:
    """Host time base: ``t_ns = start_ns + world time + gateway latency``."""

    start_ns: int
    latency_ms: float = 1.0
    jitter_ms: float = 0.05


@dataclass(frozen=True, slots=True)
class Reboot:
    """A scheduled power cycle of one node at world time ``at_s``, down for ``down_s``."""

    node: str
    at_s: float
    down_s: float = 1.0


@dataclass(frozen=True, slots=True)
class Scenario:
    """A parsed scenario file: everything :func:`workbench.sim.world.simulate` needs."""

    seed: int
    duration_s: float
    truth_rate_hz: float
    survey: Survey
    protocol: ProtocolConfig
    radio: RadioConfig
    host: HostConfig
    tags: tuple[TagSpec, ...]
    reboots: tuple[Reboot, ...]
    link: dict[str, Any]
    link_gateways: dict[str, dict[str, Any]]
    text: str
    source: str

    @property
    def infrastructure(self) -> list[str]:
        """Return the ids of the nodes that have a gateway (anchors and sync nodes), file order."""
        return [n.id for n in self.survey.nodes if n.role is not Role.TAG]

    def link_table(self, gateway: str) -> dict[str, Any]:
        """Return the ``[link]`` table for ``gateway``: the base with its overrides applied."""
        return {**self.link, **self.link_gateways.get(gateway, {})}


def _survey_section(text: str) -> str:
    """Return ``text`` with every line outside ``[survey]`` blanked and ``survey.`` stripped.

    Line numbers are kept, so survey errors point at the scenario file's lines.
    """
    out, inside = [], False
    for line in text.splitlines():
        m = _HEADER_RE.match(line)
        if m:
            name = m.group(1).replace('"', "")
            inside = name == "survey" or name.startswith("survey.")
            out.append(line.replace("survey.", "", 1) if name.startswith("survey.") else "")
        else:
            out.append(line if inside else "")
    return "\n".join(out) + "\n"


def _parse_survey_ref(top: Table, text: str, base_dir: Path | None) -> Survey:
    value = top.raw_value("survey")
    try:
        if isinstance(value, str):
            path = Path(value)
            return load_survey(path if path.is_absolute() or base_dir is None else base_dir / path)
        if not isinstance(value, dict):
            raise top.error("survey", "must be a [survey] table or a file name")
        return parse_survey(_survey_section(text), top.source)
    except SurveyError as err:
        raise ScenarioError(f"survey: {err}") from err


def _parse_protocol(tab: Table, survey: Survey) -> ProtocolConfig:
    kind = ProtocolKind(tab.string("kind", choices=tuple(k.value for k in ProtocolKind)))
    syncs = survey.sync_nodes
    sync_node = tab.string("sync_node", syncs[0] if syncs else "")
    if kind is not ProtocolKind.TWR:
        if not sync_node:
            raise tab.error("sync_node", "is required: the survey has no sync node")
        if sync_node not in syncs:
            raise tab.error("sync_node", f"{sync_node!r} is not a sync node of the survey")
    anchors = tab.raw_value("anchors", survey.anchors)
    if (
        not isinstance(anchors, list)
        or not anchors
        or any(a not in survey.anchors for a in anchors)
    ):
        raise tab.error("anchors", f"must list anchors of the survey, got {anchors!r}")
    proto = ProtocolConfig(
        kind=kind,
        sync_node=sync_node or None,
        anchors=tuple(anchors),
        sync_interval_ms=tab.number("sync_interval_ms", 100.0, positive=True),
        range_delay_ms=tab.number("range_delay_ms", 1.0, min_value=0.2),
        slot_ms=tab.number("slot_ms", 2.0, min_value=0.0),
        rate_hz=tab.optional_number("rate_hz", positive=True),
        reply_delay_us=tab.number("reply_delay_us", 500.0, min_value=100.0),
        range_reply_delay_us=tab.number("range_reply_delay_us", 500.0, min_value=100.0),
        heartbeat_s=tab.number("heartbeat_s", 1.0, positive=True),
        report_delay_us=tab.number("report_delay_us", 100.0, min_value=0.0),
        fw=tab.string("fw", "sim-1.0"),
    )
    if "," in proto.fw or "*" in proto.fw or "$" in proto.fw or not proto.fw:
        raise tab.error("fw", "must be non-empty without ',', '*' or '$'")
    tab.finish()
    return proto


def _parse_tag(tab: Table, index: int, taken: set[str]) -> TagSpec:
    tag_id = tab.string("id")
    if not _ID_RE.match(tag_id):
        raise tab.error("id", f"{tag_id!r} must be 1-8 characters of [A-Za-z0-9_-]")
    if tag_id in taken:
        raise tab.error("id", f"{tag_id!r} is already used by another node")
    taken.add(tag_id)
    spec = TagSpec(
        id=tag_id,
        trajectory=parse_trajectory(tab),
        rate_hz=tab.optional_number("rate_hz", positive=True),
        slot=tab.integer("slot", index, min_value=0),
    )
    tab.finish()
    return spec


def _parse_host(tab: Table) -> HostConfig:
    text = tab.string("start_utc", DEFAULT_START_UTC)
    try:
        when = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise tab.error("start_utc", f"must be an ISO 8601 time, got {text!r}") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.UTC)
    epoch = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
    start_ns = (when - epoch) // dt.timedelta(microseconds=1) * 1000
    host = HostConfig(
        start_ns=start_ns,
        latency_ms=tab.number("latency_ms", 1.0, min_value=0.0),
        jitter_ms=tab.number("jitter_ms", 0.05, min_value=0.0),
    )
    tab.finish()
    return host


def _parse_reboots(tabs: list[Table], nodes: set[str], duration_s: float) -> tuple[Reboot, ...]:
    out = []
    for tab in tabs:
        node = tab.string("node")
        if node not in nodes:
            raise tab.error("node", f"{node!r} is not a node of the scenario")
        reboot = Reboot(
            node,
            tab.number("at_s", min_value=0.0, max_value=duration_s),
            tab.number("down_s", 1.0, positive=True),
        )
        tab.finish()
        out.append(reboot)
    out.sort(key=lambda r: (r.node, r.at_s))
    for a, b in itertools.pairwise(out):
        if a.node == b.node and b.at_s < a.at_s + a.down_s:
            raise ScenarioError(f"reboot: reboots of {a.node} at {a.at_s} s and {b.at_s} s overlap")
    return tuple(out)


def _parse_link(
    tab: Table, gateways: list[str]
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Return the base ``[link]`` table and the per-gateway ``[link.gateway.<id>]`` overrides."""
    base = dict(tab.raw)
    per = base.pop("gateway", {})
    if not isinstance(per, dict) or any(not isinstance(v, dict) for v in per.values()):
        raise tab.error("gateway", "must hold one table per gateway id")
    for gw in per:
        if gw not in gateways:
            raise tab.error(f"gateway.{gw}", f"{gw!r} is not a gateway (anchor or sync node)")
    return base, per


def parse_scenario(text: str, source: str = "<scenario>", base_dir: Path | None = None) -> Scenario:
    """Return the scenario in TOML ``text``; raises ScenarioError naming the offending key.

    ``base_dir`` resolves a ``survey = "file.toml"`` reference (default: none).
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{source}: not valid TOML: {err}") from err
    top = Table(raw, "", source)
    survey = _parse_survey_ref(top, text, base_dir)
    duration_s = top.number("duration_s", positive=True)
    protocol = _parse_protocol(top.table("protocol"), survey)
    taken = {n.id for n in survey.nodes if n.role is not Role.TAG}
    tags = tuple(_parse_tag(t, i, taken) for i, t in enumerate(top.tables("tag")))
    if not tags:
        raise top.error("tag", "needs at least one [[tag]] table")
    gateways = [n.id for n in survey.nodes if n.role is not Role.TAG]
    link, link_gateways = _parse_link(top.table("link"), gateways)
    scenario = Scenario(
        seed=top.integer("seed", 0, min_value=0),
        duration_s=duration_s,
        truth_rate_hz=top.number("truth_rate_hz", 10.0, min_value=10.0),
        survey=survey,
        protocol=protocol,
        radio=parse_radio(top.table("radio"), gateways + [t.id for t in tags]),
        host=_parse_host(top.table("host")),
        tags=tags,
        reboots=_parse_reboots(top.tables("reboot"), taken | {t.id for t in tags}, duration_s),
        link=link,
        link_gateways=link_gateways,
        text=text,
        source=source,
    )
    top.finish()
    for gw in gateways:
        LinkConfig.from_dict(scenario.link_table(gw))
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Return the scenario in the TOML file at ``path``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"scenario file {p} does not exist") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
        raise ScenarioError(f"cannot read scenario file {p}: {err}") from err
    return parse_scenario(text, str(p), p.parent)
