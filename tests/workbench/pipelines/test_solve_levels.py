"""Track waves regrouped by how many seeds of the batch stand before each frame: a live
window whose starts all come from earlier windows is one solver call; frames seeded inside
the batch come after their seeds."""

from __future__ import annotations

import numpy as np

from workbench.pipelines.solve import Track, solve_levels, track_waves


def test_frames_seeded_from_earlier_windows_are_one_group() -> None:
    carried = [(np.array([0]), np.array([-1])), (np.array([1]), np.array([7])),
               (np.array([2]), np.array([8]))]
    (rows, seed), = solve_levels(carried, 3)
    assert rows.tolist() == [0, 1, 2] and seed.tolist() == [-1, 7, 8]


def test_frames_seeded_inside_the_batch_come_after_their_seeds() -> None:
    track = Track(np.array(["T1"] * 20, dtype=object), np.arange(20) * 20_000_000)
    waves = track_waves(track, np.arange(20))
    groups = solve_levels(waves, 20)
    assert [len(r) for r, _ in waves] == [2, 3, 15]
    # frames 0, 16 first; then 4, 8, 12 and the frames seeded by 0 or 16; then the rest
    assert sorted(groups[0][0].tolist()) == [0, 16]
    assert sorted(groups[1][0].tolist()) == [1, 2, 3, 4, 8, 12, 17, 18, 19]
    assert len(groups) == 3 and len(groups[2][0]) == 9
    done: set[int] = set()
    for rows, seed in groups:
        assert all(s in done for s in seed.tolist() if s >= 0)
        done |= set(rows.tolist())
    assert done == set(range(20))
