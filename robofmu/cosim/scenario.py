"""Scenario files: which FMUs, how they are connected, the experiment, what to record.

A scenario is TOML data (nothing in it is executed)::

    description = "PD + gravity compensation with the reduced-order observer"
    connections = [
        "plant.q -> observer.q",          # vector shorthand: q[1] -> q[1], q[2] -> q[2]
        "controller.tau[1] -> plant.tau[1]",
    ]

    [experiment]
    start = 0.0
    stop = 10.0
    step = 1e-3
    ordering = "gauss-seidel"             # or "jacobi"
    order = ["plant", "observer"]         # optional gauss-seidel order (else derived)
    hold = "zero-order"                   # how inputs follow their sources over a step (below)

    [holds]                               # optional: a hold per connection (vector shorthand too)
    "plant.q -> observer.q" = "interpolate"

    [fmus.plant]
    fmu = "BN2DoF"                        # a name (the FMU folder rule, fmu_folders) or a path ending in .fmu
    parameters = { q0 = [3.0, -2.0], h_int = 1e-4 }   # also inputs, and start values of states

    [fmus.controller]
    fmu = "PDGravity"
    step = 1e-2                           # optional: its own communication step (multi-rate)

    [record]
    variables = ["plant.q", "observer.dq_hat"]   # default: every output
    every = 1                             # every m-th communication point

    [export]                              # optional: what an SSP export declares
    step = 5e-4                           # for tools that exchange once per step (default: step)

Holds (:data:`robomodels.holds.HOLDS`, :mod:`robofmu.cosim.coupling`): ``zero-order`` (every
input constant over the step, the default), ``extrapolate`` / ``extrapolate-2`` (input
derivatives from the source's last two / three samples), ``interpolate`` (gauss-seidel: the
line to the source's new sample), ``output-derivatives`` (the source's own derivative).

Multi-rate: ``[fmus.<name>] step`` is the instance's own communication step, a whole multiple
m of ``experiment.step`` (the base step; default m = 1), in seconds or as ``"<m>x"`` (m base
steps, e.g. ``"10x"``: it follows the base step when that changes); the master exchanges with
the instance only at its own communication points, every m-th base step
(:mod:`robofmu.cosim.coupling`). :meth:`Scenario.multiple` gives m.

Everything is checked against the FMUs' model descriptions when loaded;
each problem is one :class:`~robofmu.errors.RobofmuError` line naming the
file and the field. Instance names are identifiers (ASCII letters, digits and ``_``, not
starting with a digit: they become file names, e.g. in SSP archives). Every input of every
instance is either connected or given a value in ``parameters`` (or by ``--set``): an input
left to its start value silently is an error (:func:`check_inputs`), and so is a value for a
connected input (the connection would override it). A run takes at most :data:`MAX_STEPS`
steps and records at most :data:`MAX_RECORDED_VALUES` values.

Values in ``parameters`` (and ``--set``) are typed by the variable
(:mod:`robofmu.cosim.fmi_types`: a TOML ``true`` for a Boolean, a whole number for an Integer,
an item name or value for an Enumeration) and checked against its bounds; they may be given to
parameters, inputs and variables with ``initial = "exact"`` or ``"approx"`` (start values of
states and outputs, set before initialisation as FMI 2.0 allows). A connection joins an
output and an input of the same FMI type. An FMU file the master cannot run (FMI 3.0, Model
Exchange only, no binary for this platform, ...) is refused here, in one line.
"""
from __future__ import annotations

import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from fmpy import read_model_description

from robomodels.holds import DEFAULT_HOLD, HOLDS

from ..errors import RobofmuError
from ..locations import default_fmu_dir
from .fmi_types import start_text, typed_value

ORDERINGS = ("jacobi", "gauss-seidel")
MAX_STEPS = 2**31 - 1                  # communication steps of one run
MAX_RECORDED_VALUES = 2**27            # recorded points x (signals + time): 1 GiB of float64
IDENTIFIER_RULE = "ASCII letters, digits and _, not starting with a digit"
_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_CONNECTION = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\.(\S+)\s*->\s*([A-Za-z_][A-Za-z0-9_]*)\.(\S+)\s*$")
_VECTOR_ELEMENT = re.compile(r"^(.*)\[(\d+)\]$")


SETTABLE_RULE = ('parameters, inputs, and states or outputs with initial="exact" or "approx" '
                 '(not constants, calculated parameters or the independent variable)')


@dataclass(frozen=True)
class Variable:
    """One ScalarVariable of a model description. ``value_reference`` is unique per base type
    only (:mod:`robofmu.cosim.fmi_types`); ``min``/``max`` are the variable's own, else its
    declared type's (text, as in the XML); ``items``: an Enumeration's (name, value) pairs, and
    ``declared_type`` the name of its type (of any variable that has one); ``derivative_of``: the
    variable whose time derivative this one is (FMI 2.0 ``derivative`` attribute), by name."""

    name: str
    value_reference: int
    causality: str
    type: str
    variability: str = "continuous"
    initial: str | None = None
    start: str | None = None
    min: str | None = None
    max: str | None = None
    items: tuple[tuple[str, int], ...] = ()
    declared_type: str | None = None
    derivative_of: str | None = None

    @classmethod
    def of(cls, v) -> "Variable":
        """From fmpy's ScalarVariable."""
        declared = v.declaredType
        items = tuple((item.name, int(item.value)) for item in getattr(declared, "items", None) or ())

        def bound(name):
            own = getattr(v, name)
            return own if own is not None else getattr(declared, name, None)

        return cls(v.name, v.valueReference, v.causality, v.type, v.variability or "continuous", v.initial,
                   v.start, bound("min"), bound("max"), items, getattr(declared, "name", None),
                   v.derivative.name if getattr(v, "derivative", None) is not None else None)

    @property
    def settable(self) -> bool:
        """Whether a scenario may give it a value before initialisation (FMI 2.0, section 2.2.7:
        fmi2Set* in the Instantiated state is allowed for variables with initial = exact or
        approx, and inputs; never for constants, calculated parameters or the independent one)."""
        if self.variability == "constant" or self.causality in ("independent", "calculatedParameter"):
            return False
        return self.causality in ("parameter", "input") or self.initial in ("exact", "approx")

    @property
    def is_time(self) -> bool:
        """The independent variable: recorded as the communication time, never read."""
        return self.causality == "independent"


@dataclass
class FmuInfo:
    """What the master needs from one FMU's model description."""

    path: Path
    model_description: object
    variables: dict[str, Variable]
    # output name -> input names it depends on directly (None in the XML = all inputs)
    output_dependencies: dict[str, tuple[str, ...]]
    # VendorAnnotations: tool name -> its child elements as (tag, attributes); opaque to the core
    tool_annotations: dict[str, tuple[tuple[str, dict[str, str]], ...]] = field(default_factory=dict)

    @property
    def inputs(self) -> list[str]:
        return [n for n, v in self.variables.items() if v.causality == "input"]

    @property
    def memoryless(self) -> bool:
        """The FMU says its outputs at a communication point depend on its inputs there only
        (``memoryless="true"`` on the element of its ``<Tool name="robofmu">`` annotation, e.g. a
        static control law): an input polynomial over its step could change nothing
        (robofmu.cosim.coupling). The core reads this attribute of that annotation and the next."""
        return self._robofmu_says("memoryless")

    @property
    def inputs_end_on_polynomial(self) -> bool:
        """The FMU says that after a step with input derivatives each such input holds the
        polynomial's value at the step's end (``inputsEndOnPolynomial="true"`` on the element of
        its ``<Tool name="robofmu">`` annotation; FMI 2.0 leaves it open): the master need not set
        an interpolated input to the sample it ends at (robofmu.cosim.coupling)."""
        return self._robofmu_says("inputsEndOnPolynomial")

    def _robofmu_says(self, attribute: str) -> bool:
        return any(a.get(attribute) == "true" for _, a in self.tool_annotations.get("robofmu", ()))

    @property
    def outputs(self) -> list[str]:
        return [n for n, v in self.variables.items() if v.causality == "output"]

    def base_names(self, causalities=("parameter", "input")) -> list[str]:
        """Variable names without the vector index (``q`` for ``q[1]``, ``q[2]``), in order."""
        names = []
        for variable in self.variables.values():
            if variable.causality in causalities:
                match = _VECTOR_ELEMENT.match(variable.name)
                base = match.group(1) if match else variable.name
                if base not in names:
                    names.append(base)
        return names

    def expand(self, name: str) -> list[str]:
        """``q`` -> ``[q[1], q[2]]`` (vector shorthand), ``q[1]`` -> ``[q[1]]``; [] if unknown."""
        if name in self.variables:
            return [name]
        elements = []
        for variable in self.variables:
            match = _VECTOR_ELEMENT.match(variable)
            if match and match.group(1) == name:
                elements.append((int(match.group(2)), variable))
        return [v for _, v in sorted(elements)]


_fmu_cache: dict[tuple[Path, float], FmuInfo] = {}


def read_fmu(path: Path) -> FmuInfo:
    """Model description of an FMU (cached by path and modification time); an FMU that cannot
    be read, or is not an FMI 2.0 co-simulation FMU, is one RobofmuError line naming it."""
    path = Path(path).resolve()
    key = (path, path.stat().st_mtime)
    if key not in _fmu_cache:
        md = _model_description(path)
        annotations = _tool_annotations(path)
        variables = {v.name: Variable.of(v) for v in md.modelVariables}
        inputs = tuple(v.name for v in md.modelVariables if v.causality == "input")
        dependencies = {}
        for unknown in md.outputs:
            deps = unknown.dependencies
            dependencies[unknown.variable.name] = (inputs if deps is None
                                                   else tuple(d.name for d in deps))
        _fmu_cache[key] = FmuInfo(path, md, variables, dependencies, annotations)
    return _fmu_cache[key]


def _model_description(path: Path):
    """fmpy's model description of an FMU robofmu can run; every other FMU file is one
    RobofmuError line naming it and why not (FMI 3.0 or 1.0, Model Exchange only, no binary
    for this platform, not an FMU at all)."""
    import zipfile

    from fmpy import platform, sharedLibraryExtension

    try:
        md = read_model_description(str(path))
    except Exception as error:   # BadZipFile, KeyError (no modelDescription.xml), XML errors, ...
        reason = " ".join(str(error).split()) or type(error).__name__
        raise RobofmuError(f"{path}: not a readable FMU ({type(error).__name__}: {reason})") from None
    if md.fmiVersion != "2.0":
        raise RobofmuError(f"{path}: an FMI {md.fmiVersion} FMU; robofmu runs FMI 2.0 co-simulation FMUs "
                           f"(FMI {md.fmiVersion} is not supported)")
    if md.coSimulation is None:
        raise RobofmuError(f"{path}: a Model Exchange FMU without Co-Simulation; robofmu runs FMI 2.0 "
                           "co-simulation FMUs (export it for co-simulation)")
    binary = f"binaries/{platform}/{md.coSimulation.modelIdentifier}{sharedLibraryExtension}"
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    if binary not in names:
        present = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2
                          and n.split("/")[1]})
        sources = any(n.startswith("sources/") and n.endswith(".c") for n in names)
        has = f"it has binaries for {', '.join(present)}" if present else "it has no binaries"
        hint = f"; it ships C sources: `fmpy compile {path}` builds the binary" if sources else ""
        raise RobofmuError(f"{path}: no binary for this platform ({binary}); {has}{hint}")
    return md


def _tool_annotations(path: Path) -> dict[str, tuple[tuple[str, dict[str, str]], ...]]:
    """The ``VendorAnnotations/Tool`` elements of an FMU's model description (fmpy does not read them)."""
    import zipfile
    from xml.etree import ElementTree

    with zipfile.ZipFile(path) as archive:
        root = ElementTree.fromstring(archive.read("modelDescription.xml"))
    return {tool.get("name", ""): tuple((child.tag, dict(child.attrib)) for child in tool)
            for tool in root.findall("VendorAnnotations/Tool")}


@dataclass
class Instance:
    """One FMU of a scenario. ``parameters``: the values the scenario gives its variables
    (parameters, inputs, start values), by variable name, each the Python value of the
    variable's type (float, int, bool, str; an Enumeration as its int)."""

    name: str
    fmu: FmuInfo
    parameters: dict[str, object] = field(default_factory=dict)
    # its own communication step: seconds, "<m>x" (m base steps) or None (the base step)
    step: float | str | None = None
    step_from: str = ""              # where that step was given (for messages); "": the scenario file

    def parameters_of(self, *types: str) -> dict[str, object]:
        """The scenario's values of variables of these FMI types."""
        return {n: v for n, v in self.parameters.items() if self.fmu.variables[n].type in types}

    @property
    def real_parameters(self) -> dict[str, float]:
        return self.parameters_of("Real")

    @property
    def string_parameters(self) -> dict[str, str]:
        return self.parameters_of("String")


@dataclass(frozen=True)
class Connection:
    source: str          # instance name
    output: str          # variable name
    target: str
    input: str
    hold: str | None = None   # this connection's hold; None: the experiment's

    def __str__(self) -> str:
        return f"{self.source}.{self.output} -> {self.target}.{self.input}"


@dataclass
class Scenario:
    path: Path | None
    description: str
    instances: dict[str, Instance]
    connections: list[Connection]
    start: float
    stop: float
    step: float
    ordering: str
    order: list[str] | None
    record: list[tuple[str, str]]    # (instance, variable)
    record_every: int
    # the step an SSP export declares (tools that exchange once per step); None: ``step``
    export_step: float | None = None
    hold: str = DEFAULT_HOLD         # the experiment's hold, for connections without their own

    def hold_of(self, connection: Connection) -> str:
        return connection.hold or self.hold

    @property
    def label(self) -> str:
        return str(self.path) if self.path else "scenario"

    @property
    def input_files(self) -> list[Path]:
        """The files a run of this scenario reads (an output must never replace one)."""
        return ([self.path] if self.path else []) + sorted({inst.fmu.path for inst in self.instances.values()})

    @property
    def fmu_record(self) -> list[tuple[str, str]]:
        """The recorded variables the FMUs are asked for: ``record`` without the independent
        variables (``time``), which are the communication time (:meth:`variable`)."""
        return [(inst, var) for inst, var in self.record if not self.variable(inst, var).is_time]

    def variable(self, instance: str, name: str) -> Variable:
        return self.instances[instance].fmu.variables[name]

    @property
    def n_steps(self) -> int:
        return steps_between(self.start, self.stop, self.step, self.label)

    def multiple(self, name: str) -> int:
        """How many base steps instance ``name``'s communication step is (1: the base step)."""
        return step_multiple(self.instances[name].step, self.step,
                             self.instances[name].step_from or f"{self.label}: fmus.{name}.step")

    @property
    def multiples(self) -> dict[str, int]:
        """Every instance's :meth:`multiple`, by name."""
        return {name: self.multiple(name) for name in self.instances}

    def check_rates(self) -> None:
        """Every instance's step a whole multiple of the base step, and the run a whole number of
        each instance's steps (so that every FMU ends its last step at the stop time)."""
        n = self.n_steps
        for name, m in self.multiples.items():
            if n % m:
                where = self.instances[name].step_from or f"{self.label}: fmus.{name}.step"
                raise RobofmuError(f"{where}: the run ({self.stop - self.start:g} s, {n} base steps) is not a whole "
                                   f"number of {name}'s steps of {m * self.step:g} s ({m} base steps): choose a stop "
                                   f"time that is")

    @property
    def multi_rate(self) -> bool:
        return any(m > 1 for m in self.multiples.values())

    def own_step(self, name: str) -> float:
        """Instance ``name``'s communication step in seconds."""
        return self.multiple(name) * self.step


MULTIPLE = re.compile(r"^\s*(\d+)\s*x\s*$")
MAX_MULTIPLE = 10**6


def check_instance_step(value, where: str) -> float | str | None:
    """A ``[fmus.<name>] step`` value as given (seconds > 0, or "<m>x" with m >= 1); one line otherwise."""
    if value is None:
        return None
    if isinstance(value, str):
        match = MULTIPLE.match(value)
        if match and 1 <= int(match.group(1)) <= MAX_MULTIPLE:
            return f"{int(match.group(1))}x"
    else:
        number = _finite(value)
        if number is not None and number > 0:
            return number
    raise RobofmuError(f"{where} = {value!r}: expected the instance's communication step, a positive number "
                       f"of seconds that is a whole multiple of experiment.step, or \"<m>x\" (m base steps, "
                       f"1 <= m <= {MAX_MULTIPLE})")


def step_multiple(value: float | str | None, base: float, where: str) -> int:
    """The whole number m with value = m base (checked, one line naming ``where`` otherwise)."""
    if value is None:
        return 1
    if isinstance(value, str):
        return int(value[:-1])
    m = round(value / base)
    if m < 1 or abs(m * base - value) > 1e-9 * value:
        raise RobofmuError(f"{where} = {value:g} s: not a whole multiple of the base step experiment.step = "
                           f"{base:g} s (ratio {value / base:.6g}); use a multiple of it, or \"<m>x\"")
    if m > MAX_MULTIPLE:
        raise RobofmuError(f"{where} = {value:g} s: {m} base steps of {base:g} s, more than {MAX_MULTIPLE}")
    return m


def steps_between(start: float, stop: float, step: float, where: str) -> int:
    """Number of communication steps; stop - start must be a whole multiple of the step, and
    at most :data:`MAX_STEPS`."""
    if not (step > 0 and math.isfinite(step)):
        raise RobofmuError(f"{where}: experiment.step = {step}: must be a positive number of seconds")
    for name, value in (("start", start), ("stop", stop)):
        if not math.isfinite(value):
            raise RobofmuError(f"{where}: experiment.{name} = {value}: must be a finite number of seconds")
    if not stop > start:
        raise RobofmuError(f"{where}: experiment.stop = {stop} must be after experiment.start = {start}")
    ratio = (stop - start) / step
    if not ratio <= MAX_STEPS + 0.5:
        raise RobofmuError(f"{where}: {stop - start:g} s in steps of {step:g} s is {ratio:.3g} steps, more than "
                           f"one run takes ({MAX_STEPS}): choose a larger step or a shorter run")
    n = round(ratio)
    if abs(n * step - (stop - start)) > 1e-9 * max(1.0, abs(stop)):
        raise RobofmuError(f"{where}: experiment.stop - start = {stop - start:g} s is not a whole "
                           f"multiple of the step {step:g} s (would silently shorten the run)")
    return n


def check_size(scenario: "Scenario") -> None:
    """The recorded points must fit in memory: at most :data:`MAX_RECORDED_VALUES` values."""
    rows = scenario.n_steps // scenario.record_every + 2
    values = rows * (len(scenario.record) + 1)
    if values > MAX_RECORDED_VALUES:
        raise RobofmuError(f"{scenario.label}: {rows - 1} recorded points of {len(scenario.record)} signals "
                           f"({values * 8 / 2**30:.3g} GiB) is more than a run records "
                           f"({MAX_RECORDED_VALUES * 8 / 2**30:g} GiB): record every m-th point "
                           "(record.every, --every), fewer variables (record.variables) or use a larger step")


def _finite(value) -> float | None:
    """``value`` as a finite float, or None (not a number, a bool, infinite, NaN, too large)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _unknown_variable(fmu: FmuInfo, name: str, where: str) -> RobofmuError:
    """No variable ``name``: name the nearest and the ones that can be set."""
    settable = fmu.base_names()
    near = difflib.get_close_matches(name, settable, n=3, cutoff=0.5)
    hint = f"did you mean {' or '.join(near)}? " if near else ""
    return RobofmuError(f"{where}: {fmu.path.stem} has no variable {name!r} ({hint}parameters and inputs: "
                        f"{', '.join(settable)}; `robofmu info {fmu.path.stem}` describes them)")


def fmu_folders(fmu_dir: Path | None) -> list[Path]:
    """Where a model name is looked up, in order: the user's folder (``--fmus``) if given, then
    robofmu's folder (:func:`robofmu.locations.default_fmu_dir`)."""
    own = default_fmu_dir()
    return [Path(fmu_dir)] + ([own] if Path(fmu_dir).resolve() != own.resolve() else []) if fmu_dir else [own]


def _fmu_path(value, where: str, scenario_dir: Path, fmu_dir: Path | None) -> Path:
    if not isinstance(value, str) or not value:
        raise RobofmuError(f"{where}: expected the name of an FMU (e.g. \"BN2DoF\") or a path to a .fmu")
    if value.endswith(".fmu"):
        path = (scenario_dir / value) if not Path(value).is_absolute() else Path(value)
        if not path.is_file():
            raise RobofmuError(f"{where}: unknown FMU {value!r}: {path} does not exist")
        return path
    folders = fmu_folders(fmu_dir)
    for folder in folders:
        if (folder / f"{value}.fmu").is_file():
            return folder / f"{value}.fmu"
    present = sorted({p.stem for folder in folders for p in Path(folder).glob("*.fmu")})
    looked = " and ".join(str(f) for f in folders)
    hint = (f" (FMUs there: {', '.join(present)})" if present
            else " (no FMUs there: run `robofmu build`)")
    raise RobofmuError(f"{where}: unknown FMU {value!r}: no {value}.fmu in {looked}{hint}")


def named_fmus(data: dict) -> list[str]:
    """The model names (not paths) a scenario's ``[fmus]`` tables name, in order; what is not
    well formed is left to :func:`parse_scenario` to report."""
    fmus = data.get("fmus", {}) if isinstance(data, dict) else {}
    names = [spec.get("fmu") for spec in fmus.values() if isinstance(spec, dict)] if isinstance(fmus, dict) else []
    return list(dict.fromkeys(n for n in names if isinstance(n, str) and n and not n.endswith(".fmu")))


def _parameter_values(fmu: FmuInfo, name: str, value, where: str) -> dict[str, object]:
    """Scenario value(s) for ``name`` (vector shorthand: a list, or one value for every element)
    -> {variable name: typed value}, checked against the model description
    (:func:`robofmu.cosim.fmi_types.typed_value`)."""
    names = fmu.expand(name)
    if not names:
        raise _unknown_variable(fmu, name, where)
    variables = [fmu.variables[n] for n in names]
    for v in variables:
        if not v.settable:
            what = "a constant" if v.variability == "constant" else \
                f"a{'n' if v.causality[0] in 'aeiou' else ''} {v.causality}"
            initial = f' (initial="{v.initial}")' if v.initial and v.causality in ("output", "local") else ""
            raise RobofmuError(f"{where}: {v.name!r} is {what}{initial} of {fmu.path.stem}, which cannot be "
                               f"set: settable are {SETTABLE_RULE}")
    values = value if isinstance(value, list) else [value]
    if len(names) > 1 and not isinstance(value, list):
        values = [value] * len(names)   # a scalar for a vector sets every element
    if len(values) != len(names):
        raise RobofmuError(f"{where}: expected {len(names)} values for {name} "
                           f"({', '.join(names)}), got {len(values)}")
    return {v.name: typed_value(v, x, where, fmu.path.stem) for v, x in zip(variables, values)}


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise RobofmuError(f"{where}: [{key}] must be a table")
    return value


def parse_scenario(data: dict, path: Path | None, fmu_dir: Path | None = None) -> Scenario:
    """Check a scenario's data against the FMUs it names; ``path`` is used in messages."""
    label = str(path) if path else "scenario"
    scenario_dir = path.parent if path else Path.cwd()
    known_keys = {"description", "connections", "experiment", "fmus", "record", "export", "holds"}
    for key in data:
        if key not in known_keys:
            raise RobofmuError(f"{label}: unknown field {key!r} (expected one of {', '.join(sorted(known_keys))})")

    fmus = _table(data, "fmus", label)
    if not fmus:
        raise RobofmuError(f"{label}: no [fmus.<instance>] tables: a scenario needs at least one FMU")
    instances: dict[str, Instance] = {}
    for name, spec in fmus.items():
        where = f"{label}: fmus.{name}"
        if not _IDENTIFIER.match(name):
            raise RobofmuError(f"{label}: fmus.{name!r}: an instance name must be an identifier "
                               f"({IDENTIFIER_RULE}); it names files, e.g. in SSP archives")
        if not isinstance(spec, dict):
            raise RobofmuError(f"{where}: must be a table with fields fmu and parameters")
        for key in spec:
            if key not in ("fmu", "parameters", "step"):
                raise RobofmuError(f"{where}: unknown field {key!r} (expected fmu, parameters, step)")
        if "fmu" not in spec:
            raise RobofmuError(f"{where}.fmu: missing (which FMU this instance is)")
        try:
            info = read_fmu(_fmu_path(spec["fmu"], f"{where}.fmu", scenario_dir, fmu_dir))
        except RobofmuError as error:
            message = str(error)
            raise RobofmuError(message if message.startswith(where) else f"{where}.fmu: {message}") from None
        instance = Instance(name, info, step=check_instance_step(spec.get("step"), f"{where}.step"))
        parameters = spec.get("parameters", {})
        if not isinstance(parameters, dict):
            raise RobofmuError(f"{where}.parameters: must be a table of name = value")
        for pname, value in parameters.items():
            instance.parameters.update(_parameter_values(info, pname, value, f"{where}.parameters.{pname}"))
        instances[name] = instance

    _check_instantiation(instances, label)
    connections = _parse_connections(data.get("connections", []), instances, label)
    for name, instance in instances.items():
        _check_not_connected(instance, connections, f"{label}: fmus.{name}.parameters")

    connections = _parse_holds(_table(data, "holds", label), connections, instances, label)

    experiment = _table(data, "experiment", label)
    for key in experiment:
        if key not in ("start", "stop", "step", "ordering", "order", "hold"):
            raise RobofmuError(f"{label}: experiment.{key}: unknown field "
                               "(expected start, stop, step, ordering, order, hold)")
    hold = experiment.get("hold", DEFAULT_HOLD)
    if hold not in HOLDS:
        raise RobofmuError(f"{label}: experiment.hold = {hold!r}: expected one of {', '.join(HOLDS)}")

    def number(key, default=None):
        value = experiment.get(key, default)
        if value is None:
            raise RobofmuError(f"{label}: experiment.{key}: missing")
        number = _finite(value)
        if number is None:
            raise RobofmuError(f"{label}: experiment.{key}: expected a finite number of seconds, got {value!r}")
        return number

    start, stop, step = number("start", 0.0), number("stop"), number("step")
    ordering = experiment.get("ordering", "gauss-seidel")
    if ordering not in ORDERINGS:
        raise RobofmuError(f"{label}: experiment.ordering = {ordering!r}: expected one of {', '.join(ORDERINGS)}")
    order = experiment.get("order")
    if order is not None:
        if (not isinstance(order, list) or not all(isinstance(o, str) for o in order)
                or sorted(order) != sorted(instances)):
            raise RobofmuError(f"{label}: experiment.order: expected every instance exactly once "
                               f"({', '.join(instances)}), got {order!r}")

    record_table = _table(data, "record", label)
    for key in record_table:
        if key not in ("variables", "every"):
            raise RobofmuError(f"{label}: record.{key}: unknown field (expected variables, every)")
    record = _parse_record(record_table.get("variables"), instances, f"{label}: record.variables")
    every = record_table.get("every", 1)
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise RobofmuError(f"{label}: record.every = {every!r}: expected a whole number >= 1")

    export = _table(data, "export", label)
    for key in export:
        if key != "step":
            raise RobofmuError(f"{label}: export.{key}: unknown field (expected step)")
    export_step = export.get("step")
    if export_step is not None:
        if _finite(export_step) is None:
            raise RobofmuError(f"{label}: export.step: expected a finite number of seconds, got {export_step!r}")
        export_step = _finite(export_step)
        steps_between(start, stop, export_step, f"{label}: export.step")

    scenario = Scenario(path, str(data.get("description", "")), instances, connections, start, stop,
                        step, ordering, order, record, every, export_step, hold)
    scenario.n_steps  # checks step and stop now
    scenario.check_rates()  # and every instance's own step
    check_size(scenario)
    return scenario


def _check_instantiation(instances: dict[str, Instance], label: str) -> None:
    """An FMU with canBeInstantiatedOnlyOncePerProcess cannot be two instances of one run."""
    seen: dict[Path, str] = {}
    for name, instance in instances.items():
        cs = instance.fmu.model_description.coSimulation
        if cs.canBeInstantiatedOnlyOncePerProcess and instance.fmu.path in seen:
            raise RobofmuError(f"{label}: fmus.{name}: {instance.fmu.path.name} can be instantiated only once per "
                               f"process (canBeInstantiatedOnlyOncePerProcess) and is already instance "
                               f"{seen[instance.fmu.path]}")
        seen.setdefault(instance.fmu.path, name)


def _split_variable(text: str, instances: dict[str, Instance], where: str) -> tuple[str, list[str]]:
    instance, _, variable = text.partition(".")
    if instance not in instances:
        raise RobofmuError(f"{where}: unknown instance {instance!r} in {text!r} "
                           f"(instances: {', '.join(instances)})")
    names = instances[instance].fmu.expand(variable)
    if not variable or not names:
        raise RobofmuError(f"{where}: unknown variable {variable!r} of {instance} "
                           f"({instances[instance].fmu.path.stem}) in {text!r}")
    return instance, names


def _connection_pairs(item, instances: dict[str, Instance], where: str) -> tuple[str, str, list[tuple[str, str]]]:
    """``"a.x -> b.y"`` (vector shorthand too) -> (source, target, [(output, input), ...]), checked."""
    match = _CONNECTION.match(item) if isinstance(item, str) else None
    if not match:
        raise RobofmuError(f"{where}: expected \"instance.output -> instance.input\", got {item!r}")
    source, outputs = _split_variable(f"{match.group(1)}.{match.group(2)}", instances, where)
    target, inputs = _split_variable(f"{match.group(3)}.{match.group(4)}", instances, where)
    if len(outputs) != len(inputs):
        raise RobofmuError(f"{where}: {item!r} connects {len(outputs)} outputs to {len(inputs)} inputs")
    return source, target, list(zip(outputs, inputs))


def _parse_connections(items, instances: dict[str, Instance], label: str) -> list[Connection]:
    if not isinstance(items, list):
        raise RobofmuError(f"{label}: connections: expected a list of \"a.x -> b.y\" strings")
    connections: list[Connection] = []
    fed: dict[tuple[str, str], Connection] = {}
    for k, item in enumerate(items):
        where = f"{label}: connections[{k + 1}]"
        source, target, pairs = _connection_pairs(item, instances, where)
        for output, input_ in pairs:
            out_var = instances[source].fmu.variables[output]
            in_var = instances[target].fmu.variables[input_]
            if out_var.causality != "output":
                raise RobofmuError(f"{where}: {source}.{output} is an {out_var.causality}, "
                                   "not an output (connections go output -> input)")
            if in_var.causality != "input":
                kind = "output-to-output" if in_var.causality == "output" else f"to an {in_var.causality}"
                raise RobofmuError(f"{where}: {target}.{input_} is an {in_var.causality}, not an input "
                                   f"({kind} connection)")
            if out_var.type != in_var.type:
                raise RobofmuError(f"{where}: {source}.{output} ({out_var.type}) and "
                                   f"{target}.{input_} ({in_var.type}) have different types (a connection "
                                   "joins variables of one FMI type)")
            if out_var.items and in_var.items and set(out_var.items) != set(in_var.items):
                raise RobofmuError(f"{where}: {source}.{output} and {target}.{input_} are different "
                                   f"enumerations ({dict(out_var.items)} and {dict(in_var.items)})")
            connection = Connection(source, output, target, input_)
            if (target, input_) in fed:
                raise RobofmuError(f"{where}: input {target}.{input_} is connected twice "
                                   f"(also from {fed[(target, input_)].source}.{fed[(target, input_)].output})")
            fed[(target, input_)] = connection
            connections.append(connection)
    return connections


def _parse_holds(table: dict, connections: list[Connection], instances: dict[str, Instance],
                 label: str) -> list[Connection]:
    """The ``[holds]`` table: "source.output -> target.input" = hold, for connections of the list."""
    by_pair = {(c.source, c.output, c.target, c.input): k for k, c in enumerate(connections)}
    connections = list(connections)
    for key, hold in table.items():
        where = f"{label}: holds.{key!r}"
        if hold not in HOLDS:
            raise RobofmuError(f"{where} = {hold!r}: expected one of {', '.join(HOLDS)}")
        source, target, pairs = _connection_pairs(key, instances, where)
        for output, input_ in pairs:
            k = by_pair.get((source, output, target, input_))
            if k is None:
                raise RobofmuError(f"{where}: {source}.{output} -> {target}.{input_} is not one of the "
                                   "scenario's connections")
            kind = instances[target].fmu.variables[input_].type
            if kind != "Real" and hold != DEFAULT_HOLD:
                raise RobofmuError(f"{where} = {hold!r}: {target}.{input_} is of type {kind}; holds apply to "
                                   f"Real inputs only (any other keeps its value over a step: {DEFAULT_HOLD})")
            connections[k] = replace(connections[k], hold=hold)
    return connections


def _parse_record(items, instances: dict[str, Instance], where: str) -> list[tuple[str, str]]:
    if items is None:
        return [(name, output) for name, inst in instances.items() for output in inst.fmu.outputs]
    if not isinstance(items, list) or not all(isinstance(i, str) for i in items):
        raise RobofmuError(f"{where}: expected a list of \"instance.variable\" strings")
    record = []
    for item in items:
        instance, names = _split_variable(item, instances, where)
        record.extend((instance, n) for n in names if (instance, n) not in record)
    return record


def unset_inputs(scenario: Scenario) -> list[str]:
    """Inputs that are neither connected nor given a value, as ``instance.input``."""
    fed = {(c.target, c.input) for c in scenario.connections}
    return [f"{name}.{input_}" for name, inst in scenario.instances.items() for input_ in inst.fmu.inputs
            if (name, input_) not in fed and input_ not in inst.parameters]


def check_inputs(scenario: Scenario) -> None:
    """Every input connected or set (see the module docstring); one line naming those that are not."""
    unset = unset_inputs(scenario)
    if not unset:
        return
    instance = unset[0].split(".")[0]
    fmu = scenario.instances[instance].fmu
    bases = [b for b in fmu.base_names(("input",)) if any(f"{instance}.{n}" in unset for n in fmu.expand(b))]
    example = ", ".join(f"{b} = {_start_text(fmu, b)}" for b in bases[:2])
    several = len(unset) > 1
    raise RobofmuError(f"{scenario.label}: input{'s' if several else ''} {', '.join(unset)} "
                       f"{'are' if several else 'is'} not connected: connect {'them' if several else 'it'} or "
                       f"give {'them' if several else 'it'} a constant value (fmus.{instance}.parameters = "
                       f"{{ {example} }}, or --set)")


def _start_text(fmu: FmuInfo, base: str) -> str:
    """An input's start value(s) as TOML text (``0.0``, ``[0.0, 0.0]``, ``true``)."""
    values = [start_text(fmu.variables[n]) for n in fmu.expand(base)]
    return values[0] if base in fmu.variables else f"[{', '.join(values)}]"


def _check_not_connected(instance: Instance, connections: list[Connection], where: str) -> None:
    """A value for a connected input would be overridden by the connection: an error."""
    feeding = {c.input: c for c in connections if c.target == instance.name}
    for name in instance.parameters:
        if name in feeding:
            raise RobofmuError(f"{where}: {instance.name}.{name} is a connected input ({feeding[name]}): "
                               "the connection sets it at every step; drop the value or the connection")


def read_scenario_text(path) -> str:
    """A scenario file's text (one RobofmuError line when it is missing or not UTF-8)."""
    path = Path(path)
    if not path.is_file():
        raise RobofmuError(f"{path}: scenario file not found")
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise RobofmuError(f"{path}: not a UTF-8 text file (byte 0x{data[error.start]:02x} at offset "
                           f"{error.start}); a scenario is TOML text") from None


def load_scenario(path, fmu_dir: Path | None = None) -> Scenario:
    path = Path(path)
    text = read_scenario_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise RobofmuError(f"{path}: not valid TOML: {error}") from None
    return parse_scenario(data, path, fmu_dir)


def with_overrides(scenario: Scenario, step=None, ordering=None, stop=None,
                   settings: dict[str, object] | None = None, every: int | None = None,
                   hold: str | None = None, steps: dict[str, object] | None = None) -> Scenario:
    """A copy with the CLI's --step/--ordering/--stop/--set/--hold/--set-step applied and checked.

    ``settings`` maps ``"instance.name"`` to a value (number, list or string); the name
    ``step`` is the instance's own communication step (as ``steps``, which maps instance
    names to a step: seconds or "<m>x"), so that a sweep varies it like a parameter
    (``--vary controller.step=1x,10x``). A ``step`` is the step of every engine: it replaces
    the scenario's ``[export] step`` too. ``hold``
    replaces the hold of every connection (the experiment's and the per-connection ones).
    """
    label = scenario.label
    scenario = replace(scenario, instances={k: replace(v, parameters=dict(v.parameters))
                                            for k, v in scenario.instances.items()})
    if step is not None:
        scenario.step = float(step)
        scenario.export_step = None
    if stop is not None:
        scenario.stop = float(stop)
        if not math.isfinite(scenario.stop):
            raise RobofmuError(f"--stop {stop}: expected a finite number of seconds")
    if ordering is not None:
        if ordering not in ORDERINGS:
            raise RobofmuError(f"--ordering {ordering!r}: expected one of {', '.join(ORDERINGS)}")
        scenario.ordering = ordering
    if every is not None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise RobofmuError(f"--every {every}: expected a whole number >= 1")
        scenario.record_every = int(every)
    if hold is not None:
        if hold not in HOLDS:
            raise RobofmuError(f"--hold {hold!r}: expected one of {', '.join(HOLDS)}")
        scenario.hold = hold
        scenario.connections = [replace(c, hold=None) for c in scenario.connections]
    steps = {f"{name}.step": value for name, value in (steps or {}).items()}
    for key, value in {**(settings or {}), **steps}.items():
        instance, _, name = key.partition(".")
        flag = f"--set-step {instance}" if key in steps else f"--set {key}"
        if instance not in scenario.instances or not name:
            raise RobofmuError(f"{flag}: unknown instance {instance!r} "
                               f"(instances: {', '.join(scenario.instances)})")
        inst = scenario.instances[instance]
        if name == "step":
            inst.step, inst.step_from = check_instance_step(value, flag), flag
            continue
        inst.parameters.update(_parameter_values(inst.fmu, name, value, f"--set {key}"))
        _check_not_connected(inst, scenario.connections, f"--set {key}")
    steps_between(scenario.start, scenario.stop, scenario.step, label)
    scenario.check_rates()
    check_size(scenario)
    check_inputs(scenario)
    return scenario   # (an export step that does not divide a new stop is an error of the export)


def parse_step_setting(text: str) -> tuple[str, object]:
    """``controller=1e-3`` / ``controller=10x`` (the CLI's --set-step) -> (instance, step)."""
    name, sep, raw = text.partition("=")
    if not sep or not name.strip() or not raw.strip():
        raise RobofmuError(f"--set-step {text!r}: expected INSTANCE=SECONDS or INSTANCE=<m>x")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return name.strip(), value


def parse_setting(text: str) -> tuple[str, object]:
    """``observer.N=[-30,-30]`` / ``plant.h_int=1e-4`` / ``observer.integrator=euler``."""
    key, sep, raw = text.partition("=")
    if not sep or "." not in key:
        raise RobofmuError(f"--set {text!r}: expected instance.name=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as euler is a string
    return key.strip(), value
