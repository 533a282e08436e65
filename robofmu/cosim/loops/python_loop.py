"""The reference executor of a call plan: plain Python over the FMUs' C functions.

It calls the raw ctypes functions fmpy loaded (``FMU2Slave._functions``) with arrays prepared
once, reading and writing the same value bus the C loop uses, by the rules of
:mod:`robofmu.cosim.plan` (see also ``loop.c``, which this file mirrors line for line).
"""
from __future__ import annotations

import ctypes
import math
import time

import numpy as np

from ..plan import GETS, CallPlan, Clock, Kind, Skip
from . import FUNCTIONS, LoopFailure, LoopStopped

FMI2_DISCARD, FMI2_TERMINATED = 2, 3
BUFFERS = {Kind.GET_INTEGER: ctypes.c_int, Kind.SET_INTEGER: ctypes.c_int, Kind.GET_BOOLEAN: ctypes.c_int,
           Kind.SET_BOOLEAN: ctypes.c_int, Kind.GET_STRING: ctypes.c_char_p, Kind.SET_STRING: ctypes.c_char_p}


class PythonLoop:
    def __init__(self, plan: CallPlan, slaves, start: float, step: float, record_every: int,
                 profile: bool = False):
        self.plan = plan
        self.start, self.step_size, self.record_every = start, step, record_every
        self.profile = profile
        self._bus = (ctypes.c_double * max(1, plan.n_slots))()
        self.bus = np.frombuffer(self._bus, dtype=np.float64)
        self.sent = [math.nan] * plan.n_inputs
        self.generation = [0] * len(plan.instances)
        self.got = [-1] * max(1, plan.n_slots)
        self.seconds_in_fmu = [0.0] * len(plan.instances)
        self.seconds_in_master = 0.0
        self.texts: list[bytes] = [b""]            # the string table (loop.c's `strings`)
        self._ids: dict[bytes, int] = {b"": 0}
        self.stopped = [False] * len(plan.instances)
        self.stopping: int | None = None         # the first instance that asked to stop in this step
        self._phases = {phase: [self._prepare(a, slaves) for a in actions]
                        for phase, actions in plan.phases.items()}

    def _prepare(self, a, slaves) -> tuple:
        """(action, C function, component, vrs array, values array, orders array) for one action
        (a DO_STEP's "values" is fmi2GetBooleanStatus, or None)."""
        if a.kind == Kind.COPY:
            return a, None, None, None, None, None
        slave = slaves[a.instance]
        name = FUNCTIONS.get(a.kind)
        if name is None:
            return a, None, None, None, None, None     # unknown kind: refused when executed
        function = slave._functions[name]
        vrs = (ctypes.c_uint * max(1, len(a.vrs)))(*a.vrs)
        orders = (ctypes.c_int * max(1, len(a.vrs)))(*([a.order] * len(a.vrs))) if a.order else None
        if a.kind in (Kind.GET_REAL, Kind.GET_REAL_OUTPUT_DERIVATIVES):
            values = ctypes.cast(ctypes.byref(self._bus, a.slots[0] * 8), ctypes.POINTER(ctypes.c_double))
        elif a.kind == Kind.DO_STEP:
            values = slave._functions.get("fmi2GetBooleanStatus")
        else:
            values = (BUFFERS.get(a.kind, ctypes.c_double) * max(1, len(a.vrs)))()
        return a, function, slave.component, vrs, values, orders

    def _got(self, a) -> None:
        for s in a.slots:
            self.got[s] = self.generation[a.instance]

    def text(self, string_id: int) -> str:
        return self.texts[int(string_id)].decode("utf-8", "replace")

    def _string_id(self, text: bytes | None) -> int:
        text = text or b""
        if text not in self._ids:
            self._ids[text] = len(self.texts)
            self.texts.append(text)
        return self._ids[text]

    # ------------------------------------------------------------ the rules
    def _skipped(self, a) -> bool:
        if a.skip == Skip.UNCHANGED_INPUTS:
            return all(self.sent[i] == self.bus[s] for i, s in zip(a.inputs, a.slots))
        if a.skip == Skip.FRESH_OUTPUTS:
            return all(self.got[s] == self.generation[a.instance] for s in a.slots)
        return False

    def _act(self, prepared, t: float, h: float) -> None:
        a, function, component, vrs, values, orders = prepared
        bus = self.bus
        if a.kind == Kind.COPY:
            for s, target in zip(a.slots, a.targets):
                bus[target] = bus[s]
            return
        if self.stopping is not None and self.stopped[a.instance] and a.kind not in GETS:
            return                              # asked to stop: FMI 2.0 allows only gets now
        if a.skip != Skip.NEVER and self._skipped(a):
            return
        if function is None:
            raise LoopFailure(t, a.kind, a.instance, -1, unsupported=True)
        if self.profile:
            started = time.perf_counter()
            self.seconds_in_master += started - self._mark
        kind = a.kind
        if kind == Kind.GET_REAL:
            status = function(component, vrs, len(a.vrs), values)
            self._got(a)
        elif kind == Kind.SET_REAL:
            for j, (s, i) in enumerate(zip(a.slots, a.inputs)):
                values[j] = self.sent[i] = float(bus[s])
            status = function(component, vrs, len(a.vrs), values)
            self.generation[a.instance] += 1
        elif kind == Kind.DO_STEP:
            status = function(component, t, h, 1)
            if status == FMI2_DISCARD and values is not None:
                terminated = ctypes.c_int(0)
                if values(component, FMI2_TERMINATED, ctypes.byref(terminated)) <= 1 and terminated.value:
                    self.stopped[a.instance] = True
                    if self.stopping is None:
                        self.stopping = a.instance
                    status = 0
            self.generation[a.instance] += 1
        elif kind == Kind.SET_REAL_INPUT_DERIVATIVES:
            width = len(a.weights)
            scale = 1.0 if a.power == 0 else h if a.power == 1 else h * h
            for j, i in enumerate(a.inputs):
                total = 0.0
                for m, weight in enumerate(a.weights):
                    total += weight * float(bus[a.slots[j * width + m]])
                values[j] = total / scale
                # the FMU moves the input over the step: to the slot it ends at, or somewhere
                self.sent[i] = float(bus[a.ends[j]]) if a.ends and a.ends[j] >= 0 else math.nan
            status = function(component, vrs, len(a.vrs), orders, values)
            self.generation[a.instance] += 1
        elif kind == Kind.GET_REAL_OUTPUT_DERIVATIVES:
            status = function(component, vrs, len(a.vrs), orders, values)
        elif kind in GETS:                      # the other types: convert to the bus (plan.py)
            status = function(component, vrs, len(a.vrs), values)
            for j, s in enumerate(a.slots):
                if kind == Kind.GET_INTEGER:
                    bus[s] = float(values[j])
                elif kind == Kind.GET_BOOLEAN:
                    bus[s] = 1.0 if values[j] else 0.0
                elif status <= 1:               # the texts are valid only when the call succeeded
                    bus[s] = float(self._string_id(values[j]))
            self._got(a)
        else:                                   # ... and from it
            for j, (s, i) in enumerate(zip(a.slots, a.inputs)):
                value = self.sent[i] = float(bus[s])
                values[j] = int(value) if kind == Kind.SET_INTEGER else value != 0.0 if kind == Kind.SET_BOOLEAN \
                    else self.texts[int(value)]
            status = function(component, vrs, len(a.vrs), values)
            self.generation[a.instance] += 1
        if self.profile:
            self._mark = time.perf_counter()
            self.seconds_in_fmu[a.instance] += self._mark - started
        if status > 1:                          # fmi2Discard, fmi2Error, fmi2Fatal
            raise LoopFailure(t, a.kind, a.instance, status)

    def _window(self, k: int, every: int = 1) -> tuple[float, float]:
        """(t_k, the step size) of ``every`` base steps from base step k, by the plan's clock."""
        t = self.start + k * self.step_size
        h = every * self.step_size if every > 1 else self.step_size
        if self.plan.clock == Clock.NANOSECONDS:
            t_ns = float(round(t * 1e9))
            end_ns = t_ns + every * float(round(self.step_size * 1e9))
            t = t_ns / 1e9
            h = end_ns / 1e9 - t
        return t, h

    def _run(self, prepared: list, t: float, h: float, k: int = -1) -> None:
        """Every DO_STEP steps from t; any other action reports failures at t until the first
        DO_STEP of the list, and at t + h after it. At base step k >= 0 an action with a rate
        runs only when k mod every == at, and its DO_STEP spans its own step (plan.py)."""
        now = t
        for item in prepared:
            a = item[0]
            if a.every > 1 and k >= 0 and k % a.every != a.at:
                continue
            if a.kind == Kind.DO_STEP:
                if a.every > 1 and k >= 0:
                    self._act(item, *self._window(k - a.at, a.every))
                else:
                    self._act(item, t, h)
                now = t + h
            elif a.every > 1 and k >= 0 and a.kind == Kind.SET_REAL_INPUT_DERIVATIVES:
                self._act(item, now, self._window(k - a.at, a.every)[1])   # a stencil over its own step
            else:
                self._act(item, now, h)

    def _check(self, time_: float) -> None:
        finite = np.isfinite(self.bus)
        if not finite.all():
            raise LoopFailure(time_, None, slot=int(np.flatnonzero(~finite)[0]))

    # ------------------------------------------------------------ interface
    def reset_profile(self) -> None:
        self.seconds_in_fmu = [0.0] * len(self.plan.instances)
        self.seconds_in_master = 0.0

    def execute(self, phase: str, time_: float) -> None:
        self._mark = time.perf_counter()
        self._run(self._phases[phase], time_, self.step_size)
        if self.profile:
            self.seconds_in_master += time.perf_counter() - self._mark

    def run_steps(self, k_begin: int, k_end: int, data: np.ndarray, rows: int) -> int:
        step, record = self._phases["step"], self._phases["record"]
        slots = list(self.plan.record_slots)
        self._mark = time.perf_counter()
        try:
            for k in range(k_begin, k_end):
                t, h = self._window(k)
                self._run(step, t, h, k)
                self._check(t + h)
                if (k + 1) % self.record_every == 0 or self.stopping is not None:
                    self._run(record, t + h, h, k)
                    self._check(t + h)
                    data[rows] = self.bus[slots]
                    rows += 1
                if self.stopping is not None:
                    raise LoopStopped(t + h, self.stopping, rows)
        finally:
            self.rows = rows
            if self.profile:
                self.seconds_in_master += time.perf_counter() - self._mark
        return rows
