"""Typed radio events: one record per gateway line kind of PROTOCOL.md.

Timestamps are integer device ticks (40-bit, as reported), host times integer
nanoseconds. Optional fields (an empty field on the wire) are ``None``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Kind(enum.StrEnum):
    """The ``<kind>`` field of a line."""

    BOOT = "BOOT"
    HB = "HB"
    TX = "TX"
    RX = "RX"


class Frame(enum.StrEnum):
    """Over-the-air frame types carried by TX and RX lines."""

    REQ = "REQ"
    SYNC = "SYNC"
    RANGE = "RANGE"
    POLL = "POLL"
    RESP = "RESP"
    FINAL = "FINAL"


class Role(enum.StrEnum):
    """A node's role, from its BOOT line or the site survey."""

    ANCHOR = "anchor"
    SYNC = "sync"
    TAG = "tag"


class Reject(enum.StrEnum):
    """Why a line was not interpreted. Every rejected line is kept raw and counted."""

    BAD_CRC = "bad_crc"
    BAD_SYNTAX = "bad_syntax"
    UNKNOWN_KIND = "unknown_kind"
    BAD_VERSION = "bad_version"
    TOO_LONG = "too_long"
    BAD_FIELD = "bad_field"


#: RX extras per frame, in wire order (PROTOCOL.md, "Frames and their extras").
RX_EXTRAS: dict[Frame, tuple[str, ...]] = {
    Frame.REQ: (),
    Frame.SYNC: ("sync_tx_ts",),
    Frame.RANGE: (),
    Frame.POLL: (),
    Frame.RESP: (),
    Frame.FINAL: ("poll_tx_ts", "resp_rx_ts", "final_tx_ts"),
}


@dataclass(frozen=True, slots=True)
class Boot:
    """First line after power-up."""

    node: str
    lseq: int
    fw: str
    role: Role
    ant_delay_ticks: int | None

    kind = Kind.BOOT


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Periodic housekeeping line (about 1 Hz)."""

    node: str
    lseq: int
    uptime_ms: int
    temp_c: float | None
    rx_ok: int | None
    rx_err: int | None

    kind = Kind.HB


@dataclass(frozen=True, slots=True)
class Tx:
    """This node transmitted ``frame`` to ``dst`` (``*`` = broadcast) at ``ts`` ticks."""

    node: str
    lseq: int
    frame: Frame
    dst: str
    seq: int
    ts: int

    kind = Kind.TX


@dataclass(frozen=True, slots=True)
class Rx:
    """This node received ``frame`` from ``src`` at ``ts`` ticks (its own clock).

    ``sync_tx_ts`` is set for SYNC frames, ``poll_tx_ts``, ``resp_rx_ts`` and
    ``final_tx_ts`` (the tag's own clock) for FINAL frames.
    """

    node: str
    lseq: int
    frame: Frame
    src: str
    seq: int
    ts: int
    rxp_dbm: float | None
    fpp_dbm: float | None
    cfo_ppm: float | None
    sync_tx_ts: int | None = None
    poll_tx_ts: int | None = None
    resp_rx_ts: int | None = None
    final_tx_ts: int | None = None

    kind = Kind.RX


Event = Boot | Heartbeat | Tx | Rx


@dataclass(frozen=True, slots=True)
class Rejected:
    """A line the codec refused, with the class of the fault and a short reason."""

    reason: Reject
    line: bytes
    detail: str


@dataclass(frozen=True, slots=True)
class Stamped:
    """An event with the host time its line was received and the gateway it came from."""

    t_ns: int
    gateway: str
    event: Event
