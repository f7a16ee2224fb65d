"""A Crazyflie flight in the workbench's tables: tdoa, ranges, truth and the sensor tables.

Both readers of Crazyflie flights, the uSD event log (:mod:`workbench.importers.crazyflie`)
and the UTIL dataset's CSV (:mod:`workbench.importers.util`), decode their file into
:class:`FlightColumns` and build the tables here, so one flight gives the same tables
from either file.

Time: the files count from the Crazyflie's boot (the uSD log, microseconds) or from the
log's start (the CSV, seconds), never from a wall clock. A row's host time is
``t_ns = T0_NS + (its time - the log's start)``, the start being the earliest of the
event types' first events (what the CSV calls 0 s): ``T0_NS + (timestamp_us - start_us) * 1000``
for the uSD log and ``T0_NS + round(t_s * 1e6) * 1000`` for the CSV, whose times are
microseconds printed as seconds. ``T0_NS`` is a fixed epoch, 2021-01-01T00:00:00Z.

Tables (docs/importing.md): ``estTDOA(idA, idB, distanceDiff)`` becomes a tdoa row with
anchor_a "A{idA}", anchor_b "A{idB}", ddiff_m = distanceDiff (= |p - b| - |p - a|) and
var_m2 = sigma^2; ``estDistance(id, distance)`` a ranges row; the truth pose a truth row,
moved to the antenna by a lever arm when one is given; the IMU, ToF, flow and barometer
samples rows of the sensor tables. One vehicle, tag ``T1`` unless chosen.
"""

from __future__ import annotations

import logging
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from workbench.importers.anchors import Anchors, anchor_id, crazyflie_survey
from workbench.logformat.schema import SENSOR_TABLES, TABLES
from workbench.logformat.writer import LogWriter
from workbench.model.errors import ImportFormatError
from workbench.model.survey import Survey

log = logging.getLogger(__name__)

#: The fixed epoch of the log's start: 2021-01-01T00:00:00Z in ns.
T0_NS = 1_609_459_200_000_000_000
DEFAULT_TAG = "T1"
#: The Loco Positioning filter's TDoA standard deviation (RADIO.md), metres.
TDOA_SIGMA_M = 0.15
#: The Loco Positioning TWR tag's range standard deviation, metres.
RANGE_SIGMA_M = 0.25
#: A quaternion whose norm is further than this from 1 is not a rotation (a dropout).
_QUAT_NORM_TOL = 0.1
_TAG_RE = re.compile(r"[A-Za-z0-9_-]{1,8}\Z")
_ANCHOR_NAMES = np.array([anchor_id(i) for i in range(256)], dtype=object)


def t_ns_of_us(timestamp_us: np.ndarray, start_us: int) -> np.ndarray:
    """Return host times (int64 ns) of uSD timestamps (us since boot) given the log's start."""
    return T0_NS + (timestamp_us.astype(np.int64) - np.int64(start_us)) * 1000


def t_ns_of_s(t_s: np.ndarray) -> np.ndarray:
    """Return host times (int64 ns) of times in seconds from the log's start (whole us)."""
    return T0_NS + np.rint(np.asarray(t_s, dtype=np.float64) * 1e6).astype(np.int64) * 1000


@dataclass(frozen=True)
class Pose:
    """Truth samples: ``xyz_m`` (n, 3) body positions, ``quat_xyzw`` (n, 4) or None."""

    t_ns: np.ndarray
    xyz_m: np.ndarray
    quat_xyzw: np.ndarray | None
    source: str  # what the file called it, e.g. "estPose" or "lhPosition"


@dataclass(frozen=True)
class FlightColumns:
    """A decoded flight before it becomes tables; each part maps a column to an array (n,).

    ``tdoa``: t_ns, id_a, id_b, ddiff_m; ``distances``: t_ns, id, range_m; ``sensors``:
    sensor table -> its columns (t_ns and the table's value columns).
    """

    tdoa: dict[str, np.ndarray]
    distances: dict[str, np.ndarray] | None = None
    pose: Pose | None = None
    sensors: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


@dataclass(frozen=True)
class Flight:
    """A flight in the workbench's tables; ``sensors`` holds the sensor tables it has."""

    tdoa: pd.DataFrame
    ranges: pd.DataFrame
    truth: pd.DataFrame
    sensors: dict[str, pd.DataFrame]
    survey: Survey
    truth_source: str | None


def parse_lever_arm(text: str) -> tuple[float, float, float]:
    """Return the lever arm "X,Y,Z" (metres, body frame) as three finite floats."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)):
        raise ImportFormatError(f"--lever-arm must be three numbers X,Y,Z in metres, got {text!r}")
    return values[0], values[1], values[2]


def check_tag(tag: str) -> str:
    """Return ``tag`` when it is a valid node id (1-8 of A-Z a-z 0-9 _ -)."""
    if not _TAG_RE.match(tag):
        raise ImportFormatError(f"--tag must be 1-8 letters, digits, '_' or '-', got {tag!r}")
    return tag


def rotate(quat_xyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Return (n, 3): the body vector ``v`` (3,) rotated into the world by unit quaternions.

    ``quat_xyzw`` (n, 4), scalar last; R(q) v = v + 2w (u x v) + 2 u x (u x v), u = (x, y, z).
    """
    u, w = quat_xyzw[:, :3], quat_xyzw[:, 3:4]
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)


def _check_ids(ids: np.ndarray, anchors: Anchors, event: str, source: str) -> None:
    unknown = sorted(set(np.unique(ids).tolist()) - set(anchors))
    if unknown:
        raise ImportFormatError(
            f"{source}: {event} names anchor id(s) {unknown} that the survey lacks "
            f"(it has {sorted(anchors)})"
        )


def tdoa_frame(cols: dict[str, np.ndarray], anchors: Anchors, tag: str, sigma_m: float,
               source: str) -> pd.DataFrame:
    """Return the tdoa table (t_ns, tag, anchor_a, anchor_b, ddiff_m, var_m2) of the samples."""
    ida, idb = cols["id_a"].astype(np.int64), cols["id_b"].astype(np.int64)
    _check_ids(np.concatenate([ida, idb]), anchors, "a TDoA sample", source)
    n = ida.size
    return _sorted(pd.DataFrame({
        "t_ns": cols["t_ns"].astype(np.int64),
        "tag": np.full(n, tag, dtype=object),
        "anchor_a": _ANCHOR_NAMES[ida],
        "anchor_b": _ANCHOR_NAMES[idb],
        "ddiff_m": cols["ddiff_m"].astype(np.float64),
        "var_m2": np.full(n, sigma_m**2),
    }))


def ranges_frame(cols: dict[str, np.ndarray] | None, anchors: Anchors, tag: str,
                 source: str) -> pd.DataFrame:
    """Return the ranges table (t_ns, tag, anchor, range_m, var_m2) of the distances."""
    if cols is None:
        return _empty("ranges")
    ids = cols["id"].astype(np.int64)
    _check_ids(ids, anchors, "a distance sample", source)
    n = ids.size
    return _sorted(pd.DataFrame({
        "t_ns": cols["t_ns"].astype(np.int64),
        "tag": np.full(n, tag, dtype=object),
        "anchor": _ANCHOR_NAMES[ids],
        "range_m": cols["range_m"].astype(np.float64),
        "var_m2": np.full(n, RANGE_SIGMA_M**2),
    }))


def truth_frame(pose: Pose | None, tag: str, lever_arm_m: tuple[float, float, float] | None,
                source: str) -> pd.DataFrame:
    """Return the truth table (t_ns, tag, x_m, y_m, z_m): the body position, or the antenna's
    at ``lever_arm_m`` (body frame) when given. Rows that are not finite are dropped."""
    if pose is None:
        if lever_arm_m is not None:
            raise ImportFormatError(f"{source}: --lever-arm needs a truth pose with a "
                                    "quaternion, and no truth is imported")
        return _empty("truth")
    xyz = pose.xyz_m.astype(np.float64)
    keep = np.all(np.isfinite(xyz), axis=1)
    if lever_arm_m is not None:
        if pose.quat_xyzw is None:
            raise ImportFormatError(
                f"{source}: --lever-arm needs the truth's orientation, and the {pose.source} "
                "truth has no quaternion (qx, qy, qz, qw)"
            )
        q = pose.quat_xyzw.astype(np.float64)
        norm = np.linalg.norm(q, axis=1)
        keep &= np.isfinite(norm) & (np.abs(norm - 1.0) < _QUAT_NORM_TOL)
        q = q / np.where(keep, norm, 1.0)[:, None]
        xyz = xyz + rotate(q, np.asarray(lever_arm_m, dtype=np.float64))
    if not keep.all():
        warnings.warn(f"{source}: dropped {int((~keep).sum())} of {keep.size} {pose.source} "
                      "truth rows that are not a finite position (and unit quaternion)",
                      stacklevel=3)
    n = int(keep.sum())
    return _sorted(pd.DataFrame({
        "t_ns": pose.t_ns[keep].astype(np.int64),
        "tag": np.full(n, tag, dtype=object),
        **{name: xyz[keep, j] for j, name in enumerate(("x_m", "y_m", "z_m"))},
    }))


def sensor_frame(table: str, cols: dict[str, np.ndarray], tag: str) -> pd.DataFrame:
    """Return the sensor table ``table`` (t_ns, tag, its value columns) of the columns."""
    n = cols["t_ns"].size
    data: dict[str, np.ndarray] = {"t_ns": cols["t_ns"].astype(np.int64),
                                   "tag": np.full(n, tag, dtype=object)}
    for name, _ in TABLES[table][2:]:
        data[name] = cols[name].astype(np.float64)
    return _sorted(pd.DataFrame(data))


def _sorted(df: pd.DataFrame) -> pd.DataFrame:
    """Return ``df`` in time order (stable), as the log's reader returns its tables."""
    return df.sort_values("t_ns", kind="stable").reset_index(drop=True)


def _empty(table: str) -> pd.DataFrame:
    return pd.DataFrame({name: pd.Series(dtype=object if name in ("tag", "anchor") else
                                         np.int64 if name == "t_ns" else np.float64)
                         for name, _ in TABLES[table]})


def build_flight(cols: FlightColumns, anchors: Anchors, *, name: str, tag: str = DEFAULT_TAG,
                 lever_arm_m: tuple[float, float, float] | None = None,
                 sigma_m: float = TDOA_SIGMA_M, source: str = "<flight>") -> Flight:
    """Return the flight's tables and the 3-D survey (named ``name``) of its anchors."""
    if not (np.isfinite(sigma_m) and sigma_m > 0):
        raise ImportFormatError(f"sigma_m must be finite and > 0, got {sigma_m!r}")
    check_tag(tag)
    return Flight(
        tdoa=tdoa_frame(cols.tdoa, anchors, tag, sigma_m, source),
        ranges=ranges_frame(cols.distances, anchors, tag, source),
        truth=truth_frame(cols.pose, tag, lever_arm_m, source),
        sensors={t: sensor_frame(t, cols.sensors[t], tag) for t in SENSOR_TABLES
                 if t in cols.sensors},
        survey=crazyflie_survey(anchors, name),
        truth_source=None if cols.pose is None else cols.pose.source,
    )


def write_flight(flight: Flight, out: str | Path, source: str) -> None:
    """Write the flight's tables, with its survey attached, to the log ``out``."""
    with LogWriter(out, survey=flight.survey, source=source) as w:
        w.write_tdoa(flight.tdoa)
        if len(flight.ranges):
            w.write_ranges(flight.ranges)
        if len(flight.truth):
            w.write_truth_table(flight.truth)
        for table, df in flight.sensors.items():
            w.write_sensor(table, df)
    log.info("%s: %d tdoa rows, %d ranges, %d truth rows, sensors %s", out, len(flight.tdoa),
             len(flight.ranges), len(flight.truth),
             {t: len(df) for t, df in flight.sensors.items()} or "none")
