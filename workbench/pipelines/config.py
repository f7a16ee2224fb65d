"""Method parameters and variant configs (TOML) that change any of them without code.

A :class:`MethodConfig` has one frozen section per stage. A variant file names
sections and keys exactly as the dataclasses below do, for example::

    name = "kf-robust"            # optional label, shown in the estimates' method column
    method = "tdoa-kf"            # optional; must agree with the method it is applied to
    [clock]
    h0 = 4e-19                    # explicit figures imply noise = "manual"
    [solver]
    loss = "soft_l1"

An unknown section or key, or a value of the wrong type, is a MethodError that
names ``section.key`` and the file.
"""

from __future__ import annotations

import dataclasses
import enum
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from workbench.clocks.base import ClockParams, NoiseSource
from workbench.clocks.registry import ClockModel
from workbench.epochs.params import EpochParams
from workbench.measurements.params import MeasurementParams
from workbench.model.errors import MethodError
from workbench.pipelines.track_params import TrackParams, validate_track
from workbench.pipelines.twr_params import TwrParams, apply_twr_overrides
from workbench.solvers.chan import ChanVariant


class SolverKind(enum.StrEnum):
    """Position solver of a pipeline."""

    TRF = "trf"  # scipy least_squares, trust-region reflective, per fix
    GN = "gn"  # batched Gauss-Newton over many fixes at once
    CHAN = "chan"  # Chan & Ho closed form


class LossKind(enum.StrEnum):
    """Robust loss of the least-squares solvers (scipy names)."""

    LINEAR = "linear"
    SOFT_L1 = "soft_l1"
    HUBER = "huber"


class StartPoint(enum.StrEnum):
    """Start point of the iterative solvers."""

    CENTROID = "centroid"
    CHAN = "chan"  # the closed-form fix where it exists
    TRACK = "track"  # an earlier fix of the same tag (centroid for the first ones)


@dataclass(frozen=True, slots=True)
class SolverParams:
    """Position solver."""

    kind: SolverKind = SolverKind.GN
    loss: LossKind = LossKind.LINEAR
    f_scale_m: float = 0.3
    max_iter: int = 100
    start: StartPoint = StartPoint.TRACK
    #: Bound the solution to the infrastructure's bounding box plus this margin; < 0: unbounded.
    bounds_margin_m: float = 1.0
    #: Fixes per solver call (the granularity of progress reports).
    chunk: int = 8192
    #: Processes that solve the chunks of a wave: 1 this process only, 0 one per core, N.
    #: A solve of fewer than four chunks always runs here (workbench/pipelines/pool.py).
    #: uwb-replay uses one per core unless told otherwise (--workers).
    workers: int = 1
    #: Chan & Ho with K >= dims + 2 anchors: Chan & Ho's own two steps, or "constrained"
    #: (step 1 under its constraint), which has no singular locus with exactly dims + 2.
    chan_variant: ChanVariant = ChanVariant.TWO_STEP


@dataclass(frozen=True, slots=True)
class GateParams:
    """Gating of measurements and fixes."""

    physical: bool = True  # drop |d_ab| >= baseline(a, b) + margin: no hyperbola exists
    physical_margin_m: float = 0.0
    #: Drop receptions (SYNC and RANGE) whose rxp - fpp exceeds this, dB: likely NLOS
    #: (RADIO.md: < 6 dB likely LOS, > 10 dB likely NLOS); 0 = off.
    nlos_gap_db: float = 10.0
    #: Drop the worst measurement while its |residual| / sigma exceeds this; 0 = off.
    residual_sigma: float = 0.0


@dataclass(frozen=True, slots=True)
class WindowParams:
    """Measurement-layer pipelines: a fix from the TDoA samples of a sliding window per tag."""

    window_ms: float = 100.0
    fix_interval_ms: float = 100.0
    #: 1-sigma of a sample whose var_m2 is missing (the Loco Positioning filter's figure).
    sigma_m: float = 0.15
    max_meas: int = 64  # the newest samples of a window, at most


@dataclass(frozen=True, slots=True)
class MethodConfig:
    """Every parameter of a method, by stage; ``clock_model`` picks the clock stage."""

    clock_model: ClockModel = ClockModel.KF
    epochs: EpochParams = field(default_factory=EpochParams)
    clock: ClockParams = field(default_factory=ClockParams)
    measurements: MeasurementParams = field(default_factory=MeasurementParams)
    solver: SolverParams = field(default_factory=SolverParams)
    gating: GateParams = field(default_factory=GateParams)
    window: WindowParams = field(default_factory=WindowParams)
    twr: TwrParams = field(default_factory=TwrParams)
    track: TrackParams = field(default_factory=TrackParams)
    variant: str = ""


_SECTIONS = ("epochs", "clock", "measurements", "solver", "gating", "window", "twr", "track")
_TOP_KEYS = ("name", "method", "clock_model")


def _coerce(value: Any, default: Any, where: str) -> Any:
    """Return ``value`` as the type of ``default``; raises MethodError naming ``where``."""
    kind = type(default)
    if isinstance(default, enum.Enum):
        try:
            return kind(value)
        except ValueError:
            choices = ", ".join(str(m.value) for m in kind)
            raise MethodError(f"{where} = {value!r}: choose one of {choices}") from None
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise MethodError(f"{where} = {value!r}: expected {kind.__name__}")
    return float(value) if kind is float else value


def _override_section(section: Any, values: Any, name: str, source: str) -> Any:
    """Return ``section`` with ``values`` (a TOML table) applied, validating each key."""
    if name == "twr":
        return apply_twr_overrides(section, values, source)
    if not isinstance(values, dict):
        raise MethodError(f"{source}: [{name}] must be a table")
    known = {f.name: f for f in fields(section)}
    changes = {}
    for key, value in values.items():
        if key not in known:
            raise MethodError(
                f"{source}: unknown key {name}.{key}; [{name}] keys are {', '.join(known)}"
            )
        changes[key] = _coerce(value, getattr(section, key), f"{source}: {name}.{key}")
    if name == "clock" and ({"h0", "hm2"} & changes.keys()) and "noise" not in changes:
        changes["noise"] = NoiseSource.MANUAL  # explicit oscillator figures mean: use them
    return replace(section, **changes)


def apply_overrides(config: MethodConfig, raw: dict[str, Any], source: str) -> MethodConfig:
    """Return ``config`` with the variant table ``raw`` applied; raises MethodError on a bad key."""
    changes: dict[str, Any] = {}
    for key, value in raw.items():
        if key in _SECTIONS:
            changes[key] = _override_section(getattr(config, key), value, key, source)
        elif key == "clock_model":
            changes[key] = _coerce(value, config.clock_model, f"{source}: clock_model")
        elif key == "name":
            changes["variant"] = _coerce(value, "", f"{source}: name")
        elif key != "method":
            allowed = ", ".join((*_TOP_KEYS, *(f"[{s}]" for s in _SECTIONS)))
            raise MethodError(f"{source}: unknown key {key!r}; a variant has {allowed}")
    out = replace(config, **changes)
    validate(out, source)
    return out


def validate(config: MethodConfig, source: str) -> None:
    """Raise MethodError when a parameter is out of its range (names ``section.key``)."""
    checks = [
        ("clock.sigma_ts_ps", config.clock.sigma_ts_ps > 0),
        ("clock.sync_var_factor", config.clock.sync_var_factor > 0),
        ("clock.h0", config.clock.h0 >= 0),
        ("clock.hm2", config.clock.hm2 >= 0),
        ("clock.init_skew_sigma_ppm", config.clock.init_skew_sigma_ppm > 0),
        ("clock.min_syncs", config.clock.min_syncs >= 1),
        ("clock.noise_min_syncs", config.clock.noise_min_syncs >= 8),
        ("clock.max_extrapolation_s", config.clock.max_extrapolation_s > 0),
        ("clock.lps_blend_old", 0 <= config.clock.lps_blend_old < 1),
        ("epochs.frame_gap_ms", config.epochs.frame_gap_ms > 0),
        ("epochs.clock_jump_ms", config.epochs.clock_jump_ms > 0),
        ("solver.f_scale_m", config.solver.f_scale_m > 0),
        ("solver.max_iter", config.solver.max_iter >= 1),
        ("solver.chunk", config.solver.chunk >= 1),
        ("solver.workers", config.solver.workers >= 0),
        ("gating.residual_sigma", config.gating.residual_sigma >= 0),
        ("gating.nlos_gap_db", config.gating.nlos_gap_db >= 0),
        ("window.window_ms", config.window.window_ms > 0),
        ("window.fix_interval_ms", config.window.fix_interval_ms > 0),
        ("window.sigma_m", config.window.sigma_m > 0),
        ("window.max_meas", config.window.max_meas >= 2),
    ]
    for where, ok in checks:
        if not ok:
            raise MethodError(f"{source}: {where} is out of range")
    validate_track(config.track, source)


def read_variant(path: str | Path) -> dict[str, Any]:
    """Return the TOML table of the variant file at ``path``; raises MethodError if unreadable."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MethodError(f"variant config {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as err:
        raise MethodError(f"cannot read variant config {p}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise MethodError(f"{p}: not valid TOML: {err}") from err


def as_dict(config: MethodConfig) -> dict[str, Any]:
    """Return the configuration as plain values (enums as their strings), e.g. for reports."""

    def plain(v: Any) -> Any:
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(config))
