"""One way to run many things in parallel: the standard ``concurrent.futures`` executor.

:func:`map_unordered` runs ``function(item)`` for many items and yields ``(item, result)`` as
they finish, on

* a local ``ProcessPoolExecutor`` (fork where the platform has it: no re-import of the caller's
  ``__main__``, instant start), or
* a Dask cluster, through ``distributed.Client.get_executor()`` (the same interface), when a
  ``scheduler`` (an address or a ``distributed.Client``) is given.

A worker process that dies (a native crash inside an FMU, or a worker lost by Dask) does not end
the run of the others: ``crashed(item, reason)`` becomes that item's result. Locally a dead worker
breaks the whole pool (``BrokenProcessPool`` for every unfinished future), so every item marks
itself while it runs (a file in a folder of the parent's); after a break the marked items, the
ones that were running, are run again one at a time in a pool of their own (the one that crashes
again is the culprit), the others in a fresh pool. Workers ignore Ctrl-C (the parent decides);
on an interrupt the parent terminates them, so no process stays behind.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import tempfile
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable, Iterator


def _context():
    return multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")


_SHARED: list = [None]      # in a local worker: the object shared by every call


def _worker_init(shared) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _SHARED[0] = shared


def _marked(function, markers: str, index: int, item):
    """function(item, shared) with a marker file while it runs (what a broken pool was running)."""
    marker = Path(markers) / str(index)
    marker.touch()
    try:
        return function(item, _SHARED[0])
    finally:
        marker.unlink(missing_ok=True)


def _terminate(pool: ProcessPoolExecutor) -> None:
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.terminate()
    pool.shutdown(wait=True, cancel_futures=True)


def map_unordered(function: Callable, items, workers: int | None = None, scheduler=None,
                  crashed: Callable | None = None, shared=None) -> Iterator[tuple[object, object]]:
    """Yield ``(item, function(item, shared))`` as runs finish (see the module docstring).

    ``function`` and the items must be picklable (a module-level function). ``shared`` reaches
    every call once per worker, not once per item (inherited by a local worker; scattered to
    every Dask worker). ``crashed(item, reason)`` gives the result of an item whose worker died
    (default: re-raise).
    """
    items = list(items)
    if not items:
        return
    if scheduler is not None:
        yield from _dask(function, items, scheduler, crashed, shared)
        return
    yield from _local(function, items, max(1, min(workers or os.cpu_count() or 1, len(items))), crashed, shared)


def _local(function, items, workers, crashed, shared):
    pending, suspects = list(range(len(items))), []
    with tempfile.TemporaryDirectory(prefix="robofmu_running_") as markers:
        while pending or suspects:
            alone = bool(suspects)
            batch = [suspects.pop(0)] if alone else pending
            if not alone:
                pending = []
            pool = ProcessPoolExecutor(max_workers=1 if alone else min(workers, len(batch)), mp_context=_context(),
                                       initializer=_worker_init, initargs=(shared,))
            broken = []
            try:
                futures = {pool.submit(_marked, function, markers, i, items[i]): i for i in batch}
                for future in as_completed(futures):
                    i = futures[future]
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        broken.append(i)
                        continue
                    yield items[i], result
            except BaseException:
                _terminate(pool)
                raise
            pool.shutdown(wait=True)
            if not broken:
                continue
            running = {int(p.name) for p in Path(markers).iterdir()}
            for p in Path(markers).iterdir():
                p.unlink()
            if alone:
                [i] = broken
                if crashed is None:
                    raise BrokenProcessPool(f"the worker process died running item {i}")
                yield items[i], crashed(items[i], "worker process died during the run")
                continue
            # the ones that were running are suspects (each alone); the rest simply run again
            suspected = [i for i in broken if i in running] or broken
            suspects += suspected
            pending += [i for i in broken if i not in suspected]


def _dask(function, items, scheduler, crashed, shared):
    try:
        from distributed import Client
    except ImportError:
        from ..errors import RobofmuError

        raise RobofmuError("--scheduler needs Dask's distributed scheduler: pip install 'robofmu[dask]'") from None
    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    executor = client.get_executor(pure=False)
    futures = {}
    try:
        [scattered] = client.scatter([shared], broadcast=True, hash=False) if shared is not None else [None]
        futures = {executor.submit(function, item, scattered): k for k, item in enumerate(items)}
        for future in as_completed(futures):
            item = items[futures[future]]
            try:
                result = future.result()
            except Exception as error:   # KilledWorker, a lost connection, ...
                if crashed is None:
                    raise
                result = crashed(item, f"Dask: {type(error).__name__}: {error}")
            yield item, result
    finally:
        for future in futures:
            future.cancel()
        if own:
            client.close()


def map_ordered(function: Callable, items, workers: int | None = None) -> list:
    """``[function(item) for item in items]`` on a local process pool (a worker that dies raises)."""
    items = list(items)
    results = {}
    for (_, k, _), result in map_unordered(_indexed, [(function, k, item) for k, item in enumerate(items)], workers):
        results[k] = result
    return [results[k] for k in range(len(items))]


def _indexed(task, shared):
    function, _, item = task
    return function(item)
