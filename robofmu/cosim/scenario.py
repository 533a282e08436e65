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

    [fmus.plant]
    fmu = "BN2DoF"                        # fmus/BN2DoF.fmu, or a path ending in .fmu
    parameters = { q0 = [3.0, -2.0], h_int = 1e-4 }

    [record]
    variables = ["plant.q", "observer.dq_hat"]   # default: every output
    every = 1                             # every m-th communication point

    [export]                              # optional: what an SSP export declares
    step = 5e-4                           # for tools that exchange once per step (default: step)

Everything is checked against the FMUs' model descriptions when loaded;
each problem is one :class:`~robofmu.errors.RobofmuError` line naming the
file and the field.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

from fmpy import read_model_description

from ..errors import RobofmuError
from ..locations import default_fmu_dir

ORDERINGS = ("jacobi", "gauss-seidel")
_CONNECTION = re.compile(r"^\s*([A-Za-z_]\w*)\.(\S+)\s*->\s*([A-Za-z_]\w*)\.(\S+)\s*$")
_VECTOR_ELEMENT = re.compile(r"^(.*)\[(\d+)\]$")


@dataclass(frozen=True)
class Variable:
    name: str
    value_reference: int
    causality: str
    type: str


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
    def outputs(self) -> list[str]:
        return [n for n, v in self.variables.items() if v.causality == "output"]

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
    """Model description of an FMU (cached by path and modification time)."""
    path = Path(path).resolve()
    key = (path, path.stat().st_mtime)
    if key not in _fmu_cache:
        md = read_model_description(str(path))
        variables = {v.name: Variable(v.name, v.valueReference, v.causality, v.type)
                     for v in md.modelVariables}
        inputs = tuple(v.name for v in md.modelVariables if v.causality == "input")
        dependencies = {}
        for unknown in md.outputs:
            deps = unknown.dependencies
            dependencies[unknown.variable.name] = (inputs if deps is None
                                                   else tuple(d.name for d in deps))
        _fmu_cache[key] = FmuInfo(path, md, variables, dependencies, _tool_annotations(path))
    return _fmu_cache[key]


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
    name: str
    fmu: FmuInfo
    real_parameters: dict[str, float] = field(default_factory=dict)
    string_parameters: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Connection:
    source: str          # instance name
    output: str          # variable name
    target: str
    input: str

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

    @property
    def label(self) -> str:
        return str(self.path) if self.path else "scenario"

    @property
    def n_steps(self) -> int:
        return steps_between(self.start, self.stop, self.step, self.label)


def steps_between(start: float, stop: float, step: float, where: str) -> int:
    """Number of communication steps; stop - start must be a whole multiple of the step."""
    if not (step > 0 and math.isfinite(step)):
        raise RobofmuError(f"{where}: experiment.step = {step}: must be a positive number of seconds")
    if not stop > start:
        raise RobofmuError(f"{where}: experiment.stop = {stop} must be after experiment.start = {start}")
    n = round((stop - start) / step)
    if abs(n * step - (stop - start)) > 1e-9 * max(1.0, abs(stop)):
        raise RobofmuError(f"{where}: experiment.stop - start = {stop - start:g} s is not a whole "
                           f"multiple of the step {step:g} s (would silently shorten the run)")
    return n


def _fmu_path(value, where: str, scenario_dir: Path, fmu_dir: Path) -> Path:
    if not isinstance(value, str) or not value:
        raise RobofmuError(f"{where}: expected the name of an FMU (e.g. \"BN2DoF\") or a path to a .fmu")
    if value.endswith(".fmu"):
        path = (scenario_dir / value) if not Path(value).is_absolute() else Path(value)
    else:
        path = fmu_dir / f"{value}.fmu"
    if not path.is_file():
        present = sorted(p.stem for p in Path(fmu_dir).glob("*.fmu"))
        hint = (f" (FMUs in {fmu_dir}: {', '.join(present)})" if present
                else f" (no FMUs in {fmu_dir}: run `robofmu build`)")
        raise RobofmuError(f"{where}: unknown FMU {value!r}: {path} does not exist{hint}")
    return path


def _parameter_values(fmu: FmuInfo, name: str, value, where: str) -> tuple[dict, dict]:
    """Scenario parameter -> ({real name: value}, {string name: value}), checked."""
    names = fmu.expand(name)
    if not names:
        raise RobofmuError(f"{where}: {fmu.path.stem} has no variable {name!r}")
    variables = [fmu.variables[n] for n in names]
    if any(v.causality not in ("parameter", "input") for v in variables):
        raise RobofmuError(f"{where}: {name!r} is an {variables[0].causality} of {fmu.path.stem}, "
                           "not a parameter")
    if variables[0].type == "String":
        if not isinstance(value, str):
            raise RobofmuError(f"{where}: expected a string, got {value!r}")
        return {}, {names[0]: value}
    values = value if isinstance(value, list) else [value]
    if len(names) > 1 and not isinstance(value, list):
        values = [value] * len(names)   # a scalar for a vector sets every element
    if len(values) != len(names):
        raise RobofmuError(f"{where}: expected {len(names)} values for {name} "
                           f"({', '.join(names)}), got {len(values)}")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RobofmuError(f"{where}: expected a finite number or a list of {len(names)} numbers, "
                               f"got {value!r}")
    return {n: float(v) for n, v in zip(names, values)}, {}


def _table(data: dict, key: str, where: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise RobofmuError(f"{where}: [{key}] must be a table")
    return value


def parse_scenario(data: dict, path: Path | None, fmu_dir: Path | None = None) -> Scenario:
    """Check a scenario's data against the FMUs it names; ``path`` is used in messages."""
    label = str(path) if path else "scenario"
    scenario_dir = path.parent if path else Path.cwd()
    fmu_dir = Path(fmu_dir) if fmu_dir else default_fmu_dir()
    known_keys = {"description", "connections", "experiment", "fmus", "record", "export"}
    for key in data:
        if key not in known_keys:
            raise RobofmuError(f"{label}: unknown field {key!r} (expected one of {', '.join(sorted(known_keys))})")

    fmus = _table(data, "fmus", label)
    if not fmus:
        raise RobofmuError(f"{label}: no [fmus.<instance>] tables: a scenario needs at least one FMU")
    instances: dict[str, Instance] = {}
    for name, spec in fmus.items():
        where = f"{label}: fmus.{name}"
        if not isinstance(spec, dict):
            raise RobofmuError(f"{where}: must be a table with fields fmu and parameters")
        for key in spec:
            if key not in ("fmu", "parameters"):
                raise RobofmuError(f"{where}: unknown field {key!r} (expected fmu, parameters)")
        if "fmu" not in spec:
            raise RobofmuError(f"{where}.fmu: missing (which FMU this instance is)")
        info = read_fmu(_fmu_path(spec["fmu"], f"{where}.fmu", scenario_dir, fmu_dir))
        instance = Instance(name, info)
        parameters = spec.get("parameters", {})
        if not isinstance(parameters, dict):
            raise RobofmuError(f"{where}.parameters: must be a table of name = value")
        for pname, value in parameters.items():
            reals, strings = _parameter_values(info, pname, value, f"{where}.parameters.{pname}")
            instance.real_parameters.update(reals)
            instance.string_parameters.update(strings)
        instances[name] = instance

    connections = _parse_connections(data.get("connections", []), instances, label)

    experiment = _table(data, "experiment", label)
    for key in experiment:
        if key not in ("start", "stop", "step", "ordering", "order"):
            raise RobofmuError(f"{label}: experiment.{key}: unknown field "
                               "(expected start, stop, step, ordering, order)")

    def number(key, default=None):
        value = experiment.get(key, default)
        if value is None:
            raise RobofmuError(f"{label}: experiment.{key}: missing")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobofmuError(f"{label}: experiment.{key}: expected a number, got {value!r}")
        return float(value)

    start, stop, step = number("start", 0.0), number("stop"), number("step")
    ordering = experiment.get("ordering", "gauss-seidel")
    if ordering not in ORDERINGS:
        raise RobofmuError(f"{label}: experiment.ordering = {ordering!r}: expected one of {', '.join(ORDERINGS)}")
    order = experiment.get("order")
    if order is not None:
        if (not isinstance(order, list) or sorted(order) != sorted(instances)):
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
        if isinstance(export_step, bool) or not isinstance(export_step, (int, float)):
            raise RobofmuError(f"{label}: export.step: expected a number, got {export_step!r}")
        export_step = float(export_step)
        steps_between(start, stop, export_step, f"{label}: export.step")

    scenario = Scenario(path, str(data.get("description", "")), instances, connections, start, stop,
                        step, ordering, order, record, every, export_step)
    scenario.n_steps  # checks step and stop now
    return scenario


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


def _parse_connections(items, instances: dict[str, Instance], label: str) -> list[Connection]:
    if not isinstance(items, list):
        raise RobofmuError(f"{label}: connections: expected a list of \"a.x -> b.y\" strings")
    connections: list[Connection] = []
    fed: dict[tuple[str, str], Connection] = {}
    for k, item in enumerate(items):
        where = f"{label}: connections[{k + 1}]"
        match = _CONNECTION.match(item) if isinstance(item, str) else None
        if not match:
            raise RobofmuError(f"{where}: expected \"instance.output -> instance.input\", got {item!r}")
        source, outputs = _split_variable(f"{match.group(1)}.{match.group(2)}", instances, where)
        target, inputs = _split_variable(f"{match.group(3)}.{match.group(4)}", instances, where)
        if len(outputs) != len(inputs):
            raise RobofmuError(f"{where}: {item!r} connects {len(outputs)} outputs to {len(inputs)} inputs")
        for output, input_ in zip(outputs, inputs):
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
                                   f"{target}.{input_} ({in_var.type}) have different types")
            connection = Connection(source, output, target, input_)
            if (target, input_) in fed:
                raise RobofmuError(f"{where}: input {target}.{input_} is connected twice "
                                   f"(also from {fed[(target, input_)].source}.{fed[(target, input_)].output})")
            fed[(target, input_)] = connection
            connections.append(connection)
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


def load_scenario(path, fmu_dir: Path | None = None) -> Scenario:
    path = Path(path)
    if not path.is_file():
        raise RobofmuError(f"{path}: scenario file not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise RobofmuError(f"{path}: not valid TOML: {error}") from None
    return parse_scenario(data, path, fmu_dir)


def with_overrides(scenario: Scenario, step=None, ordering=None, stop=None,
                   settings: dict[str, object] | None = None, every: int | None = None) -> Scenario:
    """A copy with the CLI's --step/--ordering/--stop/--set applied and checked.

    ``settings`` maps ``"instance.name"`` to a value (number, list or string). A ``step`` is
    the step of every engine: it replaces the scenario's ``[export] step`` too.
    """
    label = scenario.label
    scenario = replace(scenario, instances={k: replace(v, real_parameters=dict(v.real_parameters),
                                                       string_parameters=dict(v.string_parameters))
                                            for k, v in scenario.instances.items()})
    if step is not None:
        scenario.step = float(step)
        scenario.export_step = None
    if stop is not None:
        scenario.stop = float(stop)
    if ordering is not None:
        if ordering not in ORDERINGS:
            raise RobofmuError(f"--ordering {ordering!r}: expected one of {', '.join(ORDERINGS)}")
        scenario.ordering = ordering
    if every is not None:
        if every < 1:
            raise RobofmuError(f"--every {every}: expected a whole number >= 1")
        scenario.record_every = int(every)
    for key, value in (settings or {}).items():
        instance, _, name = key.partition(".")
        if instance not in scenario.instances or not name:
            raise RobofmuError(f"--set {key}: unknown instance {instance!r} "
                               f"(instances: {', '.join(scenario.instances)})")
        inst = scenario.instances[instance]
        reals, strings = _parameter_values(inst.fmu, name, value, f"--set {key}")
        inst.real_parameters.update(reals)
        inst.string_parameters.update(strings)
    steps_between(scenario.start, scenario.stop, scenario.step, label)
    return scenario   # (an export step that does not divide a new stop is an error of the export)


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
