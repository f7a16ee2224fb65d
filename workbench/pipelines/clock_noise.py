"""Each anchor's oscillator noise identified from a log: the table ``uwb-log info``, the replay
summary and the Rerun Allan plot show.

Epoch assembly as a radio method does it (the same NLOS gate and clock columns), then
:func:`workbench.clocks.identify.identify_clocks` per sync-node time base.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from workbench.clocks.identify import ClockIdentification, ClockNoise, identify_clocks
from workbench.epochs.assembly import assemble_epochs
from workbench.model.errors import WorkbenchError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig

#: Averaging times of the Allan deviations the summaries print, s.
SUMMARY_TAUS_S = (0.1, 1.0)


@dataclass(frozen=True)
class ClockNoiseReport:
    """One row per clock column (:func:`noise_frame` columns) and the Allan points to plot.

    ``allan`` is :attr:`ClockIdentification.allan` with a ``segment`` column (sync-node time
    base) added.
    """

    table: pd.DataFrame
    allan: pd.DataFrame


def identify_log(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    config: MethodConfig | None = None,
    boot: pd.DataFrame | None = None,
) -> list[ClockIdentification]:
    """Return one identification per sync-node time base of the log's radio tables."""
    cfg = config if config is not None else MethodConfig()
    parts, _ = assemble_epochs(rx, tx, survey, cfg.epochs, None, boot, cfg.gating.nlos_gap_db)
    return [identify_clocks(ep.syncs, cfg.clock.noise_min_syncs) for ep in parts]


def _row(n: ClockNoise, segment: int, common: ClockNoise | None) -> dict[str, object]:
    adev = n.adev(np.array(SUMMARY_TAUS_S), stamps=False) if n.identified else np.full(2, np.nan)
    return {
        "segment": segment,
        "anchor": n.anchor,
        "column": n.column,
        "n_syncs": n.n_syncs,
        "identified": n.identified,
        "sigma_ts_ps": n.sigma_ts_ps.value,
        "sigma_ts_bound": n.sigma_ts_ps.upper_bound,
        "h0": n.h0.value,
        "h0_bound": n.h0.upper_bound,
        "hm1": n.hm1.value,
        "hm1_bound": n.hm1.upper_bound,
        "hm2": n.hm2.value,
        "hm2_bound": n.hm2.upper_bound,
        "adev_100ms": float(adev[0]),
        "adev_1s": float(adev[1]),
        "common": common is n,
    }


def noise_frame(idents: list[ClockIdentification]) -> pd.DataFrame:
    """Return one row per clock column and one per time base for the sync node's common part.

    Columns: segment, anchor, column, n_syncs, identified, sigma_ts_ps, h0, hm1, hm2 (each
    with a ``*_bound`` flag: the value is an upper bound), adev_100ms, adev_1s (the model's
    Allan deviation of that clock alone), common (the row is the sync node's).
    """
    rows = []
    for seg, ident in enumerate(idents):
        rows += [_row(n, seg, None) for n in ident.columns]
        if ident.common is not None:
            rows.append(_row(ident.common, seg, ident.common))
    return pd.DataFrame(rows)


def noise_report(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    config: MethodConfig | None = None,
    boot: pd.DataFrame | None = None,
) -> ClockNoiseReport:
    """Return the identified noise of every clock column of the log, and its Allan points."""
    idents = identify_log(rx, tx, survey, config, boot)
    allan = [i.allan.assign(segment=s) for s, i in enumerate(idents)]
    return ClockNoiseReport(noise_frame(idents), pd.concat(allan, ignore_index=True))


def noise_lines(
    rx: pd.DataFrame,
    tx: pd.DataFrame,
    survey: Survey,
    config: MethodConfig | None = None,
    boot: pd.DataFrame | None = None,
) -> list[str]:
    """Return the report's text lines for a radio log, [] when it has no SYNCs to identify."""
    try:
        rep = noise_report(rx, tx, survey, config, boot)
    except WorkbenchError:
        return []
    return format_noise(rep.table) if len(rep.table) else []


def format_noise(table: pd.DataFrame) -> list[str]:
    """Return the report as text lines, one per clock ("<" marks an upper bound)."""

    def fig(value: Any, bound: Any, fmt: str) -> str:
        v = float(value)
        return "-" if not np.isfinite(v) else ("<" if bound else "") + format(v, fmt)

    lines = [
        f"{'clock':<10} {'syncs':>6} {'ts ps':>6} {'h0':>9} {'h-2':>9} "
        f"{'adev 0.1s':>9} {'adev 1s':>9}"
    ]
    seen: dict[str, int] = {}
    for r in table.itertuples():
        name = "sync node" if r.common else str(r.anchor)
        seen[name] = seen.get(name, 0) + 1
        if seen[name] > 1:  # a reboot restarted the anchor's counter: a clock of its own
            name = f"{name} #{seen[name]}"
        if not r.identified:
            lines.append(f"{name:<10} {r.n_syncs:>6} too few SYNCs: TCXO preset")
            continue
        lines.append(
            f"{name:<10} {r.n_syncs:>6} {fig(r.sigma_ts_ps, r.sigma_ts_bound, '.0f'):>6} "
            f"{fig(r.h0, r.h0_bound, '.2g'):>9} {fig(r.hm2, r.hm2_bound, '.2g'):>9} "
            f"{r.adev_100ms:9.2g} {r.adev_1s:9.2g}"
        )
    return lines
