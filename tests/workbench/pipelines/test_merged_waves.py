"""Track waves join when no seed of a wave is solved in the wave before it (a live window
whose starts all come from earlier windows is one solver call), and stay apart otherwise."""

from __future__ import annotations

import numpy as np

from workbench.pipelines.solve import Track, merged_waves, track_waves


def test_waves_seeded_from_earlier_windows_are_one_wave() -> None:
    carried = [(np.array([0]), np.array([-1])), (np.array([1]), np.array([7])),
               (np.array([2]), np.array([8]))]
    (rows, seed), = merged_waves(carried)
    assert rows.tolist() == [0, 1, 2] and seed.tolist() == [-1, 7, 8]


def test_waves_seeded_inside_the_window_stay_in_order() -> None:
    track = Track(np.array(["T1"] * 20, dtype=object), np.arange(20) * 20_000_000)
    waves = track_waves(track, np.arange(20))
    assert [len(r) for r, _ in merged_waves(waves)] == [len(r) for r, _ in waves] == [2, 3, 15]
