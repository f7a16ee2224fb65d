"""40-bit timestamp unwrap per node: modulo-2^40 differences of its time-ordered timestamps.

Consecutive timestamps of one node are differenced modulo 2^40 into [-2^39, 2^39),
so a pair reported slightly out of order stays a small negative step instead of a
whole wrap. A gap longer than half a wrap (8.6 s, e.g. a gateway that was away) is
resolved with the host clock: the whole number of wraps that brings the device
difference closest to the host-time difference is added. Device clocks are within
tens of ppm of the host, so this is safe for any gap.
"""

from __future__ import annotations

import numpy as np

from workbench.constants import TICK_S, TS_MASK, TS_WRAP

_HALF = TS_WRAP // 2


def unwrap_groups(ts: np.ndarray, t_ns: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Return the unwrapped int64 timestamps of rows already sorted by (group, host time).

    ``ts`` (n,) raw 40-bit ticks; ``t_ns`` (n,) host times; ``group`` (n,) int node codes.
    Each group starts at its first raw value.
    """
    ts = np.asarray(ts, dtype=np.int64)
    n = len(ts)
    if n == 0:
        return ts.copy()
    step = ((np.diff(ts) + _HALF) & TS_MASK) - _HALF
    host_ticks = np.diff(np.asarray(t_ns, dtype=np.int64)) * (1e-9 / TICK_S)
    wraps = np.maximum(np.rint((host_ticks - step) / TS_WRAP), 0).astype(np.int64)
    step = step + wraps * TS_WRAP
    start = np.ones(n, dtype=bool)
    start[1:] = np.asarray(group)[1:] != np.asarray(group)[:-1]
    steps = np.concatenate([[0], step])
    steps[start] = 0
    total = np.cumsum(steps)
    first = np.maximum.accumulate(np.where(start, np.arange(n), 0))
    return ts[first] + total - total[first]


def unwrap_by_node(ts: np.ndarray, t_ns: np.ndarray, node: np.ndarray) -> np.ndarray:
    """Return the unwrapped timestamps (n,) of rows in any order, unwrapping each node's series."""
    order = np.lexsort((np.asarray(t_ns), np.asarray(node)))
    out = np.empty(len(order), dtype=np.int64)
    out[order] = unwrap_groups(
        np.asarray(ts)[order], np.asarray(t_ns)[order], np.asarray(node)[order]
    )
    return out


def segment_starts(
    unwrapped: np.ndarray,
    t_ns: np.ndarray,
    group: np.ndarray,
    jump_s: float,
    boot_t_ns: np.ndarray | None = None,
    boot_group: np.ndarray | None = None,
) -> np.ndarray:
    """Return (n,) True where a node's clock restarts, for rows sorted by (group, host time).

    A restart (reboot: the counter begins again at an arbitrary value) is a step of the
    unwrapped device time that disagrees with the host-time step by more than ``jump_s``
    (plus 100 ppm of the step), or the first row of a group after one of its BOOT lines
    (``boot_t_ns``, ``boot_group``). A group's first row is not a restart.
    """
    n = len(unwrapped)
    out = np.zeros(n, dtype=bool)
    if n < 2:
        return out
    g = np.asarray(group)
    same = g[1:] == g[:-1]
    dev_s = np.diff(unwrapped) * TICK_S
    host_s = np.diff(np.asarray(t_ns, dtype=np.int64)).astype(float) * 1e-9
    out[1:] = same & (np.abs(dev_s - host_s) > jump_s + 1e-4 * np.abs(host_s))
    if boot_t_ns is not None and len(boot_t_ns):
        key = np.asarray(t_ns, dtype=np.int64)
        for b_t, b_g in zip(np.asarray(boot_t_ns), np.asarray(boot_group)):
            rows = np.flatnonzero(g == b_g)
            i = np.searchsorted(key[rows], b_t, side="left")
            if 0 < i < len(rows):
                out[rows[i]] = True
    return out
