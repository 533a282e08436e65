"""FMU authoring layer over pythonfmu 0.7: :class:`RobotFmu`.

Every robofmu FMU is a thin subclass of :class:`RobotFmu`. The layer adds what
pythonfmu leaves out and what users importing the FMUs into other tools need:

* vector variables with structured names (``q[1]``, ``q[2]``) backed by numpy
  arrays, each with a unit and a description, and ``UnitDefinitions``;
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
* what the study may ask the model (:mod:`robofmu.study.models`): a class names its
  ``role`` ("plant", "observer", "controller", "reference") and its ``study`` interface
  (``"module:Class"``, a class of the model math that is built from the FMU's parameter
  values), written into the model description as a vendor annotation
  ``<Tool name="robofmu"><Study role=... interface=.../></Tool>``, which the
  co-simulation core carries as opaque data.

A model declares its variables in ``__init__`` and implements

* ``setup()``: validate parameters (raise :class:`ModelError`), do the design
  computations and set the initial state;
* ``compute_outputs()``: fill the output arrays from state, inputs and time;
* ``advance(t, h)``: integrate the state over ``[t, t+h]`` with inputs held.
"""
from __future__ import annotations

from functools import partial
from operator import getitem
from typing import Iterable, Sequence
from xml.etree.ElementTree import Element, SubElement

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real, String
from pythonfmu.enums import Fmi2Initial, Fmi2Status

from robomodels.errors import ModelError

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


class RobotFmu(Fmi2Slave):
    """Base class of all robofmu FMUs (see module docstring)."""

    n_joints = 2
    role: str | None = None      # what the model is to the study: plant, observer, controller, reference
    study: str | None = None     # "module:Class" of its study interface (robofmu.study.models)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.time = 0.0
        self._getters: dict[int, object] = {}
        self._setters: dict[int, object] = {}
        self._units: dict[int, str] = {}
        self._dependencies: dict[str, tuple[str, ...]] = {}
        self._names_by_base: dict[str, list[str]] = {}
        self._output_vrs: set[int] = set()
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
            self._units[vr] = unit
            if causality == Fmi2Causality.output:
                self._output_vrs.add(vr)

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
        """Integrate the state over [t, t+h] with the inputs held."""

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

    def get_real(self, vrs: Sequence[int]) -> list[float]:
        if self._outputs_stale:
            self._refresh_outputs()
        getters = self._getters
        return [getters[vr]() for vr in vrs]

    def set_real(self, vrs: Sequence[int], values: Sequence[float]) -> None:
        setters = self._setters
        for vr, value in zip(vrs, values):
            setters[vr](value)
        self._outputs_stale = True
