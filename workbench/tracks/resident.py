"""Handing back the LLVM library's machine code once the compiled track loops are loaded.

Importing numba loads llvmlite's LLVM library, whose static initialisers touch nearly all of
its ~80 MB of code: 70-90 MB of the process's resident set (docs/performance.md, "Streamed
replay in bounded memory"). The track loops load compiled from numba's cache, after which
LLVM's code runs again only to compile or load a function not called before. Those pages
are clean pages of the library file, so ``madvise(MADV_DONTNEED)`` drops them from the
resident set and a later use faults them in again from the page cache. Only the library's
executable mapping is dropped, and only while none of its pages is private dirty (a page
written in place, which dropping would revert to the file's). Linux only; elsewhere, or
where the kernel refuses, :func:`release_compiler_code` does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

_LIBRARY = "libllvmlite.so"
_MADV_DONTNEED = 4
#: A release reads /proc/self/smaps (about 20 ms), so it is tried only once the resident
#: set has grown by this much above its lowest since the last one: LLVM's code faults in
#: again only when something compiles or loads (tens of MB), and a live run's few-row
#: windows never pay for the look.
_GROWTH_BYTES = 16 * 2**20
_floor: int | None = None  # the lowest resident set since the last release (None: none yet)
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def _code_ranges() -> list[tuple[int, int]]:
    """Return the library's executable mappings [lo, hi) whose pages are all clean."""
    ranges: list[tuple[int, int]] = []
    current: tuple[int, int] | None = None
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()
            if "-" in head[0] and len(head) >= 5:  # a mapping's first line
                current = None
                if len(head) > 5 and head[5].endswith(_LIBRARY) and head[1] == "r-xp":
                    lo, hi = (int(a, 16) for a in head[0].split("-"))
                    current = (lo, hi)
            elif current is not None and head[0] == "Private_Dirty:":
                if head[1] == "0":
                    ranges.append(current)
                current = None
    return ranges


def _resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def release_compiler_code(*, growth_bytes: int = _GROWTH_BYTES) -> int:
    """Return how many bytes of LLVM's code mappings were dropped from the resident set
    (0 where numba is not loaded, off Linux, where madvise refuses, or while the resident
    set has grown by less than ``growth_bytes`` since the last release). The mappings and
    their clean state are read afresh each time."""
    if not sys.platform.startswith("linux") or "llvmlite.binding" not in sys.modules:
        return 0
    global _floor
    try:
        if _floor is not None:
            rss = _resident_bytes()
            _floor = min(_floor, rss)
            if rss - _floor < growth_bytes:
                return 0
        ranges = _code_ranges()
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return 0
    libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    done = 0
    for lo, hi in ranges:
        if libc.madvise(lo, hi - lo, _MADV_DONTNEED) == 0:
            done += hi - lo
    with contextlib.suppress(OSError):
        _floor = _resident_bytes()
    return done


__all__ = ["release_compiler_code"]
