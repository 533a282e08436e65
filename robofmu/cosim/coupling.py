"""Coupling algorithms: each turns a scenario into one :class:`~robofmu.cosim.plan.CallPlan`.

All three resolve nothing by name; they read the scenario's connections, record list and the
FMUs' feedthrough dependencies (:mod:`robofmu.cosim.schedule`).

* :class:`Jacobi`: every FMU steps [t_k, t_k + H] with the inputs resolved at t_k (zero-order
  hold of the outputs at t_k); then the full feedthrough resolution at t_k + H.
* :class:`GaussSeidel`: FMUs step one after another (the scenario's ``order`` or one derived
  from the connection graph, :func:`~robofmu.cosim.schedule.stepping_order`); before its step an
  FMU's inputs are set from the latest outputs, i.e. from t_k + H for the FMUs that already
  stepped, and the outputs that later FMUs read (or that the feedthrough pass does not get
  again) are got right after its step. Then the feedthrough part of the resolution at t_k + H,
  where a set whose values equal those last sent is skipped, and so is a get of outputs got
  after the FMU's step with nothing sent to it since.
* :class:`OncePerStep`: libcosim's (and fmpy.ssp's) exchange. Each step sets every connected
  input from the values transferred at the previous point, steps every FMU, reads every
  connected output once right after the steps and transfers them (a bus copy); recorded
  variables are read at that moment, as libcosim's observers read them. So an output with
  direct feedthrough reaches its consumer one step late. ``initial_exchange`` (libcosim):
  the feedthrough resolution in initialisation mode; without it (fmpy.ssp) nothing is
  exchanged there and the first step runs on inputs of 0.0. ``nanosecond_time`` (default:
  with the initial exchange): libcosim's time arithmetic (:class:`~robofmu.cosim.plan.Clock`).

In Jacobi and Gauss-Seidel the same resolution runs in initialisation mode (so that FMUs
whose initial state follows an input start consistent) and right after it; recorded
parameters and unconnected inputs are read once after initialisation.
"""
from __future__ import annotations

from dataclasses import dataclass

from .plan import Action, CallPlan, Clock, Kind, Skip
from .scenario import ORDERINGS, Scenario
from .schedule import Schedule, feedthrough_schedule, stepping_order


def _record_slots(scenario: Scenario, schedule: Schedule, names: list[str]):
    """Record slots for Jacobi and Gauss-Seidel: outputs from the bus, a connected input as its
    source output, anything else (parameters, unconnected inputs) read once after
    initialisation into slots of its own past the outputs. Returns (slot names, record slots,
    the gets of those constants)."""
    slot_names = schedule.slot_names
    record_slots, constants = [], []
    for inst, var in scenario.record:
        if (inst, var) in schedule.slot_of:
            record_slots.append(schedule.slot_of[(inst, var)])
        elif (inst, var) in schedule.source_of:
            record_slots.append(schedule.slot_of[schedule.source_of[(inst, var)]])
        else:
            slot = len(slot_names)
            slot_names.append(f"{inst}.{var}")
            vr = scenario.instances[inst].fmu.variables[var].value_reference
            constants.append(Action(Kind.GET_REAL, names.index(inst), (vr,), (slot,)))
            record_slots.append(slot)
    return slot_names, record_slots, constants


@dataclass(frozen=True)
class Jacobi:
    name = "jacobi"

    def plan(self, scenario: Scenario) -> CallPlan:
        schedule = feedthrough_schedule(scenario)
        names = list(scenario.instances)
        slot_names, record_slots, constants = _record_slots(scenario, schedule, names)
        steps = tuple(Action(Kind.DO_STEP, i) for i in range(len(names)))
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(schedule.input_index),
                        initialize=schedule.full, after_initialize=schedule.full + tuple(constants),
                        step=steps + schedule.full, record=(), record_slots=tuple(record_slots)).check()


@dataclass(frozen=True)
class GaussSeidel:
    """``order``: instance names in stepping order (default: the scenario's or the derived one).
    ``skip_fresh_gets``: also skip a feedthrough-pass get whose outputs were got after the
    FMU's step with nothing sent to it since (it would read the same values; off: every get
    of the feedthrough pass is made)."""

    order: tuple[str, ...] | None = None
    skip_fresh_gets: bool = True
    name = "gauss-seidel"

    def plan(self, scenario: Scenario) -> CallPlan:
        schedule = feedthrough_schedule(scenario)
        names = list(scenario.instances)
        order = [names.index(n) for n in (self.order or stepping_order(scenario))]
        slot_names, record_slots, constants = _record_slots(scenario, schedule, names)
        # An FMU's connected inputs are set right before its step (one call) ...
        inputs: dict[int, list[tuple[int, int, int]]] = {i: [] for i in range(len(names))}
        for (target, input_), source in schedule.source_of.items():
            vr = scenario.instances[target].fmu.variables[input_].value_reference
            inputs[names.index(target)].append((vr, schedule.slot_of[source], schedule.input_index[(target, input_)]))
        # ... and its outputs got right after, where the feedthrough pass at t_k + H does not get
        # them again or an FMU stepping later reads them first.
        refreshed = {slot for a in schedule.feedthrough if a.kind == Kind.GET_REAL for slot in a.slots}
        position = {i: k for k, i in enumerate(order)}
        after_step: dict[int, list[Action]] = {i: [] for i in range(len(names))}
        for action in schedule.full:
            if action.kind != Kind.GET_REAL:
                continue
            read_later = {slot for j in order if position[j] > position[action.instance]
                          for _, slot, _ in inputs[j]}
            if any(slot not in refreshed or slot in read_later for slot in action.slots):
                after_step[action.instance].append(action)
        step: list[Action] = []
        for i in order:
            if inputs[i]:
                vrs, slots, indices = zip(*inputs[i])
                step.append(Action(Kind.SET_REAL, i, vrs, slots, inputs=indices))
            step.append(Action(Kind.DO_STEP, i))
            step += after_step[i]
        for a in schedule.feedthrough:
            if a.kind == Kind.SET_REAL:
                step.append(Action(a.kind, a.instance, a.vrs, a.slots, skip=Skip.UNCHANGED_INPUTS, inputs=a.inputs))
            else:
                step.append(Action(a.kind, a.instance, a.vrs, a.slots,
                                   skip=Skip.FRESH_OUTPUTS if self.skip_fresh_gets else Skip.NEVER))
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(schedule.input_index),
                        initialize=schedule.full, after_initialize=schedule.full + tuple(constants),
                        step=tuple(step), record=(), record_slots=tuple(record_slots),
                        notes={"order": [names[i] for i in order]}).check()


@dataclass(frozen=True)
class OncePerStep:
    initial_exchange: bool = True
    nanosecond_time: bool | None = None
    # ecos: right after the transfer every FMU's inputs are set (and its outputs read again,
    # which is what ecos records); libcosim sets them at the start of the next step. The
    # dynamics are the same, a recorded feedthrough output is computed from the new inputs.
    inputs_before_record: bool = False
    name = "once-per-step"

    def plan(self, scenario: Scenario) -> CallPlan:
        names = list(scenario.instances)
        index = {n: i for i, n in enumerate(names)}
        variables = {n: scenario.instances[n].fmu.variables for n in names}
        schedule = feedthrough_schedule(scenario) if self.initial_exchange else None
        slot_names = schedule.slot_names if schedule else []
        # connected outputs, per instance (in order of first appearance) in contiguous slots
        per_instance: dict[str, list[str]] = {}
        for c in scenario.connections:
            if c.output not in per_instance.setdefault(c.source, []):
                per_instance[c.source].append(c.output)
        out_slot: dict[tuple[str, str], int] = {}
        gets = []
        for inst, outputs in per_instance.items():
            first = len(slot_names)
            for var in outputs:
                out_slot[(inst, var)] = len(slot_names)
                slot_names.append(f"{inst}.{var}")
            gets.append(Action(Kind.GET_REAL, index[inst], tuple(variables[inst][v].value_reference for v in outputs),
                               tuple(range(first, len(slot_names)))))
        # the values transferred at the last point: what the next step's inputs are set from
        src_slot: dict[tuple[str, str], int] = {}
        for inst, var in out_slot:
            src_slot[(inst, var)] = len(slot_names)
            slot_names.append(f"{inst}.{var} (transferred)")
        transfer = (Action(Kind.COPY, slots=tuple(out_slot.values()), targets=tuple(src_slot.values())),) \
            if out_slot else ()
        per_target: dict[str, list[tuple[int, int, int]]] = {}
        for k, c in enumerate(scenario.connections):
            per_target.setdefault(c.target, []).append(
                (variables[c.target][c.input].value_reference, src_slot[(c.source, c.output)], k))
        sets = tuple(Action(Kind.SET_REAL, index[target], tuple(v for v, _, _ in items),
                            tuple(s for _, s, _ in items), inputs=tuple(k for _, _, k in items))
                     for target, items in per_target.items())
        # recorded variables are read from the FMUs at each recorded point
        record, record_slots = [], [0] * len(scenario.record)
        for name in names:
            columns = [k for k, (inst, _) in enumerate(scenario.record) if inst == name]
            if not columns:
                continue
            first = len(slot_names)
            for k in columns:
                record_slots[k] = len(slot_names)
                slot_names.append(f"{name}.{scenario.record[k][1]}")
            record.append(Action(Kind.GET_REAL, index[name],
                                 tuple(variables[name][scenario.record[k][1]].value_reference for k in columns),
                                 tuple(range(first, len(slot_names)))))
        initialize = schedule.full if schedule else ()
        after_initialize = (schedule.full if schedule else ()) + tuple(gets) + (transfer if schedule else ())
        steps = tuple(Action(Kind.DO_STEP, i) for i in range(len(names)))
        if self.inputs_before_record:
            after_initialize += sets
            step = steps + tuple(gets) + transfer + sets
        else:
            step = sets + steps + tuple(gets) + transfer
        nanoseconds = self.initial_exchange if self.nanosecond_time is None else self.nanosecond_time
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(scenario.connections),
                        initialize=initialize, after_initialize=after_initialize,
                        step=step, record=tuple(record),
                        record_slots=tuple(record_slots),
                        clock=Clock.NANOSECONDS if nanoseconds else Clock.NOMINAL).check()


def for_ordering(ordering: str):
    """The coupling algorithm of a scenario's ``ordering`` ("jacobi" or "gauss-seidel")."""
    if ordering not in ORDERINGS:
        raise ValueError(f"ordering {ordering!r}: expected one of {', '.join(ORDERINGS)}")
    return Jacobi() if ordering == "jacobi" else GaussSeidel()
