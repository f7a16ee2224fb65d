"""Import a flight of the UTIL dataset (University of Toronto's UWB TDoA dataset) from its CSV.

The dataset's CSV release holds one file per flight: the flight's Crazyflie uSD log
with each sensor's samples in its own group of columns, side by side. The header
names these columns (any order; other columns are ignored):

==========================================  ==================  ==========================
columns                                     uSD event           unit
==========================================  ==================  ==========================
t_tdoa, idA, idB, tdoa_meas                 estTDOA             s, anchor ids, m
t_acc, acc_x, acc_y, acc_z                  estAcceleration     s, g
t_gyro, gyro_x, gyro_y, gyro_z              estGyroscope        s, deg/s
t_tof, tof                                  estTOF              s, mm (range.zrange)
t_flow, deltaX, deltaY                      estFlow             s, pixels
t_baro, baro                                estBarometer        s, m (baro.asl)
t_pose, pose_x, pose_y, pose_z,             estPose             s, m, unit quaternion
pose_qx, pose_qy, pose_qz, pose_qw                                  (scalar last)
==========================================  ==================  ==========================

Times are seconds from the log's start (its earliest event). A group has as many rows
as its sensor has samples: the shorter groups are padded to the longest with empty
fields (or ``nan``). ``tdoa_meas`` keeps Bitcraze's sign, ``|p - an[idB]| - |p - an[idA]|``;
the pose is the body's (Vicon), so ``lever_arm_m`` moves it to the UWB antenna
([-0.01245, 0.00127, 0.0908] m on the UTIL quadrotor).

The tables are those of :mod:`workbench.importers.flight`, the same as the uSD log of
the flight gives (its time base included). The file is checked: a cut last line, a row
with another number of fields, a cell that is not a number, a value without its time
and an id that is not an integer 0..255 are each a one-line ImportFormatError naming
the line.
"""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from workbench.importers.anchors import read_anchors
from workbench.importers.files import read_input
from workbench.importers.flight import (
    DEFAULT_TAG,
    TDOA_SIGMA_M,
    Flight,
    FlightColumns,
    Pose,
    build_flight,
    t_ns_of_s,
    write_flight,
)
from workbench.model.errors import ImportFormatError

log = logging.getLogger(__name__)

#: Column groups: a time column and its value columns.
GROUPS: dict[str, tuple[str, ...]] = {
    "tdoa": ("t_tdoa", "idA", "idB", "tdoa_meas"),
    "accel": ("t_acc", "acc_x", "acc_y", "acc_z"),
    "gyro": ("t_gyro", "gyro_x", "gyro_y", "gyro_z"),
    "tof": ("t_tof", "tof"),
    "flow": ("t_flow", "deltaX", "deltaY"),
    "baro": ("t_baro", "baro"),
    "pose": ("t_pose", "pose_x", "pose_y", "pose_z", "pose_qx", "pose_qy", "pose_qz", "pose_qw"),
}
COLUMNS = tuple(c for cols in GROUPS.values() for c in cols)
#: pandas before 3 parses a printed double back exactly only when asked to; 3 always does,
#: and deprecates the option. Exact parsing makes the CSV's tables equal the uSD log's.
_EXACT: dict[str, Any] = (
    {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}
)
#: Sensor table -> its value columns from the CSV's, and the divisor to the table's unit.
_SENSORS: dict[str, tuple[dict[str, str], float]] = {
    "accel": ({"ax_g": "acc_x", "ay_g": "acc_y", "az_g": "acc_z"}, 1.0),
    "gyro": ({"wx_dps": "gyro_x", "wy_dps": "gyro_y", "wz_dps": "gyro_z"}, 1.0),
    "tof": ({"range_m": "tof"}, 1000.0),
    "flow": ({"dx_px": "deltaX", "dy_px": "deltaY"}, 1.0),
    "baro": ({"asl_m": "baro"}, 1.0),
}


def _lines(data: bytes, source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (start, end, 1-based number) of the non-empty lines, ends without ``\\r\\n``."""
    if not data.endswith((b"\n", b"\r")):
        raise ImportFormatError(f"{source}: truncated: the last line ends without a newline")
    buf = np.frombuffer(data, dtype=np.uint8)
    ends = np.flatnonzero(buf == ord("\n"))
    if data.endswith(b"\r"):
        ends = np.append(ends, len(data) - 1)
    starts = np.concatenate([[0], ends[:-1] + 1])
    trimmed = ends - (buf[np.maximum(ends - 1, 0)] == ord("\r")) * (ends > starts)
    number = np.arange(1, len(ends) + 1)
    keep = trimmed > starts
    return starts[keep], trimmed[keep], number[keep]


def _check_fields(data: bytes, source: str) -> tuple[list[str], np.ndarray]:
    """Return (the header's names, the line number of each data row); checks every row's
    field count against the header's."""
    starts, ends, number = _lines(data, source)
    high = np.flatnonzero(np.frombuffer(data, dtype=np.uint8) >= 0x80)
    if len(high):
        line = int(number[min(np.searchsorted(ends, high[0]), len(ends) - 1)]) if len(ends) else 1
        raise ImportFormatError(f"{source}:{line}: byte {high[0]} is not ASCII: not a UTIL CSV")
    if not len(starts):
        raise ImportFormatError(f"{source}: empty file, expected a UTIL CSV header")
    header = [h.strip() for h in data[starts[0] : ends[0]].decode("ascii").split(",")]
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise ImportFormatError(f"{source}: not a UTIL CSV: the header lacks "
                                f"{', '.join(missing)}")
    if len(set(header)) != len(header):
        raise ImportFormatError(f"{source}:{number[0]}: the header names a column twice")
    commas = np.concatenate([[0], np.cumsum(np.frombuffer(data, dtype=np.uint8) == ord(","))])
    fields = commas[ends] - commas[starts] + 1
    bad = np.flatnonzero(fields != len(header))
    if len(bad):
        i = int(bad[0])
        cut = " (the file is cut there)" if i == len(starts) - 1 else ""
        raise ImportFormatError(f"{source}:{number[i]}: {fields[i]} fields, the header has "
                                f"{len(header)}{cut}")
    return header, number[1:]


def _numbers(data: bytes, header: list[str], rows: np.ndarray, source: str) -> pd.DataFrame:
    """Return the UTIL columns as float64 (NaN where empty); raises naming a bad cell."""
    def read(dtype: type[str] | type[np.float64]) -> pd.DataFrame:
        return pd.read_csv(io.BytesIO(data), header=0, names=header, usecols=list(COLUMNS),
                           skip_blank_lines=True, engine="c", dtype=dtype,
                           keep_default_na=dtype is not str, **_EXACT)

    try:
        df = read(np.float64)
    except ValueError:
        pass
    else:
        if len(df) != len(rows):  # quotes or comment characters hid or joined lines
            raise ImportFormatError(f"{source}: {len(df)} rows read from {len(rows)} lines: "
                                    "not a plain CSV of numbers")
        return df
    try:
        text = read(str)
    except ValueError as err:
        raise ImportFormatError(f"{source}: not a readable CSV ({err})") from None
    for name in COLUMNS:
        cells = text[name].str.strip()
        parsed = pd.to_numeric(cells, errors="coerce")
        bad = np.flatnonzero(parsed.isna() & ~cells.str.lower().isin(["", "nan"]))
        if len(bad):
            raise ImportFormatError(f"{source}:{rows[bad[0]]}: {name} is not a number: "
                                    f"{cells.iloc[bad[0]]!r}")
    raise ImportFormatError(f"{source}: not a readable CSV of numbers")


def _group(df: pd.DataFrame, names: tuple[str, ...], rows: np.ndarray,
           source: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Return (the columns of the rows of one group whose time is set, their line numbers);
    each such row must set every value of the group, and no other row any."""
    values = df[list(names)].to_numpy(dtype=np.float64)
    timed = np.isfinite(values[:, 0])
    complete = np.all(np.isfinite(values), axis=1)
    empty = np.all(np.isnan(values[:, 1:]), axis=1)
    bad = np.flatnonzero((timed & ~complete) | (~timed & ~empty))
    if len(bad):
        i = int(bad[0])
        what = "a value without its time" if not timed[i] else "a time without all its values"
        raise ImportFormatError(f"{source}:{rows[i]}: {what} in {', '.join(names)}")
    return {name: values[timed, j] for j, name in enumerate(names)}, rows[timed]


def _anchor_ids(values: np.ndarray, name: str, rows: np.ndarray, source: str) -> np.ndarray:
    bad = np.flatnonzero((values != np.round(values)) | (values < 0) | (values > 255))
    if len(bad):
        value = float(values[bad[0]])
        raise ImportFormatError(f"{source}:{rows[bad[0]]}: {name} {value!r} is not an anchor id "
                                "(an integer 0..255)")
    return values.astype(np.int64)


def parse_util_csv(data: bytes, source: str = "<util csv>") -> FlightColumns:
    """Return the flight's columns from the bytes of a UTIL CSV."""
    data = data.removeprefix(b"\xef\xbb\xbf")  # a UTF-8 byte order mark, as some editors save
    header, rows = _check_fields(data, source)
    df = _numbers(data, header, rows, source)
    groups = {group: _group(df, names, rows, source) for group, names in GROUPS.items()}
    tdoa, tdoa_rows = groups["tdoa"]
    if not len(tdoa["t_tdoa"]):
        raise ImportFormatError(f"{source}: the CSV has no TDoA rows (t_tdoa is empty)")
    pose, _ = groups["pose"]
    if len(pose["t_pose"]):
        truth = Pose(t_ns_of_s(pose["t_pose"]),
                     np.stack([pose[f"pose_{a}"] for a in "xyz"], axis=1),
                     np.stack([pose[f"pose_q{a}"] for a in "xyzw"], axis=1), "estPose")
    else:
        warnings.warn(f"{source}: the CSV has no pose rows: no truth table is written",
                      stacklevel=3)
        truth = None
    sensors = {}
    for table, (columns, divisor) in _SENSORS.items():
        g, _ = groups[table]
        if len(g[GROUPS[table][0]]):
            sensors[table] = {col: g[name] / divisor for col, name in columns.items()}
            sensors[table]["t_ns"] = t_ns_of_s(g[GROUPS[table][0]])
    return FlightColumns(
        tdoa={"t_ns": t_ns_of_s(tdoa["t_tdoa"]),
              "id_a": _anchor_ids(tdoa["idA"], "idA", tdoa_rows, source),
              "id_b": _anchor_ids(tdoa["idB"], "idB", tdoa_rows, source),
              "ddiff_m": tdoa["tdoa_meas"]},
        pose=truth,
        sensors=sensors,
    )


def read_util(csv_path: str | Path, survey_path: str | Path, *,
              lever_arm_m: tuple[float, float, float] | None = None, tag: str = DEFAULT_TAG,
              sigma_m: float = TDOA_SIGMA_M) -> Flight:
    """Return the UTIL flight in ``csv_path`` with the anchors of ``survey_path`` as tables.

    ``survey_path``: the UTIL survey text, its .npz, or an anchor_positions.yaml.
    """
    p = Path(csv_path)
    data = read_input(p)
    cols = parse_util_csv(data, str(p))
    anchors = read_anchors(survey_path)
    return build_flight(cols, anchors, name=p.stem, tag=tag, lever_arm_m=lever_arm_m,
                        sigma_m=sigma_m, source=str(p))


def import_util(csv_path: str | Path, survey_path: str | Path, out_mcap: str | Path, *,
                lever_arm_m: tuple[float, float, float] | None = None, tag: str = DEFAULT_TAG,
                sigma_m: float = TDOA_SIGMA_M) -> Flight:
    """Return the UTIL flight after writing it to the log ``out_mcap``."""
    flight = read_util(csv_path, survey_path, lever_arm_m=lever_arm_m, tag=tag, sigma_m=sigma_m)
    write_flight(flight, out_mcap, f"UTIL CSV import of {csv_path}")
    return flight
