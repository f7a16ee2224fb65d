"""Run one function over many items: in this process, in a process pool, or on a Dask cluster.

``run_parallel(fn, items, jobs=N)`` uses N worker processes (default: every core this
process may use); ``scheduler="tcp://HOST:PORT"`` sends the same calls to a Dask
cluster through ``dask.distributed.Client`` instead. Results come back in the order of
``items`` whatever the order of completion; ``on_done(done, total, result)`` is called
in the calling thread as each one arrives (:func:`progress_bar` draws it on stderr).

``fn`` and the items must be picklable (a module-level function and frozen dataclasses).
Pool workers start from a fork server that has already imported ``fn``'s module and the
replay stack (:data:`PRELOAD`), so a worker costs a fork, not a fresh interpreter, and no
thread of the caller is forked. As with any non-fork start method, a script that calls
this must guard its entry point with ``if __name__ == "__main__":``.
Dask workers must have the package installed and see the same paths as the client.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any, TypeVar
from urllib.parse import urlsplit

from workbench.model.errors import WorkbenchError

log = logging.getLogger(__name__)

T = TypeVar("T")
R = TypeVar("R")
#: on_done(done, total, result): called once per finished item, in completion order.
OnDone = Callable[[int, int, Any], None]
#: Seconds to wait for a Dask scheduler to answer before giving up.
CONNECT_TIMEOUT_S = 20.0
#: Modules the fork server imports once (besides ``fn``'s): the corpus runner and its stack.
#: The server is started by the first pool of the process, so its preload list is fixed then.
PRELOAD = ("analyses.compare.run", "workbench.replay.run")


class ParallelError(WorkbenchError):
    """A bad --jobs or --scheduler, an unreachable scheduler, or a worker that died."""


def default_jobs() -> int:
    """Return the number of cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def check_scheduler(address: str) -> str:
    """Return ``address`` if it looks like PROTOCOL://HOST:PORT; raises ParallelError otherwise."""
    try:
        parts = urlsplit(address)
        port = parts.port
    except ValueError:
        port = None
        parts = None
    if parts is None or not parts.scheme or not parts.hostname or port is None:
        raise ParallelError(f"scheduler {address!r} must look like tcp://HOST:PORT")
    return address


def run_parallel(
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    on_done: OnDone | None = None,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> list[R]:
    """Return ``[fn(item) for item in items]``, computed in parallel.

    ``jobs``: worker processes (None: every core; 1: in this process, no pool);
    ``scheduler``: a Dask scheduler address, which overrides ``jobs``. An exception
    raised by ``fn`` is raised here.
    """
    items = list(items)
    if scheduler is not None:
        return _run_dask(fn, items, check_scheduler(scheduler), on_done, connect_timeout_s)
    n = default_jobs() if jobs is None else jobs
    if n < 1:
        raise ParallelError(f"jobs must be at least 1, got {n}")
    if n == 1 or len(items) <= 1:
        return _run_serial(fn, items, on_done)
    return _run_pool(fn, items, min(n, len(items)), on_done)


def _run_serial(fn: Callable[[T], R], items: list[T], on_done: OnDone | None) -> list[R]:
    out = []
    for i, item in enumerate(items, 1):
        out.append(fn(item))
        if on_done is not None:
            on_done(i, len(items), out[-1])
    return out


def _context(fn: Callable[..., Any]) -> multiprocessing.context.BaseContext:
    """Return the start method for pool workers: a preloaded fork server where there is one."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(dict.fromkeys((*PRELOAD, fn.__module__))))
    return ctx


def _collect(futures: dict[Future[R], int], on_done: OnDone | None) -> list[R]:
    """Return the futures' results in submission order, reporting each as it completes."""
    out: list[Any] = [None] * len(futures)
    for done, fut in enumerate(as_completed(futures), 1):
        out[futures[fut]] = fut.result()
        if on_done is not None:
            on_done(done, len(futures), out[futures[fut]])
    return out


def _run_pool(fn: Callable[[T], R], items: list[T], workers: int,
              on_done: OnDone | None) -> list[R]:
    log.info("%d items on %d worker processes", len(items), workers)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_context(fn))
    try:
        return _collect({pool.submit(fn, item): i for i, item in enumerate(items)}, on_done)
    except BrokenProcessPool as err:
        raise ParallelError(f"a worker process died ({err}); rerun with --jobs 1 to see why") \
            from err
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(fn: Callable[[T], R], items: list[T], address: str, on_done: OnDone | None,
              timeout_s: float) -> list[R]:
    from dask.distributed import Client
    from dask.distributed import as_completed as dask_completed

    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError) as err:
        raise ParallelError(f"cannot reach the Dask scheduler at {address}: {err}") from err
    try:
        log.info("%d items on the Dask cluster at %s", len(items), address)
        futures = client.map(fn, items, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        out: list[Any] = [None] * len(items)
        for done, fut in enumerate(dask_completed(futures, loop=client.loop), 1):
            out[index[fut.key]] = fut.result()
            if on_done is not None:
                on_done(done, len(items), out[index[fut.key]])
        return out
    finally:
        client.close()


@contextmanager
def progress_bar(total: int, description: str = "logs",
                 describe: Callable[[Any], str] | None = None) -> Iterator[OnDone]:
    """Yield an ``on_done`` callback that advances a rich progress bar on stderr."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn(), console=Console(stderr=True))
    with bar:
        task = bar.add_task(description, total=total)

        def on_done(done: int, total_: int, result: Any) -> None:
            text = description if describe is None else f"{description}: {describe(result)}"
            bar.update(task, completed=done, total=total_, description=text)

        yield on_done


__all__ = ["CONNECT_TIMEOUT_S", "OnDone", "ParallelError", "check_scheduler", "default_jobs",
           "progress_bar", "run_parallel"]
