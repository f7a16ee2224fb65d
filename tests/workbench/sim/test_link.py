"""Tests of the simulated serial link: chunking, fault injection counts, determinism."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from workbench.gateway.codec import format_payload, parse_line
from workbench.gateway.framing import LineFramer
from workbench.model.errors import ScenarioError
from workbench.model.events import Rejected
from workbench.sim.link import GatewayStream, LinkConfig, deliver

START_NS = 1_700_000_000_000_000_000


def _lines(n: int, rate_hz: float = 1000.0) -> tuple[np.ndarray, list[bytes]]:
    """Return (t_ns, lines): n distinct HB lines of one node at ``rate_hz`` from START_NS."""
    t = START_NS + (np.arange(n, dtype=np.int64) * round(1e9 / rate_hz))
    lines = [format_payload("A1", i % 65536, "HB", [str(i), "31.5", "5", "2"]) for i in range(n)]
    return t, lines


def _within(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    """Return True when ``count`` is within ``sigmas`` standard deviations of Binomial(n, p)."""
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= sigmas * sd + 1


def _framed(stream: GatewayStream) -> list[bytes]:
    framer = LineFramer()
    pieces = framer.feed(stream.payload())
    return pieces + framer.flush()


FAULTY = LinkConfig(
    garble_byte_prob=2e-3,
    drop_byte_prob=1e-3,
    lose_line_prob=0.02,
    duplicate_line_prob=0.03,
    half_line_prob=0.02,
    noise_burst_rate_hz=20.0,
    noise_burst_bytes=(1, 300),
    disconnects=((3.0, 0.5), (7.25, 1.0)),
)


def test_clean_link_delivers_every_byte_in_read_interval_chunks() -> None:
    t, lines = _lines(5000)
    cfg = LinkConfig(read_interval_ms=7.0)
    s = deliver(t, lines, cfg, np.random.default_rng(0), start_ns=START_NS)
    assert s.payload() == b"".join(lines)
    assert s.n_lines == 5000 and s.intact_copies.tolist() == [1] * 5000
    # Every chunk returns at the end of its 7 ms read window and holds the lines produced in it.
    t_chunks = np.array([c[0] for c in s.chunks])
    assert np.all((t_chunks - START_NS) % 7_000_000 == 0)
    assert np.all(np.diff(t_chunks) > 0)
    first = np.cumsum(np.concatenate(([0], s.chunk_lines[:-1])))
    assert np.all(t[first] < t_chunks) and np.all(t[first] >= t_chunks - 7_000_000)
    assert s.injected == {} and s.disconnects == []


def test_same_seed_gives_the_same_stream_and_another_seed_does_not() -> None:
    t, lines = _lines(20000)
    a = deliver(t, lines, FAULTY, np.random.default_rng(7), start_ns=START_NS)
    b = deliver(t, lines, FAULTY, np.random.default_rng(7), start_ns=START_NS)
    c = deliver(t, lines, FAULTY, np.random.default_rng(8), start_ns=START_NS)
    assert a.chunks == b.chunks and a.injected == b.injected
    assert np.array_equal(a.intact_copies, b.intact_copies)
    assert a.chunks != c.chunks


def test_intact_copies_are_exactly_the_valid_lines_the_framer_finds() -> None:
    t, lines = _lines(20000)
    s = deliver(t, lines, FAULTY, np.random.default_rng(3), start_ns=START_NS)
    pieces = _framed(s)
    known = set(lines)
    found = Counter(p for p in pieces if p in known)
    expected = {lines[i]: int(k) for i, k in enumerate(s.intact_copies) if k}
    assert found == expected
    # Whatever is not an intact copy must be rejected by the codec. A damaged line could
    # pass only by a CRC-16 collision (2^-16 per damaged line); none occurs for this seed.
    others = [p for p in pieces if p not in expected]
    assert others and all(isinstance(parse_line(p), Rejected) for p in others)


def test_fault_counts_match_the_configured_probabilities() -> None:
    n = 40000
    t, lines = _lines(n)
    cfg = LinkConfig(lose_line_prob=0.02, duplicate_line_prob=0.03, half_line_prob=0.01,
                     garble_byte_prob=1e-3, drop_byte_prob=5e-4)
    s = deliver(t, lines, cfg, np.random.default_rng(11), start_ns=START_NS)
    inj = s.injected
    # Per line one categorical draw: each count is Binomial(n, p); 5 sigma bounds.
    assert _within(inj["lines_lost"], n, 0.02)
    assert _within(inj["duplicated_lines"], n, 0.03)
    assert _within(inj["half_lines"], n, 0.01)
    # Byte faults hit body bytes (line minus CR LF) of every whole copy.
    body_bytes = sum(len(x) - 2 for x in lines) * (1 - 0.02 - 0.01 + 0.03)
    assert abs(inj["garbled_bytes"] - body_bytes * 1e-3) <= 5 * math.sqrt(body_bytes * 1e-3)
    assert abs(inj["dropped_bytes"] - body_bytes * 5e-4) <= 5 * math.sqrt(body_bytes * 5e-4)
    whole = n - inj["lines_lost"] - inj["half_lines"] + inj["duplicated_lines"]
    assert s.n_lines == whole
    assert int(s.intact_copies.sum()) == whole - inj["damaged_copies"]


def test_half_lines_are_prefixes_followed_by_the_next_line() -> None:
    t, lines = _lines(3000)
    s = deliver(t, lines, LinkConfig(half_line_prob=0.05), np.random.default_rng(5),
                start_ns=START_NS)
    pieces = _framed(s)
    assert b"".join(pieces) == s.payload()  # no noise: every byte is in a piece
    known = set(lines)
    halves = [k for k, p in enumerate(pieces) if p not in known]
    assert len(halves) == s.injected["half_lines"] > 0
    for k in halves:
        piece = pieces[k]
        assert not piece.endswith(b"\n")
        assert k + 1 == len(pieces) or pieces[k + 1].startswith(b"$UWB,")
        assert any(x.startswith(piece) and len(x) > len(piece) + 2 for x in lines)


def test_disconnect_delivers_nothing_and_flushes_the_read_before_it() -> None:
    t, lines = _lines(10000)  # 10 s at 1 kHz
    cfg = LinkConfig(read_interval_ms=30.0, disconnects=((2.0105, 1.5),), disconnect_cut_prob=1.0)
    s = deliver(t, lines, cfg, np.random.default_rng(1), start_ns=START_NS)
    d0, d1 = START_NS + 2_010_500_000, START_NS + 3_510_500_000
    assert s.disconnects == [(d0, d1)]
    times = np.array([c[0] for c in s.chunks])
    assert not np.any((times > d0) & (times < d1))
    assert times[times <= d0][-1] == d0  # the read in progress returns at the disconnect
    in_gap = (t >= d0) & (t < d1)
    assert s.injected["lines_lost_disconnected"] == int(in_gap.sum()) == 1500
    assert not s.intact_copies[in_gap].any()
    last_before = int(np.flatnonzero(t < d0)[-1])
    assert s.injected["half_lines_at_disconnect"] == 1 and s.intact_copies[last_before] == 0
    before = b"".join(data for tc, data in s.chunks if tc <= d0)
    assert lines[last_before].startswith(before[before.rindex(b"$"):])
    assert s.intact_copies[~in_gap].sum() == len(lines) - 1500 - 1


def test_noise_bursts_have_the_configured_rate_and_sizes() -> None:
    t, lines = _lines(20000)  # 20 s
    cfg = LinkConfig(noise_burst_rate_hz=10.0, noise_burst_bytes=(5, 9))
    s = deliver(t, lines, cfg, np.random.default_rng(2), start_ns=START_NS)
    k = s.injected["noise_bursts"]
    # Poisson(10 Hz x 20 s = 200): 5 sigma = 5 * sqrt(200).
    assert abs(k - 200) <= 5 * math.sqrt(200)
    assert 5 * k <= s.injected["noise_bytes"] <= 9 * k
    assert s.n_bytes == sum(map(len, lines)) + s.injected["noise_bytes"]
    assert s.intact_copies.all()  # noise lands between lines, never inside one


def test_from_dict_reads_a_scenario_table() -> None:
    cfg = LinkConfig.from_dict({"read_interval_ms": 5, "lose_line_prob": 0.1,
                                "disconnects": [[10, 2], [1, 0.5]], "noise_burst_bytes": [2, 4]})
    assert cfg.read_interval_ms == 5.0 and cfg.lose_line_prob == 0.1
    assert cfg.disconnects == ((1.0, 0.5), (10.0, 2.0))
    assert cfg.noise_burst_bytes == (2, 4)


@pytest.mark.parametrize(
    ("table", "match"),
    [
        ({"lose_prob": 0.1}, "unknown key 'lose_prob'"),
        ({"garble_byte_prob": 1.5}, r"garble_byte_prob = 1.5 must be within \[0, 1\]"),
        ({"read_interval_ms": 0}, "read_interval_ms = 0.0 must be > 0"),
        ({"read_interval_ms": "fast"}, "read_interval_ms = 'fast' is malformed"),
        ({"disconnects": [[1, 2, 3]]}, "disconnects = .* is malformed"),
        ({"disconnects": [[1, 5], [3, 1]]}, "overlaps"),
        ({"disconnects": [[1, 0]]}, "duration_s > 0"),
        ({"noise_burst_bytes": [5, 2]}, "1 <= min <= max"),
        ({"lose_line_prob": 0.6, "duplicate_line_prob": 0.6}, "must be <= 1"),
    ],
)
def test_from_dict_rejects_bad_tables_naming_the_key(table: dict, match: str) -> None:
    with pytest.raises(ScenarioError, match=match):
        LinkConfig.from_dict(table)


def test_deliver_validates_its_inputs() -> None:
    t, lines = _lines(10)
    with pytest.raises(ValueError, match="shape"):
        deliver(t[:5], lines, LinkConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="nondecreasing"):
        deliver(t[::-1].copy(), lines, LinkConfig(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="integer"):
        deliver(t.astype(float), lines, LinkConfig(), np.random.default_rng(0))
