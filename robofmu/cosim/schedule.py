"""The connection graph of a scenario: feedthrough order, algebraic loops, stepping order.

Pure functions of a loaded :class:`~robofmu.cosim.scenario.Scenario` (its connections and
each FMU's ``ModelStructure/Outputs`` dependencies); no FMU is instantiated, so they are
testable on their own.

* :func:`feedthrough_schedule`: the order in which to get outputs and set inputs so that every
  output that depends directly on inputs is evaluated after those inputs are set. Nodes are
  the outputs the exchange gets and the connected inputs; edges go from an output to the
  inputs it feeds and from an input to the outputs of the same FMU that depend on it directly.
  A cycle is a real algebraic loop: an error naming its variables. Outputs that are only
  recorded (connected to nothing) are got in the exchange too, unless points are recorded
  every m > 1 steps: then they are got when a point is recorded (``record``).
* :func:`stepping_order`: the order in which gauss-seidel steps the FMUs.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass

from ..errors import RobofmuError
from .fmi_types import FAMILY
from .plan import GET, SET, Action, Kind
from .scenario import Scenario


class AlgebraicLoop(RobofmuError):
    pass


@dataclass(frozen=True)
class Schedule:
    """The exchange of a scenario at a communication point, as plan actions.

    ``full``: every connected output got and every connected input set, in topological order
    of the feedthrough graph (batched: consecutive gets of one FMU into contiguous slots, sets
    of one FMU). ``feedthrough``: only the part whose values change when inputs change (inputs
    some output depends on, and outputs that depend on inputs). ``record``: one get per FMU of
    the outputs that only the record reads, for the moment a point is recorded: after the
    exchange no input changes, so they read what a get in the exchange would have read, and
    between recorded points nothing reads them.
    """

    instances: tuple[str, ...]
    full: tuple[Action, ...]
    feedthrough: tuple[Action, ...]
    record: tuple[Action, ...]
    slot_of: dict[tuple[str, str], int]               # (instance, output) -> slot in the value bus
    source_of: dict[tuple[str, str], tuple[str, str]]  # connected input -> its output
    input_index: dict[tuple[str, str], int]            # connected input -> index in the sent-values memory

    @property
    def slot_names(self) -> list[str]:
        names = [""] * len(self.slot_of)
        for (inst, var), slot in self.slot_of.items():
            names[slot] = f"{inst}.{var}"
        return names


def feedthrough_schedule(scenario: Scenario) -> Schedule:
    """Topological get/set schedule of the connected and recorded variables (module docstring)."""
    names = list(scenario.instances)
    index = {n: i for i, n in enumerate(names)}
    source_of = {(c.target, c.input): (c.source, c.output) for c in scenario.connections}
    input_index = {key: k for k, key in enumerate(source_of)}
    outputs: list[tuple[str, str]] = []
    for c in scenario.connections:
        if (c.source, c.output) not in outputs:
            outputs.append((c.source, c.output))
    # Outputs that only the record reads: with a point recorded every m > 1 steps they are got
    # at those points only (m - 1 of m gets of their values saved, for one more call per FMU at
    # a point: measured ~1 us a call, ~60 ns a value); with m = 1 they stay in the exchange.
    recorded_only: list[tuple[str, str]] = []
    for inst, var in scenario.record:
        if scenario.instances[inst].fmu.variables[var].causality == "output" and \
                (inst, var) not in outputs and (inst, var) not in recorded_only:
            (recorded_only if scenario.record_every > 1 else outputs).append((inst, var))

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

    # Kahn's algorithm; ties go first to the FMU and kind (set or get) of the node just
    # taken, then to the earliest instance, sets before gets, then one FMI type family after
    # the other, so that exchanges with one FMU batch into few calls (else a vector output
    # feeding a vector input alternates get, set, get, ... element by element: two FMI calls
    # per element).
    def key(node):
        return (index[node[1]], 0 if node[0] == "in" else 1, FAMILY[scenario.variable(node[1], node[2]).type], node[2])

    ready = [(key(n), n) for n in nodes if indegree[n] == 0]
    heapq.heapify(ready)
    order = []
    while ready:
        same = [item for item in ready if order and item[1][:2] == order[-1][:2]]
        item = min(same) if same else ready[0]
        ready.remove(item)
        heapq.heapify(ready)
        node = item[1]
        order.append(node)
        for succ in successors[node]:
            indegree[succ] -= 1
            if indegree[succ] == 0:
                heapq.heappush(ready, (key(succ), succ))
    if len(order) < len(nodes):
        raise AlgebraicLoop(f"{scenario.label}: algebraic loop through direct feedthrough: "
                            f"{_describe_cycle([n for n in nodes if indegree[n] > 0], successors)}")

    # Slots in the order the outputs are got, so each get action fills a contiguous run; then
    # the recorded-only outputs, grouped by FMU.
    slot_of = {(inst, var): k for k, (inst, var) in
               enumerate((inst, var) for kind, inst, var in order if kind == "out")}
    record: list[Action] = []
    for inst in names:
        by_kind: dict[Kind, list[str]] = {}     # one get per FMI type family (value references per type)
        for i, var in recorded_only:
            if i == inst:
                by_kind.setdefault(GET[scenario.variable(i, var).type], []).append(var)
        for get, variables in by_kind.items():
            first = len(slot_of)
            slot_of.update({(inst, var): first + k for k, var in enumerate(variables)})
            record.append(Action(get, index[inst], tuple(scenario.variable(inst, v).value_reference for v in variables),
                                 tuple(range(first, first + len(variables)))))
    feeds_through = {(inst, i) for inst, var in outputs for i in depends_on(inst, var)}

    def actions_of(selected) -> tuple[Action, ...]:
        batches: list[tuple[Kind, int, list, list, list]] = []
        for kind, inst, var in selected:
            variable = scenario.variable(inst, var)
            action_kind = GET[variable.type] if kind == "out" else SET[variable.type]
            vr = variable.value_reference
            slot = slot_of[(inst, var)] if kind == "out" else slot_of[source_of[(inst, var)]]
            last = batches[-1] if batches else None
            if (last is not None and last[0] == action_kind and last[1] == index[inst]
                    and (kind == "in" or last[3][-1] + 1 == slot)):
                last[2].append(vr)
                last[3].append(slot)
                if kind == "in":
                    last[4].append(input_index[(inst, var)])
            else:
                batches.append((action_kind, index[inst], [vr], [slot],
                                [input_index[(inst, var)]] if kind == "in" else []))
        return tuple(Action(kind, inst, tuple(vrs), tuple(slots), inputs=tuple(inputs))
                     for kind, inst, vrs, slots, inputs in batches)

    feedthrough_nodes = [n for n in order if (n[0] == "in" and (n[1], n[2]) in feeds_through)
                         or (n[0] == "out" and depends_on(n[1], n[2]))]
    return Schedule(tuple(names), actions_of(order), actions_of(feedthrough_nodes), tuple(record), slot_of,
                    source_of, input_index)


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
