"""Gateway line codec, PROTOCOL.md version 1: parse and format one line.

``parse_line`` never raises on bad input: it returns a :class:`Rejected` with
the class of the fault. ``format_line`` is its exact inverse for valid events.
The bulk (columnar) path for many lines at once is in :mod:`workbench.gateway.bulk`.
"""

from __future__ import annotations

import re
from binascii import crc_hqx

from workbench.model.constants import MAX_LINE_BYTES, TS_MASK
from workbench.model.events import (
    RX_EXTRAS,
    Boot,
    Event,
    Frame,
    Heartbeat,
    Kind,
    Reject,
    Rejected,
    Role,
    Rx,
    Tx,
)

_NODE_RE = re.compile(r"[A-Za-z0-9_-]{1,8}\Z")
_TS_RE = re.compile(r"[0-9A-Fa-f]{10}\Z")
_UINT_RE = re.compile(r"[0-9]{1,10}\Z")
_POWER_RE = re.compile(r"-?[0-9]{1,3}\.[0-9]\Z")
_CFO_RE = re.compile(r"-?[0-9]{1,3}\.[0-9]{3}\Z")
_TEMP_RE = re.compile(r"-?[0-9]{1,3}\.[0-9]\Z")
_CRC_HEX = frozenset(b"0123456789ABCDEF")
_FRAMES = {f.value: f for f in Frame}
_ROLES = {r.value: r for r in Role}
_FIXED_FIELDS = {Kind.BOOT: 3, Kind.HB: 4, Kind.TX: 4, Kind.RX: 7}


def crc16(data: bytes) -> int:
    """Return CRC-16/CCITT-FALSE of ``data`` (check value 0x29B1 for b"123456789")."""
    return crc_hqx(data, 0xFFFF)


class _FieldError(ValueError):
    """A field does not match its type; carries the field name for the reject detail."""


def _node(text: str, name: str) -> str:
    if not _NODE_RE.match(text):
        raise _FieldError(f"{name} {text!r} is not 1-8 of [A-Za-z0-9_-]")
    return text


def _uint(text: str, name: str, limit: int | None = None) -> int:
    if not _UINT_RE.match(text):
        raise _FieldError(f"{name} {text!r} is not a decimal integer")
    value = int(text)
    if limit is not None and value >= limit:
        raise _FieldError(f"{name} {value} is out of range 0..{limit - 1}")
    return value


def _opt_uint(text: str, name: str) -> int | None:
    return None if text == "" else _uint(text, name)


def _ts(text: str, name: str) -> int:
    if not _TS_RE.match(text):
        raise _FieldError(f"{name} {text!r} is not 10 hex digits")
    return int(text, 16)


def _opt_ts(text: str, name: str) -> int | None:
    return None if text == "" else _ts(text, name)


def _opt_fixed(text: str, name: str, pattern: re.Pattern[str]) -> float | None:
    if text == "":
        return None
    if not pattern.match(text):
        raise _FieldError(f"{name} {text!r} is not in the protocol's number format")
    return float(text)


def _frame(text: str) -> Frame | None:
    return _FRAMES.get(text)


def _parse_fields(node: str, lseq: int, kind: Kind, f: list[str]) -> Event:
    if kind is Kind.BOOT:
        role = _ROLES.get(f[1])
        if role is None:
            raise _FieldError(f"role {f[1]!r} is not anchor, sync or tag")
        if f[0] == "":
            raise _FieldError("fw is empty")
        return Boot(node, lseq, f[0], role, _opt_uint(f[2], "ant_delay"))
    if kind is Kind.HB:
        return Heartbeat(
            node,
            lseq,
            _uint(f[0], "uptime_ms"),
            _opt_fixed(f[1], "temp_c", _TEMP_RE),
            _opt_uint(f[2], "rx_ok"),
            _opt_uint(f[3], "rx_err"),
        )
    frame = _FRAMES[f[0]]
    if kind is Kind.TX:
        dst = f[1] if f[1] == "*" else _node(f[1], "dst")
        return Tx(node, lseq, frame, dst, _uint(f[2], "seq", 256), _ts(f[3], "ts"))
    extras = {name: _opt_ts(text, name) for name, text in zip(RX_EXTRAS[frame], f[7:])}
    return Rx(
        node,
        lseq,
        frame,
        _node(f[1], "src"),
        _uint(f[2], "seq", 256),
        _ts(f[3], "ts"),
        _opt_fixed(f[4], "rxp", _POWER_RE),
        _opt_fixed(f[5], "fpp", _POWER_RE),
        _opt_fixed(f[6], "cfo", _CFO_RE),
        **extras,
    )


def _expected_fields(kind: Kind, fields: list[str]) -> int | None:
    """Return how many fields follow ``<kind>``, or None when the frame is unknown."""
    if kind in (Kind.TX, Kind.RX):
        frame = _frame(fields[0]) if fields else None
        if frame is None:
            return None
        return _FIXED_FIELDS[kind] + (len(RX_EXTRAS[frame]) if kind is Kind.RX else 0)
    return _FIXED_FIELDS[kind]


def _strip_terminator(line: bytes) -> bytes:
    if line.endswith(b"\r\n"):
        return line[:-2]
    if line.endswith(b"\n"):
        return line[:-1]
    return line


def parse_line(line: bytes) -> Event | Rejected:
    """Return the event a gateway line encodes, or why it was rejected.

    ``line`` is one line from its ``$`` up to and including its CR LF (a line
    without its terminator is accepted too: the framer has removed it).
    """
    text = _strip_terminator(line)
    wire_len = len(text) + 2
    if wire_len > MAX_LINE_BYTES:
        return Rejected(Reject.TOO_LONG, line, f"{wire_len} bytes > {MAX_LINE_BYTES}")
    if len(text) < 7 or text[0] != 0x24 or text[-5] != 0x2A:
        return Rejected(Reject.BAD_SYNTAX, line, "not framed as $...*CRC")
    crc_text = text[-4:]
    if not _CRC_HEX.issuperset(crc_text):
        return Rejected(Reject.BAD_SYNTAX, line, "CRC is not 4 uppercase hex digits")
    payload = text[1:-5]
    if crc16(payload) != int(crc_text, 16):
        return Rejected(Reject.BAD_CRC, line, f"CRC {crc_text.decode()} != {crc16(payload):04X}")
    try:
        body = payload.decode("ascii")
    except UnicodeDecodeError:
        return Rejected(Reject.BAD_SYNTAX, line, "non-ASCII bytes")
    if "$" in body:
        return Rejected(Reject.BAD_SYNTAX, line, "'$' inside the line")
    fields = body.split(",")
    if len(fields) < 5 or fields[0] != "UWB":
        return Rejected(Reject.BAD_SYNTAX, line, "not $UWB,<ver>,<node>,<lseq>,<kind>,...")
    if fields[1] != "1":
        reason = Reject.BAD_VERSION if fields[1].isdigit() else Reject.BAD_SYNTAX
        return Rejected(reason, line, f"version {fields[1]!r} is not 1")
    try:
        kind = Kind(fields[4])
    except ValueError:
        return Rejected(Reject.UNKNOWN_KIND, line, f"kind {fields[4]!r}")
    rest = fields[5:]
    expected = _expected_fields(kind, rest)
    if expected is None:
        return Rejected(Reject.UNKNOWN_KIND, line, f"{kind} frame {rest[0] if rest else ''!r}")
    if len(rest) != expected:
        return Rejected(Reject.BAD_FIELD, line,
                        f"{kind} has {len(rest)} fields, expected {expected}")
    try:
        node = _node(fields[2], "node")
        lseq = _uint(fields[3], "lseq", 65536)
        return _parse_fields(node, lseq, kind, rest)
    except _FieldError as err:
        return Rejected(Reject.BAD_FIELD, line, str(err))


def _fmt_opt(value: float | int | None, spec: str) -> str:
    return "" if value is None else format(value, spec)


def _fields_of(event: Event) -> list[str]:
    if isinstance(event, Boot):
        return [event.fw, event.role.value, _fmt_opt(event.ant_delay_ticks, "d")]
    if isinstance(event, Heartbeat):
        return [
            str(event.uptime_ms),
            _fmt_opt(event.temp_c, ".1f"),
            _fmt_opt(event.rx_ok, "d"),
            _fmt_opt(event.rx_err, "d"),
        ]
    if isinstance(event, Tx):
        return [event.frame.value, event.dst, str(event.seq), f"{event.ts & TS_MASK:010X}"]
    fields = [
        event.frame.value,
        event.src,
        str(event.seq),
        f"{event.ts & TS_MASK:010X}",
        _fmt_opt(event.rxp_dbm, ".1f"),
        _fmt_opt(event.fpp_dbm, ".1f"),
        _fmt_opt(event.cfo_ppm, ".3f"),
    ]
    for name in RX_EXTRAS[event.frame]:
        value = getattr(event, name)
        fields.append("" if value is None else f"{value & TS_MASK:010X}")
    return fields


def format_payload(node: str, lseq: int, kind: str, fields: list[str], version: str = "1") -> bytes:
    """Return a complete line (with CRC and CR LF) for arbitrary fields; for tests and faults."""
    payload = ",".join(["UWB", version, node, str(lseq), kind, *fields]).encode("ascii")
    return b"$" + payload + b"*" + f"{crc16(payload):04X}".encode("ascii") + b"\r\n"


def format_line(event: Event) -> bytes:
    """Return the exact wire line of ``event``, CRC and CR LF included."""
    return format_payload(event.node, event.lseq, event.kind.value, _fields_of(event))
