"""The line framer: every byte is kept, chunk boundaries do not matter, faults are isolated."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st
from test_codec import PROTOCOL_EXAMPLES

from workbench.gateway.codec import parse_line
from workbench.gateway.framing import LineFramer
from workbench.model.constants import MAX_LINE_BYTES
from workbench.model.events import Reject, Rejected

WHITESPACE = b" \t\n\r\x0b\x0c"  # what bytes.strip() removes

lines = st.sampled_from(PROTOCOL_EXAMPLES)
half_lines = lines.flatmap(lambda line: st.integers(1, len(line) - 3).map(lambda n: line[:n]))
# Noise avoids the bytes of the over-long runs below, so that no piece can be mistaken for a
# part of a run the framer dropped.
FILLS = b"abcdefghijklmnopqrstuvwxyz"
noise = st.binary(min_size=1, max_size=30).map(
    lambda b: b.translate(None, b"7A\r\n" + FILLS)).filter(
    lambda b: b.strip(WHITESPACE) != b"")
short_parts = st.one_of(lines, lines, half_lines, noise, st.just(b"\r\n"), st.just(b"\n"),
                        st.just(b"  \r\n"), lines.map(lambda line: line[:-2] + b"\n"))
# Over-long runs: a line that never ends within the limit, with or without a '$' in it.
long_parts = st.one_of(
    st.integers(260, 700).map(lambda n: b"$UWB,1," + b"7" * n + b"\r\n"),
    st.integers(260, 700).map(lambda n: b"x" * n + b"\r\n"),
    st.integers(260, 400).map(lambda n: b"$" + b"A" * n + b"$UWB"),
)
short_streams = st.lists(short_parts, max_size=12).map(b"".join)


def _distinct_fills(parts: list[bytes]) -> bytes:
    """Join ``parts``, giving each '$'-less over-long run its own fill letter.

    Otherwise a later run could also be found inside an earlier one's dropped tail,
    and locating the pieces in the stream (``gaps``) would be ambiguous.
    """
    return b"".join(p.replace(b"x", FILLS[i:i + 1]) if p[:1] == b"x" else p
                    for i, p in enumerate(parts))


any_streams = st.lists(st.one_of(short_parts, long_parts), max_size=10).map(_distinct_fills)


def feed_in_chunks(stream: bytes, cuts: list[int]) -> tuple[list[bytes], bytes]:
    """Return (pieces, pending) of ``stream`` fed to a fresh framer cut at ``cuts``."""
    framer = LineFramer()
    pieces: list[bytes] = []
    last = 0
    for cut in sorted(set(cuts)) + [len(stream)]:
        pieces += framer.feed(stream[last:cut])
        last = cut
    return pieces, framer.pending


def cuts_of(data: st.DataObject, stream: bytes) -> list[int]:
    return data.draw(st.lists(st.integers(0, len(stream)), max_size=20))


def gaps(stream: bytes, pieces: list[bytes], pending: bytes) -> list[tuple[bytes | None, bytes]]:
    """Return, in order, each piece before a run of dropped bytes and that run.

    Asserts that the pieces, then the pending bytes, appear in the stream in order.
    """
    out = []
    pos = 0
    before: bytes | None = None
    assert stream.endswith(pending)
    for k, piece in enumerate([*pieces, pending]):
        at = stream.find(piece, pos) if k < len(pieces) else len(stream) - len(pending)
        assert at >= pos, (piece, stream[pos:pos + 40])
        out.append((before, stream[pos:at]))
        pos, before = at + len(piece), piece
    assert pos == len(stream)
    return out


def is_discarded_tail(run: bytes) -> bool:
    """Return whether ``run`` is what the framer drops after reporting an over-long line:
    bytes up to the next '$' or through the next LF, then whitespace-only segments."""
    end = run.find(b"\n")
    tail, rest = (run, b"") if end < 0 else (run[:end + 1], run[end + 1:])
    return b"$" not in tail and rest.strip(WHITESPACE) == b""


@settings(max_examples=200, deadline=None)
@given(st.data(), short_streams)
def test_every_byte_is_in_a_piece_or_pending_except_blank_runs(data: st.DataObject,
                                                               stream: bytes) -> None:
    pieces, pending = feed_in_chunks(stream, cuts_of(data, stream))
    for _, run in gaps(stream, pieces, pending):
        assert run.strip(WHITESPACE) == b"", run


@settings(max_examples=200, deadline=None)
@given(st.data(), any_streams)
def test_only_blank_runs_and_over_long_tails_are_dropped(data: st.DataObject,
                                                         stream: bytes) -> None:
    pieces, pending = feed_in_chunks(stream, cuts_of(data, stream))
    for before, run in gaps(stream, pieces, pending):
        if run.strip(WHITESPACE) == b"":
            continue
        assert before is not None and len(before) > MAX_LINE_BYTES, (before, run)
        assert is_discarded_tail(run), run


@settings(max_examples=200, deadline=None)
@given(st.data(), short_streams)
def test_chunk_boundaries_do_not_change_the_pieces(data: st.DataObject, stream: bytes) -> None:
    assert feed_in_chunks(stream, cuts_of(data, stream)) == feed_in_chunks(stream, [])


def verdict(piece: bytes) -> object:
    """Return what the codec makes of a piece: an over-long piece's bytes depend on when
    the framer gave up on it, its verdict does not."""
    result = parse_line(piece)
    if isinstance(result, Rejected):
        return result.reason if result.reason is Reject.TOO_LONG else (result.reason, piece)
    return result


def feed_and_flush(stream: bytes, cuts: list[int]) -> list[bytes]:
    """Return all pieces of ``stream`` fed cut at ``cuts``, the framer flushed at the end."""
    framer = LineFramer()
    pieces: list[bytes] = []
    last = 0
    for cut in sorted(set(cuts)) + [len(stream)]:
        pieces += framer.feed(stream[last:cut])
        last = cut
    return pieces + framer.flush()


@settings(max_examples=200, deadline=None)
@given(st.data(), any_streams)
def test_chunk_boundaries_do_not_change_what_over_long_streams_parse_to(
        data: st.DataObject, stream: bytes) -> None:
    # Giving up on an over-long line may hold a later half line back until the flush.
    chunked = feed_and_flush(stream, cuts_of(data, stream))
    whole = feed_and_flush(stream, [])
    assert [verdict(p) for p in chunked] == [verdict(p) for p in whole]


def test_half_line_is_split_at_the_next_dollar() -> None:
    half, full = PROTOCOL_EXAMPLES[4][:30], PROTOCOL_EXAMPLES[5]
    assert LineFramer().feed(half + full) == [half, full]


def test_noise_before_a_line_is_its_own_piece_and_blank_lines_vanish() -> None:
    line = PROTOCOL_EXAMPLES[1]
    assert LineFramer().feed(b"\r\n \r\n\x07noise" + line + b"\r\n") == [b"\x07noise", line]


def test_over_long_line_is_reported_once_and_the_next_line_survives() -> None:
    stream = b"$UWB,1,A1,5,RX," + b"9" * 1000 + b"\r\n" + PROTOCOL_EXAMPLES[2]
    framer = LineFramer()
    pieces = []
    for i in range(0, len(stream), 10):
        pieces += framer.feed(stream[i:i + 10])
    assert len(pieces) == 2
    assert parse_line(pieces[0]).reason is Reject.TOO_LONG
    assert pieces[0].startswith(b"$UWB,1,A1,5,RX,999") and len(pieces[0]) > MAX_LINE_BYTES
    assert pieces[1] == PROTOCOL_EXAMPLES[2]


def test_flush_returns_the_unterminated_tail_once() -> None:
    framer = LineFramer()
    assert framer.feed(PROTOCOL_EXAMPLES[3][:-2]) == []
    assert framer.pending == PROTOCOL_EXAMPLES[3][:-2]
    assert framer.flush() == [PROTOCOL_EXAMPLES[3][:-2]]
    assert framer.flush() == [] and framer.pending == b""


def test_bytes_after_a_long_blank_run_are_not_silently_lost() -> None:
    stream = b" " * 300 + b"xyz\n"
    pieces, _ = feed_in_chunks(stream, list(range(0, len(stream), 10)))
    assert any(b"xyz" in piece for piece in pieces)
