"""Seeded synthetic Crazyflie flights, written as a uSD event log and as a UTIL CSV.

A quadrotor flies a known figure-eight with a known attitude among eight Loco
Positioning anchors at two heights (a UTIL-like room). Its UWB antenna sits at
``LEVER_ARM_M`` in the body frame, and the TDoA samples are those of the antenna:
``|p_ant - a[idB]| - |p_ant - a[idA]|`` plus Gaussian noise, about 400 Hz. TDoA2 cycles
through the pairs (7, 0), (0, 1), ..., (6, 7); TDoA3 draws random pairs. The IMU,
ToF, flow and barometer carry plausible values; the motion-capture pose (estPose) is
the body's, 100 Hz.

Both files are written here with struct and numpy only, independently of the
importers, from the same events: the uSD log as Bitcraze's deck lays it out
(data_samples/real/README.md) and the CSV as the UTIL dataset's conversion lays it
out (times in seconds from the earliest event, each sensor's column group padded
with empty fields to the longest).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

#: A UTIL-like room: anchor id -> position, metres (four low, four high).
ANCHORS_M = {
    0: (-2.42, -4.02, 0.18), 1: (-2.82, 3.53, 2.59), 2: (3.48, 3.31, 0.15),
    3: (3.45, -3.72, 2.67), 4: (-3.28, -3.87, 2.67), 5: (3.27, -3.65, 0.18),
    6: (3.83, 3.65, 2.62), 7: (-2.72, 3.22, 0.16),
}  # fmt: skip
LEVER_ARM_M = (-0.01245, 0.00127, 0.0908)
BOOT_US = 123_456_789  # the Crazyflie's uptime when the log starts
TDOA2_PAIRS = [(7, 0)] + [(i, i + 1) for i in range(7)]
#: The UTIL CSV's columns, in its order.
CSV_COLUMNS = ("t_tdoa,idA,idB,tdoa_meas,t_acc,acc_x,acc_y,acc_z,t_gyro,gyro_x,gyro_y,gyro_z,"
               "t_tof,tof,t_flow,deltaX,deltaY,t_baro,baro,t_pose,pose_x,pose_y,pose_z,"
               "pose_qx,pose_qy,pose_qz,pose_qw").split(",")


def position_m(t_s: np.ndarray) -> np.ndarray:
    """Return the body's position (n, 3) at times ``t_s``: a figure-eight, about 0.5 m/s."""
    w = 2 * np.pi / 16.0
    return np.stack([1.6 * np.sin(w * t_s), 1.2 * np.sin(2 * w * t_s),
                     1.2 + 0.3 * np.sin(0.5 * w * t_s)], axis=1)


def quaternion_xyzw(t_s: np.ndarray) -> np.ndarray:
    """Return the body's attitude (n, 4), scalar last: yaw turning, roll and pitch rocking."""
    yaw, pitch, roll = 0.4 * t_s, 0.15 * np.sin(1.3 * t_s), 0.2 * np.sin(0.9 * t_s)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    return np.stack([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy], axis=1)


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """Return (n, 3, 3) body-to-world rotation matrices of unit quaternions (x, y, z, w)."""
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def antenna_m(t_s: np.ndarray) -> np.ndarray:
    """Return the UWB antenna's position (n, 3): the body's plus R(q) times the lever arm."""
    return position_m(t_s) + rotation_matrices(quaternion_xyzw(t_s)) @ np.array(LEVER_ARM_M)


@dataclass
class EventStream:
    """The events of one type: ``variables`` as ``name(code)``, timestamps, values per name."""

    variables: list[str]
    timestamp_us: np.ndarray
    values: dict[str, np.ndarray] = field(default_factory=dict)


def _times_us(rng: np.random.Generator, rate_hz: float, duration_s: float,
              offset_us: int = 0) -> np.ndarray:
    n = int(duration_s * rate_hz)
    jitter = rng.uniform(-0.2, 0.2, n) / rate_hz
    t = (np.arange(n) + 0.5) / rate_hz + jitter
    return BOOT_US + offset_us + np.rint(t * 1e6).astype(np.int64)


def _seconds(ts_us: np.ndarray) -> np.ndarray:
    return (ts_us - BOOT_US) / 1e6


def make_flight(seed: int, *, duration_s: float = 4.0, mode: str = "tdoa2",
                sigma_m: float = 0.05, tdoa_hz: float = 400.0,
                extra: bool = True) -> dict[str, EventStream]:
    """Return the event streams of a seeded flight, by event type name.

    ``extra`` adds an event type no importer knows (estYawError) and estDistance ranges.
    """
    rng = np.random.default_rng(seed)
    anchors = np.array([ANCHORS_M[i] for i in range(8)])
    out: dict[str, EventStream] = {}

    ts = _times_us(rng, tdoa_hz, duration_s)
    if mode == "tdoa2":
        pairs = np.array(TDOA2_PAIRS)[np.arange(len(ts)) % 8]
    else:
        ida = rng.integers(0, 8, len(ts))
        pairs = np.stack([ida, (ida + rng.integers(1, 8, len(ts))) % 8], axis=1)
    p = antenna_m(_seconds(ts))
    dd = (np.linalg.norm(p - anchors[pairs[:, 1]], axis=1)
          - np.linalg.norm(p - anchors[pairs[:, 0]], axis=1)
          + rng.standard_normal(len(ts)) * sigma_m)
    out["estTDOA"] = EventStream(["idA(B)", "idB(B)", "distanceDiff(f)"], ts, {
        "idA": pairs[:, 0], "idB": pairs[:, 1], "distanceDiff": dd})

    ts = _times_us(rng, 100.0, duration_s, offset_us=-8000)  # the first event of the log
    t = _seconds(ts)
    xyz, q = position_m(t), quaternion_xyzw(t)
    names = ["locSrv.x", "locSrv.y", "locSrv.z", "locSrv.qx", "locSrv.qy", "locSrv.qz",
             "locSrv.qw"]
    out["estPose"] = EventStream([n + "(f)" for n in names], ts,
                                 dict(zip(names, [*xyz.T, *q.T])))
    for event, group, rate in (("estAcceleration", "acc", 1000.0),
                               ("estGyroscope", "gyro", 1000.0)):
        ts = _times_us(rng, rate, duration_s)
        vals = rng.standard_normal((len(ts), 3)) * 0.1 + (0, 0, 1.0 if group == "acc" else 0)
        out[event] = EventStream([f"{group}.{a}(f)" for a in "xyz"], ts,
                                 {f"{group}.{a}": vals[:, i] for i, a in enumerate("xyz")})
    ts = _times_us(rng, 40.0, duration_s)
    out["estTOF"] = EventStream(["range.zrange(H)"], ts, {
        "range.zrange": np.rint(position_m(_seconds(ts))[:, 2] * 1000).astype(np.int64)})
    ts = _times_us(rng, 100.0, duration_s)
    out["estFlow"] = EventStream(["motion.deltaX(h)", "motion.deltaY(h)"], ts, {
        "motion.deltaX": rng.integers(-40, 40, len(ts)),
        "motion.deltaY": rng.integers(-40, 40, len(ts))})
    ts = _times_us(rng, 50.0, duration_s)
    out["estBarometer"] = EventStream(["baro.asl(f)"], ts, {
        "baro.asl": 112.0 + position_m(_seconds(ts))[:, 2] + rng.standard_normal(len(ts)) * 0.2})
    if extra:
        ts = _times_us(rng, 10.0, duration_s)
        out["estYawError"] = EventStream(["yawError(f)"], ts,
                                         {"yawError": rng.standard_normal(len(ts))})
        ts = _times_us(rng, 50.0, duration_s)
        ids = rng.integers(0, 8, len(ts))
        rng_m = np.linalg.norm(antenna_m(_seconds(ts)) - anchors[ids], axis=1)
        out["estDistance"] = EventStream(["id(B)", "distance(f)"], ts,
                                         {"id": ids, "distance": rng_m})
    return out


_NUMPY = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "f": "<f4",
          "d": "<f8", "Q": "<u8"}


def _split(spec: str) -> tuple[str, str]:
    return spec[:-3], spec[-2]


def as_stored(streams: dict[str, EventStream]) -> dict[str, EventStream]:
    """Return the streams with each value as the log stores it (float32 rounding and all)."""
    out = {}
    for name, s in streams.items():
        vals = {}
        for spec in s.variables:
            var, code = _split(spec)
            vals[var] = s.values[var].astype(_NUMPY[code]).astype(np.float64)
        out[name] = EventStream(s.variables, s.timestamp_us, vals)
    return out


def _header(streams: dict[str, EventStream], ids: dict[str, int]) -> bytes:
    head = bytearray(struct.pack("<BHH", 0xBC, 2, len(streams)))
    for name, s in streams.items():
        head += struct.pack("<H", ids[name]) + name.encode() + b"\0"
        head += struct.pack("<H", len(s.variables))
        for spec in s.variables:
            head += spec.encode() + b"\0"
    return bytes(head)


def _records(streams: dict[str, EventStream], ids: dict[str, int]) -> list[np.ndarray]:
    """Return per stream its packed events, (n, size) bytes."""
    rows = []
    for name, s in streams.items():
        fields = [("id", "<u2"), ("ts", "<u8")] + [
            (f"v{j}", _NUMPY[_split(v)[1]]) for j, v in enumerate(s.variables)]
        rec = np.zeros(len(s.timestamp_us), dtype=np.dtype(fields))
        rec["id"], rec["ts"] = ids[name], s.timestamp_us
        for j, spec in enumerate(s.variables):
            rec[f"v{j}"] = s.values[_split(spec)[0]]
        rows.append(rec.view(np.uint8).reshape(len(rec), rec.dtype.itemsize))
    return rows


def usd_layout(streams: dict[str, EventStream]) -> tuple[int, list[str], np.ndarray]:
    """Return (header bytes, the type name of each event in file order, each one's end byte)
    of the file :func:`usd_bytes` writes."""
    ids = {name: 3 * k + 1 for k, name in enumerate(streams)}
    head = len(_header(streams, ids))
    sizes = [r.shape[1] for r in _records(streams, ids)]
    k, _ = _file_order(streams)
    ends = head + np.cumsum(np.array(sizes)[k])
    names = list(streams)
    return head, [names[i] for i in k], ends


def _file_order(streams: dict[str, EventStream]) -> tuple[np.ndarray, np.ndarray]:
    """Return (stream index, index within the stream) of each event, in time order (ties in
    stream order)."""
    t = np.concatenate([s.timestamp_us for s in streams.values()])
    k = np.concatenate([np.full(len(s.timestamp_us), i) for i, s in enumerate(streams.values())])
    idx = np.concatenate([np.arange(len(s.timestamp_us)) for s in streams.values()])
    sort = np.lexsort((k, t))
    return k[sort], idx[sort]


def usd_bytes(streams: dict[str, EventStream], ids: dict[str, int] | None = None) -> bytes:
    """Return a version-2 uSD event log of the streams (header in dict order, events in time
    order, ties in header order), with its CRC-32."""
    ids = ids or {name: 3 * k + 1 for k, name in enumerate(streams)}
    rows = _records(streams, ids)
    k, idx = _file_order(streams)
    sizes = np.array([r.shape[1] for r in rows])[k]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    body = np.zeros(int(sizes.sum()), dtype=np.uint8)
    for kk, r in enumerate(rows):
        sel = k == kk
        body[starts[sel][:, None] + np.arange(r.shape[1])] = r[idx[sel]]
    data = _header(streams, ids) + body.tobytes()
    return data + struct.pack("<I", zlib.crc32(data))


#: The CSV's column groups: (event, variables) in the order of CSV_COLUMNS.
_CSV_GROUPS = (
    ("estTDOA", ("idA", "idB", "distanceDiff")),
    ("estAcceleration", ("acc.x", "acc.y", "acc.z")),
    ("estGyroscope", ("gyro.x", "gyro.y", "gyro.z")),
    ("estTOF", ("range.zrange",)),
    ("estFlow", ("motion.deltaX", "motion.deltaY")),
    ("estBarometer", ("baro.asl",)),
    ("estPose", ("locSrv.x", "locSrv.y", "locSrv.z", "locSrv.qx", "locSrv.qy", "locSrv.qz",
                 "locSrv.qw")),
)


def util_csv(streams: dict[str, EventStream]) -> bytes:
    """Return the UTIL CSV of the streams, as the dataset's conversion writes it."""
    stored = as_stored(streams)
    start_ms = min(s.timestamp_us.min() for s in stored.values()) / 1000.0
    columns: list[list[str]] = []
    for event, variables in _CSV_GROUPS:
        s = stored[event]
        t = (s.timestamp_us / 1000.0 - start_ms) / 1000.0
        columns.append([repr(float(v)) for v in t])
        columns += [[repr(float(v)) for v in s.values[var]] for var in variables]
    n = max(len(c) for c in columns)
    lines = [",".join(CSV_COLUMNS)]
    padded = [c + [""] * (n - len(c)) for c in columns]
    lines += [",".join(row) for row in zip(*padded)]
    return ("\r\n".join(lines) + "\r\n").encode("ascii")


def util_survey_text() -> str:
    """Return a UTIL survey text of ANCHORS_M, with the lines the importer must ignore."""
    lines = ["vicon1,0.0065,0.0096,0.0055"]
    for i, (x, y, z) in ANCHORS_M.items():
        lines += [f"anchor{i}_{k},{x + 0.1 * k!r},{y!r},{z!r}" for k in range(3)]
        lines.append(f"anchorAnt{i},{x!r},{y!r},{z + 0.02!r}")
    lines += [f"an{i}_p,{x!r},{y!r},{z!r}" for i, (x, y, z) in ANCHORS_M.items()]
    lines += [f"an{i}_quat,0.5,0.5,0.5,-0.5" for i in ANCHORS_M]
    return "\n".join(lines) + "\n"


def anchors_yaml() -> str:
    """Return ANCHORS_M as Bitcraze's anchor_positions.yaml (block style)."""
    return "".join(f"{i}:\n  x: {x}\n  y: {y}\n  z: {z}\n" for i, (x, y, z) in ANCHORS_M.items())
