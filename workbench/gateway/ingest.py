"""Per-gateway ingest: bytes -> pieces -> typed event columns, lseq tracking, statistics.

Pure: no I/O, no clock. The caller passes the host receive time of each chunk.

Sequence rules (PROTOCOL.md: ``lseq`` is +1 on every line of a node, wrapping
at 65536). Per node (identity from the lines, never from the port), with ``d =
(lseq - last) mod 65536`` against the node's last accepted line:

* ``d == 1``: in order.
* duplicate: same node, same lseq and identical bytes as one of the node's last
  ``DUPLICATE_WINDOW`` lines; counted, dropped from the typed output (the raw
  channel still holds it). A BOOT line is a duplicate only of the line just
  before it, so two real reboots in a row are not mistaken for a repeat.
* a BOOT line restarts the sequence at its own lseq without a gap; it counts as
  a reboot when the node has been heard before on this gateway (the first BOOT
  of a session is the power-up, not a reboot).
* forward jump, ``2 <= d <= 32768``: one gap, ``d - 1`` lines lost.
* backward jump without BOOT (``d == 0`` with different bytes, or ``d > 32768``):
  the node restarted and its BOOT line was lost. One gap, ``lseq`` lines lost
  (lines 0 .. lseq-1 of the new run, BOOT included); not counted as a reboot,
  because no BOOT line says so.
* the first line of a node never counts as a gap (the recording may start mid-run).
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from workbench.gateway.bulk import KIND_CODES, REJECTED, Parsed, parse_lines
from workbench.gateway.codec import parse_line
from workbench.gateway.framing import LineFramer
from workbench.model.constants import LSEQ_WRAP
from workbench.model.events import Event, Kind, Reject, Rejected

#: How many recent lines per node a repeated line is compared against.
DUPLICATE_WINDOW = 64
#: Below this many pieces per chunk the one-line codec beats the bulk parser, whose fixed
#: cost per call was measured at about 3.8 ms (vs 21 us per line for the codec, 0.8 us bulk).
BULK_MIN_PIECES = 192
_HALF_WRAP = LSEQ_WRAP // 2


class ColumnType(enum.Enum):
    """Storage type of a table column: str -> categorical, int -> int64 (-1 = absent), float."""

    STR = "str"
    INT = "int"
    FLOAT = "float"
    BOOL = "bool"
    BYTES = "bytes"


_S, _I, _F = ColumnType.STR, ColumnType.INT, ColumnType.FLOAT

#: Columns of each event table after ``t_ns`` and ``gateway`` (docs/architecture.md).
EVENT_COLUMNS: dict[Kind, tuple[tuple[str, ColumnType], ...]] = {
    Kind.BOOT: (("node", _S), ("lseq", _I), ("fw", _S), ("role", _S), ("ant_delay_ticks", _I)),
    Kind.HB: (
        ("node", _S), ("lseq", _I), ("uptime_ms", _I), ("temp_c", _F), ("rx_ok", _I),
        ("rx_err", _I),
    ),
    Kind.TX: (("node", _S), ("lseq", _I), ("frame", _S), ("dst", _S), ("seq", _I), ("ts", _I)),
    Kind.RX: (
        ("node", _S), ("lseq", _I), ("frame", _S), ("src", _S), ("seq", _I), ("ts", _I),
        ("rxp_dbm", _F), ("fpp_dbm", _F), ("cfo_ppm", _F), ("sync_tx_ts", _I),
        ("poll_tx_ts", _I), ("resp_rx_ts", _I), ("final_tx_ts", _I),
    ),
}
#: Table name of each event kind in the log and the reader.
TABLE_OF_KIND: dict[Kind, str] = {k: k.value.lower() for k in Kind}

Columns = dict[str, np.ndarray]


@dataclass(frozen=True, slots=True)
class GatewayStats:
    """Cumulative counters of one gateway since it was added (a snapshot, immutable)."""

    gateway: str
    port: str
    connected: bool = True
    lines_ok: int = 0  # accepted, distinct lines (duplicates excluded)
    bad_crc: int = 0
    bad_syntax: int = 0
    unknown_kind: int = 0
    bad_version: int = 0
    too_long: int = 0
    bad_field: int = 0
    duplicates: int = 0
    lseq_gaps: int = 0
    lines_lost: int = 0
    reboots: int = 0
    reconnects: int = 0
    bytes: int = 0
    last_line_t_ns: int = -1  # host time of the last accepted line, -1 before the first

    @property
    def rejected(self) -> int:
        """Return the number of rejected pieces of every class."""
        return sum(getattr(self, r.value) for r in Reject)


@dataclass(frozen=True, slots=True)
class Batch:
    """What one chunk (or a flush) yielded: accepted events as columns, and rejected pieces.

    ``events[kind]`` holds the columns of docs/architecture.md for that table
    (``t_ns`` and ``gateway`` included, one numpy array per column, equal
    lengths; strings as str or object arrays, absent ints -1, absent floats NaN);
    only kinds with at least one row are present. Every row carries the chunk's
    host time: a line belongs to the chunk that completed it.
    """

    gateway: str
    t_ns: int
    events: Mapping[Kind, Columns]
    rejects: tuple[Rejected, ...] = ()
    duplicates: int = 0
    #: Host time of each reject (the chunk that completed it); None: all at ``t_ns``.
    reject_t_ns: np.ndarray | None = None

    @property
    def n_events(self) -> int:
        """Return the number of accepted (typed) events in the batch."""
        return sum(len(c["t_ns"]) for c in self.events.values())


def _column(values: list[object], ctype: ColumnType) -> np.ndarray:
    if ctype is ColumnType.STR:
        return np.array([str(v) for v in values], dtype=object)
    if ctype is ColumnType.FLOAT:
        return np.array(values, dtype=np.float64)  # None -> NaN
    return np.array([-1 if v is None else v for v in values], dtype=np.int64)


def _parse_few(pieces: list[bytes]) -> Parsed:
    """Return the Parsed of a few pieces through the one-line codec.

    Same contract as :func:`workbench.gateway.bulk.parse_lines` (which equals ``parse_line``
    piece by piece), without its fixed cost per call, which dominates for the
    handful of lines one serial read delivers.
    """
    n = len(pieces)
    kind = np.full(n, REJECTED, dtype=np.int8)
    node = np.full(n, "", dtype=object)
    lseq = np.full(n, -1, dtype=np.int32)
    reason = np.full(n, "", dtype=object)
    found: dict[Kind, tuple[list[int], list[Event]]] = {k: ([], []) for k in KIND_CODES}
    rejects: list[Rejected] = []
    for i, piece in enumerate(pieces):
        res = parse_line(piece)
        if isinstance(res, Rejected):
            rejects.append(res)
            reason[i] = res.reason.value
            continue
        kind[i], node[i], lseq[i] = KIND_CODES[res.kind], res.node, res.lseq
        found[res.kind][0].append(i)
        found[res.kind][1].append(res)
    tables: dict[Kind, Columns] = {}
    for k, (index, events) in found.items():
        tables[k] = {"index": np.array(index, dtype=np.int64)}
        for name, ctype in EVENT_COLUMNS[k]:
            tables[k][name] = _column([getattr(e, name) for e in events], ctype)
    reject_index = np.flatnonzero(kind == REJECTED)
    return Parsed(kind, node, lseq, reason, tables[Kind.RX], tables[Kind.TX], tables[Kind.BOOT],
                  tables[Kind.HB], tuple(rejects), reject_index)


def parse_pieces(pieces: list[bytes]) -> Parsed:
    """Return the columnar parse of ``pieces``; the single switch point for the line parser."""
    if len(pieces) < BULK_MIN_PIECES:
        return _parse_few(pieces)
    return parse_lines(pieces)


@dataclass(slots=True)
class _NodeSeq:
    """Sequence state of one node on one gateway."""

    last: int | None = None
    recent: deque[tuple[int, bytes]] = field(
        default_factory=lambda: deque(maxlen=DUPLICATE_WINDOW)
    )


@dataclass(slots=True)
class _SeqCounts:
    duplicates: int = 0
    gaps: int = 0
    lost: int = 0
    reboots: int = 0


class GatewayIngest:
    """Frames, parses and sequence-checks the byte stream of one gateway."""

    def __init__(self, gateway: str, port: str, connected: bool = True) -> None:
        self._framer = LineFramer()
        self._nodes: dict[str, _NodeSeq] = {}
        self._stats = GatewayStats(gateway=gateway, port=port, connected=connected)

    @property
    def gateway(self) -> str:
        """Return the gateway id."""
        return self._stats.gateway

    @property
    def stats(self) -> GatewayStats:
        """Return the cumulative counters as an immutable snapshot."""
        return self._stats

    def feed(self, t_ns: int, data: bytes) -> Batch:
        """Return the events and rejects completed by ``data``, received at host time ``t_ns``."""
        self._bump(bytes=len(data))
        return self._ingest(t_ns, self._framer.feed(data))

    def feed_many(self, chunks: Sequence[tuple[int, bytes]]) -> Batch:
        """Return what ``chunks`` (host t_ns, data) complete, parsed in one columnar pass.

        Equal to feeding the chunks one by one, except that it is one batch: each line
        keeps the host time of the chunk that completed it. Parsing many reads at once
        is what lets the bulk parser pay off on the few lines a serial read returns.
        """
        if not chunks:
            return Batch(self.gateway, 0, {})
        pieces: list[bytes] = []
        times: list[int] = []
        n_bytes = 0
        for t_ns, data in chunks:
            n_bytes += len(data)
            got = self._framer.feed(data)
            pieces.extend(got)
            times.extend([t_ns] * len(got))
        self._bump(bytes=n_bytes)
        if not pieces:
            return Batch(self.gateway, chunks[0][0], {})
        return self._ingest(np.array(times, dtype=np.int64), pieces)

    def disconnected(self, t_ns: int) -> Batch:
        """Return what the pending half line yields; marks the gateway disconnected."""
        batch = self._ingest(t_ns, self._framer.flush())
        self._stats = replace(self._stats, connected=False)
        return batch

    def reconnected(self, t_ns: int) -> Batch:
        """Return what a pending half line yields; counts a reconnect, marks connected."""
        batch = self._ingest(t_ns, self._framer.flush())
        self._stats = replace(
            self._stats, connected=True, reconnects=self._stats.reconnects + 1
        )
        return batch

    def _bump(self, **delta: int) -> None:
        s = self._stats
        self._stats = replace(s, **{k: getattr(s, k) + v for k, v in delta.items()})

    def _ingest(self, t_ns: int | np.ndarray, pieces: list[bytes]) -> Batch:
        """Return the batch of ``pieces`` received at ``t_ns`` (one time, or one per piece)."""
        if not pieces:
            return Batch(self.gateway, int(np.min(t_ns)), {})
        parsed = parse_pieces(pieces)
        counts = _SeqCounts()
        keep = self._track(parsed, pieces, counts)
        events = self._select(t_ns, parsed, keep)
        n_ok = sum(len(c["t_ns"]) for c in events.values())
        rejects = {r.value: 0 for r in Reject}
        for rej in parsed.rejects:
            rejects[rej.reason.value] += 1
        self._bump(
            lines_ok=n_ok, duplicates=counts.duplicates, lseq_gaps=counts.gaps,
            lines_lost=counts.lost, reboots=counts.reboots, **rejects,
        )
        times = np.broadcast_to(np.asarray(t_ns, dtype=np.int64), (len(pieces),))
        if n_ok:
            last = int(times[np.flatnonzero(keep)[-1]])
            self._stats = replace(self._stats, last_line_t_ns=last)
        reject_t = times[parsed.reject_index] if isinstance(t_ns, np.ndarray) else None
        return Batch(self.gateway, int(times[0]), events, parsed.rejects, counts.duplicates,
                     reject_t)

    def _select(self, t_ns: int | np.ndarray, parsed: Parsed, keep: np.ndarray
                ) -> dict[Kind, Columns]:
        """Return the kept rows of each kind, with t_ns and gateway columns in front."""
        out: dict[Kind, Columns] = {}
        for kind in EVENT_COLUMNS:
            table = parsed.table(kind)
            mask = keep[table["index"]]
            n = int(mask.sum())
            if n == 0:
                continue
            rows = table["index"] if n == len(mask) else table["index"][mask]
            sel: Columns = {
                "t_ns": t_ns[rows] if isinstance(t_ns, np.ndarray)
                else np.full(n, t_ns, dtype=np.int64),
                "gateway": np.full(n, self.gateway, dtype=object),
            }
            all_kept = n == len(mask)
            for name, _ in EVENT_COLUMNS[kind]:
                sel[name] = table[name] if all_kept else table[name][mask]
            out[kind] = sel
        return out

    def _track(self, parsed: Parsed, pieces: list[bytes], counts: _SeqCounts) -> np.ndarray:
        """Return a keep-mask over pieces (False for rejects and duplicates); updates counts."""
        keep = parsed.kind != REJECTED
        is_boot = parsed.kind == KIND_CODES[Kind.BOOT]
        accepted = np.flatnonzero(keep)
        if len(accepted) == 0:
            return keep
        nodes = parsed.node[accepted]
        if np.all(nodes == nodes[0]):  # the usual case: one node per gateway
            groups = [(str(nodes[0]), accepted)]
        else:
            groups = [(str(n), accepted[nodes == n]) for n in np.unique(nodes)]
        for node, idx in groups:
            state = self._nodes.setdefault(node, _NodeSeq())
            if not self._fast_path(state, idx, parsed.lseq, is_boot, pieces):
                for i in idx.tolist():
                    keep[i] = self._step(state, int(parsed.lseq[i]), bool(is_boot[i]),
                                         pieces[i], counts)
        return keep

    @staticmethod
    def _fast_path(
        state: _NodeSeq, idx: np.ndarray, lseq: np.ndarray, is_boot: np.ndarray,
        pieces: list[bytes],
    ) -> bool:
        """Return True (state updated) when every line of the node is in order and not a BOOT."""
        seq = lseq[idx]
        if state.last is None or is_boot[idx].any():
            return False
        prev = np.concatenate(([state.last], seq[:-1]))
        if not np.all((seq - prev) % LSEQ_WRAP == 1):
            return False
        state.last = int(seq[-1])
        tail = idx[-DUPLICATE_WINDOW:].tolist()
        state.recent.extend((int(lseq[i]), pieces[i]) for i in tail)
        return True

    @staticmethod
    def _step(state: _NodeSeq, lseq: int, boot: bool, line: bytes, counts: _SeqCounts) -> bool:
        """Return whether the line is kept (not a duplicate), applying the module's rules."""
        if state.last is not None:
            if boot:
                duplicate = bool(state.recent) and state.recent[-1] == (lseq, line)
            else:
                duplicate = (lseq, line) in state.recent
            if duplicate:
                counts.duplicates += 1
                return False
        if boot:
            if state.last is not None:
                counts.reboots += 1
            state.recent.clear()
        elif state.last is not None:
            d = (lseq - state.last) % LSEQ_WRAP
            if d != 1:
                counts.gaps += 1
                counts.lost += d - 1 if 1 < d <= _HALF_WRAP else lseq
        state.last = lseq
        state.recent.append((lseq, line))
        return True
