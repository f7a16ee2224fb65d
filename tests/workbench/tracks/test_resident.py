"""LLVM's code handed back after the compiled loops are loaded: the process's resident set
shrinks, and the loops (and a compile after it) still run."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from workbench.tracks import kernel
from workbench.tracks.resident import release_compiler_code


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise on /proc/self/maps")
def test_llvm_code_leaves_the_resident_set_and_compiled_code_still_runs() -> None:
    from numba import njit

    loaded = kernel._g3(0.5)  # a compiled loop loaded (from numba's cache or compiled)
    before = _rss_kb()
    dropped = release_compiler_code()
    assert dropped > 10 * 2**20  # the library's code is tens of MB
    assert _rss_kb() < before - 10 * 2**10  # and much of it was resident
    assert kernel._g3(0.5) == loaded

    @njit
    def twice(a: np.ndarray) -> np.ndarray:  # a compile after the release: LLVM runs again
        return 2.0 * a

    np.testing.assert_array_equal(twice(np.arange(3.0)), [0.0, 2.0, 4.0])
