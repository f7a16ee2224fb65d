"""Serial gateways -> MCAP: the only package that opens serial ports (``uwb-record``)."""

from __future__ import annotations

from recorders.session import RecordConfig, RecordResult, record

__all__ = ["RecordConfig", "RecordResult", "record"]
