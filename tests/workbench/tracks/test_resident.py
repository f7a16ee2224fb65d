"""LLVM's code handed back after the compiled loops are loaded: its pages leave the
process's resident set, and compiled code (and a compile after it) still runs. Checked in a
fresh interpreter, whose mappings no earlier test has touched."""

from __future__ import annotations

import subprocess
import sys

import pytest

_CHECK = """
import numpy as np
from numba import njit
from workbench.tracks import kernel
from workbench.tracks.resident import release_compiler_code

def llvm_code_kb():
    total, mine = 0, False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if "-" in head[0] and len(head) >= 5:
                mine = len(head) > 5 and head[5].endswith("libllvmlite.so") and head[1] == "r-xp"
            elif mine and head[0] == "Rss:":
                total += int(head[1])
    return total

@njit
def twice(a):
    return 2.0 * a

loaded = kernel._g3(0.5)  # a compiled loop loaded (from numba's cache or compiled)
assert (twice(np.arange(3.0)) == [0.0, 2.0, 4.0]).all()  # LLVM ran
before = llvm_code_kb()
assert before > 1024, before  # a compile faults in megabytes of LLVM's code
released = release_compiler_code()
assert released > 10 * 2**20, released  # the mapping is tens of MB
assert llvm_code_kb() < before // 4, (llvm_code_kb(), before)
assert release_compiler_code() == 0  # the resident set has not grown since: not looked at
assert release_compiler_code(growth_bytes=0) > 0  # read afresh: still clean, released again
assert kernel._g3(0.5) == loaded
assert (twice(np.arange(3.0)) == [0.0, 2.0, 4.0]).all()

@njit
def thrice(a):  # a compile after the release: LLVM runs again
    return 3.0 * a

assert (thrice(np.arange(3.0)) == [0.0, 3.0, 6.0]).all()
print("ok")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="madvise on /proc/self/smaps")
def test_llvm_code_leaves_the_resident_set_and_compiled_code_still_runs() -> None:
    run = subprocess.run([sys.executable, "-c", _CHECK], capture_output=True, text=True,
                         timeout=300, check=False)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]
