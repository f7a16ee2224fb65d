"""The uwb-workbench MCAP log format, version 1 (docs/log-format.md): write, read, recover.

The only package that opens MCAP files. A log holds every gateway byte chunk as
delivered (lossless raw channels) plus typed tables as columnar JSON batches:
one message carries many rows as parallel arrays, because one message per event
caps Python at about 200k messages/s.

``schema`` holds what writer and reader share (names, tables, JSON schemas),
``writer`` the LogWriter, ``reader`` read_log and iter_raw, ``recover`` the
rewrite of a cut log.
"""

from __future__ import annotations

from workbench.logformat.reader import Log, RawChunk, empty_table, iter_raw, read_log
from workbench.logformat.recover import RecoverReport, recover
from workbench.logformat.schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    LINK_TOPIC,
    PARSE_BYTES,
    PARSE_WINDOW_NS,
    RAW_ENCODING,
    RAW_TOPIC_PREFIX,
    SCENARIO_ATTACHMENT,
    SURVEY_ATTACHMENT,
    TABLES,
    _message_columns,
    json_schema,
)
from workbench.logformat.writer import LogWriter
from workbench.mcapchunk import chunk_records

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "LINK_TOPIC",
    "PARSE_BYTES",
    "PARSE_WINDOW_NS",
    "RAW_ENCODING",
    "RAW_TOPIC_PREFIX",
    "SCENARIO_ATTACHMENT",
    "SURVEY_ATTACHMENT",
    "TABLES",
    "Log",
    "LogWriter",
    "RawChunk",
    "RecoverReport",
    "_message_columns",
    "chunk_records",
    "empty_table",
    "iter_raw",
    "json_schema",
    "read_log",
    "recover",
]
