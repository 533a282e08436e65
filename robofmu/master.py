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
import math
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
        self.bus = (ctypes.c_double * max(1, len(self.schedule.slot_of)))()
        self.bus_array = np.frombuffer(self.bus, dtype=np.float64)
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
        self._touched = [False] * len(self.names)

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
        self.record_slots: list[int] = []
        self.record_direct: list[tuple[int, int, int]] = []   # (instance, vr, column): got at record time
        for column, (inst, var) in enumerate(scenario.record):
            if (inst, var) in self.schedule.slot_of:
                self.record_slots.append(self.schedule.slot_of[(inst, var)])
            elif (inst, var) in self.schedule.source_of:
                self.record_slots.append(self.schedule.slot_of[self.schedule.source_of[(inst, var)]])
            else:  # an unconnected input or a parameter: constant, but read from the FMU
                self.record_slots.append(0)
                vr = scenario.instances[inst].fmu.variables[var].value_reference
                self.record_direct.append((self.names.index(inst), vr, column))
        self.record_slots_array = np.array(self.record_slots, dtype=np.intp)
        self.name_of_slot = {slot: f"{inst}.{var}" for (inst, var), slot in self.schedule.slot_of.items()}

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

    def _function(self, i: int, name: str):
        """An FMU's raw ctypes function; when profiling, wrapped to add its time to instance i."""
        function = self.slaves[i]._functions[name]
        if not self.profile:
            return function
        clock, seconds = time.perf_counter, self.seconds_in_fmu

        def timed(*args):
            started = clock()
            status = function(*args)
            seconds[i] += clock() - started
            return status

        return timed

    def _prepare(self) -> None:
        """ctypes call plans for the hot loop, once the FMUs are instantiated."""
        def plan(action: _Action):
            slave = self.slaves[action.instance]
            n = len(action.vrs)
            vrs = (ctypes.c_uint * n)(*action.vrs)
            if action.kind == "get":
                values = (ctypes.c_double * n).from_buffer(self.bus, action.slots[0] * 8)
                return (True, self._function(action.instance, "fmi2GetReal"), slave.component, vrs, n,
                        values, (), action.instance)
            return (False, self._function(action.instance, "fmi2SetReal"), slave.component, vrs, n,
                    (ctypes.c_double * n)(), tuple(enumerate(action.slots)), action.instance)

        self.plan_full = [plan(a) for a in self.schedule.full]
        gs_in_plans = {i: [plan(a) for a in self.gs_in[i]] for i in self.order}
        self.plan_gs = [(i, self._function(i, "fmi2DoStep"), self.slaves[i].component,
                         gs_in_plans[i], [plan(a) for a in self.gs_out[i]]) for i in self.order]

        # The gauss-seidel feedthrough pass at t_k + H often repeats what the steps just
        # did: a set whose values equal those the FMU's pre-step set sent, a get from an
        # FMU that nothing was sent to since its post-step get. Those calls are skipped,
        # by comparing values, so what every FMU sees is unchanged.
        def feedthrough_plan(action: _Action):
            base = plan(action)
            if action.kind == "set":
                sent_before = self.gs_in[action.instance][0]
                position = {vr: j for j, vr in enumerate(sent_before.vrs)}
                previous = gs_in_plans[action.instance][0][5]
                compare = tuple((position[vr], slot) for vr, slot in zip(action.vrs, action.slots))
                return base + (previous, compare)
            fetched_after_step = any(a is action for a in self.gs_out[action.instance])
            return base + (fetched_after_step, ())

        self.plan_feedthrough = [feedthrough_plan(a) for a in self.schedule.feedthrough]
        self.plan_steps = [(i, self._function(i, "fmi2DoStep"), s.component) for i, s in enumerate(self.slaves)]

    def _exchange(self, plans, time: float, mark: int) -> None:
        bus = self.bus
        for is_get, function, component, vrs, n, values, slots, i in plans:
            if not is_get:
                for j, slot in slots:
                    values[j] = bus[slot]
            status = function(component, vrs, n, values)
            if status > 1:
                raise self._failure(i, "fmi2GetReal" if is_get else "fmi2SetReal", status, time, mark)

    def _feedthrough_after_steps(self, time: float, mark: int) -> None:
        """Gauss-Seidel's feedthrough pass, skipping calls that would change nothing."""
        bus = self.bus
        touched = self._touched
        for k in range(len(touched)):
            touched[k] = False
        for is_get, function, component, vrs, n, values, slots, i, previous, compare in self.plan_feedthrough:
            if is_get:
                if previous and not touched[i]:
                    continue  # got right after the step, and nothing was set since
            else:
                for j, slot in compare:
                    if previous[j] != bus[slot]:
                        break
                else:
                    continue  # the same values the FMU received before its step
                for j, slot in slots:
                    values[j] = bus[slot]
                touched[i] = True
            status = function(component, vrs, n, values)
            if status > 1:
                raise self._failure(i, "fmi2GetReal" if is_get else "fmi2SetReal", status, time, mark)

    def _record(self, row: np.ndarray, time: float) -> None:
        row[:] = self.bus_array[self.record_slots_array]
        for i, vr, column in self.record_direct:
            row[column] = self._call(i, "fmi2GetReal", time, self.slaves[i].getReal, [vr])[0]

    def _check_finite(self, time: float) -> None:
        # One float sum is finite iff every value is (barring an overflow of the sum,
        # which the exact check below then clears); much cheaper than numpy per step.
        if math.isfinite(sum(self.bus)):
            return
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

    def _initialize(self) -> None:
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
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2EnterInitializationMode", s.start, slave.enterInitializationMode)
        # Inputs are set (and feedthrough resolved) in initialisation mode, so that
        # FMUs whose initial state follows an input (the reduced-order observer's z(0)
        # from q(0)) start consistent.
        self._exchange(self.plan_full, s.start, self.log.count)
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2ExitInitializationMode", s.start, slave.exitInitializationMode)
        self._exchange(self.plan_full, s.start, self.log.count)
        self._check_finite(s.start)

    def _step(self, t: float, h: float) -> None:
        mark = self.log.count
        if self.scenario.ordering == "jacobi":
            for i, do_step, component in self.plan_steps:
                status = do_step(component, t, h, 1)
                if status > 1:
                    raise self._failure(i, "fmi2DoStep", status, t, mark)
            self._exchange(self.plan_full, t + h, mark)
        else:
            for i, do_step, component, inputs, outputs in self.plan_gs:
                self._exchange(inputs, t, mark)
                status = do_step(component, t, h, 1)
                if status > 1:
                    raise self._failure(i, "fmi2DoStep", status, t, mark)
                self._exchange(outputs, t + h, mark)
            self._feedthrough_after_steps(t + h, mark)
        self._check_finite(t + h)

    # -------------------------------------------------------------------- run
    def run(self) -> pd.DataFrame:
        s = self.scenario
        n_steps = s.n_steps
        every = s.record_every
        n_rows = n_steps // every + 1
        data = np.empty((n_rows, len(self.columns)))
        times = s.start + s.step * np.arange(0, n_rows * every, every)
        rows = 0
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", desc=s.label, leave=False, mininterval=0.5)
        try:
            self._instantiate()
            self._initialize()
            self._record(data[0], s.start)
            rows = 1
            update = max(1, n_steps // 200)
            loop_started = time.perf_counter()
            for k in range(n_steps):
                t = s.start + k * s.step
                self._step(t, s.step)
                if (k + 1) % every == 0:
                    self._record(data[rows], t + s.step)
                    rows += 1
                if bar is not None and (k + 1) % update == 0:
                    bar.update(update)
            self.seconds_in_loop = time.perf_counter() - loop_started
        except RunFailed as failure:
            failure.partial = self._frame(times[:rows], data[:rows])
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
