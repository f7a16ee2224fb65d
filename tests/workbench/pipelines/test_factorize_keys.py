"""The tracked start's factorization of a window's tags is pd.factorize's, small or large."""

from __future__ import annotations

import numpy as np
import pandas as pd

from workbench.pipelines.solve import factorize_keys


def test_small_and_large_factorizations_are_pandas() -> None:
    rng = np.random.default_rng(5)
    for n in (0, 7, 300):
        keys = np.array([f"T{i}" for i in rng.integers(0, 12, n)], dtype=object)
        codes, uniques = factorize_keys(keys)
        want_codes, want_uniques = pd.factorize(keys)
        np.testing.assert_array_equal(codes, want_codes)
        assert list(uniques) == list(want_uniques)
