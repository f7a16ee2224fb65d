"""Gateway ingest: columns equal the line codec, and lseq gaps, duplicates, reboots,
reconnects and every reject class are counted on hand-built streams."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.events import random_events
from workbench.gateway.codec import format_line, format_payload, parse_line
from workbench.gateway.ingest import BULK_MIN_PIECES, EVENT_COLUMNS, Batch, GatewayIngest
from workbench.model.events import (
    Boot,
    Event,
    Kind,
    Reject,
    Rejected,
    Role,
)

T0_NS = 1_700_000_000_000_000_000



def feed_in_pieces(ing: GatewayIngest, data: bytes, rng: np.random.Generator) -> list[Batch]:
    """Return the batches of ``data`` fed in random-sized chunks at 1 ms steps."""
    cuts = np.sort(rng.choice(np.arange(1, len(data)), size=len(data) // 50, replace=False))
    bounds = [0, *cuts.tolist(), len(data)]
    return [ing.feed(T0_NS + k * 1_000_000, data[a:b])
            for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]


def rows(batches: list[Batch], kind: Kind) -> list[dict[str, object]]:
    """Return the rows of ``kind`` over batches, as dicts."""
    out = []
    for b in batches:
        cols = b.events.get(kind)
        if cols is not None:
            n = len(cols["t_ns"])
            out += [{k: v[i] for k, v in cols.items()} for i in range(n)]
    return out


def expected_row(event: Event) -> dict[str, object]:
    """Return the columns a parsed event should have (absent ints -1, absent floats NaN)."""
    row = {}
    for name, _ in EVENT_COLUMNS[event.kind]:
        value = getattr(event, name)
        if value is None:
            value = np.nan if name in ("rxp_dbm", "fpp_dbm", "cfo_ppm", "temp_c") else -1
        row[name] = str(value) if isinstance(value, str) else value
    return row


def same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return a == b


@pytest.mark.parametrize("one_chunk", [False, True], ids=["small-chunks", "one-chunk"])
def test_columns_equal_parse_line_whatever_the_chunking(one_chunk: bool) -> None:
    rng = np.random.default_rng(7)
    events = random_events(rng, "A1", 600, lseq0=65000)  # crosses the lseq wrap
    data = b"".join(format_line(e) for e in events)
    ing = GatewayIngest("gw1", "loop://")
    # Small chunks take the one-line codec, a chunk of 600 lines the bulk parser.
    assert 600 >= BULK_MIN_PIECES
    batches = [ing.feed(T0_NS, data)] if one_chunk else feed_in_pieces(ing, data, rng)
    for kind in Kind:
        parsed = [parse_line(format_line(e)) for e in events if e.kind is kind]
        want = [expected_row(p) for p in parsed if not isinstance(p, Rejected)]
        got = rows(batches, kind)
        assert len(got) == len(want)
        for g, w in zip(got, want):
            assert g["gateway"] == "gw1"
            assert all(same(g[k], w[k]) for k in w), (g, w)
    s = ing.stats
    assert s.lines_ok == 600 and s.lseq_gaps == 0 and s.duplicates == 0 and s.rejected == 0
    assert s.bytes == len(data)


def test_row_time_is_the_host_time_of_the_chunk_that_completed_the_line() -> None:
    line = format_payload("A1", 0, "HB", ["1000", "20.5", "1", "0"])
    ing = GatewayIngest("gw1", "loop://")
    assert ing.feed(10, line[:20]).n_events == 0
    batch = ing.feed(25, line[20:] + line.replace(b",0,HB", b",1,HB")[:5])
    assert batch.events[Kind.HB]["t_ns"].tolist() == [25]
    assert ing.stats.last_line_t_ns == 25


def hb(node: str, lseq: int, uptime_ms: int = 1000) -> bytes:
    return format_payload(node, lseq, "HB", [str(uptime_ms), "30.0", "1", "0"])


def boot(node: str, lseq: int = 0) -> bytes:
    return format_line(Boot(node, lseq, "fw1.0", Role.ANCHOR, 16436))


def ingest_all(lines: list[bytes]) -> tuple[GatewayIngest, list[Batch]]:
    ing = GatewayIngest("gw1", "loop://")
    return ing, [ing.feed(T0_NS + i, line) for i, line in enumerate(lines)]


def test_gaps_count_the_lines_lost_modulo_65536() -> None:
    seqs = [0, 1, 2, 5, 6, 9, 30000, 60000, 65535, 1, 2]
    # gaps: 2->5 (2 lost), 6->9 (2), 9->30000 (29990), 30000->60000 (29999),
    # 60000->65535 (5534), 65535->1 across the wrap (1: lseq 0)
    ing, _ = ingest_all([hb("A1", s, uptime_ms=i) for i, s in enumerate(seqs)])
    assert ing.stats.lseq_gaps == 6
    assert ing.stats.lines_lost == 2 + 2 + 29990 + 29999 + 5534 + 1
    assert ing.stats.lines_ok == len(seqs)


def test_first_line_of_a_node_is_never_a_gap() -> None:
    ing, _ = ingest_all([hb("A1", 40000), hb("A1", 40001)])
    assert ing.stats.lseq_gaps == 0 and ing.stats.lines_lost == 0


def test_repeated_lines_are_counted_dropped_from_typed_output_and_break_no_sequence() -> None:
    lines = [hb("A1", s, uptime_ms=s) for s in range(8)]
    stream = lines[:6] + [lines[5]] + lines[3:6] + lines[6:]  # an immediate and a block repeat
    ing, batches = ingest_all(stream)
    assert ing.stats.duplicates == 4
    assert [r["lseq"] for r in rows(batches, Kind.HB)] == list(range(8))
    assert ing.stats.lseq_gaps == 0 and ing.stats.lines_ok == 8
    assert sum(b.duplicates for b in batches) == 4


def test_same_lseq_with_other_bytes_is_not_a_duplicate() -> None:
    ing, batches = ingest_all([hb("A1", 0, 10), hb("A1", 1, 11), hb("A1", 1, 99)])
    assert ing.stats.duplicates == 0
    assert len(rows(batches, Kind.HB)) == 3
    # d = 0 with other bytes is a restart whose BOOT was lost: one gap, lseq (1) lines lost.
    assert ing.stats.lseq_gaps == 1 and ing.stats.lines_lost == 1


def test_boot_restarts_the_sequence_and_counts_a_reboot_after_the_first() -> None:
    lines = [boot("A1"), hb("A1", 1), hb("A1", 2), boot("A1"), hb("A1", 1, 5), hb("A1", 2, 6)]
    ing, batches = ingest_all(lines)
    assert ing.stats.reboots == 1  # the first BOOT is the power-up
    assert ing.stats.lseq_gaps == 0 and ing.stats.duplicates == 0
    assert len(rows(batches, Kind.BOOT)) == 2


def test_a_boot_line_repeated_at_once_is_a_duplicate_not_a_reboot() -> None:
    ing, _ = ingest_all([hb("A1", 7), boot("A1"), boot("A1"), hb("A1", 1)])
    assert ing.stats.reboots == 1 and ing.stats.duplicates == 1 and ing.stats.lseq_gaps == 0


def test_restart_without_boot_counts_a_gap_not_a_reboot() -> None:
    lines = [hb("A1", s, s) for s in range(100, 104)] + [hb("A1", s, 1000 + s) for s in (1, 2, 3)]
    ing, _ = ingest_all(lines)
    assert ing.stats.reboots == 0
    assert ing.stats.lseq_gaps == 1 and ing.stats.lines_lost == 1  # line 0 (its BOOT) missing


def test_nodes_are_told_apart_by_their_lines_not_the_port() -> None:
    lines = [hb(node, s, s) for s in range(5) for node in ("A1", "T9")]
    ing, batches = ingest_all(lines)
    assert ing.stats.lseq_gaps == 0 and ing.stats.lines_ok == 10
    assert sorted({str(r["node"]) for r in rows(batches, Kind.HB)}) == ["A1", "T9"]


def test_reconnect_flushes_the_half_line_and_counts() -> None:
    ing = GatewayIngest("gw1", "socket://x:1")
    ing.feed(1, hb("A1", 0) + hb("A1", 1)[:15])
    lost = ing.disconnected(2)
    assert not ing.stats.connected
    assert [r.reason for r in lost.rejects] == [Reject.BAD_SYNTAX]
    back = ing.reconnected(3)
    assert back.n_events == 0 and not back.rejects
    ing.feed(4, b"\x00\xff" + hb("A1", 2))  # junk after the reconnect, then the next line
    s = ing.stats
    assert s.connected and s.reconnects == 1 and s.lines_ok == 2
    # The cut line 1 is both a rejected piece and a lost line; the junk is one more piece.
    assert s.lseq_gaps == 1 and s.lines_lost == 1 and s.bad_syntax == 2


def test_disconnect_keeps_a_complete_line_whose_terminator_never_came() -> None:
    ing = GatewayIngest("gw1", "loop://")
    ing.feed(1, hb("A1", 0)[:-2])
    assert ing.disconnected(2).n_events == 1


@pytest.mark.parametrize(
    ("piece", "reason"),
    [
        (hb("A1", 3).replace(b"30.0", b"31.0"), Reject.BAD_CRC),
        (b"noise without a dollar\r\n", Reject.BAD_SYNTAX),
        (format_payload("A1", 3, "FOO", ["1"]), Reject.UNKNOWN_KIND),
        (format_payload("A1", 3, "HB", ["1", "", "", ""], version="2"), Reject.BAD_VERSION),
        (b"$UWB,1,A1,3,HB," + b"9" * 300 + b"*0000\r\n", Reject.TOO_LONG),
        (format_payload("A1", 70000, "HB", ["1", "", "", ""]), Reject.BAD_FIELD),
    ],
)
def test_each_reject_class_is_counted_kept_raw_and_never_fatal(piece: bytes,
                                                               reason: Reject) -> None:
    ing = GatewayIngest("gw1", "loop://")
    batches = [ing.feed(1, hb("A1", 0)), ing.feed(2, piece), ing.feed(3, hb("A1", 1))]
    rejects = [r for b in batches for r in b.rejects]
    assert [r.reason for r in rejects] == [reason]
    assert b"".join(r.line for r in rejects) in piece
    s = ing.stats
    assert getattr(s, reason.value) == 1 and s.rejected == 1 and s.lines_ok == 2
    assert s.lseq_gaps == 0
