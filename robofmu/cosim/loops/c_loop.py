"""The fast executor of a call plan: ``loop.c`` driven through ctypes.

:class:`CLoop` turns a :class:`~robofmu.cosim.plan.CallPlan` into the C structs of loop.c
(their ctypes mirrors are below; ``robofmu_layout`` in loop.c reports the C sizes and
offsets, and tests/test_loops.py checks them against these mirrors) and runs a chunk of steps
per call, entirely in C.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from ..plan import CallPlan, Kind, Skip
from . import FUNCTIONS, STRING_KINDS, LoopFailure, LoopStopped

RUN_OK, RUN_FMI_FAILED, RUN_DIVERGED, RUN_UNSUPPORTED, RUN_STOPPED, RUN_NO_MEMORY = 0, 1, 2, 3, 4, 5
TRACK_SENT, TRACK_GOT = 1, 2
SOURCE = Path(__file__).with_name("loop.c")


class ActionStruct(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int), ("instance", ctypes.c_int), ("function", ctypes.c_void_p),
                ("component", ctypes.c_void_p), ("vrs", ctypes.POINTER(ctypes.c_uint)), ("n", ctypes.c_size_t),
                ("values", ctypes.POINTER(ctypes.c_double)), ("slots", ctypes.POINTER(ctypes.c_int)),
                ("targets", ctypes.POINTER(ctypes.c_int)), ("skip", ctypes.c_int),
                ("inputs", ctypes.POINTER(ctypes.c_int)), ("orders", ctypes.POINTER(ctypes.c_int)),
                ("weights", ctypes.POINTER(ctypes.c_double)), ("width", ctypes.c_int), ("power", ctypes.c_int),
                ("buffer", ctypes.c_void_p), ("status_function", ctypes.c_void_p),
                ("every", ctypes.c_int), ("at", ctypes.c_int),
                ("ends", ctypes.POINTER(ctypes.c_int)), ("n_ends", ctypes.c_int)]


class ActionsStruct(ctypes.Structure):
    _fields_ = [("actions", ctypes.POINTER(ActionStruct)), ("n", ctypes.c_int)]


class LoopStruct(ctypes.Structure):
    _fields_ = [("step", ActionsStruct), ("record", ActionsStruct),
                ("bus", ctypes.POINTER(ctypes.c_double)), ("n_bus", ctypes.c_int),
                ("record_slots", ctypes.POINTER(ctypes.c_int)), ("n_record", ctypes.c_int),
                ("data", ctypes.POINTER(ctypes.c_double)), ("record_every", ctypes.c_int),
                ("start", ctypes.c_double), ("step_size", ctypes.c_double), ("clock", ctypes.c_int),
                ("n_instances", ctypes.c_int), ("seconds", ctypes.POINTER(ctypes.c_double)),
                ("master_seconds", ctypes.POINTER(ctypes.c_double)), ("mark", ctypes.c_double),
                ("generation", ctypes.POINTER(ctypes.c_long)), ("got", ctypes.POINTER(ctypes.c_long)),
                ("sent", ctypes.POINTER(ctypes.c_double)), ("track", ctypes.c_int),
                ("strings", ctypes.c_void_p), ("stopped", ctypes.POINTER(ctypes.c_int)), ("stopping", ctypes.c_int),
                ("failed_instance", ctypes.c_int), ("failed_kind", ctypes.c_int),
                ("failed_status", ctypes.c_int), ("failed_slot", ctypes.c_int), ("failed_time", ctypes.c_double)]


def expected_layout() -> list[int]:
    """The layout numbers robofmu_layout must report, from the ctypes mirrors."""
    def offsets(struct, names):
        return [getattr(struct, name).offset for name in names]

    return ([ctypes.sizeof(ActionStruct)] + offsets(ActionStruct, [f for f, _ in ActionStruct._fields_])
            + [ctypes.sizeof(ActionsStruct)] + offsets(ActionsStruct, [f for f, _ in ActionsStruct._fields_])
            + [ctypes.sizeof(LoopStruct)] + offsets(LoopStruct, [f for f, _ in LoopStruct._fields_]))


_library = None


def library():
    """loop.c, compiled once per source version into the user cache (robofmu.build.native).

    Loaded as a PyDLL: the GIL stays held while the loop runs, so pythonfmu's
    PyGILState_Ensure in every FMI call finds it already taken (cheap) instead of
    re-acquiring it from scratch.
    """
    global _library
    if _library is None:
        from ...build.native import cached_library

        lib = ctypes.PyDLL(str(cached_library(SOURCE, "the master's loop")))
        lib.robofmu_run_steps.argtypes = [ctypes.POINTER(LoopStruct), ctypes.c_long, ctypes.c_long,
                                          ctypes.POINTER(ctypes.c_long)]
        lib.robofmu_execute.argtypes = [ctypes.POINTER(LoopStruct), ctypes.POINTER(ActionsStruct), ctypes.c_double]
        lib.robofmu_layout.argtypes = [ctypes.POINTER(ctypes.c_long), ctypes.c_int]
        lib.robofmu_strings_new.restype = ctypes.c_void_p
        lib.robofmu_strings_free.argtypes = [ctypes.c_void_p]
        lib.robofmu_strings_text.argtypes = [ctypes.c_void_p, ctypes.c_long]
        lib.robofmu_strings_text.restype = ctypes.c_char_p
        _library = lib
    return _library


def c_layout() -> list[int]:
    """What loop.c reports about its structs (sizeof, offsetof), in expected_layout's order."""
    out = (ctypes.c_long * 128)()
    n = library().robofmu_layout(out, 128)
    return list(out[:n])


def _tracking(plan: CallPlan) -> int:
    """TRACK_SENT | TRACK_GOT: the memories some skip rule of the plan reads."""
    skips = {a.skip for actions in plan.phases.values() for a in actions}
    return (TRACK_SENT if Skip.UNCHANGED_INPUTS in skips else 0) | (TRACK_GOT if Skip.FRESH_OUTPUTS in skips else 0)


class CLoop:
    def __init__(self, plan: CallPlan, slaves, start: float, step: float, record_every: int,
                 profile: bool = False):
        self.plan = plan
        keep = self._keep = []           # every array a struct points into stays alive here

        def array(ctype, values):
            values = list(values)
            result = (ctype * max(1, len(values)))(*values)
            keep.append(result)
            return result

        self._bus = array(ctypes.c_double, [0.0] * plan.n_slots)
        self.bus = np.frombuffer(self._bus, dtype=np.float64)[:max(1, plan.n_slots)]
        buffers = {Kind.GET_INTEGER: ctypes.c_int, Kind.SET_INTEGER: ctypes.c_int, Kind.GET_BOOLEAN: ctypes.c_int,
                   Kind.SET_BOOLEAN: ctypes.c_int, Kind.GET_STRING: ctypes.c_char_p, Kind.SET_STRING: ctypes.c_char_p}

        def action(a) -> ActionStruct:
            struct = ActionStruct(kind=int(a.kind), instance=a.instance, skip=int(a.skip),
                                  n=len(a.slots) if a.kind == Kind.COPY else len(a.vrs),
                                  width=len(a.weights), power=a.power, every=a.every, at=a.at,
                                  n_ends=len(a.ends))
            if a.kind in FUNCTIONS:
                slave = slaves[a.instance]
                struct.function = ctypes.cast(slave._functions[FUNCTIONS[a.kind]], ctypes.c_void_p)
                struct.component = slave.component
                status = slave._functions.get("fmi2GetBooleanStatus")
                if a.kind == Kind.DO_STEP and status is not None:
                    struct.status_function = ctypes.cast(status, ctypes.c_void_p)
            if a.kind in buffers:
                struct.buffer = ctypes.cast(array(buffers[a.kind], [None if a.kind in STRING_KINDS else 0] * len(a.vrs)),
                                            ctypes.c_void_p)
            struct.vrs = array(ctypes.c_uint, a.vrs)
            struct.slots = array(ctypes.c_int, a.slots)
            struct.targets = array(ctypes.c_int, a.targets)
            struct.inputs = array(ctypes.c_int, a.inputs)
            struct.orders = array(ctypes.c_int, [a.order] * len(a.vrs))
            struct.weights = array(ctypes.c_double, a.weights)
            struct.ends = array(ctypes.c_int, a.ends)
            if a.kind in (Kind.GET_REAL, Kind.GET_REAL_OUTPUT_DERIVATIVES):
                struct.values = ctypes.cast(ctypes.byref(self._bus, a.slots[0] * 8), ctypes.POINTER(ctypes.c_double))
            else:
                struct.values = array(ctypes.c_double, [0.0] * len(a.vrs))
            return struct

        self._phases = {}
        for phase, actions in plan.phases.items():
            structs = (ActionStruct * max(1, len(actions)))(*[action(a) for a in actions])
            keep.append(structs)
            self._phases[phase] = ActionsStruct(structs, len(actions))
        uses_strings = any(a.kind in STRING_KINDS for actions in plan.phases.values() for a in actions)
        self._strings = library().robofmu_strings_new() if uses_strings else None
        if uses_strings and not self._strings:
            raise MemoryError("the string table of the C loop")
        self._seconds = array(ctypes.c_double, [0.0] * len(plan.instances))
        self._master_seconds = ctypes.c_double(0.0)
        self.loop = LoopStruct(
            step=self._phases["step"], record=self._phases["record"],
            bus=self._bus, n_bus=plan.n_slots,
            record_slots=array(ctypes.c_int, plan.record_slots), n_record=len(plan.record_slots),
            record_every=record_every, start=start, step_size=step, clock=int(plan.clock),
            n_instances=len(plan.instances),
            seconds=self._seconds if profile else None,
            master_seconds=ctypes.pointer(self._master_seconds) if profile else None,
            generation=array(ctypes.c_long, [0] * len(plan.instances)),
            got=array(ctypes.c_long, [-1] * plan.n_slots),
            sent=array(ctypes.c_double, [float("nan")] * plan.n_inputs),
            track=_tracking(plan), strings=self._strings,
            stopped=array(ctypes.c_int, [0] * len(plan.instances)), stopping=0)
        self.rows = 0

    def text(self, string_id: int) -> str:
        text = library().robofmu_strings_text(self._strings, int(string_id)) if self._strings else b""
        return (text or b"").decode("utf-8", "replace")

    def __del__(self):
        if getattr(self, "_strings", None):
            library().robofmu_strings_free(self._strings)
            self._strings = None

    @property
    def seconds_in_fmu(self) -> list[float]:
        return list(self._seconds)[:len(self.plan.instances)]

    @property
    def seconds_in_master(self) -> float:
        return self._master_seconds.value

    def reset_profile(self) -> None:
        for i in range(len(self.plan.instances)):
            self._seconds[i] = 0.0
        self._master_seconds.value = 0.0

    def _failure(self) -> LoopFailure:
        loop = self.loop
        if loop.failed_kind == -1:
            return LoopFailure(loop.failed_time, None, slot=loop.failed_slot)
        unsupported = loop.failed_status == -1
        if loop.failed_status == -2:
            raise MemoryError("the string table of the C loop")
        return LoopFailure(loop.failed_time, Kind(loop.failed_kind) if loop.failed_kind in Kind._value2member_map_
                           else loop.failed_kind, loop.failed_instance, loop.failed_status, unsupported=unsupported)

    def execute(self, phase: str, time: float) -> None:
        if library().robofmu_execute(ctypes.byref(self.loop), ctypes.byref(self._phases[phase]),
                                     ctypes.c_double(time)) != RUN_OK:
            raise self._failure()

    def run_steps(self, k_begin: int, k_end: int, data: np.ndarray, rows: int) -> int:
        self.loop.data = data.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        counted = ctypes.c_long(rows)
        result = library().robofmu_run_steps(ctypes.byref(self.loop), k_begin, k_end, ctypes.byref(counted))
        self.rows = counted.value
        if result == RUN_STOPPED:
            raise LoopStopped(self.loop.failed_time, self.loop.failed_instance, self.rows)
        if result != RUN_OK:
            raise self._failure()
        return counted.value
