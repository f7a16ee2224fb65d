"""Import a Crazyflie uSD event log (Loco Positioning TDoA3) into a log at the TDoA layer.

The file format (version 2, little endian; data_samples/real/README.md): magic 0xBC, u16 version,
u16 number of event types; per type u16 id, NUL-terminated name, u16 number of variables and
per variable a NUL-terminated ``name(t)`` whose ``t`` is a Python struct code; then events
(u16 id, u64 timestamp_us, the packed variables) up to the last 4 bytes, a CRC-32 (zlib) of
everything before them.

Mapping to the workbench: ``estTDOA(idA, idB, distanceDiff)`` becomes a tdoa row with
anchor_a = "A{idA}", anchor_b = "A{idB}" and ddiff_m = distanceDiff (= |p - b| - |p - a|);
``lhPosition(x, y, z)`` (a Lighthouse reference) becomes the truth table; the tag is ``T1``.
``t_ns = t0_ns + timestamp_us * 1000`` with the fixed default epoch ``T0_NS``
(2021-01-01T00:00:00Z): the log holds time since the drone booted, not a wall clock.
The anchors come from ``anchor_positions.yaml`` into a 3-D survey.
"""

from __future__ import annotations

import logging
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from workbench.logformat.writer import LogWriter
from workbench.model.errors import ImportFormatError
from workbench.model.events import Role
from workbench.model.survey import Survey, SurveyNode

log = logging.getLogger(__name__)

MAGIC = 0xBC
VERSION = 2
#: Default epoch added to the log's microseconds since boot: 2021-01-01T00:00:00Z in ns.
T0_NS = 1_609_459_200_000_000_000
TAG = "T1"
#: The Loco Positioning filter's TDoA standard deviation (RADIO.md), metres.
DEFAULT_SIGMA_M = 0.15
TDOA_EVENT = "estTDOA"
TRUTH_EVENT = "lhPosition"
_VAR_RE = re.compile(r"(?P<name>[^()]+)\((?P<code>[a-zA-Z?])\)\Z")
#: struct codes (standard sizes, as '<' gives them) and their numpy equivalents.
_NUMPY_OF_CODE = {
    "b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "l": "<i4",
    "L": "<u4", "q": "<i8", "Q": "<u8", "e": "<f2", "f": "<f4", "d": "<f8", "?": "?",
}  # fmt: skip
_EVENT_HEAD = struct.Struct("<HQ")


@dataclass(frozen=True)
class EventType:
    """One event type of the log: its id, name, variable names and struct codes."""

    id: int
    name: str
    variables: tuple[str, ...]
    codes: str

    @property
    def size(self) -> int:
        """Return the packed size of one event of this type in bytes, header included."""
        return _EVENT_HEAD.size + struct.calcsize("<" + self.codes)


@dataclass(frozen=True)
class UsdLog:
    """A decoded uSD event log: the event types and, per type name, columns of its events.

    ``events[name]`` maps ``"timestamp_us"`` (uint64) and each variable name to an array.
    """

    version: int
    types: tuple[EventType, ...]
    events: dict[str, dict[str, np.ndarray]]

    def count(self, name: str) -> int:
        """Return the number of events of type ``name`` (0 when the type is absent)."""
        cols = self.events.get(name)
        return 0 if cols is None else int(cols["timestamp_us"].size)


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
        if et.id in types:
            raise ImportFormatError(f"{source}: event type id {et.id} is defined twice")
        types[et.id] = et
    return types, rd.pos


def _event_offsets(data: bytes, start: int, end: int, types: dict[int, EventType],
                   source: str) -> dict[int, list[int]]:
    """Return the byte offsets of the events of each type id; raises on truncation."""
    sizes = {tid: et.size for tid, et in types.items()}
    offsets: dict[int, list[int]] = {tid: [] for tid in types}
    pos = start
    while pos < end:
        if pos + 2 > end:
            raise ImportFormatError(f"{source}: truncated: a partial event id at byte {pos}")
        (tid,) = struct.unpack_from("<H", data, pos)
        size = sizes.get(tid)
        if size is None:
            raise ImportFormatError(
                f"{source}: unknown event type id {tid} at byte {pos} (corrupt or truncated file)"
            )
        if pos + size > end:
            raise ImportFormatError(
                f"{source}: truncated: the {types[tid].name} event at byte {pos} needs {size} "
                f"bytes, {end - pos} remain before the CRC"
            )
        offsets[tid].append(pos)
        pos += size
    return offsets


def _columns(buf: np.ndarray, offsets: list[int], et: EventType) -> dict[str, np.ndarray]:
    """Return the columns of the events of one type, decoded at once with a packed dtype."""
    fields = [("id", "<u2"), ("timestamp_us", "<u8")]
    fields += [(f"v{i}", _NUMPY_OF_CODE[c]) for i, c in enumerate(et.codes)]
    dtype = np.dtype(fields)
    idx = np.asarray(offsets, dtype=np.int64)[:, None] + np.arange(dtype.itemsize)
    rec = buf[idx].reshape(-1).view(dtype) if offsets else np.zeros(0, dtype)
    cols = {"timestamp_us": rec["timestamp_us"].copy()}
    cols.update({name: rec[f"v{i}"].copy() for i, name in enumerate(et.variables)})
    return cols


def parse_usd_log(data: bytes, source: str = "<usd log>") -> UsdLog:
    """Return the decoded uSD event log in ``data``; raises ImportFormatError when it is not one.

    The structure is checked (magic, version, header, every event complete) before the CRC, so a
    cut file is reported as truncated rather than as a CRC mismatch.
    """
    if len(data) < 9:
        raise ImportFormatError(f"{source}: truncated: {len(data)} bytes is too short for a log")
    types, start = _header(data, source)
    end = len(data) - 4
    if start > end:
        raise ImportFormatError(f"{source}: truncated: the header runs into the CRC")
    offsets = _event_offsets(data, start, end, types, source)
    (stored,) = struct.unpack_from("<I", data, end)
    computed = zlib.crc32(data[:end])
    if stored != computed:
        raise ImportFormatError(
            f"{source}: CRC-32 mismatch (stored 0x{stored:08X}, computed 0x{computed:08X}): "
            "the file is corrupt"
        )
    buf = np.frombuffer(data, dtype=np.uint8)
    events = {et.name: _columns(buf, offsets[tid], et) for tid, et in types.items()}
    return UsdLog(VERSION, tuple(types.values()), events)


def read_usd_log(path: str | Path) -> UsdLog:
    """Return the decoded uSD event log at ``path``."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise ImportFormatError(f"{p} does not exist") from None
    except OSError as err:
        raise ImportFormatError(f"cannot read {p}: {err.strerror}") from err
    return parse_usd_log(data, str(p))


_YAML_KEY = re.compile(r"(?P<id>\d{1,3})\s*:\s*(#.*)?\Z")
_YAML_AXIS = re.compile(r"\s+(?P<axis>[xyz])\s*:\s*(?P<value>\S+)\s*(#.*)?\Z")


def parse_anchor_positions(
    text: str, source: str = "<anchor_positions.yaml>"
) -> dict[int, tuple[float, float, float]]:
    """Return anchor id -> (x, y, z) metres from the simple YAML of anchor_positions.yaml.

    Only that file's shape is accepted (an integer key per anchor, then indented ``x:``, ``y:``
    and ``z:`` numbers); anything else raises ImportFormatError naming the line, so no YAML
    library is needed.
    """
    anchors: dict[int, dict[str, float]] = {}
    current: int | None = None
    for no, line in enumerate(text.splitlines(), start=1):
        where = f"{source}:{no}"
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, axis = _YAML_KEY.match(line), _YAML_AXIS.match(line)
        if key is not None:
            current = int(key["id"])
            if current > 255 or current in anchors:
                raise ImportFormatError(f"{where}: anchor id {current} is repeated or above 255")
            anchors[current] = {}
        elif axis is not None and current is not None:
            try:
                value = float(axis["value"])
            except ValueError:
                raise ImportFormatError(f"{where}: {axis['axis']} is not a number") from None
            if not np.isfinite(value) or axis["axis"] in anchors[current]:
                raise ImportFormatError(f"{where}: {axis['axis']} is repeated or not finite")
            anchors[current][axis["axis"]] = value
        else:
            raise ImportFormatError(f"{where}: expected 'N:' or an indented 'x|y|z: number'")
    if not anchors:
        raise ImportFormatError(f"{source}: no anchors")
    for aid, xyz in anchors.items():
        if set(xyz) != {"x", "y", "z"}:
            lack = sorted({"x", "y", "z"} - set(xyz))
            raise ImportFormatError(f"{source}: anchor {aid} lacks {', '.join(lack)}")
    return {aid: (xyz["x"], xyz["y"], xyz["z"]) for aid, xyz in sorted(anchors.items())}


def anchor_id(firmware_id: int) -> str:
    """Return the survey id of a Loco Positioning anchor id: 3 -> "A3"."""
    return f"A{firmware_id}"


def crazyflie_survey(anchors: dict[int, tuple[float, float, float]], name: str) -> Survey:
    """Return the 3-D survey of the anchors (ids "A0".., in id order)."""
    nodes = tuple(SurveyNode(anchor_id(i), Role.ANCHOR, xyz) for i, xyz in sorted(anchors.items()))
    return Survey(name=name, frame="lps", dimensions=3, nodes=nodes)


@dataclass(frozen=True)
class Crazyflie:
    """A Crazyflie recording in the workbench's tables: tdoa, truth, the survey, the raw log."""

    tdoa: pd.DataFrame
    truth: pd.DataFrame
    survey: Survey
    usd: UsdLog


def _require(
    usd: UsdLog, name: str, variables: tuple[str, ...], source: str
) -> dict[str, np.ndarray]:
    cols = usd.events.get(name)
    missing = [] if cols is None else [v for v in variables if v not in cols]
    if cols is None or missing:
        raise ImportFormatError(
            f"{source}: the log has no {name}({', '.join(variables)}) events to import"
        )
    return cols


def tdoa_table(usd: UsdLog, anchors: dict[int, tuple[float, float, float]], *, t0_ns: int,
               sigma_m: float, source: str = "<usd log>") -> pd.DataFrame:
    """Return the tdoa table (t_ns, tag, anchor_a, anchor_b, ddiff_m, var_m2) of estTDOA."""
    cols = _require(usd, TDOA_EVENT, ("idA", "idB", "distanceDiff"), source)
    ida, idb = cols["idA"].astype(np.int64), cols["idB"].astype(np.int64)
    unknown = sorted(set(np.unique(np.concatenate([ida, idb])).tolist()) - set(anchors))
    if unknown:
        raise ImportFormatError(
            f"{source}: {TDOA_EVENT} names anchor(s) {unknown} that the anchor positions lack"
        )
    names = np.array([anchor_id(i) for i in range(256)], dtype=object)
    n = ida.size
    return pd.DataFrame({
        "t_ns": t0_ns + cols["timestamp_us"].astype(np.int64) * 1000,
        "tag": np.full(n, TAG, dtype=object),
        "anchor_a": names[ida],
        "anchor_b": names[idb],
        "ddiff_m": cols["distanceDiff"].astype(np.float64),
        "var_m2": np.full(n, sigma_m**2),
    })


def truth_table(usd: UsdLog, *, t0_ns: int, source: str = "<usd log>") -> pd.DataFrame:
    """Return the truth table (t_ns, tag, x_m, y_m, z_m) of the lhPosition events."""
    cols = _require(usd, TRUTH_EVENT, ("x", "y", "z"), source)
    n = cols["x"].size
    return pd.DataFrame({
        "t_ns": t0_ns + cols["timestamp_us"].astype(np.int64) * 1000,
        "tag": np.full(n, TAG, dtype=object),
        **{f"{v}_m": cols[v].astype(np.float64) for v in ("x", "y", "z")},
    })


def read_crazyflie(log_path: str | Path, anchors_yaml: str | Path, *, t0_ns: int = T0_NS,
                   sigma_m: float = DEFAULT_SIGMA_M) -> Crazyflie:
    """Return the recording at ``log_path`` with the anchors of ``anchors_yaml`` as tables."""
    if not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ImportFormatError(f"sigma_m must be finite and > 0, got {sigma_m!r}")
    usd = read_usd_log(log_path)
    ypath = Path(anchors_yaml)
    try:
        text = ypath.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ImportFormatError(f"{ypath} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ImportFormatError(f"cannot read {ypath}: {err}") from err
    anchors = parse_anchor_positions(text, str(ypath))
    src = str(log_path)
    return Crazyflie(
        tdoa=tdoa_table(usd, anchors, t0_ns=t0_ns, sigma_m=sigma_m, source=src),
        truth=truth_table(usd, t0_ns=t0_ns, source=src),
        survey=crazyflie_survey(anchors, Path(log_path).name),
        usd=usd,
    )


def import_crazyflie(log_path: str | Path, anchors_yaml: str | Path, out_mcap: str | Path, *,
                     t0_ns: int = T0_NS, sigma_m: float = DEFAULT_SIGMA_M) -> Crazyflie:
    """Return the recording after writing it to the log ``out_mcap`` (tdoa, truth, survey)."""
    data = read_crazyflie(log_path, anchors_yaml, t0_ns=t0_ns, sigma_m=sigma_m)
    with LogWriter(out_mcap, survey=data.survey, source=f"crazyflie uSD import of {log_path}") as w:
        w.write_tdoa(data.tdoa)
        w.write_truth_table(data.truth)
    log.info("crazyflie: %d tdoa rows, %d truth rows, %d anchors", len(data.tdoa),
             len(data.truth), len(data.survey.anchors))
    return data
