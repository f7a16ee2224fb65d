"""The method registry: a method is a named choice per layer plus its default parameters."""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import pandas as pd

from workbench.clocks.registry import ClockModel
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.catalog import SUMMARIES
from workbench.pipelines.config import (
    GateParams,
    LossKind,
    MethodConfig,
    SolverKind,
    SolverParams,
    apply_overrides,
    read_variant,
)
from workbench.pipelines.meas_stream import run_meas_track
from workbench.pipelines.output import PipelineOutput
from workbench.pipelines.solve import Progress
from workbench.pipelines.tdoa_meas import run_measurements
from workbench.pipelines.tdoa_raw import run_radio
from workbench.pipelines.tdoa_track import run_radio_track
from workbench.pipelines.track_params import TrackMode, TrackParams
from workbench.pipelines.twr import run_twr, twr_methods


class Layer(enum.StrEnum):
    """Where a method enters the data: raw radio events (TDoA or TWR), or logged measurements."""

    RADIO = "radio"
    TDOA = "tdoa"
    TWR = "twr"
    RANGES = "ranges"


@dataclass(frozen=True)
class Method:
    """A registered method: name, one line on what it is, its entry layer and defaults."""

    name: str
    summary: str
    layer: Layer
    config: MethodConfig


class LogTables(Protocol):
    """The tables a method reads (workbench.logformat.Log satisfies this)."""

    @property
    def rx(self) -> pd.DataFrame: ...

    @property
    def tx(self) -> pd.DataFrame: ...

    @property
    def tdoa(self) -> pd.DataFrame: ...


def _radio(name: str, clock: ClockModel, solver: SolverKind,
           track: TrackMode = TrackMode.OFF) -> Method:
    config = MethodConfig(clock_model=clock, solver=SolverParams(kind=solver),
                          track=TrackParams(mode=track))
    return Method(name, SUMMARIES[name], Layer.RADIO, config)


_MEAS_DEFAULTS = MethodConfig(
    solver=SolverParams(kind=SolverKind.TRF, loss=LossKind.SOFT_L1, f_scale_m=0.3),
    gating=GateParams(physical=True, residual_sigma=4.0),
)

#: Every method, by name. The least-squares methods minimise the paper's TRF cost with the
#: batched Gauss-Newton solver, which agrees with scipy's TRF to 1 mm at a hundredth of
#: the cost per fix; ``tdoa-kf-trf`` runs scipy's TRF per fix as the reference.
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        _radio(
            "tdoa",
            ClockModel.TWO_SYNC,
            SolverKind.GN,
        ),
        _radio(
            "tdoa-kf",
            ClockModel.KF,
            SolverKind.GN,
        ),
        _radio(
            "tdoa-kf-trf",
            ClockModel.KF,
            SolverKind.TRF,
        ),
        _radio(
            "tdoa-rts",
            ClockModel.RTS,
            SolverKind.GN,
        ),
        _radio(
            "tdoa-lps",
            ClockModel.LPS,
            SolverKind.GN,
        ),
        _radio("tdoa-chan", ClockModel.KF, SolverKind.CHAN),
        Method(
            "tdoa-meas",
            SUMMARIES["tdoa-meas"],
            Layer.TDOA,
            _MEAS_DEFAULTS,
        ),
        _radio(
            "tdoa-track",
            ClockModel.KF,
            SolverKind.GN,
            TrackMode.FILTER,
        ),
        _radio(
            "tdoa-smooth",
            ClockModel.RTS,
            SolverKind.GN,
            TrackMode.SMOOTH,
        ),
        Method(
            "tdoa-meas-track",
            SUMMARIES["tdoa-meas-track"],
            Layer.TDOA,
            replace(_MEAS_DEFAULTS, track=TrackParams(mode=TrackMode.FILTER)),
        ),
        Method(
            "tdoa-meas-smooth",
            SUMMARIES["tdoa-meas-smooth"],
            Layer.TDOA,
            replace(_MEAS_DEFAULTS, track=TrackParams(mode=TrackMode.SMOOTH)),
        ),
        *(
            Method(
                s.name,
                SUMMARIES[s.name],
                Layer.RANGES if s.layer == "ranges" else Layer.TWR,
                MethodConfig(twr=s.params, track=TrackParams(mode=s.track)),
            )
            for s in twr_methods()
        ),
    )
}


def get_method(name: str) -> Method:
    """Return the method ``name``; raises MethodError listing the known ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise MethodError(f"unknown method {name!r}; methods: {', '.join(METHODS)}") from None


def configure(method: Method, variant: str | Path | dict[str, Any] | None = None) -> MethodConfig:
    """Return the method's config with a variant (TOML path or table) applied."""
    if variant is None:
        return method.config
    raw, source = (
        (variant, "<variant>")
        if isinstance(variant, dict)
        else (read_variant(variant), str(variant))
    )
    named = raw.get("method")
    if named is not None and named != method.name:
        raise MethodError(f"{source}: method = {named!r} but it is applied to {method.name!r}")
    return apply_overrides(method.config, raw, source)


def method_label(method: Method, config: MethodConfig) -> str:
    """Return the estimates' method column: the name, plus ``:variant`` for a named variant."""
    return f"{method.name}:{config.variant}" if config.variant else method.name


def run_method(
    log: LogTables,
    method: Method,
    config: MethodConfig,
    survey: Survey,
    tag: str | None = None,
    progress: Progress | None = None,
) -> PipelineOutput:
    """Return the fixes of ``method`` with ``config`` over the log's tables."""
    try:
        tracked = config.track.mode is not TrackMode.OFF
        if method.layer is Layer.TDOA:
            run = run_meas_track if tracked else run_measurements
            return run(log.tdoa, survey, config, tag, progress)
        if method.layer in (Layer.TWR, Layer.RANGES):
            smooth = config.track.mode is TrackMode.SMOOTH
            return run_twr(log, config.twr, survey, tag, progress, smooth=smooth)
        if tracked:
            return run_radio_track(
                log.rx, log.tx, survey, config, tag, progress, getattr(log, "boot", None)
            )
        return run_radio(log.rx, log.tx, survey, config, tag, progress, getattr(log, "boot", None))
    except MethodError as err:
        raise MethodError(f"{method.name}: {err}") from err


__all__ = [
    "METHODS",
    "Layer",
    "LogTables",
    "Method",
    "configure",
    "get_method",
    "method_label",
    "run_method",
]
