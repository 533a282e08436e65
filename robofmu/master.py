"""The co-simulation master: couples FMI 2.0 Co-Simulation FMUs with a fixed communication step.

Algorithm (all instances, every communication point t_k = start + k H):

* **Feedthrough resolution.** Outputs that depend directly on inputs (from
  each FMU's ``ModelStructure/Outputs`` dependencies) are evaluated in
  topological order of the graph "output -> connected input -> dependent
  output", so an algebraic chain such as plant.q -> observer.dq_hat ->
  controller.tau is consistent at t_k and adds no artificial delay. A cycle
  in that graph is a real algebraic loop and an error naming its variables.
  The same resolution runs in initialisation mode and at every t_k.
* **jacobi**: every FMU steps [t_k, t_k + H] with the inputs resolved at t_k
  (zero-order hold of the outputs at t_k).
* **gauss-seidel**: FMUs step one after another (the scenario's ``order`` or
  one derived from the connection graph: sources first, then FMUs whose
  outputs do not feed through, then topological); before its step an FMU's
  inputs are set from the latest outputs, i.e. from t_k + H for the FMUs that
  already stepped, and its outputs are read right after its step.

After the steps the feedthrough resolution runs at t_k + H, then the chosen
variables are recorded (every m-th point). Instances are terminated and freed
also when a run fails.
"""
from __future__ import annotations

import ctypes
import heapq
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from fmpy import extract
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

from .errors import RobofmuError
from .scenario import Scenario

STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
RUN_OK = 0


# ctypes mirrors of the structs in robofmu/loop.c (keep in sync).
class ActionStruct(ctypes.Structure):
    _fields_ = [("kind", ctypes.c_int), ("instance", ctypes.c_int), ("function", ctypes.c_void_p),
                ("component", ctypes.c_void_p), ("vrs", ctypes.POINTER(ctypes.c_uint)), ("n", ctypes.c_size_t),
                ("values", ctypes.POINTER(ctypes.c_double)), ("slots", ctypes.POINTER(ctypes.c_int)),
                ("skippable", ctypes.c_int), ("previous", ctypes.POINTER(ctypes.c_double)),
                ("previous_index", ctypes.POINTER(ctypes.c_int))]


class GaussSeidelStruct(ctypes.Structure):
    _fields_ = [("instance", ctypes.c_int), ("do_step", ctypes.c_void_p), ("component", ctypes.c_void_p),
                ("inputs", ctypes.POINTER(ActionStruct)), ("n_inputs", ctypes.c_int),
                ("outputs", ctypes.POINTER(ActionStruct)), ("n_outputs", ctypes.c_int)]


class LoopStruct(ctypes.Structure):
    _fields_ = [("gauss_seidel", ctypes.c_int), ("n_instances", ctypes.c_int),
                ("full", ctypes.POINTER(ActionStruct)), ("n_full", ctypes.c_int),
                ("feedthrough", ctypes.POINTER(ActionStruct)), ("n_feedthrough", ctypes.c_int),
                ("order", ctypes.POINTER(GaussSeidelStruct)), ("n_order", ctypes.c_int),
                ("do_step", ctypes.POINTER(ctypes.c_void_p)), ("component", ctypes.POINTER(ctypes.c_void_p)),
                ("bus", ctypes.POINTER(ctypes.c_double)), ("n_bus", ctypes.c_int),
                ("record_slots", ctypes.POINTER(ctypes.c_int)), ("n_record", ctypes.c_int),
                ("data", ctypes.POINTER(ctypes.c_double)), ("record_every", ctypes.c_int),
                ("start", ctypes.c_double), ("step", ctypes.c_double),
                ("seconds", ctypes.POINTER(ctypes.c_double)), ("touched", ctypes.POINTER(ctypes.c_int)),
                ("failed_instance", ctypes.c_int), ("failed_kind", ctypes.c_int),
                ("failed_status", ctypes.c_int), ("failed_slot", ctypes.c_int), ("failed_time", ctypes.c_double)]


_library = None


def _native():
    """robofmu/loop.c, compiled once per source version (see robofmu.native).

    Loaded as a PyDLL: the GIL stays held while the loop runs, so pythonfmu's
    PyGILState_Ensure in every FMI call finds it already taken (cheap) instead
    of re-acquiring it from scratch.
    """
    global _library
    if _library is None:
        from .build.native import cached_library

        library = ctypes.PyDLL(str(cached_library(Path(__file__).with_name("loop.c"), "the master's loop")))
        library.run_steps.argtypes = [ctypes.POINTER(LoopStruct), ctypes.c_long, ctypes.c_long,
                                      ctypes.POINTER(ctypes.c_long)]
        library.resolve.argtypes = [ctypes.POINTER(LoopStruct), ctypes.c_double]
        _library = library
    return _library


class RunFailed(RobofmuError):
    """A run that diverged or whose FMU failed; ``partial`` holds what was recorded until then."""

    def __init__(self, message: str, time: float, partial: pd.DataFrame | None = None):
        super().__init__(message)
        self.time = time
        self.partial = partial


@dataclass
class _Action:
    """One batched exchange of a schedule: get outputs into slots, or set inputs from slots.

    A get action's slots are contiguous, so the FMU writes straight into the
    master's value bus.
    """

    kind: str            # "get" or "set"
    instance: int
    vrs: list[int] = field(default_factory=list)
    slots: list[int] = field(default_factory=list)


class AlgebraicLoop(RobofmuError):
    pass


@dataclass
class Schedule:
    """The exchange plan of a scenario, computed once before a run.

    ``full``: every needed output got and every connected input set, in
    topological order of the feedthrough graph. ``feedthrough``: only the part
    whose values change when inputs change (inputs some output depends on, and
    outputs that depend on inputs): what gauss-seidel must redo at t_k + H
    after every FMU has stepped and read its outputs.
    """

    full: list[_Action]
    feedthrough: list[_Action]
    slot_of: dict[tuple[str, str], int]       # (instance, output) -> slot in the value bus
    source_of: dict[tuple[str, str], tuple[str, str]]  # connected input -> its output


def feedthrough_schedule(scenario: Scenario) -> Schedule:
    """Topological get/set schedule of the connected and recorded variables.

    Nodes are the outputs the run needs (connected or recorded) and the
    connected inputs; edges go from an output to the inputs it feeds and from
    an input to the outputs of the same FMU that depend on it directly.
    """
    names = list(scenario.instances)
    index = {n: i for i, n in enumerate(names)}
    source_of = {(c.target, c.input): (c.source, c.output) for c in scenario.connections}
    outputs: list[tuple[str, str]] = []
    for c in scenario.connections:
        if (c.source, c.output) not in outputs:
            outputs.append((c.source, c.output))
    for inst, var in scenario.record:
        if scenario.instances[inst].fmu.variables[var].causality == "output" and (inst, var) not in outputs:
            outputs.append((inst, var))

    def depends_on(inst, var):
        return [i for i in scenario.instances[inst].fmu.output_dependencies.get(var, ())
                if (inst, i) in source_of]

    nodes = [("out", inst, var) for inst, var in outputs] + [("in", t, i) for t, i in source_of]
    successors: dict[tuple, list[tuple]] = {node: [] for node in nodes}
    indegree = {node: 0 for node in nodes}

    def edge(a, b):
        successors[a].append(b)
        indegree[b] += 1

    for (target, input_), (source, output) in source_of.items():
        edge(("out", source, output), ("in", target, input_))
    for inst, var in outputs:
        for input_ in depends_on(inst, var):
            edge(("in", inst, input_), ("out", inst, var))

    # Kahn's algorithm; ties go to the earliest instance, sets before gets, so that
    # exchanges with one FMU batch into few calls.
    def key(node):
        return (index[node[1]], 0 if node[0] == "in" else 1, node[2])

    ready = [(key(n), n) for n in nodes if indegree[n] == 0]
    heapq.heapify(ready)
    order = []
    while ready:
        _, node = heapq.heappop(ready)
        order.append(node)
        for succ in successors[node]:
            indegree[succ] -= 1
            if indegree[succ] == 0:
                heapq.heappush(ready, (key(succ), succ))
    if len(order) < len(nodes):
        raise AlgebraicLoop(f"{scenario.label}: algebraic loop through direct feedthrough: "
                            f"{_describe_cycle([n for n in nodes if indegree[n] > 0], successors)}")

    # Slots in the order the outputs are got, so each get action fills a contiguous run.
    slot_of = {(inst, var): k for k, (inst, var) in
               enumerate((inst, var) for kind, inst, var in order if kind == "out")}
    feeds_through = {(inst, i) for inst, var in outputs for i in depends_on(inst, var)}

    def actions_of(selected):
        actions: list[_Action] = []
        for kind, inst, var in selected:
            action_kind = "get" if kind == "out" else "set"
            vr = scenario.instances[inst].fmu.variables[var].value_reference
            slot = slot_of[(inst, var)] if kind == "out" else slot_of[source_of[(inst, var)]]
            last = actions[-1] if actions else None
            if (last is not None and last.kind == action_kind and last.instance == index[inst]
                    and (action_kind == "set" or last.slots[-1] + 1 == slot)):
                last.vrs.append(vr)
                last.slots.append(slot)
            else:
                actions.append(_Action(action_kind, index[inst], [vr], [slot]))
        return actions

    feedthrough_nodes = [n for n in order if (n[0] == "in" and (n[1], n[2]) in feeds_through)
                         or (n[0] == "out" and depends_on(n[1], n[2]))]
    return Schedule(actions_of(order), actions_of(feedthrough_nodes), slot_of, source_of)


def _describe_cycle(remaining: list[tuple], successors: dict) -> str:
    """Follow successors inside the unsorted remainder until a node repeats: that is a loop."""
    remaining_set = set(remaining)
    path, seen = [], {}
    node = remaining[0]
    while node not in seen:
        seen[node] = len(path)
        path.append(node)
        node = next(s for s in successors[node] if s in remaining_set)
    cycle = path[seen[node]:] + [node]
    return " -> ".join(f"{inst}.{var}" for _, inst, var in cycle)


def stepping_order(scenario: Scenario) -> list[str]:
    """Gauss-Seidel order: the scenario's, else derived from the connection graph.

    FMUs whose inputs are all satisfied go first (sources); when every remaining
    FMU waits on another (a feedback loop), the one with the fewest unsatisfied
    inputs goes next, preferring FMUs whose outputs do not feed through (their
    outputs at t+H do not depend on inputs), then declaration order.
    """
    if scenario.order:
        return list(scenario.order)
    names = list(scenario.instances)
    feeds = {n: set() for n in names}
    for c in scenario.connections:
        if c.source != c.target:
            feeds[c.target].add(c.source)
    done: list[str] = []
    while len(done) < len(names):
        candidates = [n for n in names if n not in done]

        def rank(n):
            waiting = len(feeds[n] - set(done))
            feedthrough = any(scenario.instances[n].fmu.output_dependencies.values())
            return (waiting, feedthrough, names.index(n))

        done.append(min(candidates, key=rank))
    return done


class _Log:
    """Collects the FMUs' log messages per instance (for error messages)."""

    def __init__(self):
        self.count = 0
        self.messages: dict[str, list[tuple[int, int, str]]] = {}

    def __call__(self, env, instance_name, status, category, message):
        name = instance_name.decode("utf-8", "replace") if instance_name else "?"
        text = message.decode("utf-8", "replace") if message else ""
        self.messages.setdefault(name, []).append((self.count, status, text))
        self.count += 1

    def warnings(self) -> list[str]:
        """Every warning the FMUs logged, as ``instance: message``."""
        return [f"{name}: {' '.join(text.removeprefix(name + ': ').split())}"
                for name, messages in self.messages.items() for _, status, text in messages if status == 1]

    def problem_since(self, name: str, mark: int) -> str:
        """The FMU's own warning/error messages logged since ``mark``, on one line.

        pythonfmu adds a generic "Fatal py exception encountered ..." line after
        the model's own message; it is left out when the model said more.
        """
        texts = [text for seq, status, text in self.messages.get(name, []) if seq >= mark and status >= 1]
        specific = [t for t in texts if not t.startswith("Fatal py exception encountered")]
        lines = [t.removeprefix(f"{name}: ") for t in (specific or texts)]
        return "; ".join(" ".join(t.split()) for t in lines)


class CoSimulation:
    """One run of a scenario. Use :func:`simulate` unless you need the pieces.

    The hot loop calls the FMUs' ``fmi2GetReal``/``fmi2SetReal``/``fmi2DoStep``
    through ctypes with arrays prepared once (value references, and views into
    one value bus that get actions write into directly), so a step allocates
    nothing and looks nothing up by name.
    """

    def __init__(self, scenario: Scenario, progress: bool = False, profile: bool = False):
        self.scenario = scenario
        self.progress = progress
        self.profile = profile
        self.seconds_in_fmu = [0.0] * len(scenario.instances)  # filled when profiling
        self.seconds_in_loop = 0.0
        self.names = list(scenario.instances)
        self.schedule = feedthrough_schedule(scenario)
        self.log = _Log()
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self.log)
        from fmpy import calloc, free

        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.slaves: list[FMU2Slave] = []
        self._instantiated: list[FMU2Slave] = []
        self._tmp = tempfile.mkdtemp(prefix="robofmu_run_")
        self.order = [self.names.index(n) for n in stepping_order(scenario)]

        # Gauss-Seidel: an FMU's connected inputs are set right before its step,
        # and its outputs got right after (the get actions of the full schedule
        # that belong to it; their slots are contiguous runs).
        self.gs_in: dict[int, list[_Action]] = {i: [] for i in range(len(self.names))}
        self.gs_out: dict[int, list[_Action]] = {i: [] for i in range(len(self.names))}
        for (target, input_), source in self.schedule.source_of.items():
            i = self.names.index(target)
            if not self.gs_in[i]:
                self.gs_in[i].append(_Action("set", i))
            self.gs_in[i][0].vrs.append(scenario.instances[target].fmu.variables[input_].value_reference)
            self.gs_in[i][0].slots.append(self.schedule.slot_of[source])
        # A get right after the step is needed only for outputs that the feedthrough pass
        # at t_k + H does not get again, or that an FMU stepping later reads first.
        refreshed = {slot for a in self.schedule.feedthrough if a.kind == "get" for slot in a.slots}
        position = {i: k for k, i in enumerate(self.order)}
        for action in self.schedule.full:
            if action.kind != "get":
                continue
            read_later = {slot for j in self.order if position[j] > position[action.instance]
                          for a in self.gs_in[j] for slot in a.slots}
            if any(slot not in refreshed or slot in read_later for slot in action.slots):
                self.gs_out[action.instance].append(action)

        self.columns = [f"{inst}.{var}" for inst, var in scenario.record]
        self.name_of_slot = {slot: f"{inst}.{var}" for (inst, var), slot in self.schedule.slot_of.items()}
        self.record_slots: list[int] = []
        # Recorded unconnected inputs and parameters are constant: read once after
        # initialisation into bus slots of their own, past the outputs.
        self.record_constants: list[tuple[int, int, int]] = []   # (instance, vr, slot)
        for inst, var in scenario.record:
            if (inst, var) in self.schedule.slot_of:
                self.record_slots.append(self.schedule.slot_of[(inst, var)])
            elif (inst, var) in self.schedule.source_of:
                self.record_slots.append(self.schedule.slot_of[self.schedule.source_of[(inst, var)]])
            else:
                slot = len(self.name_of_slot)
                self.name_of_slot[slot] = f"{inst}.{var}"
                vr = scenario.instances[inst].fmu.variables[var].value_reference
                self.record_constants.append((self.names.index(inst), vr, slot))
                self.record_slots.append(slot)
        self.bus = (ctypes.c_double * max(1, len(self.name_of_slot)))()
        self.bus_array = np.frombuffer(self.bus, dtype=np.float64)

    # ----------------------------------------------------------------- pieces
    def _call(self, i: int, what: str, time: float, function, *args):
        """Call an FMU function through fmpy (outside the hot loop); an FMI error becomes
        RunFailed naming the instance, time and reason."""
        mark = self.log.count
        try:
            return function(*args)
        except FMICallException as error:
            raise self._failure(i, what, error.status, time, mark) from None

    def _failure(self, i: int, what: str, status: int, time: float, mark: int) -> RunFailed:
        name = self.names[i]
        reason = self.log.problem_since(name, mark) or "no message from the FMU"
        label = STATUS[status] if 0 <= status < len(STATUS) else f"{status} (illegal)"
        return RunFailed(f"{name}: {what} failed with status {label} at t = {time:.6g} s: {reason}", time)

    def _prepare(self) -> None:
        """The C loop's plan (robofmu/loop.c), once the FMUs are instantiated.

        Every array the plan points into is kept alive on ``self._keep``.
        """
        keep = self._keep = []

        def array(ctype, values):
            values = list(values)
            result = (ctype * max(1, len(values)))(*values)
            keep.append(result)
            return result

        def action(a: _Action, previous=None) -> ActionStruct:
            slave = self.slaves[a.instance]
            n = len(a.vrs)
            function = slave._functions["fmi2GetReal" if a.kind == "get" else "fmi2SetReal"]
            struct = ActionStruct(kind=0 if a.kind == "get" else 1, instance=a.instance,
                                  function=ctypes.cast(function, ctypes.c_void_p), component=slave.component,
                                  vrs=array(ctypes.c_uint, a.vrs), n=n)
            if a.kind == "get":
                struct.values = ctypes.cast(ctypes.byref(self.bus, a.slots[0] * 8), ctypes.POINTER(ctypes.c_double))
            else:
                struct.values = array(ctypes.c_double, [0.0] * n)
                struct.slots = array(ctypes.c_int, a.slots)
            return struct

        def actions(items: list[ActionStruct]):
            result = (ActionStruct * max(1, len(items)))(*items)
            keep.append(result)
            return result, len(items)

        full, n_full = actions([action(a) for a in self.schedule.full])
        self._full = (full, n_full)
        gs_inputs = {i: actions([action(a) for a in self.gs_in[i]]) for i in self.order}
        gs_outputs = {i: actions([action(a) for a in self.gs_out[i]]) for i in self.order}
        order = [GaussSeidelStruct(instance=i,
                                   do_step=ctypes.cast(self.slaves[i]._functions["fmi2DoStep"], ctypes.c_void_p),
                                   component=self.slaves[i].component,
                                   inputs=gs_inputs[i][0], n_inputs=gs_inputs[i][1],
                                   outputs=gs_outputs[i][0], n_outputs=gs_outputs[i][1]) for i in self.order]

        # The gauss-seidel feedthrough pass at t_k + H often repeats what the steps just
        # did: a set whose values equal those the FMU's pre-step set sent, a get from an
        # FMU that nothing was sent to since its post-step get. The loop skips those, by
        # comparing values, so what every FMU sees is unchanged.
        feedthrough = []
        for a in self.schedule.feedthrough:
            struct = action(a)
            if a.kind == "set":
                before = self.gs_in[a.instance][0]
                position = {vr: j for j, vr in enumerate(before.vrs)}
                struct.skippable = 1
                struct.previous = gs_inputs[a.instance][0][0].values
                struct.previous_index = array(ctypes.c_int, [position[vr] for vr in a.vrs])
            else:
                struct.skippable = int(any(g is a for g in self.gs_out[a.instance]))
            feedthrough.append(struct)
        feedthrough, n_feedthrough = actions(feedthrough)

        self.seconds = (ctypes.c_double * len(self.slaves))()
        self.loop = LoopStruct(
            gauss_seidel=int(self.scenario.ordering == "gauss-seidel"), n_instances=len(self.slaves),
            full=full, n_full=n_full, feedthrough=feedthrough, n_feedthrough=n_feedthrough,
            order=array(GaussSeidelStruct, order), n_order=len(order),
            do_step=array(ctypes.c_void_p, [ctypes.cast(s._functions["fmi2DoStep"], ctypes.c_void_p).value
                                            for s in self.slaves]),
            component=array(ctypes.c_void_p, [s.component for s in self.slaves]),
            bus=self.bus, n_bus=len(self.bus),
            record_slots=array(ctypes.c_int, self.record_slots), n_record=len(self.record_slots),
            record_every=self.scenario.record_every, start=self.scenario.start, step=self.scenario.step,
            seconds=self.seconds if self.profile else None,
            touched=array(ctypes.c_int, [0] * len(self.slaves)))

    def _resolve(self, time: float) -> None:
        """The full feedthrough schedule (initialisation and t_0)."""
        mark = self.log.count
        if _native().resolve(ctypes.byref(self.loop), ctypes.c_double(time)) != RUN_OK:
            raise self._loop_failure(mark)

    def _loop_failure(self, mark: int) -> RunFailed:
        loop = self.loop
        if loop.failed_kind == -1:  # diverged
            slot = loop.failed_slot
            return RunFailed(f"{self.name_of_slot.get(slot, f'slot {slot}')} = {self.bus[slot]} at "
                             f"t = {loop.failed_time:.6g} s: the run diverged", loop.failed_time)
        what = ("fmi2GetReal", "fmi2SetReal", "fmi2DoStep")[loop.failed_kind]
        return self._failure(loop.failed_instance, what, loop.failed_status, loop.failed_time, mark)

    def _record_row(self, row: np.ndarray) -> None:
        row[:] = self.bus_array[self.record_slots]

    def _check_finite(self, time: float) -> None:
        if not np.isfinite(self.bus_array).all():
            slot = int(np.flatnonzero(~np.isfinite(self.bus_array))[0])
            raise RunFailed(f"{self.name_of_slot[slot]} = {self.bus_array[slot]} at t = {time:.6g} s: "
                            "the run diverged", time)

    def _instantiate(self) -> None:
        s = self.scenario
        unzipped: dict[Path, str] = {}
        for i, name in enumerate(self.names):
            inst = s.instances[name]
            path = inst.fmu.path
            if path not in unzipped:
                unzipped[path] = extract(str(path), unzipdir=str(Path(self._tmp) / f"{len(unzipped)}"))
            md = inst.fmu.model_description
            slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped[path],
                              modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
            self.slaves.append(slave)
            self._call(i, "fmi2Instantiate", s.start, slave.instantiate, False, self._callbacks, False)
            self._instantiated.append(slave)
        self._prepare()

    def _apply_parameters(self) -> None:
        """fmi2SetupExperiment and the scenario's parameter values, for every instance."""
        s = self.scenario
        for i, name in enumerate(self.names):
            inst, slave = s.instances[name], self.slaves[i]
            self._call(i, "fmi2SetupExperiment", s.start, slave.setupExperiment, None, s.start, s.stop)
            if inst.real_parameters:
                vrs = [inst.fmu.variables[n].value_reference for n in inst.real_parameters]
                self._call(i, "setting parameters", s.start, slave.setReal, vrs,
                           list(inst.real_parameters.values()))
            if inst.string_parameters:
                vrs = [inst.fmu.variables[n].value_reference for n in inst.string_parameters]
                # fmpy's setString encodes the str values itself
                self._call(i, "setting parameters", s.start, slave.setString, vrs,
                           list(inst.string_parameters.values()))

    def _initialize(self) -> None:
        s = self.scenario
        self._apply_parameters()
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2EnterInitializationMode", s.start, slave.enterInitializationMode)
        # Inputs are set (and feedthrough resolved) in initialisation mode, so that
        # FMUs whose initial state follows an input (the reduced-order observer's z(0)
        # from q(0)) start consistent.
        self._resolve(s.start)
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2ExitInitializationMode", s.start, slave.exitInitializationMode)
        self._resolve(s.start)
        for i, vr, slot in self.record_constants:
            self.bus[slot] = self._call(i, "fmi2GetReal", s.start, self.slaves[i].getReal, [vr])[0]
        self._check_finite(s.start)

    # -------------------------------------------------------------------- run
    def run(self) -> pd.DataFrame:
        s = self.scenario
        n_steps = s.n_steps
        every = s.record_every
        n_rows = n_steps // every + 1
        data = np.empty((n_rows, len(self.columns)))
        times = s.start + s.step * np.arange(0, n_rows * every, every)
        rows = ctypes.c_long(0)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", desc=s.label, leave=False, mininterval=0.5)
        try:
            self._instantiate()
            self._initialize()
            self._record_row(data[0])
            rows.value = 1
            self.loop.data = data.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
            run_steps = _native().run_steps
            # Chunks of about 1 % of the run: the progress bar moves and Ctrl-C is
            # noticed between them; a chunk runs entirely in C.
            chunk = max(1, n_steps // 100)
            started = time.perf_counter()
            for begin in range(0, n_steps, chunk):
                end = min(n_steps, begin + chunk)
                mark = self.log.count
                if run_steps(ctypes.byref(self.loop), begin, end, ctypes.byref(rows)) != RUN_OK:
                    raise self._loop_failure(mark)
                if bar is not None:
                    bar.update(end - begin)
            self.seconds_in_loop = time.perf_counter() - started
            self.seconds_in_fmu = list(self.seconds)
        except RunFailed as failure:
            failure.partial = self._frame(times[:rows.value], data[:rows.value])
            raise
        finally:
            if bar is not None:
                bar.close()
            self.close()
        return self._frame(times, data)

    def profile_table(self) -> pd.DataFrame:
        """Where a step's time went (after a run with ``profile=True``): each FMU's FMI calls
        (get, set, doStep, with the model arithmetic inside them) and the master's own work."""
        steps = max(1, self.scenario.n_steps)
        rows = [(name, seconds) for name, seconds in zip(self.names, self.seconds_in_fmu)]
        rows.append(("master", self.seconds_in_loop - sum(self.seconds_in_fmu)))
        table = pd.DataFrame(rows, columns=["part", "seconds"]).set_index("part")
        table["us_per_step"] = table["seconds"] / steps * 1e6
        table["share"] = table["seconds"] / max(self.seconds_in_loop, 1e-12)
        return table

    def _frame(self, times: np.ndarray, data: np.ndarray) -> pd.DataFrame:
        frame = pd.DataFrame(data, columns=self.columns)
        frame.insert(0, "time", times)
        return frame

    def close(self) -> None:
        """Terminate and free every instance that was created (also after a failure)."""
        for slave in self._instantiated:
            try:
                slave.terminate()
            except Exception:
                pass  # an instance in error state may refuse to terminate; it is still freed
            try:
                slave.freeInstance()
            except Exception:
                pass
        self._instantiated = []
        shutil.rmtree(self._tmp, ignore_errors=True)


def simulate(scenario: Scenario, progress: bool = False) -> pd.DataFrame:
    """Run a loaded scenario; returns the recorded variables over time (column ``time`` first)."""
    return CoSimulation(scenario, progress=progress).run()
