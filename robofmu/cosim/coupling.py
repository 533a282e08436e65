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

**Rates** (multi-rate scenarios: ``[fmus.<name>] step`` = m base steps H; single-rate plans
are unchanged). An instance's actions carry its rate (:mod:`robofmu.cosim.plan`: they run every
m-th base step), so at each base step only the FMUs whose own step ends there exchange, and an
output read between its FMU's communication points is its last value (its bus slot is not
refreshed). Jacobi and Gauss-Seidel step an instance at the base step where its step ends
(``at`` = m - 1), over [t_j, t_j + m H], with the inputs of its last communication point t_j
held (for Gauss-Seidel: the sources that step before it at this base step give their new
values at t_j + m H, the others their values at t_j, which for m > 1 are set right after the
exchange at t_j); its part of the feedthrough resolution is done at its points only.
OncePerStep follows libcosim's ``fixed_step_algorithm``: an FMU with decimation factor m sets
its inputs and steps at the start of its step (base step counter mod m = 0), its outputs are
read and transferred when the step ends, and a connection transfers at the least common
multiple of its two FMUs' factors. With a hold other than zero-order a target's input
polynomial is built from its sources' samples at the target's own points (its history moves on
at the start of its step, the stencils divide by its own step m H), so an observer at H_o
interpolates or extrapolates its measurement over H_o whatever the controller's rate.

In Jacobi and Gauss-Seidel the same resolution runs in initialisation mode (so that FMUs
whose initial state follows an input start consistent) and right after it; recorded
parameters and unconnected inputs are read once after initialisation, and outputs that only
the record reads at each recorded point (the plan's ``record`` phase), not every step.

**Holds** (the scenario's ``experiment.hold`` and ``[holds]``; :mod:`robomodels.holds` defines
each one) apply to Real inputs only (:func:`held`: Integer, Boolean and String inputs keep their
value over a step). Under the default ``zero-order`` the plans are the ones above. Any other hold is the
zero-order plan plus (:class:`_Holds`):

* a history of each held source output's samples (bus slots y_k, y_{k-1}, ...), shifted by one
  COPY at the start of every step and filled with the initial sample after initialisation;
* before a target's fmi2DoStep, per derivative order one SET_REAL_INPUT_DERIVATIVES of its held
  inputs (the hold's stencil over the source's slot and its history);
* under gauss-seidel, where the source has already stepped and its new sample is on the bus
  ("ahead"): the target's inputs are set to y_k before its step (not y_{k+1}, which the
  polynomial reaches at the step's end) and to the new sample y_{k+1} right after it, before
  its outputs are read; not after an ``interpolate`` step of a target that says it takes its
  inputs to the polynomial's value at the step's end (robofmu's FMUs:
  :attr:`FmuInfo.inputs_end_on_polynomial`), where the input is y_{k+1} already (to the last bits);
* for ``output-derivatives``: GET_REAL_OUTPUT_DERIVATIVES of the source's outputs after
  initialisation and at the end of every step (at t_k for the next step).

Which signal a connection sees (:func:`robomodels.holds.signal_of`) follows from the plan: a
source is ahead when its slot was got after its fmi2DoStep earlier in the same step.
``interpolate`` where the source has not stepped falls back to ``extrapolate`` (the same order
of accuracy): under gauss-seidel for a connection whose source steps after its target (the
controller's torque, typically; the plan's notes say which), under jacobi for every connection
(no source is ever ahead), there with one warning naming them, as asking for interpolation
under jacobi is most likely a mistake. A target that declares itself memoryless (robofmu's
vendor annotation, :attr:`FmuInfo.memoryless`: its outputs at a point depend on its inputs there
only, e.g. a static control law) is sent no derivatives for an input whose polynomial could not
show: where the source is ahead (the input is the new sample at the step's end) or the plan sets
the input anew after the step before it reads the target's outputs (jacobi); the run is the same
bit for bit, without the calls. Where its outputs are read after its step before a new set
(gauss-seidel, the target stepping before its source), they are those at the polynomial's end,
and the derivatives are sent. A target that cannot
interpolate its inputs (``canInterpolateInputs`` false) keeps a zero-order hold; a source without output derivatives
(``maxOutputDerivativeOrder`` 0) under ``output-derivatives`` is extrapolated from its samples
instead; each with one warning naming the FMU (the plan's ``notes["warnings"]``). ``notes["signals"]`` maps every
connected input ("target.input") to the signal it sees.
"""
from __future__ import annotations

from dataclasses import dataclass

from robomodels.holds import signal_of

import math
from dataclasses import replace

from .plan import GET, GETS, SET, SETS, Action, CallPlan, Clock, Kind, Skip
from .scenario import ORDERINGS, Scenario
from .schedule import Schedule, feedthrough_schedule, stepping_order


def held(scenario: Scenario, connection) -> str:
    """The hold a connection gets: its own or the experiment's for a Real input; an Integer,
    Boolean or String input keeps its value over the step (zero-order: a hold interpolates
    numbers between samples, which such a value has no meaning for)."""
    target = scenario.instances[connection.target].fmu.variables[connection.input]
    return scenario.hold_of(connection) if target.type == "Real" else "zero-order"


def _changes(variable) -> bool:
    """Whether a variable the exchange does not get may change during the run: locals and other
    continuous or discrete non-inputs (read at every recorded point); parameters, constants and
    unconnected inputs keep the value they have after initialisation (read once)."""
    return variable.causality not in ("parameter", "calculatedParameter", "input") \
        and variable.variability in ("continuous", "discrete")


def typed_gets(scenario: Scenario, names: list[str], items: list[tuple[str, str]],
               slot_names: list[str]) -> tuple[list[Action], dict[tuple[str, str], int]]:
    """One get per instance and FMI type family of ``items`` ((instance, variable), in their
    order within a group) into new contiguous slots appended to ``slot_names``; returns the
    gets and each item's slot."""
    groups: dict[tuple[str, Kind], list[str]] = {}
    for inst, var in items:
        variables = groups.setdefault((inst, GET[scenario.variable(inst, var).type]), [])
        if var not in variables:
            variables.append(var)
    actions, slot_of = [], {}
    for (inst, kind), variables in groups.items():
        first = len(slot_names)
        for var in variables:
            slot_of[(inst, var)] = len(slot_names)
            slot_names.append(f"{inst}.{var}")
        actions.append(Action(kind, names.index(inst),
                              tuple(scenario.variable(inst, v).value_reference for v in variables),
                              tuple(range(first, len(slot_names)))))
    return actions, slot_of


def typed_sets(scenario: Scenario, names: list[str], items: list[tuple[str, str, int, int]],
               skip: Skip = Skip.NEVER) -> list[Action]:
    """One set per instance and FMI type family of ``items`` ((instance, input, bus slot,
    sent-values index)), in the order of the items within a group."""
    groups: dict[tuple[str, Kind], list[tuple[int, int, int]]] = {}
    for inst, var, slot, index in items:
        variable = scenario.variable(inst, var)
        groups.setdefault((inst, SET[variable.type]), []).append((variable.value_reference, slot, index))
    return [Action(kind, names.index(inst), tuple(v for v, _, _ in group), tuple(s for _, s, _ in group),
                   skip=skip, inputs=tuple(i for _, _, i in group))
            for (inst, kind), group in groups.items()]


def _record_slots(scenario: Scenario, schedule: Schedule, names: list[str]):
    """Record slots for Jacobi and Gauss-Seidel: outputs from the bus, a connected input as its
    source output; locals (and other variables that change but the exchange does not get) got
    at every recorded point into slots of their own past the outputs, the rest (parameters,
    unconnected inputs) read once after initialisation. Returns (slot names, record slots,
    the gets after initialisation, the gets at a recorded point)."""
    slot_names = schedule.slot_names
    record = scenario.fmu_record
    others = [(inst, var) for inst, var in record
              if (inst, var) not in schedule.slot_of and (inst, var) not in schedule.source_of]
    changing, slot_of = typed_gets(scenario, names, [i for i in others if _changes(scenario.variable(*i))],
                                   slot_names)
    constants, constant_slot = typed_gets(scenario, names, [i for i in others if not _changes(scenario.variable(*i))],
                                          slot_names)
    slot_of.update(constant_slot)
    record_slots = [schedule.slot_of[item] if item in schedule.slot_of
                    else schedule.slot_of[schedule.source_of[item]] if item in schedule.source_of
                    else slot_of[item] for item in record]
    return slot_names, record_slots, constants, changing


def _rated(scenario: Scenario, names: list[str], actions, at_start: bool = False) -> tuple[Action, ...]:
    """``actions`` with their instance's rate (plan.py): at the base step where its step ends
    (``at`` = m - 1), or where it starts (``at_start``)."""
    multiples = [scenario.multiple(n) for n in names]
    out = []
    for a in actions:
        m = multiples[a.instance] if a.instance >= 0 else 1
        out.append(replace(a, every=m, at=0 if at_start else m - 1) if m > 1 else a)
    return tuple(out)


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
        # (source slot, the target's multiple m) -> [y_j, y_{j-1}, ...] slots: the samples at the
        # target's own points (spaced m H; m = 1 at one rate)
        self.history: dict[tuple[int, int], list[int]] = {}
        self.multiples = [scenario.multiple(n) for n in names]
        self.derivative_slot: dict[tuple[int, int], int] = {}   # (source slot, order) -> slot
        self.derivatives_on_bus: set[int] = set()        # of those, outputs the plan reads anyway
        self.derivative_gets: list[Action] = []
        self.signals: dict[str, str] = {}
        self.warnings: list[str] = []
        self.extrapolated: list = []                     # interpolate under jacobi
        # connected input -> (its connection, vr, source slot, sent-values index), per target
        self.inputs: dict[int, list] = {i: [] for i in range(len(names))}
        variables = {n: scenario.instances[n].fmu.variables for n in names}
        for c in scenario.connections:
            if variables[c.target][c.input].type != "Real":
                continue                                 # an Integer, Boolean or String is never held
            self.inputs[names.index(c.target)].append(
                (c, variables[c.target][c.input].value_reference, schedule.slot_of[(c.source, c.output)],
                 schedule.input_index[(c.target, c.input)]))
        self.active = any(held(scenario, c) != "zero-order" for c in scenario.connections)
        self._allocate_derivative_slots()

    @property
    def notes(self) -> dict:
        return {"signals": dict(self.signals), "warnings": list(self.warnings)}

    def _allocate_derivative_slots(self) -> None:
        """Slots for the first output derivatives the output-derivatives holds read: contiguous
        per source instance, for one GET_REAL_OUTPUT_DERIVATIVES each; or, for an output whose
        derivative is another output on the bus (FMI ``derivative`` attribute: a plant's q and
        its velocity), that output's slot: the same values (the FMU says so), read with the
        outputs it gives anyway, without a call."""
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
                on_bus = self._derivative_on_bus(i, output)
                if on_bus is not None:
                    self.derivative_slot[(source_slot, 1)] = on_bus
                    self.derivatives_on_bus.add(on_bus)
                    continue
                self.derivative_slot[(source_slot, 1)] = self._slot(f"{self.slot_names[source_slot]} (derivative 1)")
                vrs.append(variables[self.names[i]][output].value_reference)
                slots.append(self.derivative_slot[(source_slot, 1)])
            if vrs:
                self.derivative_gets.append(Action(Kind.GET_REAL_OUTPUT_DERIVATIVES, i, tuple(vrs), tuple(slots), order=1))

    def _derivative_on_bus(self, i: int, output: str) -> int | None:
        """The bus slot of an output of instance i declared as the time derivative of ``output``."""
        for name, variable in self.scenario.instances[self.names[i]].fmu.variables.items():
            if variable.derivative_of == output and variable.causality == "output" and variable.type == "Real":
                slot = self.schedule.slot_of.get((self.names[i], name))
                if slot is not None:
                    return slot
        return None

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

    def _sample(self, source_slot: int, node: int, ahead: bool, m: int = 1) -> int:
        """The bus slot of the sample y(t_j + node m H) of a source output, at the points of a
        target whose step is m base steps."""
        if node == 1:
            return source_slot
        past = self.history.setdefault((source_slot, m), [])
        while len(past) <= -node:
            step = "H" if m == 1 else f"{m} H"      # a target at m base steps: its own points
            past.append(self._slot(f"{self.slot_names[source_slot]} (t_k - {len(past)} {step})"))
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
                before, after = self._around_step(a.instance, fresh, out, self._set_before_read(actions, k))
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
        shift = []
        for m in sorted({m for _, m in self.history}):
            # rates: a target's history moves on at the start of its own step (plan.py)
            shift_from = [p for (s, mm), past in self.history.items() if mm == m for p in zip([s] + past[:-1], past)]
            shift.append(Action(Kind.COPY, slots=tuple(a for a, _ in reversed(shift_from)),
                                targets=tuple(b for _, b in reversed(shift_from)),
                                every=m, at=0))
        if not self.active:
            return actions                  # zero-order everywhere: the plan as it was
        # only the output derivatives some input takes (not those of a memoryless target's sources)
        used = {slot for a in out if a.kind == Kind.SET_REAL_INPUT_DERIVATIVES for slot in a.slots}
        self.derivative_gets = [replace(a, vrs=tuple(v for v, s in zip(a.vrs, a.slots) if s in used),
                                        slots=tuple(s for s in a.slots if s in used))
                                for a in self.derivative_gets if used.intersection(a.slots)]
        gets = tuple(self._rate(a, a.instance) for a in self.derivative_gets)
        return tuple(shift) + tuple(out) + gets

    def _rate(self, a: Action, instance: int) -> Action:
        """``a`` at the rate of ``instance``, at the base step where its own step ends."""
        m = self.multiples[instance]
        return replace(a, every=m, at=m - 1) if m > 1 else a

    @staticmethod
    def _set_before_read(actions: tuple[Action, ...], k: int) -> set[int]:
        """The input vrs of the instance stepping at ``actions[k]`` that the step's plan sets anew
        after that DO_STEP before it reads any output of the instance (in this step)."""
        i, reset = actions[k].instance, set()
        for a in actions[k + 1:]:
            if a.instance == i and a.kind in (Kind.GET_REAL, Kind.DO_STEP) or a.kind not in (*SETS, Kind.GET_REAL, Kind.DO_STEP):
                break
            if a.instance == i and a.kind == Kind.SET_REAL:
                reset.update(a.vrs)
        return reset

    def _around_step(self, i: int, fresh: set[int], out: list[Action],
                     set_before_read: set[int]) -> tuple[list[Action], list[Action]]:
        """The actions before and after instance i's DO_STEP; may redirect its pre-step set in ``out``.
        ``set_before_read``: its inputs set anew after the step before its outputs are read."""
        derivatives: dict[tuple, list] = {}     # (order, weights, power) -> [(vr, stencil slots, input, end)]
        redirect: dict[int, int] = {}           # input vr -> the slot of y_k (source ahead)
        after: list[tuple[int, int, int]] = []  # (vr, source slot, input): set to y_{k+1} after the step
        m = self.multiples[i]
        target = self.scenario.instances[self.names[i]].fmu
        memoryless, target_ends_inputs = target.memoryless, target.inputs_end_on_polynomial
        for c, vr, slot, index in self.inputs[i]:
            ahead = slot in fresh
            # a memoryless target's input polynomial can only show in its outputs read after its
            # step at the end value; not when the input is then the new sample (ahead) or set anew
            unseen = memoryless and (ahead or vr in set_before_read)
            signal = None if unseen else self._signal(c, ahead)
            self.signals[f"{c.target}.{c.input}"] = signal.name if signal else ("end" if ahead else "start")
            if signal is None:
                continue
            end = -1
            if ahead:
                redirect[vr] = self._sample(slot, 0, ahead, m)
                # the new sample after the step, unless the target's input is already there:
                # the interpolating line ends at it, in an FMU that takes its inputs to the
                # polynomial's end (to the last bits: y_k + H (y_{k+1} - y_k) / H), and the plan
                # remembers it as sent (the step's closing sets of it are skipped, as under the
                # zero-order hold)
                if signal.name == "interpolate" and target_ends_inputs:
                    end = slot
                else:
                    after.append((vr, slot, index))
            for order, weights in enumerate(signal.weights[1:], start=1):
                stencil = tuple(self._sample(slot, node, ahead, m) for node in signal.nodes)
                derivatives.setdefault((order, tuple(weights), order), []).append((vr, stencil, index, end))
            for order in range(1, signal.exact_orders + 1):
                derivative = self.derivative_slot[(slot, order)]
                if derivative in self.derivatives_on_bus:   # the output at t_k: y_k's partner
                    derivative = self._sample(derivative, 0 if ahead else 1, ahead, m)
                stencil = (derivative,)
                derivatives.setdefault((order, (1.0,), 0), []).append((vr, stencil, index, end))
        if redirect:
            # gauss-seidel: the Real set right before this step (among its sets of each type)
            # takes y_k from the history
            k = len(out) - 1
            while k >= 0 and out[k].kind in SETS and out[k].instance == i and out[k].kind != Kind.SET_REAL:
                k -= 1
            last = out[k] if k >= 0 else None
            if last is None or last.kind != Kind.SET_REAL or last.instance != i:
                raise AssertionError("a source can only be ahead of a target that is set right before its step")
            # never skipped: the input is then y_k exactly, whatever the plan remembers of it
            out[k] = replace(last, slots=tuple(redirect.get(v, s) for v, s in zip(last.vrs, last.slots)),
                             skip=Skip.NEVER)
        before = [self._rate(Action(Kind.SET_REAL_INPUT_DERIVATIVES, i, tuple(v for v, _, _, _ in items),
                                    tuple(s for _, stencil, _, _ in items for s in stencil),
                                    inputs=tuple(k for _, _, k, _ in items), order=order, weights=weights,
                                    power=power, ends=tuple(e for *_, e in items) if any(e >= 0 for *_, e in items)
                                    else ()), i)
                  for (order, weights, power), items in sorted(derivatives.items())]
        post = [self._rate(Action(Kind.SET_REAL, i, tuple(v for v, _, _ in after), tuple(s for _, s, _ in after),
                                  inputs=tuple(k for _, _, k in after)), i)] if after else []
        return before, post

    def after_initialize(self) -> tuple[Action, ...]:
        """The history filled with the sample at t0 (as if the signal had been constant before),
        and the first output derivatives."""
        pairs = [(s, p) for (s, _), past in self.history.items() for p in past]
        fill = (Action(Kind.COPY, slots=tuple(s for s, _ in pairs), targets=tuple(p for _, p in pairs)),) \
            if pairs else ()
        return fill + tuple(self.derivative_gets)


@dataclass(frozen=True)
class Jacobi:
    name = "jacobi"

    def plan(self, scenario: Scenario) -> CallPlan:
        schedule = feedthrough_schedule(scenario)
        names = list(scenario.instances)
        slot_names, record_slots, constants, changing = _record_slots(scenario, schedule, names)
        steps = tuple(Action(Kind.DO_STEP, i) for i in range(len(names)))
        holds = _Holds(scenario, schedule, names, slot_names, self.name)
        step = holds.step(_rated(scenario, names, steps + schedule.full))
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(schedule.input_index),
                        initialize=schedule.full,
                        after_initialize=schedule.full + tuple(constants) + holds.after_initialize(),
                        step=step, record=_rated(scenario, names, schedule.record + tuple(changing)),
                        record_slots=tuple(record_slots),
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
        slot_names, record_slots, constants, changing = _record_slots(scenario, schedule, names)
        # An FMU's connected inputs are set right before its step (one call per type) ...
        inputs: dict[int, list[tuple[str, str, int, int]]] = {i: [] for i in range(len(names))}
        for (target, input_), source in schedule.source_of.items():
            inputs[names.index(target)].append((target, input_, schedule.slot_of[source],
                                                schedule.input_index[(target, input_)]))
        # ... and its outputs got right after, where the feedthrough pass at t_k + H does not get
        # them again or an FMU stepping later reads them first.
        refreshed = {slot for a in schedule.feedthrough if a.kind in GETS for slot in a.slots}
        position = {i: k for k, i in enumerate(order)}
        after_step: dict[int, list[Action]] = {i: [] for i in range(len(names))}
        for action in schedule.full:
            if action.kind not in GETS:
                continue
            read_later = {slot for j in order if position[j] > position[action.instance]
                          for _, _, slot, _ in inputs[j]}
            if any(slot not in refreshed or slot in read_later for slot in action.slots):
                after_step[action.instance].append(action)
        # A slower FMU (m > 1) steps at the end of its own step: its inputs from FMUs stepping
        # after it would then be one base step old, so those are set at the start of its step
        # instead, right after the exchange at its previous point (rates: module docstring).
        source_index = {schedule.slot_of[source]: names.index(source[0]) for source in schedule.source_of.values()}
        set_after: dict[int, list[tuple[str, str, int, int]]] = {}
        for i in order:
            if scenario.multiple(names[i]) > 1:
                late = [item for item in inputs[i] if position[source_index[item[2]]] >= position[i]]
                inputs[i] = [item for item in inputs[i] if item not in late]
                set_after[i] = late
        step: list[Action] = []
        for i in order:
            # one set per type; skipped when unchanged since the last pass (e.g. a plant's torques)
            step += typed_sets(scenario, names, inputs[i], skip=Skip.UNCHANGED_INPUTS)
            step.append(Action(Kind.DO_STEP, i))
            step += after_step[i]
        for a in schedule.feedthrough:
            if a.kind in SETS:
                step.append(Action(a.kind, a.instance, a.vrs, a.slots, skip=Skip.UNCHANGED_INPUTS, inputs=a.inputs))
            else:
                step.append(Action(a.kind, a.instance, a.vrs, a.slots,
                                   skip=Skip.FRESH_OUTPUTS if self.skip_fresh_gets else Skip.NEVER))
        for i, late in set_after.items():
            step += typed_sets(scenario, names, late, skip=Skip.UNCHANGED_INPUTS)
        holds = _Holds(scenario, schedule, names, slot_names, self.name)
        step = holds.step(_rated(scenario, names, step))
        return CallPlan(self.name, tuple(names), tuple(slot_names), len(schedule.input_index),
                        initialize=schedule.full,
                        after_initialize=schedule.full + tuple(constants) + holds.after_initialize(),
                        step=step, record=_rated(scenario, names, schedule.record + tuple(changing)),
                        record_slots=tuple(record_slots),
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
        schedule = feedthrough_schedule(scenario) if self.initial_exchange else None
        slot_names = schedule.slot_names if schedule else []
        # connected outputs, per instance and type (in order of first appearance) in contiguous slots
        gets, out_slot = typed_gets(scenario, names, [(c.source, c.output) for c in scenario.connections],
                                    slot_names)
        # the values transferred at the last point: what the next step's inputs are set from;
        # libcosim transfers a connection when the base step counter is a multiple of the least
        # common multiple of its FMUs' decimation factors (L), so one transferred slot per L
        multiples = {n: scenario.multiple(n) for n in names}
        period = [math.lcm(multiples[c.source], multiples[c.target]) for c in scenario.connections]
        src_slot: dict[tuple[str, str, int], int] = {}
        for inst, var in out_slot:
            for L in sorted({L for c, L in zip(scenario.connections, period) if (c.source, c.output) == (inst, var)}):
                src_slot[(inst, var, L)] = len(slot_names)
                slot_names.append(f"{inst}.{var} (transferred{f' every {L} steps' if L > 1 else ''})")
        transfer = tuple(Action(Kind.COPY, slots=tuple(out_slot[(i, v)] for i, v, LL in src_slot if LL == L),
                                targets=tuple(slot for (_, _, LL), slot in src_slot.items() if LL == L),
                                every=L, at=L - 1)
                         for L in sorted({L for _, _, L in src_slot}))
        sets = tuple(typed_sets(scenario, names, [(c.target, c.input, src_slot[(c.source, c.output, L)], k)
                                                  for k, (c, L) in enumerate(zip(scenario.connections, period))]))
        # recorded variables are read from the FMUs at each recorded point
        record, record_slot = typed_gets(scenario, names, scenario.fmu_record, slot_names)
        record_slots = [record_slot[item] for item in scenario.fmu_record]
        initialize = schedule.full if schedule else ()
        after_initialize = (schedule.full if schedule else ()) + tuple(gets) + (transfer if schedule else ())
        # rates: an FMU sets its inputs and steps when its step starts, is read when it ends
        steps = _rated(scenario, names, (Action(Kind.DO_STEP, i) for i in range(len(names))), at_start=True)
        gets = _rated(scenario, names, gets)
        record = list(_rated(scenario, names, record))
        if self.inputs_before_record:
            after_initialize += sets
            step = steps + gets + transfer + _rated(scenario, names, sets)   # for the next step
        else:
            step = _rated(scenario, names, sets, at_start=True) + steps + gets + transfer
        nanoseconds = self.initial_exchange if self.nanosecond_time is None else self.nanosecond_time
        holds = sorted({held(scenario, c) for c in scenario.connections} - {"zero-order"})
        warnings = [f"once-per-step (libcosim's, ecos' and fmpy.ssp's exchange) holds every input constant: the "
                    f"scenario's hold {', '.join(holds)} is not applied"] if holds else []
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
