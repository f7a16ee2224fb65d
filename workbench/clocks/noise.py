"""Per clock column parameters of the Kalman and RTS clocks: a preset, the config's, or identified.

With ``noise = "auto"`` each column gets its own oscillator: h0 and h-2 and the SYNC
stamp noise identified from the log (:mod:`workbench.clocks.identify`), the sync node's
common wander removed. The sync node's part of each offset is common to every anchor and
cancels in every TDoA, so a column's filter models only its own oscillator and its own RX
stamp (``clock_pair_factor`` = ``sync_var_factor`` = 1); its variance is then what that
anchor adds to a TDoA, and an anchor with a bad crystal weighs less without touching the
others. The fixed sources ("tcxo", "crystal", "manual") keep the pair convention of
docs/methods.md (both factors 2), which has the same gain.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace

from workbench.clocks.base import NOISE_PRESETS, ClockParams, NoiseSource, SyncTable
from workbench.clocks.identify import ClockIdentification, ClockNoise, identify_clocks
from workbench.model.constants import TICK_S

log = logging.getLogger(__name__)

#: Floors that keep a filter proper when a term fitted to zero: a tick's rounding (ps) and
#: coefficients far below any oscillator's.
_MIN_SIGMA_PS = TICK_S * 1e12 / math.sqrt(12.0)
_MIN_H0 = 1e-23
_MIN_HM2 = 1e-25


def fixed_params(params: ClockParams) -> ClockParams:
    """Return ``params`` with h0 and hm2 of its fixed noise source (TCXO for "auto")."""
    source = NoiseSource.TCXO if params.noise is NoiseSource.AUTO else params.noise
    if source is NoiseSource.MANUAL:
        return params
    h0, hm2 = NOISE_PRESETS[source]
    return replace(params, h0=h0, hm2=hm2)


def identified_params(params: ClockParams, noise: ClockNoise) -> ClockParams:
    """Return the parameters of one column's filter from its identified noise."""
    var_x, h0, _, hm2 = noise.model
    sigma_ps = math.sqrt(max(var_x, 0.0)) * 1e12
    if noise.sigma_ts_ps.upper_bound:
        # white FM hides the stamps' floor at every tau the log has: the radio's own figure
        # (config sigma_ts_ps, RADIO.md's 150 ps) stands, unless the log bounds it lower
        sigma_ps = min(params.sigma_ts_ps, noise.sigma_ts_ps.value)
    sigma_ps = max(sigma_ps, _MIN_SIGMA_PS)
    return replace(
        params,
        h0=max(h0, _MIN_H0),
        hm2=max(hm2, _MIN_HM2),
        sigma_ts_ps=sigma_ps,
        clock_pair_factor=1.0,
        sync_var_factor=1.0,
    )


def column_params(
    syncs: SyncTable, params: ClockParams, ident: ClockIdentification | None = None
) -> tuple[ClockParams, ...]:
    """Return one ClockParams per clock column of ``syncs``; warns for each column that falls back.

    ``ident`` reuses an identification of this table (else it is computed when needed).
    """
    if params.noise is not NoiseSource.AUTO:
        return (fixed_params(params),) * syncs.n_anchors
    if ident is None:
        ident = identify_clocks(syncs, params.noise_min_syncs)
    fallback = fixed_params(params)
    out = []
    for noise in ident.columns:
        if noise.identified:
            out.append(identified_params(params, noise))
            continue
        log.warning(
            "anchor %s: %d SYNCs are too few to identify its clock; using the TCXO preset",
            noise.anchor,
            noise.n_syncs,
        )
        out.append(fallback)
    return tuple(out)
