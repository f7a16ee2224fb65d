"""40-bit timestamp unwrap per node: modulo-2^40 differences of its time-ordered timestamps.

Consecutive timestamps of one node are differenced modulo 2^40 into [-2^39, 2^39),
so a pair reported slightly out of order stays a small negative step instead of a
whole wrap. A gap longer than half a wrap (8.6 s, e.g. a gateway that was away) is
resolved with the host clock: the whole number of wraps that brings the device
difference closest to the host-time difference is added. Device clocks are within
tens of ppm of the host, so this is safe for any gap. :class:`CarriedClocks` carries the
unwrap and the restart detection of a set of nodes from one window of a stream to the next.
"""

from __future__ import annotations

import numpy as np

from workbench.epochs.params import EpochParams
from workbench.model.constants import TICK_S, TS_MASK, TS_WRAP

_HALF = TS_WRAP // 2
#: Sort keys with fewer distinct values than this are sorted as uint16 (numpy's radix sort).
_RADIX_SPAN = 1 << 16


def stable_order(key: np.ndarray) -> np.ndarray:
    """Return the stable argsort of ``key`` (n,): a radix sort when integers span < 2^16."""
    key = np.asarray(key)
    if len(key) and np.issubdtype(key.dtype, np.integer):
        low = int(key.min())
        if int(key.max()) - low < _RADIX_SPAN:
            return np.argsort((key - low).astype(np.uint16), kind="stable")
    return np.argsort(key, kind="stable")


def group_time_order(t_ns: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Return the order of rows by (group, host time), ties in row order: np.lexsort((t_ns, group)).

    Two stable sorts: host time first (skipped when the rows already are in host-time
    order, as a log's tables are), then the integer group codes (radix sort when small).
    """
    t = np.asarray(t_ns)
    g = np.asarray(group)
    if bool(np.all(t[1:] >= t[:-1])):
        return stable_order(g)
    by_time = np.argsort(t, kind="stable")
    return by_time[stable_order(g[by_time])]


def group_starts(group: np.ndarray) -> np.ndarray:
    """Return (n,) True at the first row of each run of equal ``group`` values."""
    g = np.asarray(group)
    start = np.ones(len(g), dtype=bool)
    start[1:] = g[1:] != g[:-1]
    return start


def unwrap_groups(ts: np.ndarray, t_ns: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Return the unwrapped int64 timestamps of rows already sorted by (group, host time).

    ``ts`` (n,) raw 40-bit ticks; ``t_ns`` (n,) host times; ``group`` (n,) int node codes.
    Each group starts at its first raw value.
    """
    ts = np.asarray(ts, dtype=np.int64)
    n = len(ts)
    if n == 0:
        return ts.copy()
    # In place, to spare the allocations (these run over every reception of a log):
    # step = ((diff(ts) + HALF) & MASK) - HALF, plus the wraps
    # max(rint((diff(t_ns) * 1e-9 / TICK_S - step) / TS_WRAP), 0) in whole TS_WRAP.
    steps = np.empty(n, dtype=np.int64)
    step = steps[1:]
    np.subtract(ts[1:], ts[:-1], out=step)
    step += _HALF
    step &= TS_MASK
    step -= _HALF
    wraps = _diff_float(np.asarray(t_ns, dtype=np.int64))
    wraps *= 1e-9 / TICK_S
    wraps -= step
    wraps /= TS_WRAP
    np.rint(wraps, out=wraps)
    np.maximum(wraps, 0, out=wraps)
    whole = wraps.astype(np.int64)
    whole *= TS_WRAP
    step += whole
    start = group_starts(group)
    steps[start] = 0
    total = np.cumsum(steps, out=steps)
    first = np.flatnonzero(start)
    out = np.repeat(ts[first] - total[first], np.diff(np.append(first, n)))
    out += total
    return out


def _diff_float(values: np.ndarray) -> np.ndarray:
    """Return np.diff(values).astype(float) in one pass and one allocation.

    The difference is taken in the values' own dtype (exact for int64 host times near
    2^61), then converted, as np.diff followed by astype does.
    """
    out = np.empty(max(len(values) - 1, 0))
    return np.subtract(values[1:], values[:-1], out=out, dtype=values.dtype)


def unwrap_by_node(ts: np.ndarray, t_ns: np.ndarray, node: np.ndarray) -> np.ndarray:
    """Return the unwrapped timestamps (n,) of rows in any order, unwrapping each node's series."""
    order = group_time_order(np.asarray(t_ns), np.asarray(node))
    out = np.empty(len(order), dtype=np.int64)
    out[order] = unwrap_groups(
        np.asarray(ts)[order], np.asarray(t_ns)[order], np.asarray(node)[order]
    )
    return out


def _boot_restarts(
    out: np.ndarray, key: np.ndarray, g: np.ndarray, boot_t_ns: np.ndarray, boot_group: np.ndarray
) -> None:
    """Mark in ``out`` the first row of each boot's group after the boot (rows sorted by group)."""
    contiguous = bool(np.all(g[1:] >= g[:-1]))
    for b_t, b_g in zip(np.asarray(boot_t_ns), np.asarray(boot_group)):
        if contiguous:  # the group's rows are one slice: no scan of the whole column
            lo, hi = np.searchsorted(g, b_g, side="left"), np.searchsorted(g, b_g, side="right")
            i = np.searchsorted(key[lo:hi], b_t, side="left")
            if 0 < i < hi - lo:
                out[lo + i] = True
            continue
        rows = np.flatnonzero(g == b_g)
        i = np.searchsorted(key[rows], b_t, side="left")
        if 0 < i < len(rows):
            out[rows[i]] = True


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
    unwrapped device time ahead of the host-time step by more than ``jump_s`` (plus 100 ppm
    of the step) or backwards by more than ``jump_s``, or the first row of a group after one
    of its BOOT lines (``boot_t_ns``, ``boot_group``). A group's first row is not a restart.

    A device step shorter than the host step is not a restart: host times are read times,
    and a read that stalled (a busy recorder, a USB hiccup) stamps the lines it had buffered
    late, so the first of them follows the row before by more host time than device time.
    A rebooted counter lands there only by chance (the step over a 17.6 s wrap).
    """
    n = len(unwrapped)
    out = np.zeros(n, dtype=bool)
    if n < 2:
        return out
    g = np.asarray(group)
    # dev_s - host_s > jump_s + 1e-4 |host_s| or dev_s < -jump_s, evaluated in place
    dev_s = _diff_float(np.asarray(unwrapped))
    dev_s *= TICK_S
    backwards = dev_s < -jump_s
    host_s = _diff_float(np.asarray(t_ns, dtype=np.int64))
    host_s *= 1e-9
    dev_s -= host_s
    np.abs(host_s, out=host_s)
    host_s *= 1e-4
    host_s += jump_s
    out[1:] = (g[1:] == g[:-1]) & ((dev_s > host_s) | backwards)
    if boot_t_ns is not None and len(boot_t_ns):
        _boot_restarts(out, np.asarray(t_ns, dtype=np.int64), g, boot_t_ns, np.asarray(boot_group))
    return out


class CarriedClocks:
    """Unwrap and restart state of a set of clocks (one group each), carried across windows.

    Each group's last row (raw timestamp, host time, unwrapped value) is prepended to the
    next window's rows, so the unwrap and the restart decisions are those of one series;
    ``column`` is the caller's clock column of each group, ``boots`` the BOOT lines whose
    group has had no row after them yet.
    """

    def __init__(self, n: int) -> None:
        self.has = np.zeros(n, dtype=bool)
        self.last_ts = np.zeros(n, dtype=np.int64)
        self.last_t = np.zeros(n, dtype=np.int64)
        self.last_unw = np.zeros(n, dtype=np.int64)
        self.column = np.full(n, -1, dtype=np.int64)
        self.boots: list[tuple[int, int]] = []  # (t_ns, group) awaiting their next row

    def run(
        self, ts: np.ndarray, t_ns: np.ndarray, group: np.ndarray, params: EpochParams,
        boots: list[tuple[int, int]],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return (order, unwrapped, stretch, continues) of the window's rows.

        ``order`` sorts the rows by (group, host time); per sorted row its unwrapped value
        and its stretch (0, 1, ... within the window); ``continues`` (stretches,) whether
        a stretch continues the group's column from the previous window.
        """
        carried = np.flatnonzero(self.has)
        if len(carried):
            all_ts = np.concatenate([self.last_ts[carried], ts])
            all_t = np.concatenate([self.last_t[carried], t_ns])
            all_g = np.concatenate([carried, group])
        else:  # the first window (a whole log): nothing to prepend
            all_ts, all_t, all_g = ts, t_ns, group
        order = group_time_order(all_t, all_g)
        s_ts, s_t, s_g = all_ts[order], all_t[order], all_g[order]
        unw = unwrap_groups(s_ts, s_t, s_g)
        if len(carried):
            # a carried row starts its group: shift the group onto its carried unwrapped value
            shift = np.zeros(len(self.has), dtype=np.int64)
            shift[carried] = self.last_unw[carried] - self.last_ts[carried]
            unw += shift[s_g]
        pending = self.boots + boots
        b_t = np.array([b[0] for b in pending], dtype=np.int64)
        b_g = np.array([b[1] for b in pending], dtype=np.int64)
        restart = segment_starts(unw, s_t, s_g, params.clock_jump_ms * 1e-3, b_t, b_g)
        starts = group_starts(s_g) | restart
        stretch = np.cumsum(starts) - 1
        is_carry = order < len(carried)
        continues = is_carry[starts]
        self._keep_boots(pending, s_t, s_g)
        # the last row of each group is the next window's carried row
        last = np.flatnonzero(np.append(s_g[1:] != s_g[:-1], True)) if len(s_g) else np.empty(
            0, dtype=np.int64)
        g_last = s_g[last]
        self.has[g_last] = True
        self.last_ts[g_last], self.last_t[g_last] = s_ts[last], s_t[last]
        self.last_unw[g_last] = unw[last]
        if not len(carried):
            return order, unw, stretch, continues
        keep = ~is_carry
        return order[keep] - len(carried), unw[keep], stretch[keep], continues

    def _keep_boots(self, pending: list[tuple[int, int]], s_t: np.ndarray, s_g: np.ndarray) -> None:
        """Keep the BOOT lines of groups seen before them and with no row after them yet."""
        keep = []
        for b_t, b_g in pending:
            rows = s_t[s_g == b_g]
            seen_before = bool(self.has[b_g]) or bool(len(rows) and rows[0] < b_t)
            if seen_before and not (rows >= b_t).any():
                keep.append((b_t, b_g))
        self.boots = keep
