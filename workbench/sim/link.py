"""The serial link between a node and the host: chunking and injected faults.

:func:`deliver` turns the lines one gateway produced (with the host time each
was produced) into what the host's chunked reads would return: a list of
``(t_ns, bytes)`` chunks, plus the disconnect windows of the port. It can
inject the faults real links show (PROTOCOL.md, "What real links do to
lines"): garbled and dropped bytes, lost, repeated and interleaved half lines,
bursts of noise and disconnects.

Modelling choices, so that tests can derive exact expectations:

* Byte faults (garble, drop) hit a line's body, from its ``$`` to the last CRC
  digit, never its CR LF: a damaged line therefore never merges with the next
  one, and a garbled byte always differs from the original (a non-zero XOR).
* Per line exactly one of lose / half / duplicate / nothing is drawn. A half
  line is a strict prefix of the body (at least the ``$``, never the last CRC
  digit), so it can never parse as a valid line.
* Noise bursts land between lines, before a line's ``$``, so they cannot
  damage a line either.
* A disconnect delivers nothing: lines produced in ``[start, start + duration)``
  are lost, the last line before it is cut to a half line with probability
  ``disconnect_cut_prob``, and the chunk read just before it returns at the
  disconnect time.

``GatewayStream.intact_copies`` says, per input line, how many byte-exact
copies reached the host (0, 1 or 2): the ground truth for lines_ok,
duplicates and sequence gaps. The module is pure (numpy only, no I/O).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from workbench.model.errors import ScenarioError

_NS_PER_S = 1_000_000_000
_NS_PER_MS = 1_000_000
_PROB_FIELDS = (
    "garble_byte_prob",
    "drop_byte_prob",
    "lose_line_prob",
    "duplicate_line_prob",
    "half_line_prob",
    "disconnect_cut_prob",
)


@dataclass(frozen=True, slots=True)
class LinkConfig:
    """How one gateway's serial link behaves; all probabilities are per line or per byte."""

    #: How often the host's chunked read returns, ms; lines are grouped by arrival time.
    read_interval_ms: float = 10.0
    #: Probability that a body byte of a line is replaced by a different byte.
    garble_byte_prob: float = 0.0
    #: Probability that a body byte of a line is dropped.
    drop_byte_prob: float = 0.0
    #: Probability that a whole line never arrives.
    lose_line_prob: float = 0.0
    #: Probability that a line arrives twice in a row.
    duplicate_line_prob: float = 0.0
    #: Probability that a line is cut short and followed immediately by the next one.
    half_line_prob: float = 0.0
    #: Port disconnects as (start_s, duration_s) from the stream start.
    disconnects: tuple[tuple[float, float], ...] = ()
    #: Probability that the line in flight at a disconnect arrives as a half line.
    disconnect_cut_prob: float = 0.5
    #: Mean rate of bursts of random bytes between lines, per second.
    noise_burst_rate_hz: float = 0.0
    #: Length range of a noise burst, bytes, inclusive.
    noise_burst_bytes: tuple[int, int] = (1, 64)

    def __post_init__(self) -> None:
        _validate(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LinkConfig:
        """Return the config a scenario's ``[link]`` table describes; unknown keys are errors."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in names:
                raise ScenarioError(
                    f"link: unknown key {key!r} (expected one of {', '.join(sorted(names))})"
                )
            kwargs[key] = _coerce(key, value)
        return cls(**kwargs)

    @property
    def is_clean(self) -> bool:
        """Return True when the link injects no fault at all (only chunking)."""
        probs = [getattr(self, name) for name in _PROB_FIELDS if name != "disconnect_cut_prob"]
        return not any(probs) and not self.disconnects and self.noise_burst_rate_hz == 0.0


def _coerce(key: str, value: Any) -> Any:
    """Return ``value`` converted to the field's type, or raise ScenarioError naming ``key``."""
    try:
        if key == "disconnects":
            pairs = tuple((float(a), float(b)) for a, b in value)
            return tuple(sorted(pairs))
        if key == "noise_burst_bytes":
            lo, hi = value
            return (_strict_int(lo), _strict_int(hi))
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TypeError(f"{value!r} is not a number")
        return float(value)
    except (TypeError, ValueError) as err:
        raise ScenarioError(f"link: {key} = {value!r} is malformed: {err}") from err


def _strict_int(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{value!r} is not an integer")
    return value


def _validate(cfg: LinkConfig) -> None:
    if not (math.isfinite(cfg.read_interval_ms) and cfg.read_interval_ms > 0):
        raise ScenarioError(f"link: read_interval_ms = {cfg.read_interval_ms} must be > 0")
    for name in _PROB_FIELDS:
        p = getattr(cfg, name)
        if not 0.0 <= p <= 1.0:
            raise ScenarioError(f"link: {name} = {p} must be within [0, 1]")
    line_total = cfg.lose_line_prob + cfg.half_line_prob + cfg.duplicate_line_prob
    if line_total > 1.0:
        raise ScenarioError(
            "link: lose_line_prob + half_line_prob + duplicate_line_prob"
            f" = {line_total} must be <= 1"
        )
    if not (math.isfinite(cfg.noise_burst_rate_hz) and cfg.noise_burst_rate_hz >= 0):
        raise ScenarioError(f"link: noise_burst_rate_hz = {cfg.noise_burst_rate_hz} must be >= 0")
    lo, hi = cfg.noise_burst_bytes
    if not 1 <= lo <= hi:
        raise ScenarioError(f"link: noise_burst_bytes = [{lo}, {hi}] needs 1 <= min <= max")
    end_s = -math.inf
    for start_s, duration_s in cfg.disconnects:
        if not (start_s >= 0 and duration_s > 0 and math.isfinite(start_s + duration_s)):
            raise ScenarioError(
                f"link: disconnect [{start_s}, {duration_s}] needs start_s >= 0, duration_s > 0"
            )
        if start_s < end_s:
            raise ScenarioError(f"link: disconnect at {start_s} s overlaps the one before")
        end_s = start_s + duration_s


@dataclass(frozen=True, slots=True)
class GatewayStream:
    """What one gateway's port delivers to the host, and what the link did to it."""

    #: (host time the read returns, ns; bytes) in time order, never empty bytes.
    chunks: list[tuple[int, bytes]]
    #: Port disconnect windows, (start_ns, end_ns) host time, half-open.
    disconnects: list[tuple[int, int]]
    #: Whole lines (intact or damaged, duplicates included) in each chunk; shape (n_chunks,).
    chunk_lines: np.ndarray
    #: Per input line, how many byte-exact copies were delivered (0, 1 or 2); shape (n_lines,).
    intact_copies: np.ndarray
    #: Counts of what was injected, by fault name.
    injected: dict[str, int] = field(default_factory=dict)
    #: Host time the stream starts, ns: time zero of the read grid and of disconnects.
    start_ns: int = 0

    @property
    def n_bytes(self) -> int:
        """Return the total number of bytes delivered."""
        return sum(len(data) for _, data in self.chunks)

    @property
    def n_lines(self) -> int:
        """Return the number of whole lines delivered (duplicates count twice)."""
        return int(self.chunk_lines.sum())

    def payload(self) -> bytes:
        """Return every delivered byte, concatenated in order."""
        return b"".join(data for _, data in self.chunks)


def deliver(
    t_ns: np.ndarray,
    lines: list[bytes],
    cfg: LinkConfig,
    rng: np.random.Generator,
    start_ns: int = 0,
) -> GatewayStream:
    """Return the chunked byte stream the host reads from a gateway, with faults injected.

    t_ns : np.ndarray(n,) int64, nondecreasing host time at which each line is
        produced, ns; all >= ``start_ns``.
    lines : n complete wire lines (each ending in CR LF).
    start_ns : host time of the stream start, ns; disconnect times and the read
        grid count from it.
    Deterministic for a given ``rng`` state; the clean path draws nothing.
    """
    t_ns = _check_inputs(t_ns, lines, start_ns)
    interval_ns = max(1, round(cfg.read_interval_ms * _NS_PER_MS))
    chunk_t = start_ns + ((t_ns - start_ns) // interval_ns + 1) * interval_ns
    disconnects = [
        (start_ns + round(a * _NS_PER_S), start_ns + round((a + b) * _NS_PER_S))
        for a, b in cfg.disconnects
    ]
    if cfg.is_clean:
        out = lines
        copies = np.ones(len(lines), dtype=np.int64)
        intact = np.ones(len(lines), dtype=np.int8)
        injected: dict[str, int] = {}
    else:
        out, copies, intact, injected = _inject(t_ns, lines, cfg, rng, disconnects)
        chunk_t = _cap_at_disconnects(t_ns, chunk_t, disconnects)
    chunks, chunk_lines = _group(chunk_t, out, copies)
    return GatewayStream(chunks, disconnects, chunk_lines, intact, injected, start_ns)


def _check_inputs(t_ns: np.ndarray, lines: list[bytes], start_ns: int) -> np.ndarray:
    t = np.asarray(t_ns)
    if t.ndim != 1 or t.shape[0] != len(lines):
        raise ValueError(f"t_ns has shape {t.shape}, expected ({len(lines)},) like lines")
    if not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"t_ns must be integer nanoseconds, got dtype {t.dtype}")
    t = t.astype(np.int64, copy=False)
    if t.size and (t[0] < start_ns or np.any(np.diff(t) < 0)):
        raise ValueError("t_ns must be nondecreasing and >= start_ns")
    return t


def _group(
    chunk_t: np.ndarray, out: list[bytes], copies: np.ndarray
) -> tuple[list[tuple[int, bytes]], np.ndarray]:
    """Return the non-empty chunks of consecutive items sharing a time, and lines per chunk."""
    if not len(out):
        return [], np.zeros(0, dtype=np.int64)
    starts = np.concatenate(([0], np.flatnonzero(np.diff(chunk_t)) + 1))
    ends = np.append(starts[1:], len(out))
    per_chunk = np.add.reduceat(copies, starts)
    chunks: list[tuple[int, bytes]] = []
    keep: list[int] = []
    join = b"".join
    for k, (s, e) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        data = join(out[s:e])
        if data:
            chunks.append((int(chunk_t[s]), data))
            keep.append(k)
    return chunks, per_chunk[keep].astype(np.int64)


def _cap_at_disconnects(
    t_ns: np.ndarray, chunk_t: np.ndarray, disconnects: list[tuple[int, int]]
) -> np.ndarray:
    """Return chunk times where a read that would end inside a disconnect returns at its start."""
    chunk_t = chunk_t.copy()
    for start, _end in disconnects:
        capped = (t_ns < start) & (chunk_t > start)
        chunk_t[capped] = start
    return chunk_t


# Line fates, drawn once per line.
_LOSE, _HALF, _DUP, _KEEP = 0, 1, 2, 3


def _draw_fates(n: int, cfg: LinkConfig, rng: np.random.Generator) -> np.ndarray:
    """Return one fate per line (lose, half, duplicate or keep); shape (n,) int8."""
    edges = np.cumsum([cfg.lose_line_prob, cfg.half_line_prob, cfg.duplicate_line_prob])
    # The number of edges <= u is the fate's index: P(lose) = p_lose, and so on.
    return np.searchsorted(edges, rng.random(n), side="right").astype(np.int8)


def _inject(
    t_ns: np.ndarray,
    lines: list[bytes],
    cfg: LinkConfig,
    rng: np.random.Generator,
    disconnects: list[tuple[int, int]],
) -> tuple[list[bytes], np.ndarray, np.ndarray, dict[str, int]]:
    """Return the delivered bytes per line, whole copies per line, intact copies, counts."""
    fates = _draw_fates(len(lines), cfg, rng)
    in_gap = np.zeros(len(lines), dtype=bool)
    for start, end in disconnects:
        in_gap |= (t_ns >= start) & (t_ns < end)
    fates[in_gap] = _LOSE
    cut = _disconnect_cuts(t_ns, fates, disconnects, cfg, rng)
    fates[cut] = _HALF
    copies = np.select([fates == _KEEP, fates == _DUP], [1, 2], 0).astype(np.int64)
    injected = {
        "lines_lost": int(np.count_nonzero((fates == _LOSE) & ~in_gap)),
        "lines_lost_disconnected": int(np.count_nonzero(in_gap)),
        "half_lines": int(np.count_nonzero(fates == _HALF) - cut.sum()),
        "half_lines_at_disconnect": int(cut.sum()),
        "duplicated_lines": int(np.count_nonzero(fates == _DUP)),
    }
    out = list(lines)
    for i in np.flatnonzero(fates == _LOSE).tolist():
        out[i] = b""
    for i in np.flatnonzero(fates == _HALF).tolist():
        body_len = len(lines[i].rstrip(b"\r\n"))
        out[i] = lines[i][: int(rng.integers(1, max(2, body_len)))]
    for i in np.flatnonzero(fates == _DUP).tolist():
        out[i] = lines[i] + lines[i]
    intact = copies.astype(np.int8)
    injected.update(_byte_faults(lines, out, copies, intact, cfg, rng))
    injected.update(_noise(t_ns, out, cfg, rng, disconnects))
    return out, copies, intact, injected


def _disconnect_cuts(
    t_ns: np.ndarray,
    fates: np.ndarray,
    disconnects: list[tuple[int, int]],
    cfg: LinkConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Return a mask of the lines in flight at a disconnect that arrive cut short."""
    cut = np.zeros(len(t_ns), dtype=bool)
    for start, _end in disconnects:
        last = int(np.searchsorted(t_ns, start, side="left")) - 1
        if last >= 0 and fates[last] != _LOSE and rng.random() < cfg.disconnect_cut_prob:
            cut[last] = True
    return cut


def _byte_faults(
    lines: list[bytes],
    out: list[bytes],
    copies: np.ndarray,
    intact: np.ndarray,
    cfg: LinkConfig,
    rng: np.random.Generator,
) -> dict[str, int]:
    """Garble and drop body bytes of whole copies (``out``, ``intact`` in place); return counts."""
    p = cfg.garble_byte_prob + cfg.drop_byte_prob
    counts = {"garbled_bytes": 0, "dropped_bytes": 0, "damaged_copies": 0}
    if p == 0.0:
        return counts
    # Body = line minus its CR LF (exact per damaged line in _damage).
    body_len = np.maximum(np.fromiter(map(len, lines), np.int64, len(lines)) - 2, 0)
    hits = rng.binomial(body_len[:, None], p, size=(len(lines), 2))
    hits[copies < 2, 1] = 0
    hits[copies < 1, 0] = 0
    damaged = np.flatnonzero(hits.any(axis=1))
    total = int(hits[damaged].sum())
    u_pos, u_kind = rng.random(total).tolist(), rng.random(total).tolist()
    xors = rng.integers(1, 256, size=total).tolist()
    draws = _Draws(u_pos, u_kind, xors, cfg.garble_byte_prob / p)
    for i, h0, h1 in zip(damaged.tolist(), *hits[damaged].T.tolist(), strict=True):
        parts = [_damage(lines[i], h, draws, counts) if h else lines[i] for h in (h0, h1)]
        out[i] = b"".join(parts[: copies[i]])
        n_bad = (h0 > 0) + (h1 > 0)
        intact[i] -= n_bad
        counts["damaged_copies"] += n_bad
    return counts


class _Draws:
    """Pre-drawn uniforms for byte faults, consumed in order (one rng call for all lines)."""

    def __init__(self, u_pos: list[float], u_kind: list[float], xors: list[int], p_garble: float):
        self.u_pos, self.u_kind, self.xors, self.p_garble = u_pos, u_kind, xors, p_garble
        self.k = 0

    def take(self, n: int) -> range:
        """Return the indices of the next ``n`` draws."""
        self.k += n
        return range(self.k - n, self.k)


def _damage(line: bytes, n_hits: int, draws: _Draws, counts: dict[str, int]) -> bytes:
    """Return ``line`` with ``n_hits`` body bytes garbled or dropped, its terminator kept.

    Two hits on one byte count once (a second XOR could restore the byte).
    """
    body = bytearray(line.rstrip(b"\r\n"))
    faults: dict[int, int] = {}
    for k in draws.take(n_hits):
        pos = int(draws.u_pos[k] * len(body))
        faults.setdefault(pos, draws.xors[k] if draws.u_kind[k] < draws.p_garble else 0)
    for pos in sorted(faults, reverse=True):
        if faults[pos]:
            body[pos] ^= faults[pos]
            counts["garbled_bytes"] += 1
        else:
            del body[pos]
            counts["dropped_bytes"] += 1
    return bytes(body) + line[len(line.rstrip(b"\r\n")) :]


def _noise(
    t_ns: np.ndarray,
    out: list[bytes],
    cfg: LinkConfig,
    rng: np.random.Generator,
    disconnects: list[tuple[int, int]],
) -> dict[str, int]:
    """Insert bursts of random bytes before lines, in place; return the counts delivered."""
    counts = {"noise_bursts": 0, "noise_bytes": 0}
    if cfg.noise_burst_rate_hz == 0.0 or not len(out):
        return counts
    t0, t1 = int(t_ns[0]), int(t_ns[-1])
    k = int(rng.poisson(cfg.noise_burst_rate_hz * (t1 - t0) / _NS_PER_S))
    times = np.sort(rng.integers(t0, t1 + 1, size=k))
    lo, hi = cfg.noise_burst_bytes
    sizes = rng.integers(lo, hi + 1, size=k)
    for tau, size in zip(times.tolist(), sizes.tolist(), strict=True):
        if any(start <= tau < end for start, end in disconnects):
            continue
        j = min(int(np.searchsorted(t_ns, tau, side="left")), len(out) - 1)
        out[j] = rng.integers(0, 256, size=size, dtype=np.uint8).tobytes() + out[j]
        counts["noise_bursts"] += 1
        counts["noise_bytes"] += size
    return counts
