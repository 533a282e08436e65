"""FMU authoring layer over pythonfmu 0.7: :class:`RobotFmu`.

Every robofmu FMU is a thin subclass of :class:`RobotFmu`. The layer adds what
pythonfmu leaves out and what users importing the FMUs into other tools need:

* vector variables with structured names (``q[1]``, ``q[2]``), each with a unit and a
  description, and ``UnitDefinitions``; a vector parameter is a numpy array, a vector
  input or output a Python list of floats of fixed length (the values the model reads and
  writes every step: see the comment above :meth:`RobotFmu.get_real`);
* ``ModelStructure/Outputs`` with each output's real input dependencies and
  ``ModelStructure/InitialUnknowns`` (pythonfmu writes neither);
* outputs computed from the current state and inputs whenever they are read,
  so a direct-feedthrough output is right after ``fmi2SetReal`` at a
  communication point, with no ``fmi2DoStep`` in between;
* fail-loud initialisation and stepping: a bad parameter or a non-finite state
  gives ``fmi2Error`` with a log message that names the variable; a parameter rejected by
  ``setup()`` is logged as ``invalid parameter: ...`` (:data:`INVALID_PARAMETER`), which the
  master reports as bad input, not as a failed run. (pythonfmu 0.7's binary reports any
  Python exception as fmi2Fatal; ``robofmu build`` installs a small shim,
  ``robofmu/build/fmi_shim.c``, that reports it as fmi2Error.)
* input derivatives (FMI 2.0 section 4.2.1): every FMU with inputs declares
  ``canInterpolateInputs="true"``; ``fmi2SetRealInputDerivatives`` of orders 1 and 2 gives an
  input the polynomial :func:`robomodels.holds.taylor` over the next step only (a new
  ``fmi2SetReal`` of the input resets it), the model integrates with it
  (:meth:`RobotFmu.step_inputs`), and after the step the input holds its value at the step's
  end. A model whose outputs have known time derivatives declares ``output_derivative_order``
  (``maxOutputDerivativeOrder``) and implements :meth:`RobotFmu.output_derivatives`, read by
  ``fmi2GetRealOutputDerivatives``. pythonfmu 0.7 offers neither call: the shim in front of its
  binary (``robofmu/build/fmi_shim.c``) turns them into fmi2SetReal / fmi2GetReal of hidden
  value references (:func:`derivative_vr`) that only this class answers;
* what the study may ask the model (:mod:`robofmu.study.models`): a class names its
  ``role`` ("plant", "observer", "controller", "reference") and its ``study`` interface
  (``"module:Class"``, a class of the model math that is built from the FMU's parameter
  values), written into the model description as a vendor annotation
  ``<Tool name="robofmu"><Study role=... interface=.../></Tool>``, which the
  co-simulation core carries as opaque data.

A model declares its variables in ``__init__`` and implements

* ``setup()``: validate parameters (raise :class:`ModelError`), do the design
  computations and set the initial state;
* ``compute_outputs()``: fill the outputs from state, inputs and time (``self.y[:] = values``:
  the lists keep their identity and length);
* ``advance(t, h)``: integrate the state over ``[t, t+h]``, inputs held or, when the master gave
  input derivatives, as :meth:`RobotFmu.step_inputs` says.
"""
from __future__ import annotations

import math
from functools import partial
from itertools import repeat
from operator import getitem
from typing import Iterable, Sequence
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real, String
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from robomodels.errors import ModelError
from robomodels.holds import MAX_INPUT_ORDER, taylor, taylor_of

# The log message of a parameter rejected by setup() starts so (robofmu.cosim.master reads it).
INVALID_PARAMETER = "invalid parameter: "

# Unit name -> exponents of the SI base units (FMI 2.0 section 2.2.2).
UNITS: dict[str, dict[str, int]] = {
    "1": {},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "1/s2": {"s": -2},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "kg": {"kg": 1},
    "kg.m": {"kg": 1, "m": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "N": {"kg": 1, "m": 1, "s": -2},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "N.m.s2/rad": {"kg": 1, "m": 2, "rad": -1},
}


# Hidden value references of the derivative calls (keep in sync with fmi_shim.c, DERIVATIVE_SHIFT):
# the derivative of order d of the variable with value reference vr is (d << 28) | vr.
DERIVATIVE_SHIFT = 28
PLAIN_VR_LIMIT = 1 << DERIVATIVE_SHIFT


def derivative_vr(vr: int, order: int) -> int:
    """The hidden value reference of the ``order``-th time derivative of variable ``vr``: what the
    shim passes to fmi2SetReal / fmi2GetReal for fmi2SetRealInputDerivatives /
    fmi2GetRealOutputDerivatives."""
    return (order << DERIVATIVE_SHIFT) | vr


class RobotFmu(Fmi2Slave):
    """Base class of all robofmu FMUs (see module docstring)."""

    n_joints = 2
    role: str | None = None      # what the model is to the study: plant, observer, controller, reference
    study: str | None = None     # "module:Class" of its study interface (robofmu.study.models)
    output_derivative_order = 0  # maxOutputDerivativeOrder: output_derivatives(order) answers 1 .. this

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.time = 0.0
        self._getters: dict[int, object] = {}
        self._setters: dict[int, object] = {}
        self._elements: dict[int, tuple[list, int]] = {}  # vr -> (list, index) of vector inputs/outputs
        self._get_plans: dict[tuple, object] = {}  # vrs -> batched access, see get_real
        self._set_plans: dict[tuple, object] = {}
        self._units: dict[int, str] = {}
        self._dependencies: dict[str, tuple[str, ...]] = {}
        self._names_by_base: dict[str, list[str]] = {}
        self._output_vrs: set[int] = set()
        self._element_of: dict[int, tuple[str, int | None]] = {}   # vr -> (base name, index or None)
        self._input_vrs_by_base: dict[str, list[int]] = {}
        # Input derivatives (FMI 2.0 section 4.2.1), by hidden value reference (derivative_vr):
        # for the next step, and the inputs they are for; after that step, the last step's and
        # the inputs still to be taken to its end (those not set anew since). Kept in sets and
        # dicts updated by C-level calls: a step costs few Python operations.
        self._derivatives: dict[int, float] = {}
        self._derived_inputs: set[int] = set()
        self._ended: dict[int, float] = {}
        self._to_advance: set[int] = set()
        self._moving = False        # either set non-empty: the one test on the zero-order hot paths
        self._end_step = 0.0
        self._base_of: dict[int, int] = {}                  # hidden -> input vr
        self._hidden_of: dict[int, tuple[int, ...]] = {}    # input vr -> its hidden vrs, orders 1 ..
        self._step_input_layouts: dict[tuple, tuple] = {}
        self._feedthrough_vrs: frozenset[int] | None = None   # inputs some output depends on directly
        self._in_initialization = True
        self._outputs_stale = True

    # ----------------------------------------------------------- declaration
    def _declare(self, name: str, causality: Fmi2Causality, variability: Fmi2Variability,
                 initial, unit: str, description: str, size: int | None, start) -> None:
        if unit not in UNITS:
            raise KeyError(f"unit {unit!r} of {name} is not in robofmu.authoring.robot_fmu.UNITS")
        if size is None:
            setattr(self, name, float(start))
            names = [name]
            getters = [partial(getattr, self, name)]
            setters = [partial(setattr, self, name)]
        else:
            values = np.broadcast_to(np.asarray(start, dtype=float), (size,)).copy()
            if causality != Fmi2Causality.parameter:
                values = values.tolist()
            setattr(self, name, values)
            names = [f"{name}[{i + 1}]" for i in range(size)]
            getters = [partial(getitem, values, i) for i in range(size)]
            setters = [partial(values.__setitem__, i) for i in range(size)]
        self._names_by_base[name] = names
        for i, (full_name, get, set_) in enumerate(zip(names, getters, setters)):
            element_description = description if size is None else f"{description} (joint/link {i + 1})"
            var = Real(full_name, causality=causality, variability=variability, initial=initial,
                       description=element_description, getter=get, setter=set_)
            self.register_variable(var, nested=False)
            vr = var.value_reference
            self._getters[vr] = get
            self._setters[vr] = set_
            if size is not None and isinstance(values, list):
                self._elements[vr] = (values, i)
            self._units[vr] = unit
            self._element_of[vr] = (name, None if size is None else i)
            if causality == Fmi2Causality.output:
                self._output_vrs.add(vr)
            if causality == Fmi2Causality.input:
                self._input_vrs_by_base.setdefault(name, []).append(vr)
                self._hidden_of[vr] = tuple(derivative_vr(vr, order) for order in range(1, MAX_INPUT_ORDER + 1))
                self._base_of.update((hidden, vr) for hidden in self._hidden_of[vr])

    def parameter(self, name: str, start, unit: str, description: str, size: int | None = None) -> None:
        """A fixed parameter (scalar, or a vector of ``size`` elements named ``name[i]``)."""
        self._declare(name, Fmi2Causality.parameter, Fmi2Variability.fixed, Fmi2Initial.exact,
                      unit, description, size, start)

    def string_parameter(self, name: str, start: str, description: str) -> None:
        setattr(self, name, start)
        self._names_by_base[name] = [name]
        self.register_variable(String(name, causality=Fmi2Causality.parameter,
                                      variability=Fmi2Variability.fixed, initial=Fmi2Initial.exact,
                                      description=description), nested=False)

    def integrator_parameters(self, h_int: float = 1e-3) -> None:
        """The ``h_int`` and ``integrator`` parameters of an observer FMU (robomodels.integrate)."""
        self.parameter("h_int", h_int, "s", "Largest internal step of the rk4 integrator")
        self.string_parameter("integrator", "rk4",
                              "Observer integration over a communication step: 'rk4' (substeps <= h_int) "
                              "or 'euler' (one forward-Euler step per communication step, as a "
                              "discrete-time observer on a controller would run)")

    def input(self, name: str, unit: str, description: str, size: int | None = None, start=0.0) -> None:
        self._declare(name, Fmi2Causality.input, Fmi2Variability.continuous, None,
                      unit, description, size, start)

    def output(self, name: str, unit: str, description: str, depends_on: Iterable[str] = (),
               size: int | None = None) -> None:
        """An output; ``depends_on`` names the inputs it depends on directly (feedthrough)."""
        self._declare(name, Fmi2Causality.output, Fmi2Variability.continuous, None,
                      unit, description, size, 0.0)
        self._dependencies[name] = tuple(depends_on)

    # ----------------------------------------------------- model description
    def to_xml(self, model_options: dict[str, str] = dict()) -> Element:
        root = super().to_xml(model_options)
        cosimulation = root.find("CoSimulation")
        if self._input_vrs_by_base:       # fmi2SetRealInputDerivatives, orders 1 .. MAX_INPUT_ORDER
            cosimulation.set("canInterpolateInputs", "true")
        if self.output_derivative_order:
            cosimulation.set("maxOutputDerivativeOrder", str(self.output_derivative_order))
        variables = list(self.vars.values())
        index_of = {v.name: i + 1 for i, v in enumerate(variables)}
        for element, var in zip(root.find("ModelVariables"), variables):
            if var.value_reference in self._units:
                element.find("Real").set("unit", self._units[var.value_reference])

        units = Element("UnitDefinitions")
        for unit_name in sorted(set(self._units.values())):
            unit = SubElement(units, "Unit", name=unit_name)
            SubElement(unit, "BaseUnit", {k: str(v) for k, v in UNITS[unit_name].items()})
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, units)

        if self.role or self.study:
            # FMI 2.0 orders VendorAnnotations after DefaultExperiment, before ModelVariables
            annotations = Element("VendorAnnotations")
            tool = SubElement(annotations, "Tool", name="robofmu")
            attributes = {"role": self.role} if self.role else {}
            if self.study:
                attributes["interface"] = self.study
            SubElement(tool, "Study", attributes)
            root.insert(list(root).index(root.find("ModelVariables")), annotations)

        root.remove(root.find("ModelStructure"))
        structure = SubElement(root, "ModelStructure")
        outputs = SubElement(structure, "Outputs")
        initial_unknowns = SubElement(structure, "InitialUnknowns")
        parameters = [index_of[v.name] for v in variables if v.causality == Fmi2Causality.parameter]
        for base, inputs in self._dependencies.items():
            input_indices = sorted(index_of[n] for b in inputs for n in self._names_by_base[b])
            for name in self._names_by_base[base]:
                SubElement(outputs, "Unknown", index=str(index_of[name]),
                           dependencies=" ".join(map(str, input_indices)))
                # At initialisation an output may also depend on the (exact) parameters.
                SubElement(initial_unknowns, "Unknown", index=str(index_of[name]),
                           dependencies=" ".join(map(str, sorted(input_indices + parameters))))
        return root

    # ------------------------------------------------------- model interface
    def setup(self) -> None:
        """Validate parameters, do design computations, set the initial state."""

    def compute_outputs(self) -> None:
        raise NotImplementedError

    def advance(self, t: float, h: float) -> None:
        """Integrate the state over [t, t+h], the inputs as :meth:`step_inputs` says."""

    def output_derivatives(self, order: int) -> dict:
        """The ``order``-th time derivatives of the outputs now (1 <= order <=
        ``output_derivative_order``), by output base name (a float or a sequence per vector)."""
        raise NotImplementedError

    # ------------------------------------------------------- input derivatives
    def input_polynomials(self, names: tuple[str, ...]):
        """The inputs ``names`` over the next step as polynomials (:func:`robomodels.holds.taylor`):
        None when none of them was given derivatives for this step (they are held: read them as
        they are), else per name (values as set, first derivatives, half second derivatives),
        three lists (of one element for a scalar input)."""
        if not self._moving or not self._derived_inputs:
            return None
        layout = self._step_input_layouts.get(names)
        if layout is None:
            layout = self._step_input_layouts[names] = self._step_input_layout(names)
        groups_of, members = layout
        if members.isdisjoint(self._derived_inputs):
            return None
        get, zeros, half = self._derivatives.get, repeat(0.0), (0.5).__mul__
        return [(getattr(self, name)[:] if vector else [getattr(self, name)], list(map(get, first, zeros)),
                 list(map(half, map(get, second, zeros))))
                for name, vector, first, second in groups_of]

    def step_inputs(self, names: tuple[str, ...], t: float):
        """The inputs ``names`` over the step from ``t``: None when none of them was given
        derivatives for this step (they are held: read them as they are), else a function of the
        time s returning a list per name of its values at s (:func:`robomodels.holds.taylor`; one
        element for a scalar input). Values are cached per s (an RK4 substep asks for three)."""
        groups = self.input_polynomials(names)
        if groups is None:
            return None
        cache: dict[float, list] = {t: [u for u, _, _ in groups]}     # w = 0: the values as set

        def at(s: float) -> list:
            values = cache.get(s)
            if values is None:
                w = s - t
                values = cache[s] = [taylor_of(u, d1, half_d2, w) for u, d1, half_d2 in groups]
            return values

        return at

    def _step_input_layout(self, names: tuple[str, ...]) -> tuple:
        groups, members = [], set()
        for name in names:
            vrs = self._input_vrs_by_base[name]
            members.update(vrs)
            groups.append((name, self._element_of[vrs[0]][1] is not None,
                           [self._hidden_of[vr][0] for vr in vrs], [self._hidden_of[vr][1] for vr in vrs]))
        return groups, frozenset(members)

    def _take_input_derivatives(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """fmi2SetRealInputDerivatives through the shim (hidden value references; the shim checked
        the orders): for the next step."""
        if not self._base_of.keys() >= set(vrs):
            self._derivative_failure(next(v for v in vrs if v not in self._base_of), "is not a derivative of an input")
        if not all(map(math.isfinite, values)):
            hidden, value = next((v, x) for v, x in zip(vrs, values) if not math.isfinite(x))
            self._derivative_failure(hidden, f"= {value}: must be finite")
        self._derivatives.update(zip(vrs, values))
        self._derived_inputs.update(map(self._base_of.__getitem__, vrs))
        self._moving = True
        self._outputs_stale = True

    def _derivative_failure(self, hidden: int, problem: str) -> None:
        order, vr = hidden >> DERIVATIVE_SHIFT, hidden & (PLAIN_VR_LIMIT - 1)
        name, index = self._element_of.get(vr, (f"value reference {vr}", None))
        element = name if index is None else f"{name}[{index + 1}]"
        error = ModelError(f"fmi2SetRealInputDerivatives: the derivative of order {order} of {element} {problem}")
        self._fail(error)
        raise error

    def _reset_input_derivatives(self, vrs: Sequence[int]) -> None:
        """A new value of an input resets its derivatives (FMI 2.0) and replaces its value at the
        last step's end."""
        derived = self._derived_inputs
        if derived and not derived.isdisjoint(vrs):
            for vr in derived.intersection(vrs):
                for hidden in self._hidden_of[vr]:
                    self._derivatives.pop(hidden, None)
            derived.difference_update(vrs)
        self._to_advance.difference_update(vrs)
        self._moving = bool(derived or self._to_advance)

    def _end_input_polynomials(self, only: frozenset[int] | None = None) -> None:
        """After a step with input derivatives each such input takes its value at the step's end
        (the derivatives applied to that step only). Done when the inputs are next needed, for the
        inputs not set anew since (a host that sets them right after the step pays nothing):
        ``only`` the inputs some output depends on when outputs are computed, all of them before
        the next step or when an input is read."""
        todo = self._to_advance if only is None else self._to_advance & only
        if not todo:
            return
        getters, setters, get, h = self._getters, self._setters, self._ended.get, self._end_step
        for vr in list(todo):
            first, second = self._hidden_of[vr]
            setters[vr](taylor(getters[vr](), get(first, 0.0), get(second, 0.0), h))
        self._to_advance.difference_update(todo)
        self._moving = bool(self._derived_inputs or self._to_advance)

    @property
    def _feedthrough_inputs(self) -> frozenset[int]:
        if self._feedthrough_vrs is None:
            self._feedthrough_vrs = frozenset(vr for inputs in self._dependencies.values() for base in inputs
                                              for vr in self._input_vrs_by_base.get(base, ()))
        return self._feedthrough_vrs

    def _output_derivative_values(self, vrs: Sequence[int]) -> list[float]:
        """fmi2GetRealOutputDerivatives through the shim: hidden value references (derivative_vr)."""
        if self._outputs_stale:
            self._refresh_outputs()
        answers: dict[int, dict] = {}
        values = []
        for hidden in vrs:
            order, vr = hidden >> DERIVATIVE_SHIFT, hidden & (PLAIN_VR_LIMIT - 1)
            try:
                if vr not in self._output_vrs:
                    raise ModelError(f"fmi2GetRealOutputDerivatives: value reference {vr} is not an output")
                if not 1 <= order <= self.output_derivative_order:
                    raise ModelError(f"fmi2GetRealOutputDerivatives: order {order} is not available "
                                     f"(maxOutputDerivativeOrder = {self.output_derivative_order})")
                if order not in answers:
                    answers[order] = self.output_derivatives(order)
            except ModelError as error:
                self._fail(error)
                raise
            name, index = self._element_of[vr]
            value = answers[order][name]
            values.append(float(value if index is None else value[index]))
        return values

    # ------------------------------------------------------------ FMI calls
    def _fail(self, error: Exception, in_setup: bool = False) -> None:
        prefix = INVALID_PARAMETER if in_setup else ""
        self.log(f"{self.instance_name}: {prefix}{error}", Fmi2Status.error)

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self.time = float(start_time)

    def enter_initialization_mode(self):
        self._in_initialization = True
        self._outputs_stale = True

    def exit_initialization_mode(self):
        try:
            self.setup()
        except ModelError as error:
            self._fail(error, in_setup=True)
            raise
        try:
            self.compute_outputs()
        except ModelError as error:
            self._fail(error)
            raise
        self._in_initialization = False
        self._outputs_stale = False

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self._moving and self._to_advance:
            self._end_input_polynomials()
        try:
            try:
                self.advance(current_time, step_size)
            except ModelError:
                raise
            except (ArithmeticError, ValueError) as error:
                # float arithmetic that left the reals (math.sin(inf), overflow in math.exp)
                raise ModelError(f"state left the finite range during the step from t = "
                                 f"{current_time:.6g} s ({error}): the integration diverged") from None
        except ModelError as error:
            # Raising (not returning False, which pythonfmu reports as fmi2Discard) makes
            # the call fail; robofmu's binary shim reports it as fmi2Error.
            self._fail(error)
            raise
        if self._moving:
            self._ended, self._to_advance = self._derivatives, self._derived_inputs
            self._derivatives, self._derived_inputs = {}, set()
            self._end_step = step_size
            self._moving = bool(self._to_advance)
        self.time = current_time + step_size
        self._outputs_stale = True
        return True

    def _refresh_outputs(self) -> None:
        if self._moving and self._to_advance:
            self._end_input_polynomials(self._feedthrough_inputs)
        if self._in_initialization:
            try:
                self.setup()  # outputs in initialisation mode follow the parameters just set
            except ModelError as error:
                self._fail(error, in_setup=True)
                raise
        try:
            self.compute_outputs()
        except ModelError as error:
            self._fail(error)
            raise
        self._outputs_stale = False

    # A host asks for the same value references step after step (a master's batched
    # exchanges), and mostly whole vectors in order. For a request of vector inputs/outputs
    # only, the plan made at the first call cuts it into runs of consecutive elements of one
    # list: a get concatenates the runs' slices, a set assigns them (one list slice per run).
    # Measured on CPython 3.11: ~10 ns a value for the runs of a VDC FMU, against 40-60 ns
    # element by element on numpy arrays (scalar boxing, item stores) and 250-500 ns for
    # each numpy slice assignment a model made to fill an array; the values themselves are
    # lists of floats because that is what the models compute (robomodels works on floats).
    # Requests with a scalar or a parameter go through pythonfmu's getters and setters.
    def _new_plan(self, plans: dict, key: tuple[int, ...]):
        """The runs of a request, cached in ``plans``: [(list, first, stop, position in the
        request)] for maximal runs of consecutive elements of one list (a whole list: first =
        None), or False when an element is a scalar or a parameter."""
        if len(plans) > 1000:   # a host that never asks the same twice: do not grow without bound
            plans.clear()
        runs: list[list] = []
        for position, vr in enumerate(key):
            element = self._elements.get(vr)
            if element is None:
                plans[key] = False
                return False
            values, index = element
            last = runs[-1] if runs else None
            if last is not None and last[0] is values and last[2] == index:
                last[2] += 1
            else:
                runs.append([values, index, index + 1, position])
        plan = plans[key] = [(values, None, stop, position) if first == 0 and stop == len(values)
                             else (values, first, stop, position) for values, first, stop, position in runs]
        return plan

    def get_real(self, vrs: Sequence[int]) -> list[float]:
        if self._outputs_stale:
            self._refresh_outputs()
        if self._moving and not self._to_advance.isdisjoint(vrs):   # a host reading an input
            self._end_input_polynomials()
        key = tuple(vrs)
        plan = self._get_plans.get(key)
        if plan is None:
            plan = self._new_plan(self._get_plans, key)
        if plan is False:
            getters = self._getters
            try:
                return [getters[vr]() for vr in vrs]
            except KeyError:    # the shim's fmi2GetRealOutputDerivatives: only hidden references
                if vrs[0] >= PLAIN_VR_LIMIT:
                    return self._output_derivative_values(vrs)
                raise
        out: list[float] = []
        for values, first, stop, _ in plan:
            out += values if first is None else values[first:stop]
        return out

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        key = tuple(vrs)
        plan = self._set_plans.get(key)
        if plan is None:
            plan = self._new_plan(self._set_plans, key)
        if plan is False:
            setters = self._setters
            try:
                for vr, value in zip(vrs, values):
                    setters[vr](value)
            except KeyError:    # the shim's fmi2SetRealInputDerivatives: only hidden references
                if vrs[0] >= PLAIN_VR_LIMIT:
                    self._take_input_derivatives(vrs, values)
                    return
                raise
        else:
            for target, first, stop, position in plan:
                if first is None:
                    target[:] = values[position:position + stop]
                else:
                    target[first:stop] = values[position:position + stop - first]
        if self._moving:
            self._reset_input_derivatives(vrs)
        self._outputs_stale = True
