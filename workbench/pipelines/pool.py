"""Worker processes for the solve stage: the chunks of one wave solved on every core.

Fixes are independent within a wave (:func:`workbench.pipelines.solve.track_waves`), so
the chunks of a wave go to a process pool and come back in order: the result is the serial
one, bit for bit. The pool is started once per process, from a fork server (a fresh
interpreter, not a fork of a process that already runs reader and viewer threads), and
kept for later replays; it costs about half a second to start, so a solve of fewer than
``MIN_CHUNKS`` chunks stays in this process. As with any non-fork start method, a script
that sets ``[solver] workers`` other than 1 must guard its entry point with
``if __name__ == "__main__":`` (uwb-replay does).
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from workbench.model.errors import MethodError

log = logging.getLogger(__name__)

#: A solve of fewer chunks than this runs in the calling process.
MIN_CHUNKS = 4
_pool: ProcessPoolExecutor | None = None
_pool_workers = 0
_lock = threading.Lock()


def available_cores() -> int:
    """Return the cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def processes(requested: int) -> int:
    """Return the processes ``[solver] workers = requested`` asks for (0: one per core)."""
    return available_cores() if requested == 0 else requested


def workers_for(requested: int, n_chunks: int) -> int:
    """Return how many processes should solve ``n_chunks`` chunks (1: this one).

    ``requested`` is ``[solver] workers``: 0 picks one per core, 1 keeps the solve serial.
    """
    want = processes(requested)
    if want <= 1 or n_chunks < MIN_CHUNKS:
        return 1
    return min(want, n_chunks)


def _executor(workers: int) -> ProcessPoolExecutor:
    global _pool, _pool_workers
    with _lock:
        if _pool is None or _pool_workers != workers:
            _shutdown_locked()
            ctx = multiprocessing.get_context("forkserver")
            ctx.set_forkserver_preload(["workbench.pipelines.solve"])
            _pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
            _pool_workers = workers
            log.debug("started %d solver processes", workers)
        return _pool


def _noop() -> None:
    return None


def warm(requested: int) -> threading.Thread | None:
    """Start the worker processes for ``[solver] workers = requested`` in the background.

    Call it before a long one-core step (epoch assembly, clocks) so the solve does not
    wait for them; returns the thread (or None when the solve will be serial).
    """
    workers = processes(requested)
    if workers <= 1:
        return None

    def start() -> None:
        try:
            ex = _executor(workers)
            for f in [ex.submit(_noop) for _ in range(workers)]:
                f.result()
        except Exception as err:  # the solve reports a broken pool itself
            log.debug("solver processes did not start: %s", err)

    thread = threading.Thread(target=start, name="solver-pool-warm", daemon=True)
    thread.start()
    return thread


def worker_peak_rss_mb() -> float:
    """Return the largest peak resident memory of the running worker processes, MB (0 when
    none run; NaN where /proc cannot tell)."""
    with _lock:
        pids = list(getattr(_pool, "_processes", None) or {}) if _pool is not None else []
    peak = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/status") as status:
                for line in status:
                    if line.startswith("VmHWM:"):
                        peak = max(peak, int(line.split()[1]) / 1024)
        except (OSError, ValueError, IndexError):
            return float("nan")
    return peak


def shutdown() -> None:
    """Stop the worker processes, if any."""
    with _lock:
        _shutdown_locked()


def _shutdown_locked() -> None:
    global _pool, _pool_workers
    if _pool is not None:
        _pool.shutdown(wait=True, cancel_futures=True)
    _pool, _pool_workers = None, 0


atexit.register(shutdown)


def map_ordered(fn: Callable[..., Any], tasks: Iterable[tuple[Any, ...]], workers: int
                ) -> Iterator[Any]:
    """Yield fn(*task) for each task, in order, on ``workers`` processes (or here for 1)."""
    if workers <= 1:
        for task in tasks:
            yield fn(*task)
        return
    try:
        yield from _executor(workers).map(fn, *zip(*tasks))
    except BrokenProcessPool as err:
        shutdown()
        raise MethodError(f"a solver process died ({err}); rerun with [solver] workers = 1"
                          ) from err
