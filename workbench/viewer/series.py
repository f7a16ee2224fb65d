"""Time series of a replay recording: each anchor's clock skew, offset residual and KF
innovation with their 1-sigma bands, and each gateway's cumulative health counters.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.viewer import blueprint as bp
from workbench.viewer.columns import Item, scalar_item
from workbench.viewer.trace import MethodTrace, SyncMap

#: Clock-trace series: (column, its 1-sigma column or None, panel).
_CLOCK_SERIES = (
    ("skew_ppm", "sigma_skew_ppm", bp.SKEW),
    ("offset_resid_ns", "sigma_offset_ns", bp.OFFSET),
    ("innovation_ns", None, bp.INNOVATION),
)


def _band(values: np.ndarray, sigma: np.ndarray | None, name: str,
          rgb: tuple[int, int, int]) -> tuple[np.ndarray, list[str], list[tuple[int, int, int]]]:
    """Return (values (n,) or (n, 3) with +-1 sigma, series names, colours)."""
    if sigma is None or not np.isfinite(sigma).any():
        return values, [name], [rgb]
    faint = bp.shade(rgb, 2)
    return (np.stack([values, values + sigma, values - sigma], axis=1),
            [name, f"{name} +1σ", f"{name} -1σ"], [rgb, faint, faint])


def clock_items(tr: MethodTrace, k_method: int) -> list[Item]:
    """Return each anchor's clock skew and offset residual (with +-1 sigma) and KF innovations."""
    clock = tr.clock
    if clock is None or not len(clock):
        return []
    items: list[Item | None] = []
    anchors = clock["anchor"].astype(str).to_numpy()
    t_ns = clock["t_ns"].to_numpy(np.int64)
    sync_ns = (np.round(clock["t_sync_s"].to_numpy(float) * 1e9).astype(np.int64)
               if "t_sync_s" in clock else None)
    for i, anchor in enumerate(sorted(set(anchors))):
        sel = np.nonzero(anchors == anchor)[0]
        sel = sel[np.argsort(t_ns[sel], kind="stable")]
        times = bp.Times(t_ns[sel], None if sync_ns is None else sync_ns[sel])
        rgb = bp.shade(bp.ANCHOR_RGB[i % len(bp.ANCHOR_RGB)], k_method)
        for col, sigma_col, panel in _CLOCK_SERIES:
            if col not in clock:
                continue
            sigma = clock[sigma_col].to_numpy(float)[sel] if sigma_col in clock else None
            v, names, rgbs = _band(clock[col].to_numpy(float)[sel], sigma,
                                   f"{tr.method} {anchor}", rgb)
            items.append(scalar_item(bp.clock_path(tr.method, anchor, col), panel, times, v,
                                      names, rgbs))
    return [i for i in items if i is not None]


_BAD_LINE_COLUMNS = ("bad_crc", "bad_syntax", "unknown_kind", "bad_version", "too_long",
                     "bad_field")


_HEALTH_SERIES = (("lseq_gaps", "lseq gaps"), ("lines_lost", "lines lost"),
                  ("reboots", "reboots"), ("reconnects", "reconnects"), ("connected", "connected"))


def gateway_items(status: pd.DataFrame | None, sync: SyncMap | None) -> list[Item]:
    """Return each gateway's cumulative health counters: bad lines, gaps, lost lines, reboots."""
    if status is None or not len(status) or "gateway" not in status:
        return []
    items: list[Item | None] = []
    gateways = status["gateway"].astype(str).to_numpy()
    t_ns = status["t_ns"].to_numpy(np.int64)
    bad_cols = [c for c in _BAD_LINE_COLUMNS if c in status]
    for i, gw in enumerate(sorted(set(gateways))):
        sel = np.nonzero(gateways == gw)[0]
        sel = sel[np.argsort(t_ns[sel], kind="stable")]
        times = bp.Times(t_ns[sel], None if sync is None else sync(t_ns[sel]))
        rgb = bp.ANCHOR_RGB[i % len(bp.ANCHOR_RGB)]
        series = [("bad_lines", "bad lines", status[bad_cols].to_numpy(float)[sel].sum(axis=1))
                  ] if bad_cols else []
        series += [(c, name, status[c].to_numpy(float)[sel]) for c, name in _HEALTH_SERIES
                   if c in status]
        for k, (what, name, values) in enumerate(series):
            items.append(scalar_item(bp.gateway_path(gw, what), bp.HEALTH, times, values,
                                      [f"{gw} {name}"], [bp.shade(rgb, k)]))
    return [i for i in items if i is not None]
