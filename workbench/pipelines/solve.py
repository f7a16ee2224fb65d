"""Solver stage: TDoA batches -> FixBatch, in chunks (for progress), with the configured solver."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from workbench.measurements.tdoa import TdoaBatch
from workbench.pipelines.config import GateParams, SolverKind, SolverParams, StartPoint
from workbench.pipelines.output import concat_fixes
from workbench.pipelines.pool import map_ordered, workers_for
from workbench.solvers.chan import solve_tdoa_chan
from workbench.solvers.fixes import FixBatch
from workbench.solvers.tdoa import solve_tdoa

#: progress(stage, done, total)
Progress = Callable[[str, int, int], None]
#: Per tag, the frames solved in each wave of a tracked start: every 16th, every 4th, all.
_TRACK_STRIDES = (16, 4, 1)
#: A tracked start older than this is not used: the fix starts at the configured point.
TRACK_MAX_GAP_NS = 1_000_000_000


def solve_chan(
    anchors_m: np.ndarray,
    dims: int,
    toa_m: np.ndarray,
    sigma_m: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    variant: str = "two-step",
) -> FixBatch:
    """Return Chan & Ho fixes of arrivals ``toa_m`` (n, K) metres (NaN: not used)."""
    safe_sigma = np.where(np.isfinite(toa_m), sigma_m, 1.0)
    return solve_tdoa_chan(anchors_m, toa_m, dims=dims, sigma_m=safe_sigma, bounds=bounds,
                           variant=variant)


def _solve_chunk(
    anchors_m: np.ndarray,
    dims: int,
    batch: TdoaBatch,
    toa_m: np.ndarray,
    toa_sigma_m: np.ndarray,
    params: SolverParams,
    gating: GateParams,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    x0: np.ndarray | None = None,
) -> FixBatch:
    """Return the fixes of one chunk of frames with the configured solver, started at ``x0``
    (n, 3) where it is finite."""
    chan = None
    if params.kind is SolverKind.CHAN or params.start is StartPoint.CHAN:
        chan = solve_chan(anchors_m, dims, toa_m, toa_sigma_m, bounds, params.chan_variant.value)
        if params.kind is SolverKind.CHAN:
            return chan
        x0 = chan.xyz_m
    return solve_tdoa(
        anchors_m,
        batch.pair_a,
        batch.pair_b,
        batch.ddiff_m,
        dims=dims,
        sigma_m=batch.sigma_m,
        cov_meas=batch.cov_m2,
        x0=x0,
        method=params.kind.value,
        loss=params.loss.value,
        f_scale_m=params.f_scale_m,
        max_iter=params.max_iter,
        bounds=bounds,
        residual_gate_sigma=gating.residual_sigma or None,
    )


@dataclass(frozen=True, slots=True)
class Track:
    """Which fixes follow one another: ``key`` (n,) the tag of each frame, ``t_ns`` (n,) its
    time, for the frames of the batch in time order."""

    key: np.ndarray
    t_ns: np.ndarray


@dataclass(slots=True)
class TagStart:
    """One tag's tracked start carried from earlier windows: ``count`` frames solved so far;
    per wave stride (16, 4) the position (3,) of the last of them whose rank is a multiple of
    it (NaN: it did not solve) and its host time."""

    count: int
    seeds: dict[int, tuple[np.ndarray, int]]


#: Per tag, the tracked start carried across windows of frames (empty: the first window).
TrackStarts = dict[str, TagStart]


#: Below this many keys a dictionary factorizes faster than pandas (~40 us a call).
_FEW_KEYS = 256


def factorize_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (codes (n,), distinct keys in order of first appearance), as ``pd.factorize``."""
    if len(keys) >= _FEW_KEYS:
        codes, uniques = pd.factorize(keys)
        return codes, np.asarray(uniques)
    index: dict[object, int] = {}
    codes = np.array([index.setdefault(k, len(index)) for k in keys.tolist()], dtype=np.int64)
    uniques = np.empty(len(index), dtype=keys.dtype if keys.dtype == object else object)
    uniques[:] = list(index)
    return codes, uniques


def track_waves(
    track: Track, rows: np.ndarray, starts: TrackStarts | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return the solve order of ``rows`` as waves of (rows, seed): seed is the row whose
    solution starts each fix, -1 for none (the configured start point).

    Per tag, every 16th frame is solved first; then every 4th from the 16th frame before
    it, then the rest from the 4th before: every seed is solved in an earlier wave, and is
    at most 3 frames (at 50 Hz 60 ms) from the fixes of the last, largest wave. A seed more
    than ``TRACK_MAX_GAP_NS`` older than its fix is not used.

    ``starts``: the frames of earlier windows (ranks continue from their counts); a seed in
    an earlier window is ``n + 2 c + s``, n = len(track.key), c the tag's position in
    :func:`carried_seeds`, s = 0 for the 16th frame, 1 for the 4th.
    """
    key, tags = factorize_keys(track.key[rows])  # hashing: no sort of the tag strings
    order = np.lexsort((track.t_ns[rows], key))  # by tag, then time
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(rows)), 0))
    rank = np.empty(len(rows), dtype=np.int64)
    rank[order] = np.arange(len(rows)) - start
    row_at = np.empty(len(rows), dtype=np.int64)  # (group start + rank) -> position in rows
    row_at[np.arange(len(rows))] = order
    base = np.empty(len(rows), dtype=np.int64)
    base[order] = start
    prior = _carried(tags, starts)
    offset = prior.count[key]
    rank += offset
    waves, done = [], np.zeros(len(rows), dtype=bool)
    for stride, parent in zip(_TRACK_STRIDES, (None, *_TRACK_STRIDES[:-1])):
        here = (rank % stride == 0) & ~done
        pos = np.flatnonzero(here)
        seed = np.full(len(pos), -1, dtype=np.int64)
        if parent is not None:
            local = rank[pos] // parent * parent - offset[pos]  # the seed's rank in this window
            inside = local >= 0
            src = rows[row_at[base[pos] + np.maximum(local, 0)]]
            slot = 0 if parent == _TRACK_STRIDES[0] else 1
            seed_t = np.where(inside, track.t_ns[src], prior.t_ns[key[pos], slot])
            seed = np.where(inside, src, len(track.key) + 2 * key[pos] + slot)
            near = track.t_ns[rows[pos]] - seed_t <= TRACK_MAX_GAP_NS
            seed = np.where(near, seed, -1)
        waves.append((rows[pos], seed))
        done |= here
    return waves


@dataclass(frozen=True, slots=True)
class _Carried:
    """Per tag code of a window: frames before it (T,), seeds' positions (T, 2, 3) and times
    (T, 2) for strides 16 and 4."""

    count: np.ndarray
    xyz_m: np.ndarray
    t_ns: np.ndarray


def _carried(tags: pd.Index | np.ndarray, starts: TrackStarts | None) -> _Carried:
    """Return the carried starts of ``tags`` (the window's tags, in factorize order)."""
    count = np.zeros(len(tags), dtype=np.int64)
    xyz = np.full((len(tags), 2, 3), np.nan)
    t_ns = np.zeros((len(tags), 2), dtype=np.int64)
    for c, tag in enumerate(tags):
        prev = (starts or {}).get(tag)
        if prev is None:
            continue
        count[c] = prev.count
        for slot, stride in enumerate(_TRACK_STRIDES[:2]):
            xyz[c, slot], t_ns[c, slot] = prev.seeds[stride]
    return _Carried(count, xyz, t_ns)


def carried_seeds(track: Track, rows: np.ndarray, starts: TrackStarts | None) -> np.ndarray:
    """Return (2 T, 3) the positions of the seeds in earlier windows (:func:`track_waves`)."""
    tags = factorize_keys(track.key[rows])[1]
    return _carried(tags, starts).xyz_m.reshape(-1, 3)


def advance_starts(
    track: Track, rows: np.ndarray, xyz_m: np.ndarray, starts: TrackStarts
) -> None:
    """Update ``starts`` in place after the frames ``rows`` solved to ``xyz_m`` (n, 3) (NaN:
    not solved), so the next window's ranks and seeds continue from them."""
    key, tags = factorize_keys(track.key[rows])
    t = track.t_ns[rows]
    for c, tag in enumerate(tags):
        mine = np.flatnonzero(key == c)  # in time order: rows are
        prev = starts.get(tag, TagStart(0, {}))
        rank = prev.count + np.arange(len(mine))
        seeds = dict(prev.seeds)
        for stride in _TRACK_STRIDES[:2]:
            at = mine[rank % stride == 0]
            if len(at):
                seeds[stride] = (xyz_m[rows[at[-1]]].copy(), int(t[at[-1]]))
        starts[tag] = TagStart(prev.count + len(mine), seeds)


def solve_levels(waves: list[tuple[np.ndarray, np.ndarray]], n: int) -> list[
        tuple[np.ndarray, np.ndarray]]:
    """Return the rows of ``waves`` (of a batch of ``n`` frames) regrouped by how many seeds
    in this batch stand before them: a frame whose seed is not solved here (an earlier
    window's, or none) is in the first group, one seeded from a frame of group k in group
    k + 1 (wave order kept within a group). A small live window, whose seeds all come from
    earlier windows, is then one solver call instead of three; a fix's solution does not
    depend on its batch, so the fixes stay the same."""
    level = np.zeros(n, dtype=np.int64)
    groups: list[tuple[list[np.ndarray], list[np.ndarray]]] = []
    for rows, seed in waves:
        inside = (seed >= 0) & (seed < n)
        lv = np.where(inside, level[np.where(inside, seed, 0)] + 1, 0)
        level[rows] = lv
        for k in np.unique(lv).tolist():
            while len(groups) <= k:
                groups.append(([], []))
            groups[k][0].append(rows[lv == k])
            groups[k][1].append(seed[lv == k])
    return [(np.concatenate(r), np.concatenate(s)) for r, s in groups]


def solve_fixes(
    anchors_m: np.ndarray,
    dims: int,
    batch: TdoaBatch,
    toa_m: np.ndarray,
    toa_sigma_m: np.ndarray,
    params: SolverParams,
    gating: GateParams,
    bounds: tuple[np.ndarray, np.ndarray] | None,
    progress: Progress | None = None,
    rows: np.ndarray | None = None,
    track: Track | None = None,
    starts: TrackStarts | None = None,
) -> FixBatch:
    """Return the fixes of the frames ``rows`` of ``batch`` (default: all), in chunks.

    Chan solves the arrivals ``toa_m`` (n, K) m with ``toa_sigma_m`` (n, K); TRF and GN
    the batch's pairs. With ``params.start = "track"`` and a ``track``, each fix starts from
    an earlier fix of the same tag (:func:`track_waves`) where that one solved; ``starts``
    carries those of earlier windows and is updated for the next one.
    """
    todo = np.arange(len(batch.pair_a)) if rows is None else rows
    n = len(batch.pair_a)
    carried = np.empty((0, 3))
    if params.start is not StartPoint.TRACK or track is None or params.kind is SolverKind.CHAN:
        waves = [(todo, np.full(len(todo), -1, dtype=np.int64))]
    else:
        waves = solve_levels(track_waves(track, todo, starts), n)
        carried = carried_seeds(track, todo, starts)
    xyz = np.concatenate([np.full((n, 3), np.nan), carried])
    parts: list[FixBatch] = []
    solved: list[np.ndarray] = []
    workers = workers_for(params.workers, -(-len(todo) // params.chunk))
    done = 0
    for wave, seed in waves:
        chunks = [(wave[i : i + params.chunk], seed[i : i + params.chunk])
                  for i in range(0, len(wave), params.chunk)]
        tasks = ((anchors_m, dims, batch.rows(idx), toa_m[idx], toa_sigma_m[idx], params,
                  gating, bounds, np.where((src >= 0)[:, None], xyz[np.maximum(src, 0)], np.nan))
                 for idx, src in chunks)
        for (idx, _), fb in zip(chunks, map_ordered(_solve_chunk, tasks, workers)):
            xyz[idx] = np.where(fb.ok[:, None], fb.xyz_m, np.nan)
            parts.append(fb)
            solved.append(idx)
            done += len(idx)
            if progress is not None:
                progress("solve", done, len(todo))
    if starts is not None and track is not None:
        advance_starts(track, todo, xyz, starts)
    order = np.concatenate(solved) if solved else todo
    if not parts or np.array_equal(order, todo):
        return concat_fixes(parts)
    at = np.empty(n, dtype=np.int64)  # batch row -> its position in the concatenated parts
    at[order] = np.arange(len(todo))
    whole, take = concat_fixes(parts), at[todo]
    return FixBatch(whole.xyz_m[take], whole.cov_m2[take], whole.residual_rms_m[take],
                    whole.n_meas[take], whole.status[take])


def predicted_ddiff_m(
    anchors_m: np.ndarray, dims: int, xyz_m: np.ndarray, pair_a: np.ndarray, pair_b: np.ndarray
) -> np.ndarray:
    """Return (n, P) |p - b| - |p - a| at the fixes ``xyz_m`` (n, 3) (NaN: unsolved, padding).

    Each fix's distances to its K anchors are computed once and looked up per pair; the
    squares are summed x, y, z in turn on (n, K) columns (a reduction over a length-3 axis
    costs numpy far more per element).
    """
    anchors = np.asarray(anchors_m, dtype=float)
    diffs = [xyz_m[:, d, None] - anchors[None, :, d] for d in range(dims)]
    sq_m2 = diffs[0] * diffs[0]
    for diff in diffs[1:]:
        sq_m2 = sq_m2 + diff * diff
    dist_m = np.sqrt(sq_m2)
    rows = np.arange(len(dist_m))[:, None]
    da = dist_m[rows, np.maximum(pair_a, 0)]
    db = dist_m[rows, np.maximum(pair_b, 0)]
    return np.where((pair_a >= 0) & (pair_b >= 0), db - da, np.nan)
