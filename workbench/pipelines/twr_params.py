"""Parameters of the TWR methods: the ``[twr]`` section of a variant config.

A variant TOML changes any of them by name, for example::

    method = "twr-ekf"
    [twr]
    accel_psd_m2_s3 = 0.1
    window_ms = 600.0
    anchors = ["A1", "A2"]           # use only these anchors (the paper's 2-anchor rows)
    bounds = [[-0.5, -0.5, -1.0], [5.7, 4.8, 1.0]]   # or "survey" (default) or "none"

This module imports nothing of the pipelines, so the method configuration can hold
a :class:`TwrParams` section without an import cycle.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields, replace
from typing import Any

from workbench.measurements.ranging import Scheme
from workbench.model.errors import MethodError


class RangeSource(enum.StrEnum):
    """Where a TWR method takes its ranges from."""

    AUTO = "auto"  # DS-TWR exchanges when the log has RX FINAL lines, else the ranges table
    EXCHANGES = "exchanges"
    RANGES = "ranges"


class TwrSolver(enum.StrEnum):
    """The fix stage of a TWR method."""

    CLOSED = "closed"
    POWELL = "powell"
    BFGS = "bfgs"
    TRF = "trf"
    BATCHED = "batched"
    EKF = "ekf"


@dataclass(frozen=True, slots=True)
class TwrParams:
    """Every knob of a TWR method, in SI units as named (times in ms, as the other sections)."""

    solver: TwrSolver = TwrSolver.TRF
    source: RangeSource = RangeSource.AUTO
    scheme: Scheme = Scheme.ASYMMETRIC
    #: 1-sigma of a DS-TWR range, and of a logged range without var_m2.
    sigma_m: float = 0.05
    #: A FINAL this long after its POLL (host time) belongs to another exchange.
    max_exchange_ms: float = 200.0
    #: A fix takes each anchor's latest range no older than this.
    window_ms: float = 500.0
    #: Use only these anchors (empty: every surveyed anchor).
    anchors: tuple[str, ...] = ()
    #: Apply each anchor's survey calibration: (measured - range_bias_m) / range_scale.
    calibrate: bool = True
    #: Start each fix from the last one and resolve two-anchor mirrors by it.
    history: bool = True
    #: "survey": the infrastructure box plus margin_m; "none"; "box": box_m.
    bounds: str = "survey"
    margin_m: float = 0.5
    #: (x, y, z) low then (x, y, z) high corner, metres, when bounds = "box".
    box_m: tuple[float, ...] = ()
    #: A prior start (x, y, z) for the first fix's history (empty: none).
    start_m: tuple[float, ...] = ()
    #: twr-ekf: white-acceleration spectral density, gate, and reset after this many gated.
    accel_psd_m2_s3: float = 0.5
    gate_sigma: float = 4.0
    reset_after: int = 8
    #: twr-ekf: prior 1-sigma of the tag's range bias (0: not estimated), its random walk
    #: (m per root second), and Huber's constant on the normalized innovation (0: off).
    range_bias_sigma_m: float = 0.2
    range_bias_walk_m_sqrt_s: float = 0.001
    huber_k: float = 1.345
    #: twr-smooth streamed (``uwb-replay --stream``): an epoch is smoothed over the ranges of
    #: this many seconds after it (the whole log's smoother reaches to the end). The range
    #: bias state has a long memory, so the lag is long: docs/methods.md, "Incremental replay".
    smooth_lag_s: float = 120.0


_ENUMS: dict[str, type[enum.StrEnum]] = {"solver": TwrSolver, "source": RangeSource,
                                         "scheme": Scheme}
_POSITIVE = ("sigma_m", "max_exchange_ms", "window_ms", "accel_psd_m2_s3", "gate_sigma",
             "smooth_lag_s")


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MethodError(f"{where} = {value!r}: expected a finite number")
    return float(value)


def _coerce(key: str, value: Any, default: Any, where: str) -> Any:
    if key in _ENUMS:
        try:
            return _ENUMS[key](value)
        except ValueError:
            choices = ", ".join(m.value for m in _ENUMS[key])
            raise MethodError(f"{where} = {value!r}: choose one of {choices}") from None
    if key == "anchors":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise MethodError(f"{where} = {value!r}: expected a list of anchor ids")
        return tuple(value)
    if key in ("start_m", "box_m"):
        if not isinstance(value, list):
            raise MethodError(f"{where} = {value!r}: expected a list of numbers")
        return tuple(_number(v, where) for v in value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise MethodError(f"{where} = {value!r}: expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise MethodError(f"{where} = {value!r}: expected an integer")
        return value
    if isinstance(default, float):
        return _number(value, where)
    if not isinstance(value, str):
        raise MethodError(f"{where} = {value!r}: expected a string")
    return value


def _bounds_value(value: Any, where: str) -> dict[str, Any]:
    """Return the fields a ``bounds`` value sets: a name, or a [[low], [high]] box."""
    if isinstance(value, str):
        if value not in ("survey", "none", "box"):
            raise MethodError(f"{where} = {value!r}: choose survey, none or [[x, y, z], [x, y, z]]")
        return {"bounds": value}
    if (isinstance(value, list) and len(value) == 2
            and all(isinstance(c, list) and len(c) == 3 for c in value)):
        return {"bounds": "box", "box_m": tuple(_number(v, where) for c in value for v in c)}
    raise MethodError(f"{where} = {value!r}: expected survey, none or [[x, y, z], [x, y, z]]")


def apply_twr_overrides(params: TwrParams, values: Any, source: str) -> TwrParams:
    """Return ``params`` with a ``[twr]`` table applied; raises MethodError naming twr.key."""
    if not isinstance(values, dict):
        raise MethodError(f"{source}: [twr] must be a table")
    known = {f.name for f in fields(TwrParams)}
    changes: dict[str, Any] = {}
    for key, value in values.items():
        where = f"{source}: twr.{key}"
        if key not in known:
            raise MethodError(f"{source}: unknown key twr.{key!r}; [twr] keys are "
                              f"{', '.join(sorted(known))}")
        if key == "bounds":
            changes.update(_bounds_value(value, where))
        else:
            changes[key] = _coerce(key, value, getattr(params, key), where)
    out = replace(params, **changes)
    validate_twr(out, source)
    return out


def validate_twr(p: TwrParams, source: str) -> None:
    """Raise MethodError when a parameter is out of its range (names twr.key)."""
    for key in _POSITIVE:
        if not getattr(p, key) > 0:
            raise MethodError(f"{source}: twr.{key} must be positive, got {getattr(p, key)!r}")
    for key in ("margin_m", "range_bias_sigma_m", "range_bias_walk_m_sqrt_s", "huber_k"):
        if not getattr(p, key) >= 0:
            raise MethodError(f"{source}: twr.{key} must be >= 0, got {getattr(p, key)!r}")
    if p.reset_after < 1:
        raise MethodError(f"{source}: twr.reset_after must be >= 1, got {p.reset_after!r}")
    if p.bounds == "box" and (len(p.box_m) != 6 or not all(
            lo < hi for lo, hi in zip(p.box_m[:3], p.box_m[3:]))):
        raise MethodError(f"{source}: twr.bounds box needs low < high on x, y and z")
    if p.start_m and len(p.start_m) not in (2, 3):
        raise MethodError(f"{source}: twr.start_m must be [x, y] or [x, y, z]")


def no_ranges_message(source: str | RangeSource) -> str:
    """Return why a TWR method found no ranges: for "auto" the log has neither exchanges nor
    a ranges table; for "ranges" (twr-meas) it has no ranges table, which is all it reads."""
    if RangeSource(source) is RangeSource.RANGES:
        return ("no ranges table (the logged ranges of an imported dataset), which "
                "[twr] source = \"ranges\" reads (twr-meas); the other TWR methods take "
                "DS-TWR exchanges")
    return "neither DS-TWR exchanges (RX FINAL lines) nor a ranges table"
