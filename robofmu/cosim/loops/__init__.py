"""Executors of a :class:`~robofmu.cosim.plan.CallPlan` over instantiated FMUs.

* :mod:`.python_loop`: the reference, plain Python over fmpy's ctypes function pointers;
  always available.
* :mod:`.c_loop` with ``loop.c``: the fast path, the same plan executed in C (compiled at
  first use into the user cache).

Both implement the same interface (:class:`Loop`) and give bit-identical results: the FMUs
receive the same calls with the same values in the same order, and the times passed to
fmi2DoStep are computed with the same floating-point operations.
"""
from __future__ import annotations

import sys
from typing import Protocol

import numpy as np

from ..plan import CallPlan, Kind

LOOPS = ("c", "python")


class LoopFailure(Exception):
    """An FMI call that failed (``kind``, ``instance``, ``status``) or a bus that diverged
    (``kind`` None, ``slot``), at ``time``."""

    def __init__(self, time: float, kind: Kind | None = None, instance: int = -1, status: int = 0,
                 slot: int = -1, unsupported: bool = False):
        super().__init__(f"loop failure at t = {time}")
        self.time, self.kind, self.instance, self.status, self.slot = time, kind, instance, status, slot
        self.unsupported = unsupported


class LoopStopped(Exception):
    """An FMU asked to stop (fmi2Discard and fmi2Terminated) in the step that ended at ``time``;
    that point was recorded (``rows`` rows in all). ``instance``: the first FMU that asked."""

    def __init__(self, time: float, instance: int, rows: int):
        super().__init__(f"instance {instance} asked to stop at t = {time}")
        self.time, self.instance, self.rows = time, instance, rows


# The FMI function of each action kind that calls one (a DO_STEP also asks fmi2GetBooleanStatus
# after an fmi2Discard, plan.py).
FUNCTIONS = {Kind.GET_REAL: "fmi2GetReal", Kind.SET_REAL: "fmi2SetReal", Kind.DO_STEP: "fmi2DoStep",
             Kind.GET_INTEGER: "fmi2GetInteger", Kind.SET_INTEGER: "fmi2SetInteger",
             Kind.GET_BOOLEAN: "fmi2GetBoolean", Kind.SET_BOOLEAN: "fmi2SetBoolean",
             Kind.GET_STRING: "fmi2GetString", Kind.SET_STRING: "fmi2SetString",
             Kind.SET_REAL_INPUT_DERIVATIVES: "fmi2SetRealInputDerivatives",
             Kind.GET_REAL_OUTPUT_DERIVATIVES: "fmi2GetRealOutputDerivatives"}
STRING_KINDS = frozenset((Kind.GET_STRING, Kind.SET_STRING))


class Loop(Protocol):
    """What both executors offer. ``bus`` is the value bus (float64, one slot per plan slot; a
    String slot holds the id of its text, :meth:`text`); ``seconds_in_fmu`` (per instance) and
    ``seconds_in_master`` are filled when profiling."""

    bus: np.ndarray
    seconds_in_fmu: list[float]
    seconds_in_master: float

    def execute(self, phase: str, time: float) -> None: ...          # raises LoopFailure

    def reset_profile(self) -> None: ...                              # the steps' profile only

    def run_steps(self, k_begin: int, k_end: int, data: np.ndarray, rows: int) -> int: ...  # LoopStopped too

    def text(self, string_id: int) -> str: ...                       # a String value's text


def make_loop(name: str | None, plan: CallPlan, slaves, start: float, step: float, record_every: int,
              profile: bool = False, note=None) -> tuple[str, Loop]:
    """The loop ``name`` ("c", "python"; None: C if it can be compiled, else Python with one
    ``note``, default to stderr) over ``slaves`` (fmpy FMU2Slave, instantiated); returns
    (the name of the loop used, the loop)."""
    if name not in (None, *LOOPS):
        raise ValueError(f"loop {name!r}: expected one of {', '.join(LOOPS)}")
    if name in (None, "c"):
        from ...build.native import NativeBuildError
        from .c_loop import CLoop, library

        try:
            library()
        except NativeBuildError as error:
            if name == "c":
                raise
            (note or (lambda text: print(text, file=sys.stderr)))(
                f"robofmu: note: {error}; running the plan with the Python loop instead (slower)")
        else:
            return "c", CLoop(plan, slaves, start, step, record_every, profile)
    from .python_loop import PythonLoop

    return "python", PythonLoop(plan, slaves, start, step, record_every, profile)
