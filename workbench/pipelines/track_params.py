"""Parameters of the track stage: the ``[track]`` section of a variant config.

A variant TOML changes any of them by name, for example::

    method = "tdoa-smooth"
    [track]
    model = "ca"          # constant acceleration (agile vehicles); "imm": two CV models
    psd = 20.0            # m^2/s^5 for "ca", m^2/s^3 for "cv" ("imm": imm_psd_low, _high)
    rate_hz = 50.0        # output at a fixed rate instead of per frame / sample

``mode`` is what the registry sets per method: "off" (a snapshot fix per frame),
"filter" (the causal EKF) or "smooth" (offline: the EKF forward and backward in time, fused
per epoch, or with ``smoother = "rts"`` RTS over the forward track).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields

from workbench.model.errors import MethodError
from workbench.tracks.motion import MotionModel
from workbench.tracks.tdoa_ekf import TrackConfig


class TrackMode(enum.StrEnum):
    """Whether a method tracks, and how."""

    OFF = "off"
    FILTER = "filter"  # causal EKF
    SMOOTH = "smooth"  # EKF, then a smoother over the whole track (offline; ``Smoother``)


class Smoother(enum.StrEnum):
    """How a smoothing method smooths its track (offline)."""

    RTS = "rts"  # Rauch-Tung-Striebel over the forward filter (workbench/tracks/rts.py)
    #: the forward and a time-reversed filter, fused per epoch (workbench/tracks/two_filter.py)
    TWO_FILTER = "two-filter"


#: The EKF's own defaults: the [track] keys that tune it default to them (one source).
_EKF = TrackConfig()


@dataclass(frozen=True, slots=True)
class TrackParams:
    """The track stage: the EKF's tuning (workbench/tracks/tdoa_ekf.py, whose
    :class:`TrackConfig` holds the defaults and their meaning) and the output rate."""

    mode: TrackMode = TrackMode.OFF
    model: MotionModel = _EKF.model
    psd: float = _EKF.psd
    vertical_psd_ratio: float = _EKF.vertical_psd_ratio
    damping_s: float = _EKF.damping_s
    vertical_damping_s: float = _EKF.vertical_damping_s
    gate_sigma: float = _EKF.gate_sigma
    huber_k: float = _EKF.huber_k
    huber_iters: int = _EKF.huber_iters
    nlos_sigma: float = _EKF.nlos_sigma
    reset_after: int = _EKF.reset_after
    snapshot_gate_sigma: float = _EKF.snapshot_gate_sigma
    lost_sigma_m: float = _EKF.lost_sigma_m
    reacquire_age_s: float = _EKF.reacquire_age_s
    init_vel_sigma_m_s: float = _EKF.init_vel_sigma_m_s
    init_acc_sigma_m_s2: float = _EKF.init_acc_sigma_m_s2
    reopen_pos_sigma_m: float = _EKF.reopen_pos_sigma_m
    max_dt_s: float = _EKF.max_dt_s
    imm_psd_low: float = _EKF.imm_psd_low
    imm_psd_high: float = _EKF.imm_psd_high
    imm_to_high_per_s: float = _EKF.imm_to_high_per_s
    imm_to_low_per_s: float = _EKF.imm_to_low_per_s
    imm_init_high: float = _EKF.imm_init_high
    adapt_tau_s: float = _EKF.adapt_tau_s
    adapt_min: float = _EKF.adapt_min
    adapt_max: float = _EKF.adapt_max
    #: Output at this fixed rate per tag, Hz; 0: one row per frame (or logged sample).
    rate_hz: float = 0.0
    #: The smoother of mode "smooth".
    smoother: Smoother = Smoother.TWO_FILTER
    #: Logged samples: 1-sigma of a sample, m; 0 takes each sample's var_m2 (else window.sigma_m).
    sigma_m: float = 0.0
    #: A streamed smoother (``--stream``) outputs an epoch once the track has run this far
    #: past it, s: a fixed-lag RTS (docs/methods.md, "Incremental replay").
    smooth_lag_s: float = 5.0

    def filter_config(self) -> TrackConfig:
        """Return the EKF configuration of these parameters."""
        same = {f.name for f in fields(TrackConfig)} & {f.name for f in fields(self)}
        return TrackConfig(**{name: getattr(self, name) for name in same})


def validate_track(p: TrackParams, source: str) -> None:
    """Raise MethodError when a track parameter is out of its range (names track.key)."""
    if not (math.isfinite(p.rate_hz) and p.rate_hz >= 0):
        raise MethodError(f"{source}: track.rate_hz must be >= 0, got {p.rate_hz!r}")
    if not (math.isfinite(p.sigma_m) and p.sigma_m >= 0):
        raise MethodError(f"{source}: track.sigma_m must be >= 0, got {p.sigma_m!r}")
    if not (math.isfinite(p.smooth_lag_s) and p.smooth_lag_s > 0):
        raise MethodError(f"{source}: track.smooth_lag_s must be > 0, got {p.smooth_lag_s!r}")
    if p.model is MotionModel.IMM and p.mode is TrackMode.SMOOTH:
        raise MethodError(f"{source}: track.model = \"imm\" has no smoother; use a filter method "
                          "(tdoa-track, tdoa-meas-track) or model = \"cv\" / \"ca\"")
    try:
        p.filter_config()
    except MethodError as err:
        raise MethodError(f"{source}: {err}") from None
