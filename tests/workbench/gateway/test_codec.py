"""The one-line codec against PROTOCOL.md: CRC, the documented examples, round trips, rejects."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.support.paths import DOCS
from workbench.gateway.codec import crc16, format_line, format_payload, parse_line
from workbench.model.constants import MAX_LINE_BYTES, TS_MASK
from workbench.model.events import (
    RX_EXTRAS,
    Boot,
    Event,
    Frame,
    Heartbeat,
    Reject,
    Rejected,
    Role,
    Rx,
    Tx,
)

#: The example lines of PROTOCOL.md ("Examples (valid CRCs)"), byte for byte.
PROTOCOL_EXAMPLES = [
    b"$UWB,1,S0,0,BOOT,fw1.0,sync,16436*88B8\r\n",
    b"$UWB,1,S0,17,RX,REQ,T1,41,00A1B2C3D4,-79.1,-80.3,*3DCA\r\n",
    b"$UWB,1,S0,18,TX,SYNC,*,42,00A1C4E200*9109\r\n",
    b"$UWB,1,A1,1203,RX,SYNC,S0,42,3F00120A55,-81.2,-83.0,-3.412,00A1C4E200*22EF\r\n",
    b"$UWB,1,A1,1204,RX,RANGE,T1,42,3F0033C1F0,-77.8,-78.9,4.905*2644\r\n",
    b"$UWB,1,A2,77,RX,POLL,T1,9,1C20004000,-75.0,-76.2,*2515\r\n",
    b"$UWB,1,A2,78,TX,RESP,T1,9,1C2001A000*7BC8\r\n",
    b"$UWB,1,A2,79,RX,FINAL,T1,9,1C20030F00,-75.1,-76.4,,0A00000200,0A00016080,0A0002C0A0*5F6C\r\n",
    b"$UWB,1,A1,1205,HB,60200,31.5,5123,2*AD8A\r\n",
]

# --- strategies for valid events (shared with test_bulk) ------------------------------------

NODE_CHARS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-"
nodes = st.text(NODE_CHARS, min_size=1, max_size=8)
lseqs = st.integers(0, 65535)
seqs = st.integers(0, 255)
stamps = st.integers(0, TS_MASK)
uints = st.integers(0, 9_999_999_999)  # the codec takes up to 10 decimal digits
# Fixed-point values as integers over a power of ten: the formatted text then parses back to
# the very same double (both sides round the same decimal correctly).
powers = st.none() | st.integers(-9999, 9999).map(lambda k: k / 10)
cfos = st.none() | st.integers(-999_999, 999_999).map(lambda k: k / 1000)
temps = st.none() | st.integers(-9999, 9999).map(lambda k: k / 10)
# Firmware text: printable ASCII without the separators , * $.
fws = st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E, exclude_characters=",*$"),
              min_size=1, max_size=16)


@st.composite
def rx_events(draw: st.DrawFn, frame: Frame | None = None) -> Rx:
    """Return a valid RX event of ``frame`` (any frame when None)."""
    frame = draw(st.sampled_from(list(Frame))) if frame is None else frame
    extras = {name: draw(st.none() | stamps) for name in RX_EXTRAS[frame]}
    return Rx(draw(nodes), draw(lseqs), frame, draw(nodes), draw(seqs), draw(stamps),
              draw(powers), draw(powers), draw(cfos), **extras)


@st.composite
def tx_events(draw: st.DrawFn) -> Tx:
    """Return a valid TX event (any frame, broadcast or addressed)."""
    return Tx(draw(nodes), draw(lseqs), draw(st.sampled_from(list(Frame))),
              draw(st.just("*") | nodes), draw(seqs), draw(stamps))


boots = st.builds(Boot, nodes, lseqs, fws, st.sampled_from(list(Role)), st.none() | uints)
heartbeats = st.builds(Heartbeat, nodes, lseqs, uints, temps, st.none() | uints,
                       st.none() | uints)
events = rx_events() | tx_events() | boots | heartbeats


def test_crc16_has_the_ccitt_false_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1


def protocol_text() -> str:
    """Return the gateway protocol's text (docs/protocol.md, the firmware contract)."""
    return (DOCS / "protocol.md").read_text()


def test_protocol_examples_are_the_document_lines() -> None:
    documented = [line.encode() + b"\r\n"
                  for line in re.findall(r"^\$UWB,1,.*$", protocol_text(), re.M)]
    assert documented == PROTOCOL_EXAMPLES


@pytest.mark.parametrize("line", PROTOCOL_EXAMPLES)
def test_protocol_example_parses_and_formats_back_byte_identically(line: bytes) -> None:
    event = parse_line(line)
    assert not isinstance(event, Rejected), event
    assert format_line(event) == line


def test_protocol_examples_carry_the_documented_values() -> None:
    boot, req, tx_sync, rx_sync, rng, poll, resp, final, hb = map(parse_line, PROTOCOL_EXAMPLES)
    assert boot == Boot("S0", 0, "fw1.0", Role.SYNC, 16436)
    assert req == Rx("S0", 17, Frame.REQ, "T1", 41, 0x00A1B2C3D4, -79.1, -80.3, None)
    assert tx_sync == Tx("S0", 18, Frame.SYNC, "*", 42, 0x00A1C4E200)
    # The anchor's SYNC carries the sync node's own TX time of that frame.
    assert isinstance(rx_sync, Rx) and rx_sync.sync_tx_ts == tx_sync.ts
    assert rx_sync.cfo_ppm == -3.412 and rng.cfo_ppm == 4.905
    assert isinstance(poll, Rx) and poll.cfo_ppm is None and poll.frame is Frame.POLL
    assert resp == Tx("A2", 78, Frame.RESP, "T1", 9, 0x1C2001A000)
    assert isinstance(final, Rx) and final.cfo_ppm is None
    assert (final.poll_tx_ts, final.resp_rx_ts, final.final_tx_ts) == (
        0x0A00000200, 0x0A00016080, 0x0A0002C0A0)
    assert hb == Heartbeat("A1", 1205, 60200, 31.5, 5123, 2)


@settings(max_examples=300, deadline=None)
@given(events)
def test_format_parse_format_round_trips(event: Event) -> None:
    line = format_line(event)
    parsed = parse_line(line)
    assert parsed == event
    assert format_line(parsed) == line


@pytest.mark.parametrize("frame", list(Frame))
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_every_rx_frame_round_trips(frame: Frame, data: st.DataObject) -> None:
    event = data.draw(rx_events(frame))
    assert parse_line(format_line(event)) == event


def test_line_without_terminator_or_with_bare_lf_parses_the_same() -> None:
    line = PROTOCOL_EXAMPLES[4]
    expected = parse_line(line)
    assert parse_line(line[:-2]) == expected
    assert parse_line(line[:-2] + b"\n") == expected


# --- every class of bad line ------------------------------------------------------------------


def with_crc(payload: bytes, terminator: bytes = b"\r\n") -> bytes:
    """Return ``payload`` framed as a line with its correct CRC."""
    return b"$" + payload + b"*" + f"{crc16(payload):04X}".encode() + terminator


def rejected(line: bytes) -> Rejected:
    result = parse_line(line)
    assert isinstance(result, Rejected), result
    assert result.line == line
    return result


def test_bad_crc_is_reported_with_both_values() -> None:
    line = PROTOCOL_EXAMPLES[4].replace(b"-77.8", b"-77.9")
    result = rejected(line)
    assert result.reason is Reject.BAD_CRC
    assert re.search(r"CRC 2644 != [0-9A-F]{4}", result.detail)


@pytest.mark.parametrize(
    ("line", "detail"),
    [
        (b"garbage\r\n", r"not framed"),
        (b"UWB,1,A1,5,HB,1,,,*0000\r\n", r"not framed"),
        (PROTOCOL_EXAMPLES[4].replace(b"*2644", b"*2644x"), r"not framed"),
        (PROTOCOL_EXAMPLES[3].lower(), r"CRC is not 4 uppercase hex digits"),
        (with_crc(b"UWB,1,A1,5,HB,1,\xb0C,,"), r"non-ASCII"),
        (with_crc(b"UWB,1,A1,5,HB,1,$,,"), r"'\$' inside"),
        (with_crc(b"NMEA,1,A1,5,HB,1,,,"), r"not \$UWB"),
        (with_crc(b"UWB,1,A1,5"), r"not \$UWB"),
        (with_crc(b"UWB,v1,A1,5,HB,1,,,"), r"version 'v1' is not 1"),
    ],
)
def test_bad_syntax_is_reported(line: bytes, detail: str) -> None:
    result = rejected(line)
    assert result.reason is Reject.BAD_SYNTAX
    assert re.search(detail, result.detail)


def test_other_version_is_bad_version_not_bad_syntax() -> None:
    result = rejected(format_payload("A1", 5, "HB", ["1", "", "", ""], version="2"))
    assert result.reason is Reject.BAD_VERSION
    assert re.search(r"version '2' is not 1", result.detail)


@pytest.mark.parametrize(
    ("line", "detail"),
    [
        (format_payload("A1", 5, "PING", ["1"]), r"kind 'PING'"),
        (format_payload("A1", 5, "rx", ["RANGE"]), r"kind 'rx'"),
        (format_payload("A1", 5, "RX", ["PONG", "T1", "1", "0000000000", "", "", ""]),
         r"RX frame 'PONG'"),
        (format_payload("A1", 5, "TX", ["sync", "*", "1", "0000000000"]), r"TX frame 'sync'"),
        (format_payload("A1", 5, "TX", []), r"TX frame ''"),
    ],
)
def test_unknown_kind_and_unknown_frame_are_unknown_kind(line: bytes, detail: str) -> None:
    result = rejected(line)
    assert result.reason is Reject.UNKNOWN_KIND
    assert re.search(detail, result.detail)


def test_line_of_exactly_the_limit_is_accepted_and_one_more_byte_is_too_long() -> None:
    base = format_payload("A1", 5, "BOOT", ["f", "anchor", ""])
    fill = MAX_LINE_BYTES - len(base)
    at_limit = format_payload("A1", 5, "BOOT", ["f" * (1 + fill), "anchor", ""])
    assert len(at_limit) == MAX_LINE_BYTES
    assert isinstance(parse_line(at_limit), Boot)
    over = format_payload("A1", 5, "BOOT", ["f" * (2 + fill), "anchor", ""])
    result = rejected(over)
    assert result.reason is Reject.TOO_LONG
    assert re.search(rf"{MAX_LINE_BYTES + 1} bytes > {MAX_LINE_BYTES}", result.detail)


def test_too_long_is_judged_before_anything_else() -> None:
    assert rejected(b"x" * 300 + b"\n").reason is Reject.TOO_LONG


_RX = ["RANGE", "T1", "42", "3F0033C1F0", "-77.8", "-78.9", "4.905"]


@pytest.mark.parametrize(
    ("node", "lseq", "kind", "fields", "detail"),
    [
        ("A123456789", "5", "RX", _RX, r"node 'A123456789' is not 1-8"),
        ("A.1", "5", "RX", _RX, r"node 'A\.1'"),
        ("", "5", "RX", _RX, r"node ''"),
        ("A1", "65536", "RX", _RX, r"lseq 65536 is out of range 0..65535"),
        ("A1", "-1", "RX", _RX, r"lseq '-1' is not a decimal integer"),
        ("A1", "5", "RX", _RX[:6], r"RX has 6 fields, expected 7"),
        ("A1", "5", "RX", [*_RX, ""], r"RX has 8 fields, expected 7"),
        ("A1", "5", "RX", ["SYNC", *_RX[1:]], r"RX has 7 fields, expected 8"),
        ("A1", "5", "RX", [_RX[0], "*", *_RX[2:]], r"src '\*'"),
        ("A1", "5", "RX", [*_RX[:2], "256", *_RX[3:]], r"seq 256 is out of range 0..255"),
        ("A1", "5", "RX", [*_RX[:3], "3F0033C1F", *_RX[4:]], r"ts '3F0033C1F' is not 10 hex"),
        ("A1", "5", "RX", [*_RX[:3], "3F0033C1FG", *_RX[4:]], r"ts '3F0033C1FG'"),
        ("A1", "5", "RX", [*_RX[:4], "-77.85", *_RX[5:]], r"rxp '-77\.85' is not in"),
        ("A1", "5", "RX", [*_RX[:5], "-1000.0", _RX[6]], r"fpp '-1000\.0'"),
        ("A1", "5", "RX", [*_RX[:6], "4.9"], r"cfo '4\.9'"),
        ("A1", "5", "RX", ["SYNC", *_RX[1:], "00A1C4E2"], r"sync_tx_ts '00A1C4E2'"),
        ("A1", "5", "TX", ["SYNC", "**", "42", "00A1C4E200"], r"dst '\*\*'"),
        ("A1", "5", "TX", ["SYNC", "*", "42", ""], r"ts '' is not 10 hex"),
        ("A1", "5", "HB", ["", "31.5", "1", "2"], r"uptime_ms '' is not a decimal"),
        ("A1", "5", "HB", ["60200", "31.5C", "1", "2"], r"temp_c '31\.5C'"),
        ("A1", "5", "HB", ["60200", "31.5", "1", "x"], r"rx_err 'x'"),
        ("A1", "5", "HB", ["60200", "31.5", "1"], r"HB has 3 fields, expected 4"),
        ("A1", "5", "BOOT", ["fw1.0", "drone", "16436"], r"role 'drone' is not anchor"),
        ("A1", "5", "BOOT", ["", "anchor", "16436"], r"fw is empty"),
        ("A1", "5", "BOOT", ["fw1.0", "anchor", "-3"], r"ant_delay '-3'"),
    ],
)
def test_bad_field_names_the_field(node: str, lseq: str, kind: str, fields: list[str],
                                   detail: str) -> None:
    payload = ",".join(["UWB", "1", node, lseq, kind, *fields]).encode()
    result = rejected(with_crc(payload))
    assert result.reason is Reject.BAD_FIELD
    assert re.search(detail, result.detail), result.detail


def test_empty_optional_fields_mean_not_available() -> None:
    hb = parse_line(format_payload("A1", 5, "HB", ["60200", "", "", ""]))
    assert hb == Heartbeat("A1", 5, 60200, None, None, None)
    boot = parse_line(format_payload("A1", 5, "BOOT", ["fw1.0", "tag", ""]))
    assert boot == Boot("A1", 5, "fw1.0", Role.TAG, None)


def test_timestamps_take_either_case_and_lseq_leading_zeros() -> None:
    line = with_crc(b"UWB,1,A1,00017,TX,SYNC,*,042,00a1c4e2ff")
    assert parse_line(line) == Tx("A1", 17, Frame.SYNC, "*", 42, 0x00A1C4E2FF)


# --- never raises -----------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_parse_line_never_raises_on_arbitrary_bytes(data: bytes) -> None:
    result = parse_line(data)
    assert isinstance(result, (Boot, Heartbeat, Tx, Rx, Rejected))
    if isinstance(result, Rejected):
        assert result.line == data and isinstance(result.reason, Reject)


@settings(max_examples=300, deadline=None)
@given(events, st.data())
def test_parse_line_never_raises_on_mutated_lines_with_a_fresh_crc(event: Event,
                                                                   data: st.DataObject) -> None:
    payload = bytearray(format_line(event)[1:-7])
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.integers(0, len(payload)))
        byte = data.draw(st.sampled_from(b",.-*$0123456789AFafXZ\x00\x7f\xff "))
        if data.draw(st.booleans()) and at < len(payload):
            payload[at] = byte
        else:
            payload.insert(at, byte)
    line = with_crc(bytes(payload))
    result = parse_line(line)
    assert isinstance(result, (Boot, Heartbeat, Tx, Rx, Rejected))
    if isinstance(result, Rejected):
        assert result.reason is not Reject.BAD_CRC and result.line == line
