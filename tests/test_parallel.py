"""The one executor interface (robofmu.cosim.parallel): results as they finish, a worker that
dies becomes that item's result and the others go on, an interrupt leaves no process behind."""
import multiprocessing
import os
import time

import pytest

from robofmu.cosim.parallel import map_ordered, map_unordered


def square_or_die(item, shared):
    if item == "die":
        os._exit(3)                     # as a native crash inside an FMU would end the worker
    time.sleep(0.05)
    return item * item + (shared or 0)


def test_results_come_back_for_every_item_with_the_shared_object():
    results = dict(map_unordered(square_or_die, range(7), workers=2, shared=100))
    assert results == {k: k * k + 100 for k in range(7)}


def test_a_dying_worker_is_that_items_result_and_the_others_finish():
    items = [1, 2, "die", 3, 4, 5, 6]
    results = dict(map_unordered(square_or_die, items, workers=2,
                                 crashed=lambda item, reason: f"crashed: {reason}"))
    assert results.pop("die") == "crashed: worker process died during the run"
    assert results == {k: k * k for k in (1, 2, 3, 4, 5, 6)}
    with pytest.raises(Exception, match="died"):       # without crashed(), the crash is an error
        list(map_unordered(square_or_die, ["die"], workers=1))


def sleep_long(item, shared):
    time.sleep(30)


def test_an_interrupt_leaves_no_worker_behind():
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 0.5)          # Ctrl-C half a second into two 30 s runs
    started = time.perf_counter()
    try:
        with pytest.raises(KeyboardInterrupt):
            list(map_unordered(sleep_long, range(2), workers=2))
    finally:
        signal.signal(signal.SIGALRM, previous)
    assert time.perf_counter() - started < 5
    assert multiprocessing.active_children() == []


def test_map_ordered_keeps_the_order():
    assert map_ordered(abs, [-3, 2, -1]) == [3, 2, 1]
    assert multiprocessing.active_children() == []
