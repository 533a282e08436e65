"""The call plan: a co-simulation algorithm stated as plain data.

A coupling algorithm (:mod:`robofmu.cosim.coupling`) turns a scenario into a
:class:`CallPlan`; a loop (:mod:`robofmu.cosim.loops`) executes it over FMU instances, and
the study's theory (:mod:`robofmu.study.model_loop`) over the models' own step maps. The plan
knows instances by index, variables by value reference and values by their slot in one value
bus (a float64 array); nothing in it is specific to a model.

Phases (each a tuple of :class:`Action`):

* ``initialize``: after fmi2EnterInitializationMode, before fmi2ExitInitializationMode;
* ``after_initialize``: right after fmi2ExitInitializationMode (the state at t0);
* ``step``: one communication step t_k -> t_k + H;
* ``record``: before a recorded point (every ``record_every``-th step, and t0) is copied
  from the bus slots ``record_slots``.

Action kinds (:class:`Kind`) and the rules every executor applies:

* ``GET_REAL``: fmi2GetReal of ``vrs`` into the bus ``slots`` (contiguous, ascending);
* ``SET_REAL``: fmi2SetReal of ``vrs`` with the values of the bus ``slots``; every value set
  is remembered as the value last sent to that input (``inputs``: one index per value into
  the plan's memory of ``n_inputs`` sent values);
* ``GET_INTEGER`` / ``GET_BOOLEAN`` / ``GET_STRING``, ``SET_INTEGER`` / ``SET_BOOLEAN`` /
  ``SET_STRING``: the same for the other FMI types (fmi2GetInteger serves Integer and
  Enumeration; :data:`GET`, :data:`SET` by type). On the bus every type is a double
  (:mod:`robofmu.cosim.fmi_types`): an Integer as itself, a Boolean as 0.0 / 1.0 (a set sends
  fmi2True for any value but 0.0), a String as the index of its text in the executor's string
  table (0: the empty string; new texts are appended in the order they are got, so every
  executor numbers them alike);
* ``DO_STEP``: fmi2DoStep of the instance over [t_k, t_k + H] (see :class:`Clock`); actions of
  a step before its first DO_STEP happen at t_k, later ones at t_k + H. An FMU that returns
  fmi2Discard and says fmi2Terminated (fmi2GetBooleanStatus) asks to stop: the rest of the step
  runs without that instance's sets, steps and derivative calls (FMI 2.0 allows only gets
  then), the point t_k + H is recorded whatever ``record_every`` says, and the executor ends
  the run there, reporting the instance;
* ``COPY``: bus ``targets`` = bus ``slots`` (a transfer, no FMI call); the pairs are copied in
  order, so one copy can shift a history (oldest pair first);
* ``SET_REAL_INPUT_DERIVATIVES``: fmi2SetRealInputDerivatives of ``vrs``, every value of
  derivative ``order``, each value a stencil over the bus: value j =
  (sum_m ``weights[m]`` bus[``slots[j * w + m]``]) / h^``power`` (w = len(weights), h the step
  size; the sum in the order of the weights, starting from 0.0, so that every executor computes
  the same bits). FMI 2.0: the derivatives apply to the next fmi2DoStep only and the FMU may
  take its inputs to their value at the step's end, so the values last sent to ``inputs`` are
  forgotten (a later set of them is never skipped), except where ``ends`` (one per value, or
  empty) names the bus slot whose value the input holds at the step's end (-1: forgotten),
  which is then remembered as sent. Real inputs only: a hold has no meaning for an Integer,
  Boolean or String;
* ``GET_REAL_OUTPUT_DERIVATIVES``: fmi2GetRealOutputDerivatives of ``vrs``, derivative
  ``order``, into the bus ``slots`` (contiguous, ascending).

Skip rules (:class:`Skip`), stated on the values so that a skipped call provably changes
nothing an FMU sees:

* ``UNCHANGED_INPUTS`` (a set): skipped when every value equals the value last sent to its input;
* ``FRESH_OUTPUTS`` (a get): skipped when every slot was got after the instance's last executed
  set or step.

After every step the whole bus must be finite (else the run diverged at t_k + H).

Rates (multi-rate plans; every action has ``every`` = m >= 1 and ``at`` in 0..m-1, default 1
and 0): in the ``step`` and ``record`` phases an action runs at base step k (t_k -> t_k + H)
only when k mod m = ``at``; the other phases run every action. A DO_STEP with m > 1 steps
its instance over its own step [t_j, t_j + m H] with j = k - ``at`` (under the nanosecond clock
t_j rounded to whole ns and the step size m times the rounded H). So an instance whose
communication points are every m-th base point exchanges (sets, steps, gets) only at those
base steps, and the executors spend nothing but one comparison per action on the others.
A plan's :attr:`CallPlan.period` (the least common multiple of the ``every`` of its step
actions) is the length in base steps after which the pattern repeats.

The input derivatives are how the master's holds reach the FMUs (:mod:`robofmu.cosim.coupling`,
:mod:`robomodels.holds`): a hold is history COPYs, a stencil per input and the output-derivative
gets, nothing an executor needs to know about holds. For later issues the enum stays open:
new kinds or fields here and a ``case`` in each executor; an executor refuses a kind it does not
know (the C loop with RUN_UNSUPPORTED, the Python loop with the same error).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum


class Kind(IntEnum):
    GET_REAL = 0
    SET_REAL = 1
    DO_STEP = 2
    COPY = 3
    SET_REAL_INPUT_DERIVATIVES = 4
    GET_REAL_OUTPUT_DERIVATIVES = 5
    GET_INTEGER = 6          # Integer and Enumeration (fmi2GetInteger)
    SET_INTEGER = 7
    GET_BOOLEAN = 8
    SET_BOOLEAN = 9
    GET_STRING = 10
    SET_STRING = 11


MAX_DERIVATIVE_ORDER = 2          # what the executors pass on (robomodels.holds.MAX_INPUT_ORDER)

# The get and set of each FMI type (robofmu.cosim.fmi_types: an Enumeration is an fmi2Integer).
GET = {"Real": Kind.GET_REAL, "Integer": Kind.GET_INTEGER, "Enumeration": Kind.GET_INTEGER,
       "Boolean": Kind.GET_BOOLEAN, "String": Kind.GET_STRING}
SET = {"Real": Kind.SET_REAL, "Integer": Kind.SET_INTEGER, "Enumeration": Kind.SET_INTEGER,
       "Boolean": Kind.SET_BOOLEAN, "String": Kind.SET_STRING}
GETS = frozenset(GET.values())
SETS = frozenset(SET.values())


class Skip(IntEnum):
    NEVER = 0
    UNCHANGED_INPUTS = 1
    FRESH_OUTPUTS = 2


class Clock(IntEnum):
    """How a step's time and size are computed from its index k."""

    NOMINAL = 0       # t_k = start + k H, step size H
    NANOSECONDS = 1   # libcosim: t_k and t_k + H rounded to whole ns, step size their difference


@dataclass(frozen=True)
class Action:
    kind: Kind
    instance: int = -1
    vrs: tuple[int, ...] = ()
    slots: tuple[int, ...] = ()
    targets: tuple[int, ...] = ()        # COPY: the slots written
    skip: Skip = Skip.NEVER
    inputs: tuple[int, ...] = ()         # SET_REAL(_INPUT_DERIVATIVES): index of each value in the sent-values memory
    order: int = 0                       # derivative actions: the derivative's order
    weights: tuple[float, ...] = ()      # SET_REAL_INPUT_DERIVATIVES: the stencil over each value's slots
    power: int = 0                       # SET_REAL_INPUT_DERIVATIVES: the stencil is divided by h^power
    ends: tuple[int, ...] = ()           # SET_REAL_INPUT_DERIVATIVES: per value the slot the input ends at, or -1
    every: int = 1                       # rates: runs at base steps k with k mod every == at
    at: int = 0

    def __str__(self) -> str:
        if self.kind == Kind.COPY:
            rate = f" (every {self.every} steps, at {self.at})" if self.every > 1 else ""
            return f"COPY {list(self.slots)} -> {list(self.targets)}{rate}"
        what = f"{self.kind.name} #{self.instance}"
        if self.every > 1:
            what += f" (every {self.every} steps, at {self.at})"
        if self.kind == Kind.DO_STEP:
            return what
        if self.kind == Kind.SET_REAL_INPUT_DERIVATIVES:
            per = len(self.weights)
            stencils = [list(self.slots[j * per:(j + 1) * per]) for j in range(len(self.vrs))]
            scale = f" / h^{self.power}" if self.power else ""
            ends = f" ends {list(self.ends)}" if self.ends else ""
            return f"{what} order {self.order} vr {list(self.vrs)} = {list(self.weights)} . slots {stencils}{scale}{ends}"
        if self.kind == Kind.GET_REAL_OUTPUT_DERIVATIVES:
            return f"{what} order {self.order} vr {list(self.vrs)} slots {list(self.slots)}"
        skip = f" skip if {self.skip.name.lower()}" if self.skip else ""
        return f"{what} vr {list(self.vrs)} slots {list(self.slots)}{skip}"


@dataclass(frozen=True)
class CallPlan:
    algorithm: str                       # e.g. "jacobi", "gauss-seidel", "once-per-step"
    instances: tuple[str, ...]           # instance names by index
    slot_names: tuple[str, ...]          # "instance.variable" of each bus slot (for messages)
    n_inputs: int
    initialize: tuple[Action, ...]
    after_initialize: tuple[Action, ...]
    step: tuple[Action, ...]
    record: tuple[Action, ...]
    record_slots: tuple[int, ...]
    clock: Clock = Clock.NOMINAL
    notes: dict = field(default_factory=dict, compare=False)   # what the algorithm wants to say (e.g. order)

    @property
    def n_slots(self) -> int:
        return len(self.slot_names)

    @property
    def period(self) -> int:
        """Base steps after which the step phase's pattern of rates repeats (1: single rate)."""
        return math.lcm(*(a.every for a in (*self.step, *self.record)), 1)

    @property
    def phases(self) -> dict[str, tuple[Action, ...]]:
        return {"initialize": self.initialize, "after_initialize": self.after_initialize,
                "step": self.step, "record": self.record}

    def check(self) -> "CallPlan":
        """Raise ValueError if the plan breaks a rule the executors rely on; returns the plan."""
        n = len(self.instances)
        for phase, actions in self.phases.items():
            for a in actions:
                where = f"{self.algorithm} plan, {phase}: {a}"
                if a.kind == Kind.COPY:
                    if len(a.slots) != len(a.targets) or a.instance != -1:
                        raise ValueError(f"{where}: a copy needs as many targets as slots, no instance")
                elif not 0 <= a.instance < n:
                    raise ValueError(f"{where}: no instance {a.instance}")
                if a.kind in GETS | SETS | {Kind.GET_REAL_OUTPUT_DERIVATIVES} and len(a.vrs) != len(a.slots):
                    raise ValueError(f"{where}: one slot per value reference")
                if a.kind in GETS | {Kind.GET_REAL_OUTPUT_DERIVATIVES} and \
                        list(a.slots) != list(range(a.slots[0], a.slots[0] + len(a.slots))):
                    raise ValueError(f"{where}: a get fills contiguous slots")
                if a.kind in (Kind.SET_REAL_INPUT_DERIVATIVES, Kind.GET_REAL_OUTPUT_DERIVATIVES):
                    if not 1 <= a.order <= MAX_DERIVATIVE_ORDER:
                        raise ValueError(f"{where}: derivative order must be 1 to {MAX_DERIVATIVE_ORDER}")
                    if phase == "initialize":
                        raise ValueError(f"{where}: no derivative calls in initialisation mode")
                if a.kind == Kind.SET_REAL_INPUT_DERIVATIVES:
                    if not a.weights or len(a.slots) != len(a.vrs) * len(a.weights):
                        raise ValueError(f"{where}: one stencil of len(weights) slots per value reference")
                    if len(a.inputs) != len(a.vrs):
                        raise ValueError(f"{where}: one sent-values index per value")
                    if not 0 <= a.power <= MAX_DERIVATIVE_ORDER:
                        raise ValueError(f"{where}: the stencil's power of h must be 0 to {MAX_DERIVATIVE_ORDER}")
                    if a.ends and (len(a.ends) != len(a.vrs) or any(not -1 <= e < self.n_slots for e in a.ends)):
                        raise ValueError(f"{where}: ends needs one slot (or -1) per value")
                elif a.ends:
                    raise ValueError(f"{where}: only a SET_REAL_INPUT_DERIVATIVES has ends")
                if a.kind in SETS and len(a.inputs) != len(a.slots):
                    raise ValueError(f"{where}: one sent-values index per value")
                if a.kind == Kind.DO_STEP and phase != "step":
                    raise ValueError(f"{where}: fmi2DoStep belongs to the step phase")
                if not (isinstance(a.every, int) and a.every >= 1 and 0 <= a.at < a.every):
                    raise ValueError(f"{where}: a rate needs every >= 1 and 0 <= at < every")
                if any(not 0 <= s < self.n_slots for s in (*a.slots, *a.targets)):
                    raise ValueError(f"{where}: slot out of range")
                if any(not 0 <= i < self.n_inputs for i in a.inputs):
                    raise ValueError(f"{where}: sent-values index out of range")
                if a.skip == Skip.UNCHANGED_INPUTS and a.kind not in SETS or \
                        a.skip == Skip.FRESH_OUTPUTS and a.kind not in GETS:
                    raise ValueError(f"{where}: skip rule does not fit the action")
        return self

    def describe(self) -> str:
        """The plan as text, one action a line."""
        lines = [f"{self.algorithm} ({self.clock.name.lower()} time); instances: "
                 + ", ".join(f"#{i} {name}" for i, name in enumerate(self.instances))]
        for phase, actions in self.phases.items():
            lines.append(f"{phase}:")
            lines += [f"  {a}" for a in actions] or ["  (nothing)"]
        return "\n".join(lines)
