"""40-bit unwrap: modulo-2^40 differences, host time across long gaps, counter restarts."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from workbench.epochs.unwrap import (
    group_time_order,
    segment_starts,
    stable_order,
    unwrap_by_node,
    unwrap_groups,
)
from workbench.model.constants import TICK_S, TS_MASK, TS_WRAP

S = round(1 / TICK_S)  # ticks per second


def test_unwrap_crosses_the_40_bit_wrap() -> None:
    true = TS_WRAP - 3 * S + np.arange(10) * S  # crosses 2^40 after three steps
    t_ns = np.arange(10) * 1_000_000_000
    out = unwrap_groups(true & TS_MASK, t_ns, np.zeros(10, dtype=np.int64))
    np.testing.assert_array_equal(out, true)


def test_unwrap_keeps_a_small_out_of_order_step_negative() -> None:
    raw = np.array([TS_WRAP - 10, 5, 2, 100], dtype=np.int64)  # 5 then 2: reported out of order
    out = unwrap_groups(raw, np.array([0, 1, 1, 2]) * 1_000_000, np.zeros(4, dtype=np.int64))
    np.testing.assert_array_equal(np.diff(out), [15, -3, 98])


def test_unwrap_resolves_a_gap_longer_than_half_a_wrap_with_host_time() -> None:
    # 20 s of silence (a gateway away): 20 s = 1.16 wraps, invisible to the modulo difference
    gap_s = 20.0
    true = np.array([0, S, S + int(gap_s * S), 2 * S + int(gap_s * S)], dtype=np.int64) + 12345
    t_ns = np.array([0.0, 1.0, 1.0 + gap_s, 2.0 + gap_s]) * 1e9 + np.array([3e6, -2e6, 1e6, 0])
    out = unwrap_groups(true & TS_MASK, t_ns.astype(np.int64), np.zeros(4, dtype=np.int64))
    np.testing.assert_array_equal(out - out[0], true - true[0])


def test_unwrap_by_node_keeps_each_nodes_series_apart() -> None:
    a = (np.arange(5) * 5 * S + TS_WRAP - S) & TS_MASK
    b = (np.arange(5) * 5 * S + 7) & TS_MASK
    t_ns = np.tile(np.arange(5) * 5_000_000_000, 2)
    node = np.repeat([0, 1], 5)
    shuffle = np.random.default_rng(0).permutation(10)
    out = unwrap_by_node(np.concatenate([a, b])[shuffle], t_ns[shuffle], node[shuffle])
    back = np.empty(10, dtype=np.int64)
    back[shuffle] = out
    np.testing.assert_array_equal(np.diff(back[:5]), 5 * S)
    np.testing.assert_array_equal(np.diff(back[5:]), 5 * S)


@settings(max_examples=60, deadline=None)
@given(
    start=st.integers(0, TS_MASK),
    gaps_ms=st.lists(st.integers(1, 40_000), min_size=1, max_size=40),
    skew_ppm=st.floats(-40, 40),
)
def test_unwrap_recovers_any_increasing_series(
    start: int, gaps_ms: list[int], skew_ppm: float
) -> None:
    t_s = np.concatenate([[0.0], np.cumsum(gaps_ms) * 1e-3])
    true = start + np.rint(t_s * (1 + skew_ppm * 1e-6) * S).astype(np.int64)
    t_ns = np.rint(t_s * 1e9).astype(np.int64) + 2_000_000  # host latency
    out = unwrap_groups(true & TS_MASK, t_ns, np.zeros(len(t_s), dtype=np.int64))
    np.testing.assert_array_equal(out - out[0], true - true[0])


def test_a_counter_restart_starts_a_new_segment() -> None:
    t_s = np.arange(8) * 0.1
    ticks = np.rint(t_s * S).astype(np.int64) + 10**9
    ticks[5:] = ticks[5:] - ticks[5] + 777  # rebooted before row 5: counter starts over
    t_ns = np.rint(t_s * 1e9).astype(np.int64)
    group = np.zeros(8, dtype=np.int64)
    out = unwrap_groups(ticks, t_ns, group)
    starts = segment_starts(out, t_ns, group, jump_s=0.25)
    assert starts.tolist() == [False] * 5 + [True, False, False]


def test_a_boot_line_marks_a_restart_even_without_a_visible_jump() -> None:
    t_s = np.arange(6) * 0.1
    ticks = np.rint(t_s * S).astype(np.int64)  # a restart that happens to continue the count
    t_ns = np.rint(t_s * 1e9).astype(np.int64)
    group = np.zeros(6, dtype=np.int64)
    starts = segment_starts(ticks, t_ns, group, 0.25, np.array([t_ns[3] - 1]), np.array([0]))
    assert np.flatnonzero(starts).tolist() == [3]


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(st.tuples(st.integers(0, 5), st.integers(-3, 3)), max_size=60),
    presorted=st.booleans(),
)
def test_group_time_order_is_the_lexsort_by_group_then_host_time(
    rows: list[tuple[int, int]], presorted: bool
) -> None:
    # few distinct times and groups: ties everywhere, which must keep row order
    t_ns = np.array([t for t, _ in rows], dtype=np.int64)
    group = np.array([g for _, g in rows], dtype=np.int64)
    if presorted:
        by_time = np.argsort(t_ns, kind="stable")
        t_ns, group = t_ns[by_time], group[by_time]
    np.testing.assert_array_equal(group_time_order(t_ns, group), np.lexsort((t_ns, group)))


def test_stable_order_sorts_small_and_wide_integer_keys_like_a_stable_argsort() -> None:
    rng = np.random.default_rng(1)
    for high in (3, 65_535, 65_536, 2**40):  # radix sort below a 2^16 span, else numpy's
        key = rng.integers(-7, high, 5000)
        np.testing.assert_array_equal(stable_order(key), np.argsort(key, kind="stable"))


def test_restarts_are_the_same_for_a_boot_whether_groups_are_contiguous_or_not() -> None:
    t_s = np.arange(12) * 0.1
    t_ns = np.rint(t_s * 1e9).astype(np.int64) + 1_765_000_000_000_000_000  # epoch-scale
    group = np.repeat([0, 1], 6)
    ticks = np.rint(t_s * S).astype(np.int64)
    boot_t, boot_g = np.array([t_ns[8] - 1]), np.array([1])
    sorted_rows = segment_starts(ticks, t_ns, group, 0.25, boot_t, boot_g)
    assert np.flatnonzero(sorted_rows).tolist() == [8]
    swap = np.r_[6:12, 0:6]  # group 1 first: still contiguous runs, not ascending codes
    swapped = segment_starts(ticks[swap], t_ns[swap], group[swap], 0.25, boot_t, boot_g)
    assert np.flatnonzero(swapped).tolist() == [2]
