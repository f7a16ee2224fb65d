"""What a log holds, as :class:`LogSummary` (:func:`summarize`) and as the text of
``uwb-log info`` (:func:`format_summary`): duration, survey, gateways and their counters,
nodes and their roles, rows per table, frames, rejects, truth and sensor rates.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from workbench.logformat.reader import Log
from workbench.logformat.schema import SENSOR_TABLES, TABLES
from workbench.model.events import Frame, Role

_COUNTERS = ("lines_ok", "lseq_gaps", "lines_lost", "duplicates", "reboots", "reconnects")


#: Frames whose reception or transmission says what the reporting node is.
_SYNC_EVIDENCE = {("TX", Frame.SYNC.value), ("RX", Frame.REQ.value)}


_TAG_FRAMES = {Frame.REQ.value, Frame.RANGE.value, Frame.POLL.value, Frame.FINAL.value}


@dataclass(frozen=True, slots=True)
class LogSummary:
    """What ``uwb-log info`` shows about one log."""

    path: Path
    source: str
    format_version: str
    truncated: bool
    duration_s: float
    gateways: dict[str, str]  # gateway -> port
    gateway_counters: dict[str, dict[str, int]]  # gateway -> final cumulative counters
    nodes: dict[str, str]  # node -> role (and how it is known)
    rows: dict[str, int]  # table -> rows
    rx_frames: dict[str, int]
    tx_frames: dict[str, int]
    rejects: dict[str, int]  # reason -> count
    truth_tags: tuple[str, ...]
    survey_name: str | None
    sensor_rates_hz: dict[str, float]  # sensor table with rows -> mean rate over its span


def _value_counts(col: pd.Series) -> dict[str, int]:
    counts = col.astype(str).value_counts()
    return {str(k): int(v) for k, v in sorted(counts.items())}


#: Tables whose times say how long a log lasts (status and rejects follow the others).
_TIMED = ("rx", "tx", "boot", "hb", "truth", "ranges", "tdoa", *SENSOR_TABLES)


def _duration_s(log: Log) -> float:
    times = [df["t_ns"] for df in map(log.table, _TIMED) if len(df)]
    if not times:
        return 0.0
    t = pd.concat(times)
    return float(t.max() - t.min()) / 1e9


def _distinct(col: pd.Series) -> set[str]:
    """Return the set of a column's values as strings.

    Only the distinct values are converted and iterated: Python-level iteration over a
    string column costs about a microsecond a row.
    """
    return set(col.drop_duplicates().astype(str))


def _roles(log: Log) -> dict[str, str]:
    """Return each node's role: from its BOOT line, else the survey, else its traffic."""
    roles: dict[str, str] = {}
    for node, role in zip(log.boot["node"].astype(str), log.boot["role"].astype(str)):
        roles[node] = f"{role} (BOOT)"
    reporting = _distinct(log.rx["node"]) | _distinct(log.tx["node"]) | _distinct(log.hb["node"])
    pairs = log.rx[["src", "frame"]].drop_duplicates().astype(str)
    heard = {src for src, frame in zip(pairs["src"], pairs["frame"])
             if frame in _TAG_FRAMES} - reporting
    for node in sorted(reporting | heard):
        if node in roles:
            continue
        if log.survey is not None and log.survey.has(node):
            roles[node] = f"{log.survey.node(node).role.value} (survey)"
        elif node in heard:
            roles[node] = f"{Role.TAG.value} (heard only)"
        else:
            roles[node] = f"{_traffic_role(log, node)} (traffic)"
    tags, anchors = _measured_nodes(log)
    survey = log.survey
    for node in sorted(anchors - roles.keys()):
        roles[node] = (f"{survey.node(node).role.value} (survey)"
                       if survey is not None and survey.has(node)
                       else f"{Role.ANCHOR.value} (measurements)")
    for node in sorted(tags - roles.keys()):
        roles[node] = f"{Role.TAG.value} (measurements)"
    return dict(sorted(roles.items()))


#: The measurement tables (a log entering at the measurement layer, such as an imported
#: flight): their tag column and their anchor columns.
_MEASURED = (("tdoa", "tag", ("anchor_a", "anchor_b")), ("ranges", "tag", ("anchor",)))


def _measured_nodes(log: Log) -> tuple[set[str], set[str]]:
    """Return (tags, anchors) of the measurement tables."""
    tags: set[str] = set()
    anchors: set[str] = set()
    for name, tag, columns in _MEASURED:
        table = log.table(name)
        if len(table):
            tags |= _distinct(table[tag])
            for column in columns:
                anchors |= _distinct(table[column])
    return tags, anchors


def _traffic_role(log: Log, node: str) -> str:
    tx = _distinct(log.tx[log.tx["node"] == node]["frame"])
    rx = _distinct(log.rx[log.rx["node"] == node]["frame"])
    seen = {("TX", f) for f in tx} | {("RX", f) for f in rx}
    return Role.SYNC.value if seen & _SYNC_EVIDENCE else Role.ANCHOR.value


def summarize(log: Log) -> LogSummary:
    """Return the summary of a decoded log."""
    last = log.status.groupby("gateway", observed=True).tail(1)
    counters = {str(row["gateway"]): {c: int(row[c]) for c in _COUNTERS}
                for _, row in last.iterrows()}
    return LogSummary(
        path=log.path,
        source=log.metadata.get("source", ""),
        format_version=log.metadata.get("format_version", ""),
        truncated=log.truncated,
        duration_s=_duration_s(log),
        gateways=dict(log.gateways),
        gateway_counters=counters,
        nodes=_roles(log),
        rows={name: len(log.table(name)) for name in TABLES},
        rx_frames=_value_counts(log.rx["frame"]),
        tx_frames=_value_counts(log.tx["frame"]),
        rejects=_value_counts(log.rejects["reason"]),
        truth_tags=tuple(sorted(_distinct(log.truth["tag"]))),
        survey_name=None if log.survey is None else log.survey.name,
        sensor_rates_hz={t: _rate_hz(log.table(t)) for t in SENSOR_TABLES if len(log.table(t))},
    )


def _rate_hz(df: pd.DataFrame) -> float:
    """Return the mean sample rate of a table over its span (0 for a single row)."""
    span_ns = int(df["t_ns"].max() - df["t_ns"].min())
    return (len(df) - 1) / span_ns * 1e9 if span_ns > 0 else 0.0


def _pairs(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"


def format_summary(s: LogSummary) -> str:
    """Return the summary as the text ``uwb-log info`` prints."""
    lines = [
        f"log        {s.path}" + ("  (TRUNCATED: read up to the cut)" if s.truncated else ""),
        f"format     uwb-workbench {s.format_version}, source {s.source or '?'}",
        f"duration   {s.duration_s:.3f} s",
        f"survey     {s.survey_name if s.survey_name is not None else 'none'}",
        f"gateways   {len(s.gateways)}",
    ]
    for gw, port in s.gateways.items():
        c = s.gateway_counters.get(gw)
        counts = ", ".join(f"{k} {c[k]}" for k in _COUNTERS) if c else "no status row"
        lines.append(f"  {gw:<10} {port}  {counts}")
    lines.append(f"nodes      {len(s.nodes)}")
    lines += [f"  {node:<10} {role}" for node, role in s.nodes.items()]
    lines += [
        "rows       " + _pairs({k: v for k, v in s.rows.items() if v}),
        f"rx frames  {_pairs(s.rx_frames)}",
        f"tx frames  {_pairs(s.tx_frames)}",
        f"rejects    {_pairs(s.rejects)}",
        "truth      " + (f"{s.rows['truth']} rows, tags {', '.join(s.truth_tags)}"
                         if s.truth_tags else "none"),
        "sensors    " + (", ".join(f"{t} {s.rows[t]} ({hz:.1f} Hz)"
                                   for t, hz in s.sensor_rates_hz.items()) or "none"),
    ]
    return "\n".join(lines)
