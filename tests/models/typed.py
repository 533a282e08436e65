"""Test FMUs (pythonfmu only) with every FMI 2.0 type, for what the Reference-FMUs do not show.

Two variants of one class (``FMU_VARIANTS``, built by robofmu.build like the shipped models):

* ``TypedCounter``: counts its steps from ``start_count`` (Integer parameter, 0..100), up or down
  (``rising``, Boolean), and outputs ``count`` (Integer), ``level`` = gain * count (Real), ``even``
  (Boolean), ``label`` = prefix + count (String), ``mode`` = 1 + count mod 3 (an Enumeration
  low/mid/high); the locals ``doubled`` = 2 level (Real) and ``steps`` (Integer) change every step;
  ``ramp`` (Real output, initial="exact", start 0.0) integrates 1; ``time`` is its independent
  variable. It asks to stop (do_step returns False: pythonfmu gives fmi2Discard and
  fmi2Terminated) when ``count`` reaches ``stop_at``.
* ``TypedEcho``: inputs n_in (Integer), x_in (Real), b_in (Boolean), s_in (String), m_in
  (Enumeration); outputs with direct feedthrough n_out = 10 n_in, x_out = x_in + 1,
  b_out = not b_in, s_out = s_in + "!", m_out = m_in.

Value references are numbered per type (FMI 2.0 makes them unique per base type only): the
first Real, the first Integer, the first Boolean and the first String all have value reference 1,
so a master that reads a variable with the wrong type's function gets the wrong variable.
pythonfmu has no Enumeration variable: ``mode``, ``m_in`` and ``m_out`` are Integers inside and
declared as the enumeration ``Mode`` in the model description (fmi2GetInteger serves both).
"""
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, String

FMU_VARIANTS = {"TypedCounter": {"role": "counter"}, "TypedEcho": {"role": "echo"}}
MODE_ITEMS = (("low", 1), ("mid", 2), ("high", 3))
ENUMERATIONS = ("mode", "m_in", "m_out")
BOUNDS = {"start_count": ("0", "100"), "gain": ("0.5", "2"), "stop_at": ("1", None)}


class Typed(Fmi2Slave):
    author = "robofmu tests"
    description = "Every FMI 2.0 type, value references shared across types"
    role = "counter"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        out, local, par = Fmi2Causality.output, Fmi2Causality.local, Fmi2Causality.parameter
        if self.role == "counter":
            self.start_count, self.rising, self.prefix, self.stop_at, self.gain = 1, True, "n", 1000, 1.0
            self.count, self.steps, self.ramp = 1, 0, 0.0
            for variable in (Real("level", causality=out, variability=Fmi2Variability.discrete),
                             Integer("count", causality=out, variability=Fmi2Variability.discrete),
                             Boolean("even", causality=out, variability=Fmi2Variability.discrete),
                             String("label", causality=out, variability=Fmi2Variability.discrete),
                             Integer("mode", causality=out, variability=Fmi2Variability.discrete),
                             Real("ramp", causality=out, initial=Fmi2Initial.exact,
                                  variability=Fmi2Variability.continuous),
                             Real("doubled", causality=local, variability=Fmi2Variability.discrete),
                             Integer("steps", causality=local, variability=Fmi2Variability.discrete),
                             Integer("start_count", causality=par, variability=Fmi2Variability.fixed),
                             Boolean("rising", causality=par, variability=Fmi2Variability.fixed),
                             String("prefix", causality=par, variability=Fmi2Variability.fixed),
                             Integer("stop_at", causality=par, variability=Fmi2Variability.fixed),
                             Real("gain", causality=par, variability=Fmi2Variability.fixed)):
                self.register_variable(variable)
        else:
            self.n_in, self.x_in, self.b_in, self.s_in, self.m_in = 0, 0.0, False, "", 1
            inp = Fmi2Causality.input
            for variable in (Real("x_in", causality=inp, variability=Fmi2Variability.discrete),
                             Integer("n_in", causality=inp, variability=Fmi2Variability.discrete),
                             Boolean("b_in", causality=inp, variability=Fmi2Variability.discrete),
                             String("s_in", causality=inp, variability=Fmi2Variability.discrete),
                             Integer("m_in", causality=inp, variability=Fmi2Variability.discrete),
                             Real("x_out", causality=out, variability=Fmi2Variability.discrete),
                             Integer("n_out", causality=out, variability=Fmi2Variability.discrete),
                             Boolean("b_out", causality=out, variability=Fmi2Variability.discrete),
                             String("s_out", causality=out, variability=Fmi2Variability.discrete),
                             Integer("m_out", causality=out, variability=Fmi2Variability.discrete)):
                self.register_variable(variable)
        # value references per type, from 1 (pythonfmu numbers them across types and allows no
        # renumbering through its property, hence its private attributes)
        counters = {}
        for variable in self.vars.values():
            counters[type(variable)] = counters.get(type(variable), 0) + 1
            variable._ScalarVariable__attrs["valueReference"] = counters[type(variable)]
        self._typed = {(type(v), v.value_reference): v for v in self.vars.values()}

    # ---------------------------------------------------------------- the model
    @property
    def level(self):
        return self.gain * self.count

    @property
    def doubled(self):
        return 2.0 * self.level

    @property
    def even(self):
        return self.count % 2 == 0

    @property
    def label(self):
        return f"{self.prefix}{self.count}"

    @property
    def mode(self):
        return 1 + self.count % 3

    @property
    def x_out(self):
        return self.x_in + 1.0

    @property
    def n_out(self):
        return 10 * self.n_in

    @property
    def b_out(self):
        return not self.b_in

    @property
    def s_out(self):
        return self.s_in + "!"

    @property
    def m_out(self):
        return self.m_in

    def enter_initialization_mode(self):
        if self.role == "counter":
            self.count = self.start_count

    def do_step(self, current_time, step_size):
        if self.role == "counter":
            self.count += 1 if self.rising else -1
            self.steps += 1
            self.ramp += step_size
            return self.count < self.stop_at
        return True

    # ------------------------------------------------- value references per type
    def _variables(self, kind, vrs):
        return [self._typed[(kind, vr)] for vr in vrs]

    def get_real(self, vrs):
        return [float(v.getter()) for v in self._variables(Real, vrs)]

    def get_integer(self, vrs):
        return [int(v.getter()) for v in self._variables(Integer, vrs)]

    def get_boolean(self, vrs):
        return [bool(v.getter()) for v in self._variables(Boolean, vrs)]

    def get_string(self, vrs):
        return [str(v.getter()) for v in self._variables(String, vrs)]

    def set_real(self, vrs, values):
        for v, value in zip(self._variables(Real, vrs), values):
            v.setter(value)

    def set_integer(self, vrs, values):
        for v, value in zip(self._variables(Integer, vrs), values):
            v.setter(value)

    def set_boolean(self, vrs, values):
        for v, value in zip(self._variables(Boolean, vrs), values):
            v.setter(value)

    def set_string(self, vrs, values):
        for v, value in zip(self._variables(String, vrs), values):
            v.setter(value)

    # ------------------------------------- the enumeration and bounds in the XML
    def to_xml(self, model_options=None):
        from xml.etree.ElementTree import Element, SubElement

        root = super().to_xml(model_options or {})
        definitions = Element("TypeDefinitions")
        enumeration = SubElement(SubElement(definitions, "SimpleType", {"name": "Mode"}), "Enumeration")
        for name, value in MODE_ITEMS:
            SubElement(enumeration, "Item", {"name": name, "value": str(value)})
        position = [child.tag for child in root].index("ModelVariables")
        root.insert(min(position, [child.tag for child in root].index("CoSimulation") + 1), definitions)
        for variable in root.find("ModelVariables"):
            name = variable.get("name")
            typed = variable[0]
            if name in ENUMERATIONS:
                typed.tag = "Enumeration"
                typed.set("declaredType", "Mode")
            for key, bound in zip(("min", "max"), BOUNDS.get(name, ())):
                if bound is not None:
                    typed.set(key, bound)
        # the independent variable, last so that pythonfmu's output indices stay right (pythonfmu
        # declares none; the master never reads it: a recorded ``time`` is the communication time)
        independent = SubElement(root.find("ModelVariables"), "ScalarVariable", {
            "name": "time", "valueReference": "0", "causality": "independent", "variability": "continuous"})
        SubElement(independent, "Real")
        # the outputs computed at initialisation (pythonfmu lists none; fmpy validate asks for them)
        variables = list(root.find("ModelVariables"))
        unknowns = SubElement(root.find("ModelStructure"), "InitialUnknowns")
        for index, variable in enumerate(variables, start=1):
            if variable.get("causality") == "output" and variable.get("initial") != "exact":
                SubElement(unknowns, "Unknown", {"index": str(index)})
        return root
