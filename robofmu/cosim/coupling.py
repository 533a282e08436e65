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
  after the FMU's step with nothing sent to it since. A set before a step is skipped by the
  same rule (a plant's torques, sent in the previous step's feedthrough pass, usually are).
* :class:`OncePerStep`: libcosim's (and fmpy.ssp's) exchange, which holds every input constant
  (a scenario's holds are not applied: one warning says so). Each step sets every connected
  input from the values transferred at the previous point, steps every FMU, reads every
  connected output once right after the steps and transfers them (a bus copy); recorded
  variables are read at that moment, as libcosim's observers read them. So an output with
  direct feedthrough reaches its consumer one step late. ``initial_exchange`` (libcosim):
  the feedthrough resolution in initialisation mode; without it (fmpy.ssp) nothing is
  exchanged there and the first step runs on inputs of 0.0. ``nanosecond_time`` (default:
  with the initial exchange): libcosim's time arithmetic (:class:`~robofmu.cosim.plan.Clock`).

In Jacobi and Gauss-Seidel the same resolution runs in initialisation mode (so that FMUs
whose initial state follows an input start consistent) and right after it; recorded
parameters and unconnected inputs are read once after initialisation, and outputs that only
the record reads at each recorded point (the plan's ``record`` phase), not every step.

**Holds** (the scenario's ``experiment.hold`` and ``[holds]``; :mod:`robomodels.holds` defines
each one). Under the default ``zero-order`` the plans are the ones above. Any other hold is the
zero-order plan plus (:class:`_Holds`):

* a history of each held source output's samples (bus slots y_k, y_{k-1}, ...), shifted by one
  COPY at the start of every step and filled with the initial sample after initialisation;
* before a target's fmi2DoStep, per derivative order one SET_REAL_INPUT_DERIVATIVES of its held
  inputs (the hold's stencil over the source's slot and its history);
* under gauss-seidel, where the source has already stepped and its new sample is on the bus
  ("ahead"): the target's inputs are set to y_k before its step (not y_{k+1}, which the
  polynomial reaches at the step's end) and to the new sample y_{k+1} right after it, before
  its outputs are read;
* for ``output-derivatives``: GET_REAL_OUTPUT_DERIVATIVES of the source's outputs after
  initialisation and at the end of every step (at t_k for the next step).

Which signal a connection sees (:func:`robomodels.holds.signal_of`) follows from the plan: a
source is ahead when its slot was got after its fmi2DoStep earlier in the same step.
``interpolate`` where the source has not stepped falls back to ``extrapolate`` (the same order
of accuracy): under gauss-seidel for a connection whose source steps after its target (the
controller's torque, typically; the plan's notes say which), under jacobi for every connection
(no source is ever ahead), there with one warning naming them, as asking for interpolation
under jacobi is most likely a mistake. A target that cannot interpolate its inputs
(``canInterpolateInputs`` false) keeps a zero-order hold; a source without output derivatives
(``maxOutputDerivativeOrder`` 0) under ``output-derivatives`` is extrapolated from its samples
instead; each with one warning naming the FMU (the plan's ``notes["warnings"]``). ``notes["signals"]`` maps every
connected input ("target.input") to the signal it sees.
"""
from __future__ import annotations

from dataclasses import dataclass

from robomodels.holds import signal_of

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


class _Holds:
    """The scenario's holds added to a zero-order step plan (see the module docstring).

    ``step(actions)`` walks the zero-order step and returns it with the holds' actions; the
    history and derivative slots are appended to ``slot_names``; ``after_initialize()`` fills
    them; ``notes`` has "signals" and "warnings".
    """

    def __init__(self, scenario: Scenario, schedule: Schedule, names: list[str], slot_names: list[str],
                 algorithm: str):
        self.scenario, self.schedule, self.names = scenario, schedule, names
        self.slot_names, self.algorithm = slot_names, algorithm
        self.history: dict[int, list[int]] = {}          # source slot -> [y_k, y_{k-1}, ...] slots
        self.derivative_slot: dict[tuple[int, int], int] = {}   # (source slot, order) -> slot
        self.derivative_gets: list[Action] = []
        self.signals: dict[str, str] = {}
        self.warnings: list[str] = []
        self.extrapolated: list = []                     # interpolate under jacobi
        # connected input -> (its connection, vr, source slot, sent-values index), per target
        self.inputs: dict[int, list] = {i: [] for i in range(len(names))}
        variables = {n: scenario.instances[n].fmu.variables for n in names}
        for c in scenario.connections:
            self.inputs[names.index(c.target)].append(
                (c, variables[c.target][c.input].value_reference, schedule.slot_of[(c.source, c.output)],
                 schedule.input_index[(c.target, c.input)]))
        self.active = any(scenario.hold_of(c) != "zero-order" for c in scenario.connections)
        self._allocate_derivative_slots()

    @property
    def notes(self) -> dict:
        return {"signals": dict(self.signals), "warnings": list(self.warnings)}

    def _allocate_derivative_slots(self) -> None:
        """Slots for the first output derivatives the output-derivatives holds read: contiguous
        per source instance, for one GET_REAL_OUTPUT_DERIVATIVES each."""
        wanted: dict[int, list[tuple[str, int]]] = {}
        for items in self.inputs.values():
            for c, _, slot, _ in items:
                if self.scenario.hold_of(c) == "output-derivatives" and self._capable(c) and self._derives(c):
                    outputs = wanted.setdefault(self.names.index(c.source), [])
                    if (c.output, slot) not in outputs:
                        outputs.append((c.output, slot))
        variables = {n: self.scenario.instances[n].fmu.variables for n in self.names}
        for i in sorted(wanted):
            vrs, slots = [], []
            for output, source_slot in wanted[i]:
                self.derivative_slot[(source_slot, 1)] = self._slot(f"{self.slot_names[source_slot]} (derivative 1)")
                vrs.append(variables[self.names[i]][output].value_reference)
                slots.append(self.derivative_slot[(source_slot, 1)])
            self.derivative_gets.append(Action(Kind.GET_REAL_OUTPUT_DERIVATIVES, i, tuple(vrs), tuple(slots), order=1))

    def _capable(self, c) -> bool:
        """False (with one warning naming the FMU) when the target cannot interpolate its inputs."""
        target = self.scenario.instances[c.target].fmu
        if not target.model_description.coSimulation.canInterpolateInputs:
            self._warn(f"{c.target} ({target.path.name}) cannot interpolate its inputs (canInterpolateInputs "
                       f"is false): its inputs keep a zero-order hold")
            return False
        return True

    def _derives(self, c) -> bool:
        """For output-derivatives: True when the source gives first output derivatives, else
        False with one warning naming it (its outputs are extrapolated instead)."""
        source = self.scenario.instances[c.source].fmu
        if (source.model_description.coSimulation.maxOutputDerivativeOrder or 0) >= 1:
            return True
        self._warn(f"{c.source} ({source.path.name}) gives no output derivatives (maxOutputDerivativeOrder "
                   "is 0): its outputs are extrapolated from their samples instead")
        return False

    # ---------------------------------------------------------------- slots
    def _slot(self, name: str) -> int:
        self.slot_names.append(name)
        return len(self.slot_names) - 1

    def _sample(self, source_slot: int, node: int, ahead: bool) -> int:
        """The bus slot of the sample y(t_k + node H) of a source output."""
        if node == 1:
            return source_slot
        past = self.history.setdefault(source_slot, [])
        while len(past) <= -node:
            past.append(self._slot(f"{self.slot_names[source_slot]} (t_k - {len(past)} H)"))
        return past[-node]

    # ---------------------------------------------------------------- what each input sees
    def _signal(self, c, ahead: bool):
        """The signal of connection c, or None for a zero-order hold (after the fallbacks)."""
        hold = self.scenario.hold_of(c)
        if hold == "zero-order" or not self._capable(c):
            return None
        if hold == "interpolate" and not ahead:
            if self.algorithm == "jacobi":
                self.extrapolated.append(c)
            hold = "extrapolate"    # the source has not stepped (module docstring)
        if hold == "output-derivatives" and not self._derives(c):
            hold = "extrapolate"
        return signal_of(hold, ahead)

    def _warn(self, text: str) -> None:
        if text not in self.warnings:
            self.warnings.append(text)

    # ---------------------------------------------------------------- the plan
    def step(self, actions: tuple[Action, ...]) -> tuple[Action, ...]:
        out: list[Action] = []
        stepped: set[int] = set()
        fresh: set[int] = set()          # slots got after their instance stepped in this step
        for k, a in enumerate(actions):
            if a.kind == Kind.DO_STEP:
                before, after = self._around_step(a.instance, fresh, out)
                out += before
                out.append(a)
                out += after
                stepped.add(a.instance)
                continue
            out.append(a)
            if a.kind == Kind.GET_REAL and a.instance in stepped:
                fresh.update(a.slots)
        if self.extrapolated:
            bases = list(dict.fromkeys(f"{c.source}.{c.output.partition('[')[0]} -> {c.target}.{c.input.partition('[')[0]}"
                                       for c in self.extrapolated))
            self._warn(f"hold interpolate under jacobi: no source has stepped when its target steps, so "
                       f"{', '.join(bases)} {'is' if len(bases) == 1 else 'are'} extrapolated instead")
        shift_from = [p for s, past in self.history.items() for p in zip([s] + past[:-1], past)]
        shift = (Action(Kind.COPY, slots=tuple(a for a, _ in reversed(shift_from)),
                        targets=tuple(b for _, b in reversed(shift_from))),) if shift_from else ()
        if not self.active:
            return actions                  # zero-order everywhere: the plan as it was
        return shift + tuple(out) + tuple(self.derivative_gets)

    def _around_step(self, i: int, fresh: set[int], out: list[Action]) -> tuple[list[Action], list[Action]]:
        """The actions before and after instance i's DO_STEP; may redirect its pre-step set in ``out``."""
        derivatives: dict[tuple, list] = {}     # (order, weights, power) -> [(vr, stencil slots, input)]
        redirect: dict[int, int] = {}           # input vr -> the slot of y_k (source ahead)
        after: list[tuple[int, int, int]] = []  # (vr, source slot, input): set to y_{k+1} after the step
        for c, vr, slot, index in self.inputs[i]:
            ahead = slot in fresh
            signal = self._signal(c, ahead)
            self.signals[f"{c.target}.{c.input}"] = signal.name if signal else ("end" if ahead else "start")
            if signal is None:
                continue
            if ahead:
                redirect[vr] = self._sample(slot, 0, ahead)
                after.append((vr, slot, index))
            for order, weights in enumerate(signal.weights[1:], start=1):
                stencil = tuple(self._sample(slot, node, ahead) for node in signal.nodes)
                derivatives.setdefault((order, tuple(weights), order), []).append((vr, stencil, index))
            for order in range(1, signal.exact_orders + 1):
                stencil = (self.derivative_slot[(slot, order)],)
                derivatives.setdefault((order, (1.0,), 0), []).append((vr, stencil, index))
        if redirect:
            # gauss-seidel: the set right before this step takes y_k from the history
            last = out[-1] if out else None
            if last is None or last.kind != Kind.SET_REAL or last.instance != i:
                raise AssertionError("a source can only be ahead of a target that is set right before its step")
            out[-1] = Action(Kind.SET_REAL, i, last.vrs, tuple(redirect.get(v, s) for v, s in zip(last.vrs, last.slots)),
                             skip=last.skip, inputs=last.inputs)
        before = [Action(Kind.SET_REAL_INPUT_DERIVATIVES, i, tuple(v for v, _, _ in items),
                         tuple(s for _, stencil, _ in items for s in stencil), inputs=tuple(k for _, _, k in items),
                         order=order, weights=weights, power=power)
                  for (order, weights, power), items in sorted(derivatives.items())]
        post = [Action(Kind.SET_REAL, i, tuple(v for v, _, _ in after), tuple(s for _, s, _ in after),
                       inputs=tuple(k for _, _, k in after))] if after else []
        return before, post

    def after_initialize(self) -> tuple[Action, ...]:
        """The history filled with the sample at t0 (as if the signal had been constant before),
        and the first output derivatives."""
        pairs = [(s, p) for s, past in self.history.items() for p in past]
        fill = (Action(Kind.COPY, slots=tuple(s for s, _ in pairs), targets=tuple(p for _, p in pairs)),) \
            if pairs else ()
        return fill + tuple(self.derivative_gets)


@dataclass(frozen=True)
class Jacobi:
    name = "jacobi"

    def plan(self, scenario: Scenario) -> CallPlan:
        schedule = feedthrough_schedule(scenario)
        names = list(scenario.instances)
        slot_names, record_slots, constants = _record_slots(scenario, schedule, names)
        steps = tuple(Action(Kind.DO_STEP, i) for i in range(len(names)))
        holds = _Holds(scenario, schedule, names, slot_names, self.name)
        step = holds.step(steps + schedule.full)
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(schedule.input_index),
                        initialize=schedule.full,
                        after_initialize=schedule.full + tuple(constants) + holds.after_initialize(),
                        step=step, record=schedule.record, record_slots=tuple(record_slots),
                        notes=holds.notes).check()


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
            if inputs[i]:   # unchanged since the last pass (e.g. a plant's torques): nothing to send
                vrs, slots, indices = zip(*inputs[i])
                step.append(Action(Kind.SET_REAL, i, vrs, slots, skip=Skip.UNCHANGED_INPUTS, inputs=indices))
            step.append(Action(Kind.DO_STEP, i))
            step += after_step[i]
        for a in schedule.feedthrough:
            if a.kind == Kind.SET_REAL:
                step.append(Action(a.kind, a.instance, a.vrs, a.slots, skip=Skip.UNCHANGED_INPUTS, inputs=a.inputs))
            else:
                step.append(Action(a.kind, a.instance, a.vrs, a.slots,
                                   skip=Skip.FRESH_OUTPUTS if self.skip_fresh_gets else Skip.NEVER))
        holds = _Holds(scenario, schedule, names, slot_names, self.name)
        step = holds.step(tuple(step))
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(schedule.input_index),
                        initialize=schedule.full,
                        after_initialize=schedule.full + tuple(constants) + holds.after_initialize(),
                        step=step, record=schedule.record, record_slots=tuple(record_slots),
                        notes={"order": [names[i] for i in order], **holds.notes}).check()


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
        held = sorted({scenario.hold_of(c) for c in scenario.connections} - {"zero-order"})
        warnings = [f"once-per-step (libcosim's, ecos' and fmpy.ssp's exchange) holds every input constant: the "
                    f"scenario's hold {', '.join(held)} is not applied"] if held else []
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(scenario.connections),
                        initialize=initialize, after_initialize=after_initialize,
                        step=step, record=tuple(record),
                        record_slots=tuple(record_slots),
                        clock=Clock.NANOSECONDS if nanoseconds else Clock.NOMINAL,
                        notes={"warnings": warnings}).check()


def for_ordering(ordering: str):
    """The coupling algorithm of a scenario's ``ordering`` ("jacobi" or "gauss-seidel")."""
    if ordering not in ORDERINGS:
        raise ValueError(f"ordering {ordering!r}: expected one of {', '.join(ORDERINGS)}")
    return Jacobi() if ordering == "jacobi" else GaussSeidel()
