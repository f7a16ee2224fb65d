"""The log format's names, tables and JSON schemas: what the writer and the reader share."""

from __future__ import annotations

from typing import Any

import numpy as np

from workbench.gateway.ingest import (
    EVENT_COLUMNS,
    TABLE_OF_KIND,
    ColumnType,
)

FORMAT_NAME = "uwb-workbench"
FORMAT_VERSION = "1"
RAW_ENCODING = "application/octet-stream"
RAW_TOPIC_PREFIX = "raw/"
LINK_TOPIC = "link"
SURVEY_ATTACHMENT = "survey.toml"
SCENARIO_ATTACHMENT = "scenario.toml"
#: A gateway's raw chunks are parsed together once this many bytes or this much host time
#: has accumulated (and at every status, flush and close, i.e. at least once a second).
PARSE_BYTES = 256 * 1024
PARSE_WINDOW_NS = 500_000_000
_MAGIC = b"\x89MCAP0\r\n"
_S, _I, _F, _B, _Y = (ColumnType.STR, ColumnType.INT, ColumnType.FLOAT, ColumnType.BOOL,
                      ColumnType.BYTES)
_STATUS_COUNTS = ("lines_ok", "bad_crc", "bad_syntax", "unknown_kind", "bad_version", "too_long",
                  "bad_field", "duplicates", "lseq_gaps", "lines_lost", "reboots", "reconnects")

#: Every table: its columns (docs/architecture.md) in order, with their storage types.
TABLES: dict[str, tuple[tuple[str, ColumnType], ...]] = {
    **{TABLE_OF_KIND[k]: (("t_ns", _I), ("gateway", _S), *cols)
       for k, cols in EVENT_COLUMNS.items()},
    "truth": (("t_ns", _I), ("tag", _S), ("x_m", _F), ("y_m", _F), ("z_m", _F)),
    "ranges": (("t_ns", _I), ("tag", _S), ("anchor", _S), ("range_m", _F), ("var_m2", _F)),
    "tdoa": (("t_ns", _I), ("tag", _S), ("anchor_a", _S), ("anchor_b", _S), ("ddiff_m", _F),
             ("var_m2", _F)),
    "status": (("t_ns", _I), ("gateway", _S), ("port", _S), ("connected", _B),
               *((c, _I) for c in _STATUS_COUNTS)),
    "rejects": (("t_ns", _I), ("gateway", _S), ("reason", _S), ("line", _Y)),
    # The vehicle's own sensors, as an imported flight logged them (docs/log-format.md).
    "accel": (("t_ns", _I), ("tag", _S), ("ax_g", _F), ("ay_g", _F), ("az_g", _F)),
    "gyro": (("t_ns", _I), ("tag", _S), ("wx_dps", _F), ("wy_dps", _F), ("wz_dps", _F)),
    "tof": (("t_ns", _I), ("tag", _S), ("range_m", _F)),
    "flow": (("t_ns", _I), ("tag", _S), ("dx_px", _F), ("dy_px", _F)),
    "baro": (("t_ns", _I), ("tag", _S), ("asl_m", _F)),
}
#: The sensor tables: IMU (accelerometer in g, gyroscope in deg/s), downward ToF range,
#: optical flow (pixel counts per frame) and barometric height above sea level.
SENSOR_TABLES = ("accel", "gyro", "tof", "flow", "baro")
#: Tables whose batches belong to one gateway: ``gateway`` is a scalar of the message.
_PER_GATEWAY = {*TABLE_OF_KIND.values(), "rejects"}
#: Columns a batch may omit when every row would be -1 (RX extras of other frames).
_OPTIONAL = {"sync_tx_ts", "poll_tx_ts", "resp_rx_ts", "final_tx_ts"}
#: Extra status fields carried in the messages (not columns of the status table).
_STATUS_EXTRA = (("bytes", _I), ("last_line_t_ns", _I))
_DESCRIPTIONS = {
    _I: "integer; -1 where the field was empty",
    _F: "number; null where the field was empty",
    _Y: "the piece's bytes, each byte as one code point U+0000..U+00FF (latin-1)",
}


def _json_type(ctype: ColumnType) -> dict[str, Any]:
    base = {_S: "string", _I: "integer", _F: ["number", "null"], _B: "boolean", _Y: "string"}
    item: dict[str, Any] = {"type": base[ctype]}
    if ctype in _DESCRIPTIONS:
        item["description"] = _DESCRIPTIONS[ctype]
    return item


def _message_columns(table: str) -> tuple[tuple[str, ColumnType], ...]:
    """Return the per-row arrays a batch message of ``table`` carries."""
    cols = TABLES[table]
    if table in _PER_GATEWAY:
        cols = tuple(c for c in cols if c[0] != "gateway")
    return cols + (_STATUS_EXTRA if table == "status" else ())


def json_schema(table: str) -> dict[str, Any]:
    """Return the JSON Schema of one batch message of ``table``."""
    props: dict[str, Any] = {}
    required = []
    if table in _PER_GATEWAY:
        props["gateway"] = {"type": "string", "description": "gateway id of every row"}
        required.append("gateway")
    for name, ctype in _message_columns(table):
        props[name] = {"type": "array", "items": _json_type(ctype)}
        if name not in _OPTIONAL:
            required.append(name)
    props["t_ns"]["description"] = "host receive time of each row, ns since the Unix epoch"
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"uwb-workbench {table} batch, format {FORMAT_VERSION}",
        "description": "a columnar batch: parallel arrays of equal length, one entry per row",
        "type": "object",
        "properties": props,
        "required": required,
    }


_LINK_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": f"uwb-workbench gateway link event, format {FORMAT_VERSION}",
    "type": "object",
    "properties": {
        "gateway": {"type": "string"},
        "t_ns": {"type": "integer"},
        "event": {"enum": ["disconnect", "reconnect"]},
        "reason": {"type": "string"},
        "connection": {"type": "integer", "description": "connection number after the event"},
    },
    "required": ["gateway", "t_ns", "event", "reason", "connection"],
}


def object_column(values: list[Any]) -> np.ndarray:
    """Return a 1-D object array of ``values`` (numpy would not nest bytes, but be explicit)."""
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out
