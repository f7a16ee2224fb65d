"""The Crazyflie uSD event log (Bitcraze's uSD-card deck), decoded into numpy columns.

The file, version 2, little endian (data_samples/real/README.md):

    u8    magic 0xBC
    u16   version (2)
    u16   number of event types
    per event type:
      u16     id
      char[]  name, NUL-terminated (e.g. ``estTDOA``)
      u16     number of variables
      per variable: char[] ``name(t)``, NUL-terminated; ``t`` is a Python struct code
              (``B b H h I i L l Q q e f d ?``), e.g. ``idA(B)``, ``locSrv.x(f)``
    events, up to the last 4 bytes:
      u16     event type id
      u64     timestamp, microseconds since the Crazyflie booted
      ...     the packed variables of that type, in header order, no padding
    u32   CRC-32 (zlib) of every byte before it

Older version-1 files (a u32 millisecond timestamp) are refused by name. Event types
may be declared in any order and the events of many types interleave.

A file cut short (battery out, card pulled) has no CRC: it reads up to the last
complete event, with a warning, also when blank bytes (all 0x00 or all 0xFF) follow
it. A file whose CRC matches must be exactly a header and whole events; anything else
is corrupt and raises ImportFormatError.

The events are found without a loop per event: every byte position whose two bytes
name a declared event type, whose event fits in the file and whose timestamp is
below 2^40 us (12.7 days of uptime) is a candidate; true events are candidates, and
the few false ones (a u16 inside an event that happens to name a type) are left out
by following each candidate to the one its size leads to, in runs of consecutive
candidates (one Python step per false candidate met, not per event).
"""

from __future__ import annotations

import logging
import re
import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.importers.files import read_input
from workbench.model.errors import ImportFormatError

log = logging.getLogger(__name__)

MAGIC = 0xBC
VERSION = 2
#: Bytes of an event's head: u16 id and u64 timestamp.
HEAD_BYTES = 10
#: A candidate event's timestamp must be below this (its top three bytes zero): 12.7 days.
_MAX_TIMESTAMP_US = 1 << 40
_VAR_RE = re.compile(r"(?P<name>[^()]+)\((?P<code>[a-zA-Z?])\)\Z")
#: struct codes (standard sizes, as '<' gives them) and their numpy equivalents.
_NUMPY_OF_CODE = {
    "b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "l": "<i4",
    "L": "<u4", "q": "<i8", "Q": "<u8", "e": "<f2", "f": "<f4", "d": "<f8", "?": "?",
}  # fmt: skip
#: Candidate positions are found this many bytes at a time (bounds the temporaries).
_SCAN_BYTES = 1 << 24


@dataclass(frozen=True)
class EventType:
    """One event type of the log: its id, name, variable names and struct codes."""

    id: int
    name: str
    variables: tuple[str, ...]
    codes: str

    @property
    def size(self) -> int:
        """Return the packed size of one event of this type in bytes, head included."""
        return HEAD_BYTES + struct.calcsize("<" + self.codes)

    def dtype(self) -> np.dtype:
        """Return the packed numpy dtype of one event (fields id, timestamp_us, v0, v1...)."""
        fields = [("id", "<u2"), ("timestamp_us", "<u8")]
        fields += [(f"v{i}", _NUMPY_OF_CODE[c]) for i, c in enumerate(self.codes)]
        return np.dtype(fields)


@dataclass(frozen=True)
class UsdLog:
    """A decoded uSD event log: the event types and, per type name, columns of its events.

    ``events[name]`` maps ``"timestamp_us"`` (uint64) and each variable name to an array
    in file order. ``truncated`` says why the file ended early (None when it is whole).
    """

    version: int
    types: tuple[EventType, ...]
    events: dict[str, dict[str, np.ndarray]]
    truncated: str | None = None

    def count(self, name: str) -> int:
        """Return the number of events of type ``name`` (0 when the type is absent)."""
        cols = self.events.get(name)
        return 0 if cols is None else int(cols["timestamp_us"].size)

    @property
    def start_us(self) -> int | None:
        """Return the log's start: the earliest of the event types' first timestamps (None
        without events).

        Each type's events are in time order, so this is the earliest event; it is also
        the UTIL dataset's definition of time 0 (its CSV counts from it).
        """
        firsts = [int(c["timestamp_us"][0]) for c in self.events.values()
                  if c["timestamp_us"].size]
        return min(firsts) if firsts else None


class _Reader:
    """Cursor over the header bytes that names the offset of any truncation."""

    def __init__(self, data: bytes, source: str) -> None:
        self.data, self.pos, self.source = data, 0, source

    def take(self, fmt: str, what: str) -> tuple[int, ...]:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise ImportFormatError(f"{self.source}: truncated header: {what} at byte {self.pos}")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise ImportFormatError(f"{self.source}: truncated header: {what} at byte {self.pos}")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("ascii")
        except UnicodeDecodeError:
            raise ImportFormatError(
                f"{self.source}: {what} at byte {self.pos} is not ASCII"
            ) from None


def _event_type(rd: _Reader) -> EventType:
    (type_id,) = rd.take("<H", "event type id")
    name = rd.cstring("event type name")
    (n_vars,) = rd.take("<H", f"variable count of {name}")
    names, codes = [], []
    for _ in range(n_vars):
        spec = rd.cstring(f"a variable of {name}")
        m = _VAR_RE.match(spec)
        if m is None or m["code"] not in _NUMPY_OF_CODE:
            raise ImportFormatError(
                f"{rd.source}: variable {spec!r} of {name} is not 'name(t)' with a struct code"
            )
        names.append(m["name"])
        codes.append(m["code"])
    if len(set(names)) != len(names):
        raise ImportFormatError(f"{rd.source}: event type {name} names a variable twice")
    return EventType(type_id, name, tuple(names), "".join(codes))


def _header(data: bytes, source: str) -> tuple[dict[int, EventType], int]:
    """Return the event types by id and the offset of the first event."""
    rd = _Reader(data, source)
    (magic,) = rd.take("<B", "magic")
    if magic != MAGIC:
        raise ImportFormatError(
            f"{source}: not a Crazyflie uSD event log (magic 0x{magic:02X}, expected 0x{MAGIC:02X})"
        )
    (version,) = rd.take("<H", "version")
    if version != VERSION:
        raise ImportFormatError(f"{source}: unsupported uSD log version {version} (need {VERSION})")
    (n_types,) = rd.take("<H", "event type count")
    types: dict[int, EventType] = {}
    for _ in range(n_types):
        et = _event_type(rd)
        if et.id in types or any(t.name == et.name for t in types.values()):
            raise ImportFormatError(
                f"{source}: event type {et.name} (id {et.id}) is defined twice"
            )
        types[et.id] = et
    return types, rd.pos


def _candidates(buf: np.ndarray, start: int, size_of: np.ndarray) -> np.ndarray:
    """Return the sorted positions >= start that could begin an event (see the module doc)."""
    n = len(buf)
    parts = []
    for lo in range(start, n - HEAD_BYTES + 1, _SCAN_BYTES):
        hi = min(lo + _SCAN_BYTES, n - HEAD_BYTES + 1)
        # The top three bytes of the u64 timestamp are zero (below 2^40 us): cheap, and it
        # leaves a few positions per event to look up.
        zero = buf[lo + 7 : hi + 9] == 0
        pos = np.flatnonzero(zero[:-2] & zero[1:-1] & zero[2:]) + lo
        size = size_of[buf[pos].astype(np.int64) | (buf[pos + 1].astype(np.int64) << 8)]
        parts.append(pos[(size > 0) & (pos + size <= n)])
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _chain(cand: np.ndarray, first: int, size_of_pos: np.ndarray) -> tuple[np.ndarray, int]:
    """Return (indices into ``cand`` of the events from ``first`` on, the byte after the last).

    ``size_of_pos`` (len(cand),) is each candidate's event size. The walk follows runs of
    candidates that lead to the next one, and steps once per run (a false candidate ends
    a run: the true event before it leads past it).
    """
    if not len(cand) or cand[0] != first:
        return np.zeros(0, dtype=np.int64), first
    after = cand + size_of_pos
    nxt = np.searchsorted(cand, after)
    nxt_pos = cand[np.minimum(nxt, len(cand) - 1)]
    succ = np.where((nxt < len(cand)) & (nxt_pos == after), nxt, -1)
    breaks = np.flatnonzero(succ != np.arange(1, len(cand) + 1))
    runs = []
    i = 0
    while True:
        j = int(breaks[np.searchsorted(breaks, i)])  # the last candidate is always a break
        runs.append((i, j))
        if succ[j] < 0:
            break
        i = int(succ[j])
    lo = np.array([r[0] for r in runs], dtype=np.int64)
    hi = np.array([r[1] for r in runs], dtype=np.int64) + 1
    lengths = hi - lo
    idx = np.repeat(lo - np.cumsum(lengths) + lengths, lengths) + np.arange(int(lengths.sum()))
    return idx, int(after[j])


def _columns(buf: np.ndarray, offsets: np.ndarray, et: EventType) -> dict[str, np.ndarray]:
    """Return the columns of the events of one type, decoded at once with a packed dtype."""
    dtype = et.dtype()
    if len(offsets):
        rows = np.lib.stride_tricks.sliding_window_view(buf, dtype.itemsize)[offsets]
        rec = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    else:
        rec = np.zeros(0, dtype)
    cols = {"timestamp_us": rec["timestamp_us"].copy()}
    cols.update({name: rec[f"v{i}"].copy() for i, name in enumerate(et.variables)})
    return cols


def _end_problem(data: bytes, e: int, end: int, types: dict[int, EventType]) -> tuple[str, bool]:
    """Return (what is at byte ``e`` where the events stop before ``end``, whether it is a cut).

    A cut is a known event that the file ends inside; anything else there is corruption.
    """
    rest = end - e
    if rest < 2:
        return f"a partial event id at byte {e}", True
    if data.count(data[e : e + 1], e, end) == rest and data[e] in (0x00, 0xFF):
        # A card that lost power can leave the file's last block unwritten: all 0x00 or 0xFF.
        return f"{rest} bytes of 0x{data[e]:02X} padding after the last event at byte {e}", True
    (tid,) = struct.unpack_from("<H", data, e)
    et = types.get(tid)
    if et is None and rest < 4:
        return f"{rest} bytes after the last event at byte {e}: a cut CRC-32", True
    if et is None:
        return f"unknown event type id {tid} at byte {e}", False
    if e + et.size > end:
        return f"the {et.name} event at byte {e} needs {et.size} bytes, {end - e} remain", True
    (ts,) = struct.unpack_from("<Q", data, e + 2)
    if ts >= _MAX_TIMESTAMP_US:
        return f"the {et.name} event at byte {e} has an impossible timestamp {ts} us", False
    return f"the {et.name} event at byte {e} does not follow from the one before", False


def parse_usd_log(data: bytes, source: str = "<usd log>") -> UsdLog:
    """Return the decoded uSD event log in ``data``; raises ImportFormatError when it is not one.

    A whole file (its CRC-32 matches) must hold only whole events. A file without a
    matching CRC is read up to its last complete event with a warning when it was cut
    short, and refused when its bytes are corrupt.
    """
    if len(data) < 5:
        raise ImportFormatError(f"{source}: truncated: {len(data)} bytes is too short for a log")
    types, start = _header(data, source)
    crc_ok = len(data) >= start + 4 and (
        struct.unpack_from("<I", data, len(data) - 4)[0] == zlib.crc32(data[:-4])
    )
    end = len(data) - 4 if crc_ok else len(data)
    buf = np.frombuffer(data, dtype=np.uint8)[:end]
    size_lut = np.zeros(1 << 16, dtype=np.int64)
    for tid, et in types.items():
        size_lut[tid] = et.size
    cand = _candidates(buf, start, size_lut)
    ids = buf[cand].astype(np.int64) | (buf[cand + 1].astype(np.int64) << 8)
    chain, e = _chain(cand, start, size_lut[ids])
    truncated = None
    if e != end:
        problem, cut = _end_problem(data, e, end, types)
        truncated = _classify(data, source, crc_ok, e, problem, cut, types)
    elif not crc_ok:
        truncated = f"it ends at byte {end}, after the header or a whole event, without a CRC-32"
    events_at, event_ids = cand[chain], ids[chain]
    events = {et.name: _columns(buf, events_at[event_ids == tid], et) for tid, et in types.items()}
    if truncated is not None:
        warnings.warn(
            f"{source}: truncated ({truncated}): read the {len(chain)} complete events before "
            f"byte {e}", stacklevel=2,
        )
    return UsdLog(VERSION, tuple(types.values()), events, truncated)


def _classify(data: bytes, source: str, crc_ok: bool, e: int, problem: str, cut: bool,
              types: dict[int, EventType]) -> str:
    """Return how the file was cut at byte ``e``; raises ImportFormatError when it is corrupt."""
    if crc_ok:  # the writer finished the file: its header or an event is wrong
        what = "truncated" if cut else "corrupt"
        raise ImportFormatError(f"{source}: {what}: {problem} before the CRC")
    if e == len(data) - 4:
        # Events end just where a CRC would start: a whole file with a bad CRC, unless the
        # last four bytes begin an event (a cut four bytes into it).
        (tid,) = struct.unpack_from("<H", data, e)
        if tid not in types:
            stored = struct.unpack_from("<I", data, e)[0]
            raise ImportFormatError(
                f"{source}: CRC-32 mismatch (stored 0x{stored:08X}, computed "
                f"0x{zlib.crc32(data[:e]):08X}): the file is corrupt"
            )
        return f"the {types[tid].name} event at byte {e} is cut after 4 bytes"
    if not cut:
        raise ImportFormatError(f"{source}: corrupt: {problem} (and no matching CRC-32)")
    return problem


def read_usd_log(path: str | Path) -> UsdLog:
    """Return the decoded uSD event log at ``path``."""
    p = Path(path)
    data = read_input(p)
    return parse_usd_log(data, str(p))
