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
again is the culprit), the others in a fresh pool.

No worker outlives the parent: workers ignore Ctrl-C (the parent decides); on an interrupt the
parent sends them SIGTERM, and a worker whose parent dies (also by SIGKILL) gets SIGUSR1 from
the kernel (:func:`robofmu.cosim.lifetime.die_with_parent`). Then an idle worker exits at once; a
busy one ends its run as an interrupt (its FMU instances freed, its temporary files removed,
nothing written) and exits, at the latest 10 s later; a worker whose parent died removes the
parent's scratch folders too.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable, Iterator

from ..errors import RobofmuError
from . import lifetime


def _context():
    return multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")


_SHARED: list = [None]      # in a local worker: the object shared by every call
_WORKER = {"busy": False, "orphaned": False, "signalled": False}
HARD_STOP_SECONDS = 10
PARENT_DIED = signal.SIGUSR1  # what the kernel sends a worker whose parent died (only it does)


def _worker_init(shared, parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for signum in (signal.SIGTERM, signal.SIGHUP, PARENT_DIED):
        signal.signal(signum, _worker_signal)
    lifetime.die_with_parent(parent, PARENT_DIED)
    sys.unraisablehook = _worker_unraisable
    _SHARED[0] = shared


def _worker_unraisable(unraisable) -> None:
    """An interrupt raised where Python cannot propagate it (a weakref callback, a ``__del__``,
    e.g. inside an import) would be printed and lost, and the worker would run on until the hard
    stop: it leaves now instead, as it does between runs (lifetime.raise_again does the parent's)."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt):
        _leave(getattr(unraisable.exc_value, "signum", signal.SIGTERM))
    sys.__unraisablehook__(unraisable)


def _worker_signal(signum, frame) -> None:
    if signum == PARENT_DIED:
        _WORKER["orphaned"] = True
        signum = signal.SIGTERM
    if _WORKER["signalled"]:
        return                              # one is enough: the worker is on its way out
    _WORKER["signalled"] = True
    signal.signal(signal.SIGALRM, signal.SIG_DFL)
    signal.alarm(HARD_STOP_SECONDS)         # if the run does not come back in time (a hung FMU)
    if not _WORKER["busy"]:
        _leave(signum)
    lifetime.handle(signum, frame)          # noted inside FMU calls, raised between steps


def _leave(signum: int) -> None:
    lifetime.remove_scratch(inherited=_WORKER["orphaned"])   # the parent cannot, when it died
    os._exit(128 + signum)


def _marked(function, markers: str, index: int, item):
    """function(item, shared) with a marker file while it runs (what a broken pool was running)."""
    marker = Path(markers) / str(index)
    marker.touch()
    _WORKER["busy"] = True
    try:
        return function(item, _SHARED[0])
    except KeyboardInterrupt as interrupt:  # SIGTERM: the run has cleaned up after itself
        marker.unlink(missing_ok=True)
        _leave(getattr(interrupt, "signum", signal.SIGTERM))
    finally:
        _WORKER["busy"] = False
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
    with lifetime.scratch_dir("running") as markers:
        while pending or suspects:
            alone = bool(suspects)
            batch = [suspects.pop(0)] if alone else pending
            if not alone:
                pending = []
            pool = ProcessPoolExecutor(max_workers=1 if alone else min(workers, len(batch)), mp_context=_context(),
                                       initializer=_worker_init, initargs=(shared, os.getpid()))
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
            marked = [p for p in Path(markers).iterdir() if p.name.isdigit()]
            running = {int(p.name) for p in marked}
            for p in marked:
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


def check_scheduler(scheduler) -> None:
    """A Dask scheduler address (``tcp://host:port``) or ``distributed.Client``: checked
    before anything runs (one RobofmuError line: no Dask installed, not an address)."""
    try:
        from distributed import Client
        from distributed.comm.addressing import parse_address, parse_host_port
    except ImportError:
        raise RobofmuError("--scheduler needs Dask's distributed scheduler: pip install 'robofmu[dask]'") from None
    if isinstance(scheduler, Client):
        return
    try:
        scheme, location = parse_address(str(scheduler), strict=False)
        if scheme in ("tcp", "tls", "ws", "wss"):
            parse_host_port(location)
    except ValueError as error:
        raise RobofmuError(f"--scheduler {scheduler}: not a scheduler address ({error}); expected e.g. "
                           "tcp://host:8786") from None


def _dask(function, items, scheduler, crashed, shared):
    check_scheduler(scheduler)
    from distributed import Client

    own = not isinstance(scheduler, Client)
    try:
        client = Client(scheduler) if own else scheduler
    except (OSError, ValueError, TimeoutError) as error:
        raise RobofmuError(f"--scheduler {scheduler}: cannot connect ({' '.join(str(error).split())})") from None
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


def map_ordered(function: Callable, items, workers: int | None = None, done: Callable | None = None) -> list:
    """``[function(item) for item in items]`` on a local process pool (a worker that dies raises);
    ``done(item)`` as each finishes."""
    items = list(items)
    results = {}
    for (_, k, _), result in map_unordered(_indexed, [(function, k, item) for k, item in enumerate(items)], workers):
        results[k] = result
        if done is not None:
            done(items[k])
    return [results[k] for k in range(len(items))]


def _indexed(task, shared):
    function, _, item = task
    return function(item)
