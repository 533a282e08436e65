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
  (:meth:`RobotFmu.rk4_step`, or :meth:`RobotFmu.input_derivatives` with
  :func:`robomodels.integrate.rk4_driven`, or :meth:`RobotFmu.input_polynomials`), and after
  the step the input holds its value at the step's end (said in the vendor annotation,
  ``inputsEndOnPolynomial``). A model whose outputs have known time derivatives declares
  ``output_derivative_order`` (``maxOutputDerivativeOrder``) and implements
  :meth:`RobotFmu.output_derivatives`, read by ``fmi2GetRealOutputDerivatives``; an output
  that is another's derivative says so (``derivative_of``: the FMI ``derivative`` attribute).
  pythonfmu 0.7 offers neither call: the shim in front of its binary
  (``robofmu/build/fmi_shim.c``) turns them into fmi2SetReal / fmi2GetReal of hidden value
  references (:func:`derivative_vr`) that only this class answers, and works on one array of
  the model's (:data:`DERIVATIVE_BUFFER`) without a Python call where it can: it writes usable
  input derivatives into it, evaluates the input polynomial at the stages of
  :meth:`RobotFmu.rk4_step`, and in step mode keeps an fmi2SetReal of inputs for the model to
  take at its next call (:meth:`RobotFmu._take_inputs`);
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
  input derivatives, following them (:meth:`RobotFmu.input_derivatives`, and
  :meth:`RobotFmu.inputs_reached` to hand back the inputs at the step's end);
* optionally ``on_demand_outputs`` and ``compute_on_demand_outputs()``: outputs left out of
  ``compute_outputs()`` and computed when a get asks for them (evaluation-only outputs);
  ``memoryless = True`` for a static law (the master then spares it input derivatives).
"""
from __future__ import annotations

import math
from array import array
from functools import partial
from operator import getitem
from typing import Iterable, Sequence
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real, String
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from robomodels.errors import ModelError
from robomodels.holds import MAX_INPUT_ORDER, taylor_of
from robomodels.integrate import rk4_driven, substeps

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


# The shim asks for the address of the input-derivative array once, by fmi2GetReal of this
# hidden value reference (order 7, above any derivative order; pythonfmu passes value references
# as signed 32-bit integers), and from then on writes
# fmi2SetRealInputDerivatives into it itself (keep in sync with fmi_shim.c). Layout, in doubles,
# for the m input elements in the order declared (derivative_buffer): m, their m value
# references, the highest order given for the next step (0: none), the m first derivatives, the
# m second derivatives. A step spends them by setting the order to 0; the first write after that
# zeroes the derivatives (so a step sees only its own). The array is never resized once the shim
# knows it (all inputs are declared in __init__), and lives as long as the instance.
# After them: the m input values as last set (the shim keeps them from every fmi2SetReal; the
# model writes them when it hands the array over and whenever it changes its inputs itself), the
# step size and the number of RK4 substeps the model announced (RobotFmu.rk4_step; 0: none; the
# shim evaluates the stages of a step of that size only), a flag the shim sets (1) once it has
# evaluated the stages for the coming step (the model sets it to 2 when it integrated on them:
# after the step the shim's copy of the inputs is then the stages' end), a flag the shim sets when it kept an fmi2SetReal of
# inputs without calling the model (step mode: _take_inputs), and the stages' input values: per
# substep k the m values at its mid-point, then the m at its end (room for MAX_STAGE_SUBSTEPS).
# The shim asks for the array at fmi2ExitInitializationMode (or at the first
# fmi2SetRealInputDerivatives, if that comes first).
DERIVATIVE_BUFFER = 7 << DERIVATIVE_SHIFT
MAX_STAGE_SUBSTEPS = 16     # (keep in sync with fmi_shim.c)


def derivative_buffer(input_vrs: list[int]) -> array:
    """A zeroed input-derivative array for the inputs ``input_vrs`` (see DERIVATIVE_BUFFER)."""
    m = len(input_vrs)
    return (array("d", [float(m), *map(float, input_vrs), 0.0])
            + array("d", [0.0]) * (3 * m + 4 + 2 * MAX_STAGE_SUBSTEPS * m))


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
    # Outputs at a communication point that depend on the inputs there only (no state, no past
    # inputs; a static control law): written as memoryless="true" on the robofmu vendor
    # annotation's element, from which robofmu's master sends such an FMU no input derivatives
    # (robofmu.cosim.coupling: nothing in its step could use them).
    memoryless = False
    # Outputs a model computes only when a get asks for them (evaluation-only outputs that cost
    # a step's time and that no scenario need connect): compute_outputs() leaves them and sets
    # on_demand_outputs_stale; a get of any of them calls compute_on_demand_outputs() first.
    on_demand_outputs: tuple[str, ...] = ()

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.time = 0.0
        self._getters: dict[int, object] = {}
        self._setters: dict[int, object] = {}
        self._elements: dict[int, tuple[list, int]] = {}  # vr -> (list, index) of vector inputs/outputs
        self._get_plans: dict[tuple, object] = {}  # vrs -> batched access, see get_real
        self._derivative_get_plans: dict[tuple, tuple] = {}   # hidden vrs -> _derivative_get_plan
        self._on_demand_keys: dict[tuple, bool] = {}          # vrs -> asks for an on_demand_outputs
        self.on_demand_outputs_stale = False
        self._set_plans: dict[tuple, object] = {}
        self._units: dict[int, str] = {}
        self._dependencies: dict[str, tuple[str, ...]] = {}
        self._derivative_of: dict[str, str] = {}            # output -> the output it is the derivative of
        self._names_by_base: dict[str, list[str]] = {}
        self._output_vrs: set[int] = set()
        self._element_of: dict[int, tuple[str, int | None]] = {}   # vr -> (base name, index or None)
        self._input_vrs_by_base: dict[str, list[int]] = {}
        # Input derivatives (FMI 2.0 section 4.2.1) for the next step, in one array of doubles
        # that the shim writes directly (see DERIVATIVE_BUFFER): no Python call per
        # fmi2SetRealInputDerivatives. The one test on the zero-order hot paths is on its order.
        self._input_index: dict[int, int] = {}               # input vr -> its element (flat, as declared)
        self._buffer = array("d", [0.0, 0.0])                # m = 0 inputs, order 0
        self._order_at = 1
        self._inputs_kept_at = 1                             # (no inputs: the order, always 0)
        self._shim_keeps_values = False                      # the shim has the array (_hand_over_buffer)
        self._stage_views: list[memoryview] | None = None     # rk4_step: the shim's stage values
        self._inputs_at_end: list[float] | None = None       # inputs_reached()
        self._vector_inputs: list[tuple[list, int, int]] = []   # (values, first, stop) of the flat elements
        self._only_vector_inputs = True                       # (a scalar input: the general ways)
        self._input_groups: list[tuple[str, bool, int, int]] = []   # (name, vector, first, stop) of the flat elements
        self._group_of: dict[str, tuple[bool, int, int]] = {}      # name -> (vector, first, stop)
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
                self._input_index[vr] = len(self._input_index)
        if causality == Fmi2Causality.input:
            stop = len(self._input_index)
            self._input_groups.append((name, size is not None, stop - len(names), stop))
            self._group_of[name] = self._input_groups[-1][1:]
            if size is not None:
                self._vector_inputs.append((values, stop - len(names), stop))
            else:
                self._only_vector_inputs = False
            self._buffer = derivative_buffer(list(self._input_index))   # the shim learns it later
            self._order_at, self._d1_at, self._d2_at = 1 + stop, 2 + stop, 2 + 2 * stop
            self._values_at, self._stage_step_at, self._stage_count_at = 2 + 3 * stop, 2 + 4 * stop, 3 + 4 * stop
            self._stages_ready_at, self._inputs_kept_at, self._stages_at = 4 + 4 * stop, 5 + 4 * stop, 6 + 4 * stop
            self._zeros = array("d", [0.0]) * (2 * stop)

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
               size: int | None = None, derivative_of: str | None = None) -> None:
        """An output; ``depends_on`` names the inputs it depends on directly (feedthrough);
        ``derivative_of`` an output (declared before, of the same size) whose time derivative it is,
        element by element: written as the FMI ``derivative`` attribute, from which a master may
        read it in place of that output's fmi2GetRealOutputDerivatives of order 1 (the model's
        output_derivatives must then give the same values)."""
        self._declare(name, Fmi2Causality.output, Fmi2Variability.continuous, None,
                      unit, description, size, 0.0)
        self._dependencies[name] = tuple(depends_on)
        if derivative_of is not None:
            if len(self._names_by_base[derivative_of]) != len(self._names_by_base[name]):
                raise ValueError(f"{name} cannot be the derivative of {derivative_of}: not of the same size")
            self._derivative_of[name] = derivative_of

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
        elements = {var.name: element for element, var in zip(root.find("ModelVariables"), variables)}
        for var in variables:
            if var.value_reference in self._units:
                elements[var.name].find("Real").set("unit", self._units[var.value_reference])
        for derivative, of in self._derivative_of.items():
            for name, of_name in zip(self._names_by_base[derivative], self._names_by_base[of]):
                elements[name].find("Real").set("derivative", str(index_of[of_name]))

        units = Element("UnitDefinitions")
        for unit_name in sorted(set(self._units.values())):
            unit = SubElement(units, "Unit", name=unit_name)
            SubElement(unit, "BaseUnit", {k: str(v) for k, v in UNITS[unit_name].items()})
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, units)

        # One element (the FMI 2.0 schema allows a Tool one child), read by the study (role,
        # interface) and by the master (memoryless, inputsEndOnPolynomial: FMI 2.0 leaves open
        # what an input holds after a step with derivatives; here the polynomial's end value,
        # _end_input_polynomials).
        attributes = {"role": self.role} if self.role else {}
        if self.study:
            attributes["interface"] = self.study
        if self.memoryless:
            attributes["memoryless"] = "true"
        if self._input_groups:
            attributes["inputsEndOnPolynomial"] = "true"
        if attributes:
            # FMI 2.0 orders VendorAnnotations after DefaultExperiment, before ModelVariables
            annotations = Element("VendorAnnotations")
            tool = SubElement(annotations, "Tool", name="robofmu")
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
        """Integrate the state over [t, t+h], the inputs held or following input_derivatives()."""

    def compute_on_demand_outputs(self) -> None:
        """Fill the :attr:`on_demand_outputs` for the state and inputs of the last compute_outputs()."""
        raise NotImplementedError

    def output_derivatives(self, order: int, names: frozenset[str]) -> dict:
        """The ``order``-th time derivatives of the outputs ``names`` now (1 <= order <=
        ``output_derivative_order``), by output base name (a float or a sequence per vector; more
        names than asked may be given)."""
        raise NotImplementedError

    # ------------------------------------------------------- input derivatives
    def input_derivatives(self):
        """The inputs' time derivatives for the step about to be taken: None when none was given
        (every input is held: read the inputs as they are), else (d1, d2): lists of the first and
        second derivatives of the input elements, flat in the order the inputs were declared (0.0
        where none was given; d2 None when no second derivative was), for
        :func:`robomodels.integrate.rk4_driven`."""
        buffer = self._buffer
        order = buffer[self._order_at]
        if not order:
            return None
        d1, d2 = self._d1_at, self._d2_at
        return buffer[d1:d2].tolist(), buffer[d2:d2 + d2 - d1].tolist() if order > 1 else None

    def inputs_reached(self, end: list[float]) -> None:
        """A model that computed its inputs at the step's end (flat, as input_derivatives(); or
        only the first elements, when the others had no derivatives) says so during ``advance``:
        after the step they hold these values, not computed again (a model that does not say
        leaves it to :meth:`_end_input_polynomials`)."""
        if self._only_vector_inputs:
            self._inputs_at_end = end

    def rk4_step(self, rate, t: float, x: list, h: float, h_max: float, inputs: list) -> list:
        """x after :func:`robomodels.integrate.rk4_driven` over [t, t + h] on the FMU's inputs,
        ``inputs`` being all of them, flat as declared: held, or following this step's input
        polynomials, the inputs then ending on them (:meth:`inputs_reached`).

        The stages' inputs are what the shim evaluated in C at fmi2DoStep (see
        DERIVATIVE_BUFFER), the same operations as rk4_driven's, so the same bits, read here
        as lists; the model announces its step size and substeps for that at its first step
        with derivatives, computed here (and again whenever the step size changes, or when
        there is no shim: a host of the class itself). Measured through fmpy's FMI calls, what
        a first-order input costs a step more than a held one: the plant 1.7-1.9 -> 0.5-0.8 us,
        the observer 2.1-2.9 -> 0.7-1.1 us (the Python polynomial: reading the derivatives and
        two list comprehensions a substep; a list comprehension of 2-4 floats alone is 0.3-0.4
        us in CPython 3.11)."""
        buffer = self._buffer
        if not buffer[self._order_at]:
            return rk4_driven(rate, t, x, h, h_max, inputs)[0]
        if buffer[self._stages_ready_at] == 1.0:
            views = self._stage_views
            if views is None:
                views = self._stage_views = self._new_stage_views()
            x, end = rk4_driven(rate, t, x, h, h_max, inputs, stages=views)
            # the inputs end on the polynomial (the shim's copy follows after the step: flag 2),
            # the derivatives are spent: what _end_input_polynomials does, without its generality
            self._assign_inputs(end)
            buffer[self._order_at] = 0.0
            buffer[self._stages_ready_at] = 2.0
            return x
        x, end = rk4_driven(rate, t, x, h, h_max, inputs, *self.input_derivatives())
        if self._only_vector_inputs:   # (scalar inputs: never in C)
            n = substeps(h, h_max)
            buffer[self._stage_step_at] = h
            buffer[self._stage_count_at] = n if n <= MAX_STAGE_SUBSTEPS else 0
        self.inputs_reached(end)
        return x

    def _new_stage_views(self) -> list[memoryview]:
        """The stage values' slots in the buffer, per substep its mid-point's and its end's."""
        m, first = self._d2_at - self._d1_at, self._stages_at
        whole = memoryview(self._buffer)
        return [whole[first + j * m:first + (j + 1) * m] for j in range(2 * MAX_STAGE_SUBSTEPS)]

    def _assign_inputs(self, flat: list[float]) -> int:
        """The vector inputs that ``flat`` (elements flat as declared, or the first of them)
        covers whole, set from it; returns how many elements those are."""
        written = 0
        for values, first, stop in self._vector_inputs:
            if stop > len(flat):
                break
            values[:] = flat[first:stop]
            written = stop
        return written

    def _input_values(self) -> list[float]:
        """Every input element's value, flat as declared."""
        values: list[float] = []
        for name, vector, _, _ in self._input_groups:
            values += getattr(self, name) if vector else [getattr(self, name)]
        return values

    def _hand_over_buffer(self) -> float:
        """The buffer's address for the shim (fmi2GetReal of DERIVATIVE_BUFFER), its copy of
        the input values brought up to date: from now on the shim keeps it."""
        buffer = self._buffer
        if self._input_groups:
            values = self._input_values()
            buffer[self._values_at:self._values_at + len(values)] = array("d", values)
            self._shim_keeps_values = True
        return float(buffer.buffer_info()[0])

    def _take_inputs(self) -> None:
        """The input values the shim kept from fmi2SetReal calls that did not reach Python (see
        DERIVATIVE_BUFFER), taken before anything else the model does: every call that may read
        an input (the gets, the sets, the step) starts with this, when the flag is up."""
        buffer = self._buffer
        buffer[self._inputs_kept_at] = 0.0
        kept = buffer[self._values_at:self._stage_step_at].tolist()
        self._assign_inputs(kept)
        if not self._only_vector_inputs:
            for name, vector, first, _ in self._input_groups:
                if not vector:
                    setattr(self, name, kept[first])
        self._outputs_stale = True

    def input_polynomials(self, names: tuple[str, ...]):
        """The inputs ``names`` over the next step as polynomials (:func:`robomodels.holds.taylor`):
        None when none of them was given derivatives for this step (they are held: read them as
        they are), else per name (values as set, first derivatives, half second derivatives),
        three lists (of one element for a scalar input)."""
        derivatives = self.input_derivatives()
        if derivatives is None:
            return None
        d1, d2 = derivatives
        d2 = d2 or [0.0] * len(d1)
        ranges = [self._group_of[name] for name in names]
        if not any(any(d1[first:stop]) or any(d2[first:stop]) for _, first, stop in ranges):
            return None
        return [(getattr(self, name)[:] if vector else [getattr(self, name)], d1[first:stop],
                 [0.5 * x for x in d2[first:stop]]) for name, (vector, first, stop) in zip(names, ranges)]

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

    def _take_input_derivatives(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        """fmi2SetRealInputDerivatives reaching Python (hidden value references, orders checked by
        the shim): where the shim leaves it to Python to name what is wrong (a reference that is
        not an input's, a value that is not finite), and for a host of the class without the shim
        (tests). Checked first, then written where the shim writes."""
        for hidden, value in zip(vrs, values):
            order, vr = hidden >> DERIVATIVE_SHIFT, hidden & (PLAIN_VR_LIMIT - 1)
            if vr not in self._input_index or not 1 <= order <= MAX_INPUT_ORDER:
                self._derivative_failure(hidden, "is not a derivative of an input")
            if not math.isfinite(value):
                self._derivative_failure(hidden, f"= {value}: must be finite")
        buffer = self._buffer
        if not buffer[self._order_at]:      # the first derivatives for this step: the last step's are spent
            buffer[self._d1_at:self._values_at] = self._zeros
        for hidden, value in zip(vrs, values):
            order, vr = hidden >> DERIVATIVE_SHIFT, hidden & (PLAIN_VR_LIMIT - 1)
            buffer[(self._d1_at if order == 1 else self._d2_at) + self._input_index[vr]] = value
            buffer[self._order_at] = max(buffer[self._order_at], order)

    def _derivative_failure(self, hidden: int, problem: str) -> None:
        order, vr = hidden >> DERIVATIVE_SHIFT, hidden & (PLAIN_VR_LIMIT - 1)
        name, index = self._element_of.get(vr, (f"value reference {vr}", None))
        element = name if index is None else f"{name}[{index + 1}]"
        error = ModelError(f"fmi2SetRealInputDerivatives: the derivative of order {order} of {element} {problem}")
        self._fail(error)
        raise error

    def _reset_input_derivatives(self, vrs: Sequence[int]) -> None:
        """A new value of an input resets its derivatives (FMI 2.0)."""
        buffer, index, d1, d2 = self._buffer, self._input_index, self._d1_at, self._d2_at
        for vr in vrs:
            if vr in index:
                buffer[d1 + index[vr]] = buffer[d2 + index[vr]] = 0.0
        m = d2 - d1
        buffer[self._order_at] = 2 if any(buffer[d2:d2 + m]) else 1 if any(buffer[d1:d2]) else 0

    def _end_input_polynomials(self, h: float) -> None:
        """After a step with input derivatives each such input holds its value at the step's end:
        the values the model handed back (:meth:`inputs_reached`), else
        :func:`robomodels.holds.taylor` at w = h; and the derivatives are spent (they applied to
        that step only; see DERIVATIVE_BUFFER)."""
        buffer, end = self._buffer, self._inputs_at_end
        # The shim's copy of the input values follows what the model's inputs now hold.
        keep_values = self._shim_keeps_values
        order = buffer[self._order_at]
        buffer[self._order_at] = buffer[self._stages_ready_at] = 0.0
        if end is not None:
            written = self._assign_inputs(end)
            self._inputs_at_end = None
            if keep_values:
                buffer[self._values_at:self._values_at + written] = array("d", end[:written])
            return
        d1, d2 = self._d1_at, self._d2_at
        first_derivatives = buffer[d1:d2].tolist()
        second = order > 1
        second_derivatives = buffer[d2:d2 + d2 - d1].tolist() if second else None
        for name, vector, first, stop in self._input_groups:
            g1 = first_derivatives[first:stop]
            g2 = second_derivatives[first:stop] if second else None
            if not (any(g1) or second and any(g2)):
                continue
            values = getattr(self, name) if vector else [getattr(self, name)]
            if second:
                end = [a + h * (b + h * (0.5 * c)) for a, b, c in zip(values, g1, g2)]
            else:
                end = [a + h * b for a, b in zip(values, g1)]     # the same bits as with c = 0
            if vector:
                values[:] = end
            else:
                setattr(self, name, end[0])
        if keep_values:
            values = self._input_values()
            buffer[self._values_at:self._values_at + len(values)] = array("d", values)

    def _asks_on_demand(self, key: tuple[int, ...]) -> bool:
        asks = self._on_demand_keys.get(key)
        if asks is None:
            if len(self._on_demand_keys) > 1000:
                self._on_demand_keys.clear()
            asks = self._on_demand_keys[key] = any(
                self._element_of.get(vr, ("",))[0] in self.on_demand_outputs for vr in key)
        return asks

    def _output_derivative_values(self, vrs: Sequence[int]) -> list[float]:
        """fmi2GetRealOutputDerivatives through the shim: hidden value references (derivative_vr).
        Checked once per request (a host asks the same every step), each order asked of the model
        once, for the outputs requested only."""
        if self._outputs_stale:
            self._refresh_outputs()
        key = tuple(vrs)
        plan = self._derivative_get_plans.get(key)
        if plan is None:
            plan = self._derivative_get_plan(key)
        answers = {order: self.output_derivatives(order, names) for order, names in plan[0]}
        return [float(answers[order][name] if index is None else answers[order][name][index])
                for order, name, index in plan[1]]

    def _derivative_get_plan(self, key: tuple[int, ...]):
        """((order, names), ...) to ask and (order, name, index) per value, after the checks."""
        wanted: dict[int, set[str]] = {}
        values = []
        for hidden in key:
            order, vr = hidden >> DERIVATIVE_SHIFT, hidden & (PLAIN_VR_LIMIT - 1)
            try:
                if vr not in self._output_vrs:
                    raise ModelError(f"fmi2GetRealOutputDerivatives: value reference {vr} is not an output")
                if not 1 <= order <= self.output_derivative_order:
                    raise ModelError(f"fmi2GetRealOutputDerivatives: order {order} is not available "
                                     f"(maxOutputDerivativeOrder = {self.output_derivative_order})")
            except ModelError as error:
                self._fail(error)
                raise
            name, index = self._element_of[vr]
            wanted.setdefault(order, set()).add(name)
            values.append((order, name, index))
        if len(self._derivative_get_plans) > 1000:
            self._derivative_get_plans.clear()
        plan = self._derivative_get_plans[key] = (tuple((o, frozenset(n)) for o, n in wanted.items()), values)
        return plan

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
        if self._buffer[self._inputs_kept_at]:
            self._take_inputs()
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
        if self._buffer[self._order_at]:
            self._end_input_polynomials(step_size)
        self.time = current_time + step_size
        self._outputs_stale = True
        return True

    def _refresh_outputs(self) -> None:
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
        plan = [(values, None, stop, position) if first == 0 and stop == len(values)
                else (values, first, stop, position) for values, first, stop, position in runs]
        plans[key] = plan
        return plan

    def get_real(self, vrs: Sequence[int]) -> list[float]:
        if self._buffer[self._inputs_kept_at]:
            self._take_inputs()
        if self._outputs_stale:
            self._refresh_outputs()
        key = tuple(vrs)
        if self.on_demand_outputs_stale and self._asks_on_demand(key):
            self.compute_on_demand_outputs()
            self.on_demand_outputs_stale = False
        plan = self._get_plans.get(key)
        if plan is None:
            plan = self._new_plan(self._get_plans, key)
        if plan is False:
            if key[0] >= PLAIN_VR_LIMIT:    # from the shim: only hidden references
                if key[0] == DERIVATIVE_BUFFER:
                    return [self._hand_over_buffer()]
                return self._output_derivative_values(vrs)      # fmi2GetRealOutputDerivatives
            getters = self._getters
            return [getters[vr]() for vr in vrs]
        out: list[float] = []
        for values, first, stop, _ in plan:
            out += values if first is None else values[first:stop]
        return out

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        if self._buffer[self._inputs_kept_at]:
            self._take_inputs()
        key = tuple(vrs)
        plan = self._set_plans.get(key)
        if plan is None:
            plan = self._new_plan(self._set_plans, key)
        if plan is False:
            setters = self._setters
            try:
                for vr, value in zip(vrs, values):
                    setters[vr](value)
            except KeyError:    # fmi2SetRealInputDerivatives forwarded by the shim: only hidden references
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
        if self._buffer[self._order_at]:
            self._reset_input_derivatives(vrs)
        self._outputs_stale = True
