"""The bulk parser equals the one-line codec on every piece, valid or not."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_codec import PROTOCOL_EXAMPLES, events, with_crc

from workbench.gateway import bulk
from workbench.gateway.bulk import (
    KIND_CODES,
    REJECTED,
    Parsed,
    parse_buffer,
    parse_lines,
    to_frames,
)
from workbench.gateway.codec import format_line, parse_line
from workbench.gateway.framing import LineFramer
from workbench.model.constants import TS_MASK
from workbench.model.events import (
    RX_EXTRAS,
    Boot,
    Event,
    Frame,
    Heartbeat,
    Kind,
    Rejected,
    Role,
    Rx,
    Tx,
)

#: The table layouts of docs/architecture.md (without t_ns and gateway), plus ``index``.
LAYOUT = {
    Kind.RX: ["index", "node", "lseq", "frame", "src", "seq", "ts", "rxp_dbm", "fpp_dbm",
              "cfo_ppm", "sync_tx_ts", "poll_tx_ts", "resp_rx_ts", "final_tx_ts"],
    Kind.TX: ["index", "node", "lseq", "frame", "dst", "seq", "ts"],
    Kind.BOOT: ["index", "node", "lseq", "fw", "role", "ant_delay_ticks"],
    Kind.HB: ["index", "node", "lseq", "uptime_ms", "temp_c", "rx_ok", "rx_err"],
}


def scalar_value(event: Event, name: str) -> object:
    """Return the column value the tables must hold for one field of a scalar event."""
    value = getattr(event, name)
    if isinstance(value, (Frame, Role)):
        return value.value
    if value is None:
        return math.nan if name in ("rxp_dbm", "fpp_dbm", "cfo_ppm", "temp_c") else -1
    return value


def same_column(got: np.ndarray, want: list[object]) -> bool:
    """Return whether a column equals the scalar values (NaN equal to NaN, sign of zero kept)."""
    if len(got) != len(want):
        return False
    if got.dtype.kind == "f":
        w = np.array(want, dtype=np.float64)
        return bool(np.array_equal(got, w, equal_nan=True)
                    and np.array_equal(np.signbit(got), np.signbit(w)))
    return got.tolist() == want


def assert_matches_scalar(pieces: list[bytes], parsed: Parsed) -> None:
    """Assert that ``parsed`` holds, piece by piece, what ``parse_line`` says of each piece."""
    results = [parse_line(p) for p in pieces]
    assert len(parsed) == len(pieces)
    for i, res in enumerate(results):
        if isinstance(res, Rejected):
            assert (parsed.kind[i], parsed.node[i], parsed.lseq[i]) == (REJECTED, "", -1), i
            assert parsed.reason[i] == res.reason.value, (i, pieces[i])
        else:
            got = (parsed.kind[i], parsed.node[i], parsed.lseq[i], parsed.reason[i])
            assert got == (KIND_CODES[res.kind], res.node, res.lseq, ""), (i, pieces[i])
    for kind, names in LAYOUT.items():
        table = parsed.table(kind)
        assert list(table) == names
        rows = [(i, r) for i, r in enumerate(results)
                if not isinstance(r, Rejected) and r.kind is kind]
        assert table["index"].tolist() == [i for i, _ in rows]
        for name in names[1:]:
            want = [scalar_value(r, name) for _, r in rows]
            assert same_column(table[name], want), (kind, name, table[name], want)
    expected_rejects = [(i, r) for i, r in enumerate(results) if isinstance(r, Rejected)]
    assert parsed.reject_index.tolist() == [i for i, _ in expected_rejects]
    assert [(r.reason, r.line) for r in parsed.rejects] == [
        (r.reason, r.line) for _, r in expected_rejects]


# --- corrupted traffic ------------------------------------------------------------------------

#: Bytes that matter to the grammar, plus a few that never belong in a line.
GRAMMAR = b",.-*$0123456789ABCDEFabcdefRXTHBSYNCGE_ \x00\x7f\x80\xff\r\n"
#: Field values at and just past the edges of every field type.
EDGES = [b"", b"0", b"-", b"*", b"**", b"00000", b"000017", b"65535", b"65536", b"255", b"256",
         b"-1", b"1.5", b"-0.0", b"12.34", b"-999.9", b"1000.0", b"-99.99", b"4.905", b"-123.456",
         b"1234.567", b"4.9050", b".5", b"5.", b"-.5", b"1.-5", b"A2345678", b"A23456789",
         b"A.1", b"a_-Z", b"00A1C4E200", b"00a1c4e2ff", b"00A1C4E20", b"00A1C4E2000",
         b"00A1C4E20G", b"99999999", b"999999999", b"9999999999", b"SYNC", b"sync", b"RANGE",
         b"FINAL", b"FINALS", b"RX", b"TX", b"HB", b"BOOT", b"tag", b"2", b"1 ", b"\x80"]


def with_field(line: bytes, at: int, value: bytes) -> bytes:
    """Return ``line`` with field ``at`` (0 = ``UWB``) replaced by ``value``, CRC made right."""
    fields = line[1:-7].split(b",")
    fields[at % len(fields)] = value
    return with_crc(b",".join(fields))


@st.composite
def damaged(draw: st.DrawFn, line: bytes) -> bytes:
    """Return ``line`` after one fault of a real link, or a valid but unusual spelling."""
    payload = bytearray(line[1:-7])
    how = draw(st.sampled_from(["keep", "flip", "cut", "recrc", "recrc", "edge", "edge", "lf",
                                "bare", "long", "noise", "lower", "zeros", "crc_case"]))
    if how == "edge":
        return with_field(line, draw(st.integers(1, 16)), draw(st.sampled_from(EDGES)))
    if how == "crc_case":  # the right CRC, written in lowercase
        return line[:-7] + line[-7:-2].lower() + line[-2:]
    if how == "flip":
        at = draw(st.integers(0, len(line) - 1))
        return line[:at] + bytes([line[at] ^ draw(st.integers(1, 255))]) + line[at + 1:]
    if how == "cut":
        return line[:draw(st.integers(0, len(line) - 1))]
    if how == "recrc":  # a damaged payload whose CRC is right: the field checks must catch it
        for _ in range(draw(st.integers(1, 3))):
            at = draw(st.integers(0, len(payload)))
            byte = draw(st.sampled_from(GRAMMAR))
            if draw(st.booleans()) and at < len(payload):
                payload[at] = byte
            elif draw(st.booleans()) and at < len(payload):
                del payload[at]
            else:
                payload.insert(at, byte)
        return with_crc(bytes(payload), draw(st.sampled_from([b"\r\n", b"\n", b""])))
    if how == "lf":
        return line[:-2] + b"\n"
    if how == "bare":
        return line[:-2]
    if how == "long":
        return line[:-2] * 5 + b"\r\n"
    if how == "noise":
        return draw(st.binary(min_size=1, max_size=40))
    if how == "lower":  # timestamps may be written in either case
        return with_crc(bytes(payload).lower().replace(b"uwb", b"UWB"))
    if how == "zeros":  # decimal fields may carry leading zeros
        fields = bytes(payload).split(b",")
        fields[3] = b"000" + fields[3]
        return with_crc(b",".join(fields))
    return line


@st.composite
def traffic(draw: st.DrawFn) -> list[bytes]:
    """Return a list of lines, most of them damaged in some way."""
    lines = [format_line(e) for e in draw(st.lists(events, min_size=1, max_size=12))]
    out = [draw(damaged(line)) for line in lines]
    if draw(st.booleans()):  # a half line interleaved into another after a USB hiccup
        a, b = draw(st.sampled_from(lines)), draw(st.sampled_from(lines))
        out.append(a[:draw(st.integers(1, len(a) - 1))] + b)
    if draw(st.booleans()):
        out.append(draw(st.sampled_from(out)))  # a repeated line
    return out


@settings(max_examples=100, deadline=None)
@given(traffic())
def test_bulk_equals_scalar_on_damaged_pieces(pieces: list[bytes]) -> None:
    assert_matches_scalar(pieces, parse_lines(pieces))


@settings(max_examples=40, deadline=None)
@given(traffic())
def test_bulk_equals_scalar_on_framed_streams(lines: list[bytes]) -> None:
    framer = LineFramer()
    pieces = framer.feed(b"".join(lines))
    pieces += framer.flush()
    assert_matches_scalar(pieces, parse_lines(pieces))
    assert_matches_scalar(pieces, parse_buffer(b"".join(lines)))


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=120), max_size=20))
def test_bulk_equals_scalar_on_arbitrary_bytes(pieces: list[bytes]) -> None:
    assert_matches_scalar(pieces, parse_lines(pieces))


# --- every neighbour of the documented lines and of the longest fields ------------------------

#: Lines whose fields are as long as the protocol allows.
WIDEST = [
    with_crc(b"UWB,1,ABCDEFGH,65535,RX,SYNC,abcdefgh,255,FFFFFFFFFF,-999.9,-999.9,-123.456,"
             b"ffffffffff"),
    with_crc(b"UWB,1,ABCDEFGH,65535,TX,FINAL,_-_-_-_-,255,ffffffffff"),
    with_crc(b"UWB,1,ABCDEFGH,65535,HB,99999999,-999.9,99999999,99999999"),
]
NEIGHBOURHOOD = PROTOCOL_EXAMPLES + WIDEST


def test_bulk_equals_scalar_on_every_edge_value_in_every_field() -> None:
    pieces = [with_field(line, at, value) for line in NEIGHBOURHOOD
              for at in range(1, line.count(b",") + 1) for value in EDGES]
    assert_matches_scalar(pieces, parse_lines(pieces))


def test_bulk_equals_scalar_on_every_one_byte_edit_with_a_right_crc() -> None:
    pieces = []
    for line in NEIGHBOURHOOD:
        payload = line[1:-7]
        for at in range(len(payload) + 1):
            pieces.append(with_crc(payload[:at] + payload[at + 1:]))
            for byte in GRAMMAR:
                edit = bytes([byte])
                pieces.append(with_crc(payload[:at] + edit + payload[at + 1:]))
                pieces.append(with_crc(payload[:at] + edit + payload[at:]))
    assert_matches_scalar(pieces, parse_lines(pieces))


# --- a large seeded mix -----------------------------------------------------------------------


def random_event(rng: np.random.Generator) -> Event:
    """Return a random valid event, values spread over their whole ranges."""
    node = "".join(rng.choice(list("AST0123456789_-xyz"), size=rng.integers(1, 9)))
    lseq, seq = int(rng.integers(0, 65536)), int(rng.integers(0, 256))
    ts = int(rng.integers(0, TS_MASK))

    def maybe(value: float | int) -> float | int | None:
        return None if rng.random() < 0.1 else value

    u = rng.random()
    if u < 0.8:
        frame = [Frame.RANGE, Frame.SYNC, Frame.SYNC, Frame.REQ, Frame.POLL, Frame.RESP,
                 Frame.FINAL][rng.integers(0, 7)]
        extras = {name: maybe(int(rng.integers(0, TS_MASK))) for name in RX_EXTRAS[frame]}
        return Rx(node, lseq, frame, "T1", seq, ts, maybe(int(rng.integers(-9999, 10000)) / 10),
                  maybe(int(rng.integers(-9999, 10000)) / 10),
                  maybe(int(rng.integers(-999999, 1000000)) / 1000), **extras)
    if u < 0.93:
        return Tx(node, lseq, Frame.SYNC, "*" if rng.random() < 0.7 else "T2", seq, ts)
    if u < 0.99:
        return Heartbeat(node, lseq, int(rng.integers(0, 10**10)),
                         maybe(int(rng.integers(-9999, 10000)) / 10),
                         maybe(int(rng.integers(0, 10**10))), maybe(int(rng.integers(0, 100))))
    return Boot(node, lseq, "fw1.2", Role.ANCHOR, maybe(int(rng.integers(16000, 17000))))


def damage(line: bytes, rng: np.random.Generator) -> bytes:
    """Return ``line`` with one random fault."""
    at = int(rng.integers(1, len(line) - 2))
    fault = rng.integers(0, 5)
    if fault == 4:
        return with_field(line, int(rng.integers(1, 16)), EDGES[rng.integers(0, len(EDGES))])
    if fault == 0:
        return line[:at] + bytes([line[at] ^ int(rng.integers(1, 256))]) + line[at + 1:]
    if fault == 1:
        return line[:at]
    if fault == 2:
        return with_crc(line[1:at] + bytes([GRAMMAR[rng.integers(0, len(GRAMMAR))]]) + line[at:-7])
    return line * 4


def test_bulk_equals_scalar_on_a_large_seeded_mix_across_chunks(
        monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(20261213)
    lines = [format_line(random_event(rng)) for _ in range(8000)]
    pieces = [damage(line, rng) if rng.random() < 0.1 else line for line in lines]
    monkeypatch.setattr(bulk, "CHUNK_PIECES", 1000)  # many chunks, odd boundaries
    assert_matches_scalar(pieces, parse_lines(pieces))


def test_chunk_size_does_not_change_the_result(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(7)
    pieces = [format_line(random_event(rng)) for _ in range(500)]
    pieces[100] = pieces[100][:30]
    whole = parse_lines(pieces)
    monkeypatch.setattr(bulk, "CHUNK_PIECES", 7)
    small = parse_lines(pieces)
    for kind in KIND_CODES:
        for name, col in whole.table(kind).items():
            assert same_column(small.table(kind)[name], col.tolist()), (kind, name)
    assert small.reason.tolist() == whole.reason.tolist()


def test_canonical_traffic_never_needs_the_one_line_codec(
        monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    evs = [e for e in (random_event(rng) for _ in range(3000)) if not isinstance(e, Boot)]
    evs = [e for e in evs if not isinstance(e, Heartbeat) or e.uptime_ms < 10**8
           and (e.rx_ok is None or e.rx_ok < 10**8)]
    pieces = [format_line(e) for e in evs]

    def refuse(line: bytes) -> None:
        raise AssertionError(f"fell back to the one-line codec for {line!r}")

    monkeypatch.setattr(bulk, "parse_line", refuse)
    parsed = parse_lines(pieces)
    assert [parsed.event(i) for i in range(len(pieces))] == evs


def test_protocol_examples_in_bulk() -> None:
    pieces = [*PROTOCOL_EXAMPLES, PROTOCOL_EXAMPLES[4][:20]]
    parsed = parse_lines(pieces)
    assert_matches_scalar(pieces, parsed)
    assert [parsed.event(i) for i in range(len(pieces))] == [parse_line(p) for p in pieces]
    parsed = parse_lines(PROTOCOL_EXAMPLES)
    assert parsed.kind.tolist() == [0, 3, 2, 3, 3, 3, 2, 3, 1]
    assert parsed.rx["sync_tx_ts"].tolist() == [-1, 0x00A1C4E200, -1, -1, -1]
    assert parsed.rx["frame"].tolist() == ["REQ", "SYNC", "RANGE", "POLL", "FINAL"]
    assert parsed.tx["dst"].tolist() == ["*", "T1"]
    assert parsed.boot["fw"].tolist() == ["fw1.0"] and parsed.boot["role"].tolist() == ["sync"]


def test_negative_zero_and_extreme_values_survive() -> None:
    lines = [
        with_crc(b"UWB,1,ABCDEFGH,65535,RX,RANGE,_-09azAZ,255,FFFFFFFFFF,-0.0,-999.9,-999.999"),
        with_crc(b"UWB,1,A,0,RX,SYNC,S,0,0000000000,999.9,0.0,0.000,ffffffffff"),
        with_crc(b"UWB,1,A1,7,HB,99999999,-0.0,99999999,"),
    ]
    parsed = parse_lines(lines)
    assert_matches_scalar(lines, parsed)
    assert np.signbit(parsed.rx["rxp_dbm"]).tolist() == [True, False]
    assert parsed.rx["ts"].tolist() == [TS_MASK, 0]
    assert parsed.rx["sync_tx_ts"].tolist() == [-1, TS_MASK]
    assert parsed.hb["rx_err"].tolist() == [-1]


def test_empty_input_gives_empty_columns() -> None:
    parsed = parse_lines([])
    assert len(parsed) == 0 and parsed.rejects == ()
    assert parsed.kind.dtype == np.int8 and parsed.lseq.dtype == np.int32
    for kind, names in LAYOUT.items():
        assert list(parsed.table(kind)) == names
        assert all(len(col) == 0 for col in parsed.table(kind).values())
    assert len(parse_buffer(b"")) == 0


def test_column_types() -> None:
    parsed = parse_lines(PROTOCOL_EXAMPLES)
    assert parsed.node.dtype.kind == "U" and parsed.reason.dtype.kind == "U"
    assert parsed.rx["ts"].dtype == np.int64 and parsed.rx["lseq"].dtype == np.int32
    assert parsed.rx["cfo_ppm"].dtype == np.float64 and parsed.rx["src"].dtype.kind == "U"
    assert parsed.hb["uptime_ms"].dtype == np.int64


def test_to_frames_makes_categoricals() -> None:
    pieces = [*PROTOCOL_EXAMPLES, b"junk\n"]
    frames = to_frames(parse_lines(pieces))
    assert set(frames) == {"rx", "tx", "boot", "hb", "rejects"}
    assert len(frames["rx"]) == 5 and len(frames["rejects"]) == 1
    assert isinstance(frames["rx"]["node"].dtype, pd.CategoricalDtype)
    assert isinstance(frames["rx"]["frame"].dtype, pd.CategoricalDtype)
    assert frames["rx"]["ts"].dtype == np.int64
    assert frames["rejects"]["reason"].tolist() == ["bad_syntax"]
    assert frames["rejects"]["line"].tolist() == [b"junk\n"]
