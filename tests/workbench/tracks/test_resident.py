"""LLVM's code handed back after the compiled loops are loaded: its pages leave the
process's resident set, and compiled code (and a compile after it) still runs."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from workbench.tracks import kernel
from workbench.tracks.resident import release_compiler_code


def _llvm_code_kb() -> int:
    """Return the resident kB of LLVM's executable mapping."""
    total, mine = 0, False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if "-" in head[0] and len(head) >= 5:
                mine = len(head) > 5 and head[5].endswith("libllvmlite.so") and head[1] == "r-xp"
            elif mine and head[0] == "Rss:":
                total += int(head[1])
    return total


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise on /proc/self/smaps")
def test_llvm_code_leaves_the_resident_set_and_compiled_code_still_runs() -> None:
    from numba import njit

    @njit
    def twice(a: np.ndarray) -> np.ndarray:
        return 2.0 * a

    loaded = kernel._g3(0.5)  # a compiled loop loaded (from numba's cache or compiled)
    np.testing.assert_array_equal(twice(np.arange(3.0)), [0.0, 2.0, 4.0])  # LLVM ran
    before = _llvm_code_kb()
    assert before > 1024  # a compile faults in megabytes of LLVM's code
    assert release_compiler_code() > 10 * 2**20  # the mapping is tens of MB
    assert _llvm_code_kb() < before // 4
    assert kernel._g3(0.5) == loaded
    np.testing.assert_array_equal(twice(np.arange(3.0)), [0.0, 2.0, 4.0])

    @njit
    def thrice(a: np.ndarray) -> np.ndarray:  # a compile after the release: LLVM runs again
        return 3.0 * a

    np.testing.assert_array_equal(thrice(np.arange(3.0)), [0.0, 3.0, 6.0])
