"""The tracked start: fixes seeded by earlier fixes of the same tag find the same minimum."""

from __future__ import annotations

import numpy as np

from tests.support.tdoa_synth import SQUARE_ANCHORS, make_log
from workbench.pipelines.solve import TRACK_MAX_GAP_NS, Track, track_waves
from workbench.replay.run import replay


def _track(n_per_tag: int, tags: int, dt_ns: int) -> Track:
    """Return a track of tags interleaved in time order, one frame each dt_ns."""
    key = np.tile(np.array([f"T{k}" for k in range(tags)], dtype=object), n_per_tag)
    return Track(key, np.arange(len(key), dtype=np.int64) * dt_ns)


def test_every_row_is_solved_once_after_its_seed() -> None:
    tr = _track(100, 3, 20_000_000)
    rows = np.arange(len(tr.key))[::-1][:290]  # any subset, in any order
    waves = track_waves(tr, rows)
    order = np.concatenate([w for w, _ in waves])
    assert sorted(order) == sorted(rows)
    solved: set[int] = set()
    for wave, seed in waves:
        for row, src in zip(wave, seed):
            if src >= 0:  # an earlier, solved frame of the same tag, at most 15 frames back
                assert src in solved and tr.key[src] == tr.key[row]
                assert 0 < tr.t_ns[row] - tr.t_ns[src] <= 15 * 3 * 20_000_000
        solved.update(wave.tolist())
    assert (waves[0][1] == -1).all()
    last_wave, last_seed = waves[-1]
    # The last, largest wave starts within 3 frames of the tag's own earlier fix.
    gaps = tr.t_ns[last_wave] - tr.t_ns[last_seed]
    assert (last_seed >= 0).all() and gaps.max() <= 3 * 3 * 20_000_000


def test_a_seed_older_than_the_gap_limit_is_not_used() -> None:
    tr = _track(40, 1, TRACK_MAX_GAP_NS // 2)  # frames 0.5 s apart
    waves = track_waves(tr, np.arange(40))
    # Every 4th frame would start from the 16th before it: 2-6 s back, never used.
    assert len(waves) == 3 and (waves[1][1] == -1).all()
    # The rest start from the 4th before: 0.5 and 1.0 s back are used, 1.5 s is not.
    rest, seed = waves[2]
    assert np.array_equal(seed >= 0, rest % 4 != 3)
    assert np.array_equal(seed[seed >= 0], rest[seed >= 0] // 4 * 4)


def test_tracked_and_centroid_starts_give_the_same_fixes() -> None:
    # A tag circling in a 6 x 5 m square: seeded from its earlier fixes, Gauss-Newton must
    # stop at the same minimum as from the anchors' centroid. Both stop once a step is under
    # 0.1 mm and contracting, so they agree far below the 150 ps (4.5 cm) noise: 1 mm.
    def circle(t_s: np.ndarray) -> np.ndarray:
        return np.column_stack([3 + 1.5 * np.cos(0.4 * t_s), 2.5 + 1.5 * np.sin(0.4 * t_s),
                                np.zeros_like(t_s)])

    lg = make_log(31, anchors=SQUARE_ANCHORS, tags={"T1": circle, "T2": (1.0, 4.0, 0.0)},
                  duration_s=30.0)
    tracked = replay(lg, "tdoa-kf", config={"solver": {"start": "track"}}).estimates
    centroid = replay(lg, "tdoa-kf", config={"solver": {"start": "centroid"}}).estimates
    assert (tracked["status"] == centroid["status"]).all()
    ok = (tracked["status"] == "ok").to_numpy()
    assert ok.mean() > 0.95
    diff = tracked.loc[ok, ["x_m", "y_m"]].to_numpy() - centroid.loc[ok, ["x_m", "y_m"]].to_numpy()
    assert np.abs(diff).max() < 1e-3
