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

import heapq
import math
import shutil
import tempfile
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
    """One batched exchange of the feedthrough schedule: get outputs into slots, or set inputs from slots."""

    kind: str            # "get" or "set"
    instance: int
    vrs: list[int] = field(default_factory=list)
    slots: list[int] = field(default_factory=list)


class AlgebraicLoop(RobofmuError):
    pass


def feedthrough_schedule(scenario: Scenario) -> tuple[list[_Action], dict[tuple[str, str], int]]:
    """Topological get/set schedule of the connected variables, and the slot of each connected output.

    Nodes are connected outputs and connected inputs; edges go from an output to
    the inputs it feeds and from an input to the outputs of the same FMU that
    depend on it directly.
    """
    names = list(scenario.instances)
    index = {n: i for i, n in enumerate(names)}
    slot_of: dict[tuple[str, str], int] = {}
    for c in scenario.connections:
        slot_of.setdefault((c.source, c.output), len(slot_of))
    source_of = {(c.target, c.input): (c.source, c.output) for c in scenario.connections}

    nodes = [("out", inst, var) for inst, var in slot_of] + [("in", t, i) for t, i in source_of]
    successors: dict[tuple, list[tuple]] = {node: [] for node in nodes}
    indegree = {node: 0 for node in nodes}

    def edge(a, b):
        successors[a].append(b)
        indegree[b] += 1

    for (target, input_), (source, output) in source_of.items():
        edge(("out", source, output), ("in", target, input_))
    for inst, var in slot_of:
        for input_ in scenario.instances[inst].fmu.output_dependencies.get(var, ()):
            if (inst, input_) in source_of:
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

    actions: list[_Action] = []
    for kind, inst, var in order:
        action_kind = "get" if kind == "out" else "set"
        vr = scenario.instances[inst].fmu.variables[var].value_reference
        slot = slot_of[(inst, var)] if kind == "out" else slot_of[source_of[(inst, var)]]
        if actions and actions[-1].kind == action_kind and actions[-1].instance == index[inst]:
            actions[-1].vrs.append(vr)
            actions[-1].slots.append(slot)
        else:
            actions.append(_Action(action_kind, index[inst], [vr], [slot]))
    return actions, slot_of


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
        self.messages: dict[str, list[tuple[int, str]]] = {}

    def __call__(self, env, instance_name, status, category, message):
        name = instance_name.decode("utf-8", "replace") if instance_name else "?"
        text = message.decode("utf-8", "replace") if message else ""
        self.messages.setdefault(name, []).append((status, text))

    def mark(self, name: str) -> int:
        return len(self.messages.get(name, ()))

    def problem_since(self, name: str, mark: int) -> str:
        """The FMU's own warning/error messages logged since ``mark``, on one line.

        pythonfmu adds a generic "Fatal py exception encountered ..." line after
        the model's own message; it is left out when the model said more.
        """
        texts = [text for status, text in self.messages.get(name, [])[mark:] if status >= 1]
        specific = [t for t in texts if not t.startswith("Fatal py exception encountered")]
        lines = [t.removeprefix(f"{name}: ") for t in (specific or texts)]
        return "; ".join(" ".join(t.split()) for t in lines)


class CoSimulation:
    """One run of a scenario. Use :func:`simulate` unless you need the pieces."""

    def __init__(self, scenario: Scenario, progress: bool = False):
        self.scenario = scenario
        self.progress = progress
        self.names = list(scenario.instances)
        self.schedule, self.slot_of = feedthrough_schedule(scenario)
        self.values = [0.0] * len(self.slot_of)
        self.log = _Log()
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self.log)
        from fmpy import calloc, free

        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.slaves: list[FMU2Slave] = []
        self._instantiated: list[FMU2Slave] = []
        self._tmp = tempfile.mkdtemp(prefix="robofmu_run_")

        index = {n: i for i, n in enumerate(self.names)}
        gs_in: dict[int, _Action] = {i: _Action("set", i) for i in range(len(self.names))}
        gs_out: dict[int, _Action] = {i: _Action("get", i) for i in range(len(self.names))}
        for c in scenario.connections:
            target = scenario.instances[c.target].fmu.variables[c.input]
            gs_in[index[c.target]].vrs.append(target.value_reference)
            gs_in[index[c.target]].slots.append(self.slot_of[(c.source, c.output)])
        for (inst, var), slot in self.slot_of.items():
            gs_out[index[inst]].vrs.append(scenario.instances[inst].fmu.variables[var].value_reference)
            gs_out[index[inst]].slots.append(slot)
        self.order = [index[n] for n in stepping_order(scenario)]
        self.gs_in, self.gs_out = gs_in, gs_out

        self.columns = [f"{inst}.{var}" for inst, var in scenario.record]
        self.record_groups: list[tuple[int, list[int], list[int]]] = []
        for i, name in enumerate(self.names):
            cols = [k for k, (inst, _) in enumerate(scenario.record) if inst == name]
            if cols:
                vrs = [scenario.instances[name].fmu.variables[scenario.record[k][1]].value_reference
                       for k in cols]
                self.record_groups.append((i, vrs, cols))

    # ----------------------------------------------------------------- pieces
    def _call(self, i: int, what: str, time: float, function, *args):
        """Call an FMU function; an FMI error becomes RunFailed naming the instance, time and reason."""
        name = self.names[i]
        mark = self.log.mark(name)
        try:
            return function(*args)
        except FMICallException as error:
            reason = self.log.problem_since(name, mark) or "no message from the FMU"
            raise RunFailed(f"{name}: {what} failed with status {STATUS[error.status]} at "
                            f"t = {time:.6g} s: {reason}", time) from None

    def _run_actions(self, actions, time: float) -> None:
        values = self.values
        for action in actions:
            slave = self.slaves[action.instance]
            if action.kind == "get":
                got = self._call(action.instance, "fmi2GetReal", time, slave.getReal, action.vrs)
                for slot, value in zip(action.slots, got):
                    values[slot] = value
            else:
                self._call(action.instance, "fmi2SetReal", time, slave.setReal, action.vrs,
                           [values[s] for s in action.slots])

    def _record(self, row: np.ndarray, time: float) -> None:
        for i, vrs, cols in self.record_groups:
            row[cols] = self._call(i, "fmi2GetReal", time, self.slaves[i].getReal, vrs)
        if not np.all(np.isfinite(row)):
            k = int(np.flatnonzero(~np.isfinite(row))[0])
            raise RunFailed(f"{self.columns[k]} = {row[k]} at t = {time:.6g} s: the run diverged", time)

    def _check_connected(self, time: float) -> None:
        for (inst, var), slot in self.slot_of.items():
            if not math.isfinite(self.values[slot]):
                raise RunFailed(f"{inst}.{var} = {self.values[slot]} at t = {time:.6g} s: "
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
                self._call(i, "setting parameters", s.start, slave.setString, vrs,
                           [v.encode() for v in inst.string_parameters.values()])
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2EnterInitializationMode", s.start, slave.enterInitializationMode)
        self._run_actions(self.schedule, s.start)
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2ExitInitializationMode", s.start, slave.exitInitializationMode)
        self._run_actions(self.schedule, s.start)

    def _step(self, t: float, h: float) -> None:
        if self.scenario.ordering == "jacobi":
            for i in range(len(self.slaves)):
                self._call(i, "fmi2DoStep", t, self.slaves[i].doStep, t, h)
        else:
            for i in self.order:
                self._run_actions((self.gs_in[i],), t)
                self._call(i, "fmi2DoStep", t, self.slaves[i].doStep, t, h)
                self._run_actions((self.gs_out[i],), t + h)
        self._run_actions(self.schedule, t + h)
        self._check_connected(t + h)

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
            for k in range(n_steps):
                t = s.start + k * s.step
                self._step(t, s.step)
                if (k + 1) % every == 0:
                    self._record(data[rows], t + s.step)
                    rows += 1
                if bar is not None and (k + 1) % update == 0:
                    bar.update(update)
        except RunFailed as failure:
            failure.partial = self._frame(times[:rows], data[:rows])
            raise
        finally:
            if bar is not None:
                bar.close()
            self.close()
        return self._frame(times, data)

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
