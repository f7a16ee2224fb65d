"""Import a Crazyflie uSD event log (Loco Positioning TDoA2 or TDoA3) into a log at the TDoA layer.

The file format is :mod:`workbench.importers.usdlog`'s; the tables, the time base and the
anchor naming are :mod:`workbench.importers.flight`'s. What each event type becomes:

==================  =================================================  =====================
event type          variables (any ``group.`` prefix accepted)          becomes
==================  =================================================  =====================
estTDOA             idA, idB, distanceDiff (m)                          tdoa (required)
estDistance         id, distance (m)                                    ranges
lhPosition          x, y, z (m)                                         truth (lighthouse)
estPose             locSrv.x/y/z (m), locSrv.qx/qy/qz/qw                truth (mocap)
estPosition         locSrv.x/y/z (m)                                    truth (mocap)
estAcceleration     acc.x/y/z (g)                                       accel
estGyroscope        gyro.x/y/z (deg/s)                                  gyro
estTOF              range.zrange (mm), or distance (m)                  tof (m)
estFlow             motion.deltaX, motion.deltaY (pixels)               flow
estBarometer        baro.asl (m)                                        baro
==================  =================================================  =====================

TDoA2 and TDoA3 firmware log the same estTDOA event; distanceDiff is
``|p - anchor[idB]| - |p - anchor[idA]|``. Other event types are skipped (logged). A
variable is found by its full name, else by its last dotted part when only one variable
of the event has it (``x`` finds ``locSrv.x``); an event with two candidates (``ext.x``
and ``stateEstimate.x``) must be named in full.

Truth: ``auto`` takes the first of lhPosition, estPose, estPosition that has events;
``lighthouse`` takes lhPosition and ``mocap`` estPose, else estPosition; ``none`` imports
no truth, with a warning. A lever arm needs estPose's quaternion.
"""

from __future__ import annotations

import enum
import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from workbench.importers.anchors import read_anchors
from workbench.importers.flight import (
    DEFAULT_TAG,
    TDOA_SIGMA_M,
    Flight,
    FlightColumns,
    Pose,
    build_flight,
    t_ns_of_us,
    write_flight,
)
from workbench.importers.usdlog import UsdLog, read_usd_log
from workbench.model.errors import ImportFormatError

log = logging.getLogger(__name__)

TDOA_EVENT = "estTDOA"
DISTANCE_EVENT = "estDistance"
LIGHTHOUSE_EVENT = "lhPosition"
POSE_EVENT = "estPose"
POSITION_EVENT = "estPosition"
_XYZ = ("x", "y", "z")
_QUAT = ("qx", "qy", "qz", "qw")


class TruthChoice(enum.Enum):
    """Where the truth comes from (``--truth``)."""

    AUTO = "auto"
    LIGHTHOUSE = "lighthouse"
    MOCAP = "mocap"
    NONE = "none"


#: The truth events each choice tries, in order.
_TRUTH_EVENTS = {
    TruthChoice.AUTO: (LIGHTHOUSE_EVENT, POSE_EVENT, POSITION_EVENT),
    TruthChoice.LIGHTHOUSE: (LIGHTHOUSE_EVENT,),
    TruthChoice.MOCAP: (POSE_EVENT, POSITION_EVENT),
    TruthChoice.NONE: (),
}
_SPELLED = {LIGHTHOUSE_EVENT: "lhPosition(x, y, z)",
            POSE_EVENT: "estPose(locSrv.x/y/z/qx/qy/qz/qw)",
            POSITION_EVENT: "estPosition(locSrv.x/y/z)"}
#: Sensor table -> (event, alternatives of (value column -> variable names, divisor to the
#: table's unit)).
_SENSORS: dict[str, tuple[str, tuple[tuple[dict[str, tuple[str, ...]], float], ...]]] = {
    "accel": ("estAcceleration",
              (({"ax_g": ("acc.x",), "ay_g": ("acc.y",), "az_g": ("acc.z",)}, 1.0),)),
    "gyro": ("estGyroscope",
             (({"wx_dps": ("gyro.x",), "wy_dps": ("gyro.y",), "wz_dps": ("gyro.z",)}, 1.0),)),
    "tof": ("estTOF", (({"range_m": ("range.zrange", "zrange")}, 1000.0),
                       ({"range_m": ("distance",)}, 1.0))),
    "flow": ("estFlow",
             (({"dx_px": ("motion.deltaX", "deltaX"), "dy_px": ("motion.deltaY", "deltaY")},
               1.0),)),
    "baro": ("estBarometer", (({"asl_m": ("baro.asl", "asl")}, 1.0),)),
}


@dataclass(frozen=True)
class Crazyflie(Flight):
    """A Crazyflie recording in the workbench's tables, with the decoded uSD log."""

    usd: UsdLog


def truth_choice(truth: TruthChoice | str) -> TruthChoice:
    """Return the TruthChoice named ``truth`` (auto, lighthouse, mocap or none)."""
    if isinstance(truth, TruthChoice):
        return truth
    try:
        return TruthChoice(truth)
    except ValueError:
        raise ImportFormatError(f"--truth must be one of {', '.join(c.value for c in TruthChoice)},"
                                f" got {truth!r}") from None


def variable(cols: dict[str, np.ndarray], names: tuple[str, ...], event: str,
             source: str) -> np.ndarray | None:
    """Return the first of ``names`` that the event's columns hold, else the one variable
    whose last dotted part is a name's last part; None when there is none."""
    for name in names:
        if name in cols:
            return cols[name]
    for name in names:
        short = name.rsplit(".", 1)[-1]
        hits = [v for v in cols if v != "timestamp_us" and v.rsplit(".", 1)[-1] == short]
        if len(hits) == 1:
            return cols[hits[0]]
        if hits:
            raise ImportFormatError(
                f"{source}: {event} has several {short} variables ({', '.join(hits)}); "
                "none is named " + " or ".join(names)
            )
    return None


def _present(usd: UsdLog, event: str) -> dict[str, np.ndarray] | None:
    cols = usd.events.get(event)
    return cols if cols is not None and cols["timestamp_us"].size else None


def _required(usd: UsdLog, event: str, fields: dict[str, tuple[str, ...]],
              source: str) -> dict[str, np.ndarray]:
    """Return the event's timestamps and the variables of ``fields`` by field name."""
    cols = _present(usd, event)
    found = {} if cols is None else {f: variable(cols, names, event, source)
                                     for f, names in fields.items()}
    if cols is None or any(v is None for v in found.values()):
        spelled = ", ".join(names[0] for names in fields.values())
        raise ImportFormatError(f"{source}: the log has no {event}({spelled}) events to import")
    out = {f: v for f, v in found.items() if v is not None}
    out["timestamp_us"] = cols["timestamp_us"]
    return out


def _pose(usd: UsdLog, event: str, start_us: int, source: str) -> Pose | None:
    """Return the truth samples of ``event`` (None when it has no events or no x, y, z)."""
    cols = _present(usd, event)
    if cols is None:
        return None
    prefix = "" if event == LIGHTHOUSE_EVENT else "locSrv."
    xyz = [variable(cols, (prefix + a, a), event, source) for a in _XYZ]
    quat = [variable(cols, (prefix + q, q), event, source) for q in _QUAT]
    if any(v is None for v in xyz):
        log.info("%s: %s has no x, y, z variables (%s)", source, event, ", ".join(cols))
        return None
    q = None
    if all(v is not None for v in quat):
        q = np.stack([np.asarray(v, dtype=np.float64) for v in quat if v is not None], axis=1)
    return Pose(t_ns_of_us(cols["timestamp_us"], start_us),
                np.stack([np.asarray(v, dtype=np.float64) for v in xyz if v is not None], axis=1),
                q, event)


def _truth(usd: UsdLog, choice: TruthChoice, start_us: int, source: str) -> Pose | None:
    if choice is TruthChoice.NONE:
        warnings.warn(f"{source}: --truth none: no truth table is written, so replays of the "
                      "log report no error", stacklevel=3)
        return None
    for event in _TRUTH_EVENTS[choice]:
        pose = _pose(usd, event, start_us, source)
        if pose is not None:
            return pose
    names = " or ".join(_SPELLED[e] for e in _TRUTH_EVENTS[choice])
    if choice is TruthChoice.AUTO:
        warnings.warn(f"{source}: the log has no {names} events: no truth table is written",
                      stacklevel=3)
        return None
    raise ImportFormatError(f"{source}: the log has no {names} events to import "
                            f"(--truth {choice.value})")


def _sensors(usd: UsdLog, start_us: int, source: str) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for table, (event, alternatives) in _SENSORS.items():
        cols = _present(usd, event)
        if cols is None:
            continue
        for fields, divisor in alternatives:
            found = {f: variable(cols, names, event, source) for f, names in fields.items()}
            if all(v is not None for v in found.values()):
                out[table] = {f: np.asarray(v, dtype=np.float64) / divisor
                              for f, v in found.items()}
                out[table]["t_ns"] = t_ns_of_us(cols["timestamp_us"], start_us)
                break
        else:
            warnings.warn(f"{source}: {event} has none of the variables of the {table} table "
                          f"(it has {', '.join(v for v in cols if v != 'timestamp_us')}); "
                          "its events are skipped", stacklevel=3)
    return out


def flight_columns(usd: UsdLog, truth: TruthChoice = TruthChoice.AUTO,
                   source: str = "<usd log>") -> FlightColumns:
    """Return the flight's columns from a decoded uSD log (the truth chosen by ``truth``)."""
    tdoa = _required(usd, TDOA_EVENT, {"id_a": ("idA",), "id_b": ("idB",),
                                       "ddiff_m": ("distanceDiff",)}, source)
    start_us = usd.start_us
    assert start_us is not None  # estTDOA has events
    distances = None
    cols = _present(usd, DISTANCE_EVENT)
    if cols is not None:
        ids, dist = (variable(cols, (n,), DISTANCE_EVENT, source) for n in ("id", "distance"))
        if ids is None or dist is None:
            warnings.warn(f"{source}: {DISTANCE_EVENT} lacks its id or distance variable; its "
                          "events are skipped", stacklevel=2)
        else:
            distances = {"t_ns": t_ns_of_us(cols["timestamp_us"], start_us), "id": ids,
                         "range_m": dist}
    used = {TDOA_EVENT, DISTANCE_EVENT, LIGHTHOUSE_EVENT, POSE_EVENT, POSITION_EVENT,
            *(event for event, _ in _SENSORS.values())}
    skipped = {t.name: usd.count(t.name) for t in usd.types if t.name not in used}
    if skipped:
        log.info("%s: skipped event types %s", source, skipped)
    return FlightColumns(
        tdoa={"t_ns": t_ns_of_us(tdoa["timestamp_us"], start_us), "id_a": tdoa["id_a"],
              "id_b": tdoa["id_b"], "ddiff_m": tdoa["ddiff_m"]},
        distances=distances,
        pose=_truth(usd, truth, start_us, source),
        sensors=_sensors(usd, start_us, source),
    )


def read_crazyflie(log_path: str | Path, anchors_path: str | Path, *,
                   truth: TruthChoice | str = TruthChoice.AUTO,
                   lever_arm_m: tuple[float, float, float] | None = None,
                   tag: str = DEFAULT_TAG, sigma_m: float = TDOA_SIGMA_M) -> Crazyflie:
    """Return the recording at ``log_path`` with the anchors of ``anchors_path`` as tables.

    ``anchors_path``: anchor_positions.yaml, a UTIL survey text or its .npz
    (:func:`workbench.importers.anchors.read_anchors`).
    """
    choice = truth_choice(truth)
    usd = read_usd_log(log_path)
    anchors = read_anchors(anchors_path)
    src = str(log_path)
    flight = build_flight(flight_columns(usd, choice, src), anchors, name=Path(log_path).stem,
                          tag=tag, lever_arm_m=lever_arm_m, sigma_m=sigma_m, source=src)
    return Crazyflie(**vars(flight), usd=usd)


def import_crazyflie(log_path: str | Path, anchors_path: str | Path, out_mcap: str | Path, *,
                     truth: TruthChoice | str = TruthChoice.AUTO,
                     lever_arm_m: tuple[float, float, float] | None = None,
                     tag: str = DEFAULT_TAG, sigma_m: float = TDOA_SIGMA_M) -> Crazyflie:
    """Return the recording after writing it to the log ``out_mcap``."""
    data = read_crazyflie(log_path, anchors_path, truth=truth, lever_arm_m=lever_arm_m,
                          tag=tag, sigma_m=sigma_m)
    write_flight(data, out_mcap, f"crazyflie uSD import of {log_path}")
    return data
