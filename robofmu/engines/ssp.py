"""``robofmu export-ssp``: a scenario as an SSP 1.0 archive, for other FMI tools.

The archive holds

* ``SystemStructure.ssd``: one ``ssd:Component`` per scenario instance (its FMU
  under ``resources/``) with a connector for every input and output of that FMU,
  one ``ssd:Connection`` per scalar connection (vector shorthand such as
  ``plant.q -> observer.q`` is expanded to ``q[1]``, ``q[2]``), the units of the
  connectors, and the default experiment: start and stop time, and the
  communication step as an OSP ``FixedStepAlgorithm`` annotation (which libcosim
  reads; SSP 1.0 itself has no field for it) and in a robofmu annotation together
  with the scenario's ordering; an instance with its own communication step (a multi-rate
  scenario, ``[fmus.<name>] step``) carries it as OSP's ``osp:StepSizeHint`` annotation of its
  component, from which libcosim's fixed-step algorithm takes its step decimation factor
  (SSP 1.0 has no field for it either);
* ``resources/<instance>.ssv``: the instance's parameter values from the scenario
  as an SSV 1.0 parameter set, bound to its component by an ``ssd:ParameterBinding``.
  The names are the FMU's variable names, as SSP requires for FMU components.
  An instance without scenario parameters gets no binding (the FMU's defaults).
  Every set carries the same name, the system's (the scenario's file name): ecos applies
  the one set named on its command line (``--parameterSet``) and took per-instance names
  for alternatives, applying one instance's parameters only.

The step the export declares (:func:`export_scenario`): the tools that read an SSP
(libcosim, fmpy.ssp, ecos) exchange values once per step, Jacobi-style, so every
direct-feedthrough FMU in a chain adds one step of delay that robofmu's master does not
have. A scenario whose loop does not tolerate that delay at its own step names the step
it does tolerate in ``[export] step`` (found by measurement, see the scenario file); the
export declares that step and first runs robofmu's emulation of the once-per-step exchange
(:func:`robofmu.engines.libcosim.simulate_once_per_step`) over the first
:data:`CHECK_SECONDS`: an export whose run fails there is refused with one line that says
why and what to do.

What the importing tools make of it (measured; see docs/interoperability.md):
libcosim reads all of it, parameter bindings and step included. fmpy's
``fmpy.ssp`` reads and validates it, but ``simulate_ssp`` ignores parameter
bindings; it takes one parameter set with hierarchical names
(``plant.q0[1]``), which :func:`fmpy_parameter_set` builds from the bindings.

libcosim's SSP reader (0.11) does not resolve XML namespaces: it looks for the
literal prefixes ``ssd:``, ``ssc:``, ``ssv:`` and ``osp:``, so exactly those
prefixes are written.
"""
from __future__ import annotations

import math
import re
import zipfile
from dataclasses import replace
from pathlib import Path
from xml.etree import ElementTree as ET

import pandas as pd

from ..cosim.atomic import check_output, replacing
from ..cosim.master import RunFailed
from ..errors import RobofmuError
from ..cosim.scenario import IDENTIFIER_RULE, Instance, Scenario

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
    "robofmu": "urn:robofmu:ssp-annotations",
}
for _prefix, _uri in NS.items():
    ET.register_namespace(_prefix, _uri)

SSD_NAME = "SystemStructure.ssd"
OSP_ANNOTATION = "com.opensimulationplatform"
ROBOFMU_ANNOTATION = "org.robofmu.experiment"
_BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")
CHECK_SECONDS = 0.2   # how much of an export robofmu runs in the once-per-step exchange first


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


def _number(value: float) -> str:
    """Shortest text that reads back as exactly the same double (in Python, C++ and xs:double)."""
    return repr(float(value))


def system_name(scenario: Scenario) -> str:
    return scenario.path.stem if scenario.path else "robofmu"


def ssv_path(instance: str) -> str:
    """Where an instance's parameter set lives inside the archive (an instance name is an
    identifier, checked when the scenario is read; checked again here, as it names a file)."""
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", instance):
        raise RobofmuError(f"instance {instance!r}: not an identifier ({IDENTIFIER_RULE}); it cannot name "
                           "a file in the archive")
    return f"resources/{instance}.ssv"


def fmu_path(instance: Instance) -> str:
    return f"resources/{instance.fmu.path.name}"


def _units_of(instance: Instance) -> dict[str, str | None]:
    return {v.name: v.unit or (v.declaredType.unit if v.declaredType else None)
            for v in instance.fmu.model_description.modelVariables}


def parameter_set(instance: Instance, set_name: str) -> ET.Element:
    """The instance's scenario parameters as an ``ssv:ParameterSet`` called ``set_name`` (the
    system's: one name for every set, see the module docstring), FMU variable names, each as its
    FMI type (an Enumeration by the name of its item, as SSV 1.0 states it)."""
    root = ET.Element(_q("ssv", "ParameterSet"), {"version": "1.0", "name": set_name})
    parameters = ET.SubElement(root, _q("ssv", "Parameters"))
    units = _units_of(instance)
    for name, value in instance.parameters.items():
        variable = instance.fmu.variables[name]
        p = ET.SubElement(parameters, _q("ssv", "Parameter"), {"name": name})
        if variable.type == "Real":
            attributes = {"value": _number(value)}
            if units.get(name):
                attributes["unit"] = units[name]
        elif variable.type == "Enumeration":     # (FMI 2.0: an Enumeration always has a declared type)
            attributes = {"value": next(item for item, number in variable.items if number == value)}
        elif variable.type == "Boolean":
            attributes = {"value": "true" if value else "false"}
        else:
            attributes = {"value": str(value)}
        ET.SubElement(p, _q("ssv", variable.type), attributes)
    if any(units.get(n) for n in instance.real_parameters):
        _add_units(root, [instance], only=set(instance.real_parameters), tag=_q("ssv", "Units"))
    return root


def _add_units(parent: ET.Element, instances, only: set[str] | None, tag: str) -> None:
    """``<Units>`` with every unit the connectors/parameters use, from the FMUs' UnitDefinitions."""
    used: dict[str, object] = {}
    for instance in instances:
        md = instance.fmu.model_description
        definitions = {u.name: u for u in md.unitDefinitions}
        for name, unit in _units_of(instance).items():
            variable = instance.fmu.variables.get(name)
            wanted = (name in only) if only is not None else (
                variable is not None and variable.causality in ("input", "output"))
            if unit and wanted and unit in definitions:
                used.setdefault(unit, definitions[unit])
    if not used:
        return
    units = ET.SubElement(parent, tag)
    for name in sorted(used):
        unit = ET.SubElement(units, _q("ssc", "Unit"), {"name": name})
        base = used[name].baseUnit
        attributes = {k: str(getattr(base, k)) for k in _BASE_UNITS if getattr(base, k, 0)}
        if base is not None and base.factor != 1.0:
            attributes["factor"] = _number(base.factor)
        if base is not None and base.offset != 0.0:
            attributes["offset"] = _number(base.offset)
        ET.SubElement(unit, _q("ssc", "BaseUnit"), attributes)


def _enumeration_name(variable) -> str:
    return variable.declared_type or f"{variable.name} items"


def _type_element(variable) -> tuple[str, dict[str, str]]:
    """A connector's type element: ssc:Real, Integer, Boolean, String, or ssc:Enumeration naming
    its enumeration in the SSD's ``Enumerations``."""
    if variable.type == "Enumeration":
        return _q("ssc", "Enumeration"), {"name": _enumeration_name(variable)}
    return _q("ssc", variable.type), {}


def _add_enumerations(root: ET.Element, enumerations: dict[str, tuple[tuple[str, int], ...]]) -> None:
    """``<ssd:Enumerations>`` with the items of every enumeration a connector names."""
    if not enumerations:
        return
    element = ET.SubElement(root, _q("ssd", "Enumerations"))
    for name, items in enumerations.items():
        enumeration = ET.SubElement(element, _q("ssc", "Enumeration"), {"name": name})
        for item, value in items:
            ET.SubElement(enumeration, _q("ssc", "Item"), {"name": item, "value": str(value)})


def system_structure(scenario: Scenario) -> ET.Element:
    """The SSD of a scenario (see the module docstring)."""
    from .. import __version__

    name = system_name(scenario)
    root = ET.Element(_q("ssd", "SystemStructureDescription"),
                      {"version": "1.0", "name": name, "generationTool": f"robofmu {__version__}"})
    system_attributes = {"name": name}
    if scenario.description:
        system_attributes["description"] = " ".join(scenario.description.split())
    system = ET.SubElement(root, _q("ssd", "System"), system_attributes)
    elements = ET.SubElement(system, _q("ssd", "Elements"))
    enumerations: dict[str, tuple[tuple[str, int], ...]] = {}
    for instance in scenario.instances.values():
        component = ET.SubElement(elements, _q("ssd", "Component"), {
            "name": instance.name, "type": "application/x-fmu-sharedlibrary",
            "source": fmu_path(instance), "implementation": "CoSimulation"})
        connectors = ET.SubElement(component, _q("ssd", "Connectors"))
        units = _units_of(instance)
        connected = {c.input for c in scenario.connections if c.target == instance.name} | \
            {c.output for c in scenario.connections if c.source == instance.name}
        for variable in instance.fmu.variables.values():
            if variable.causality not in ("input", "output"):
                continue
            if variable.type == "Enumeration" and variable.name not in connected:
                continue   # libcosim 0.11's SSP reader aborts on any Enumeration connector
            connector = ET.SubElement(connectors, _q("ssd", "Connector"),
                                      {"name": variable.name, "kind": variable.causality})
            tag, attributes = _type_element(variable)
            if variable.type == "Real" and units.get(variable.name):
                attributes["unit"] = units[variable.name]
            if variable.type == "Enumeration":
                enumerations.setdefault(attributes["name"], variable.items)
            ET.SubElement(connector, tag, attributes)
        if instance.parameters:
            bindings = ET.SubElement(component, _q("ssd", "ParameterBindings"))
            ET.SubElement(bindings, _q("ssd", "ParameterBinding"), {
                "type": "application/x-ssp-parameter-set", "source": ssv_path(instance.name)})
        if scenario.multiple(instance.name) > 1:
            # after the bindings: the SSD schema puts a component's Annotations last
            hint = ET.SubElement(ET.SubElement(component, _q("ssd", "Annotations")), _q("ssc", "Annotation"),
                                 {"type": OSP_ANNOTATION})
            ET.SubElement(hint, _q("osp", "StepSizeHint"), {"value": _number(scenario.own_step(instance.name))})
    if scenario.connections:
        connections = ET.SubElement(system, _q("ssd", "Connections"))
        for c in scenario.connections:
            ET.SubElement(connections, _q("ssd", "Connection"), {
                "startElement": c.source, "startConnector": c.output,
                "endElement": c.target, "endConnector": c.input})
    _add_enumerations(root, enumerations)
    _add_units(root, scenario.instances.values(), only=None, tag=_q("ssd", "Units"))

    experiment = ET.SubElement(root, _q("ssd", "DefaultExperiment"),
                               {"startTime": _number(scenario.start), "stopTime": _number(scenario.stop)})
    annotations = ET.SubElement(experiment, _q("ssd", "Annotations"))
    osp = ET.SubElement(annotations, _q("ssc", "Annotation"), {"type": OSP_ANNOTATION})
    algorithm = ET.SubElement(osp, _q("osp", "Algorithm"))
    ET.SubElement(algorithm, _q("osp", "FixedStepAlgorithm"), {"baseStepSize": _number(scenario.step)})
    ours = ET.SubElement(annotations, _q("ssc", "Annotation"), {"type": ROBOFMU_ANNOTATION})
    ET.SubElement(ours, _q("robofmu", "Experiment"), {
        "stepSize": _number(scenario.step), "ordering": scenario.ordering,
        "recordEvery": str(scenario.record_every),
        "record": " ".join(f"{i}.{v}" for i, v in scenario.record)})
    return root


def _xml_bytes(root: ET.Element) -> bytes:
    ET.indent(root)
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True) + b"\n"


def check_ssp_output(scenario: Scenario, out, what: str = "--out") -> Path:
    """``out`` may take the SSP archive of ``scenario`` (ends in .ssp, a regular file or
    nothing, not one of the scenario's files); raises a one-line RobofmuError."""
    out = Path(out)
    if out.suffix != ".ssp":
        raise RobofmuError(f"{what} {out}: an SSP archive must end in .ssp")
    check_output(out, what, scenario.input_files)
    return out


def export_scenario(scenario: Scenario) -> Scenario:
    """The scenario as the SSP's tools run it: at the ``[export] step`` (else its own step),
    Jacobi (their only ordering), the recorded points kept at the same times where the steps
    allow; each instance keeps its own communication step in seconds (a whole multiple of the
    exported step, else a one-line error). Applying it twice changes nothing."""
    step = scenario.export_step or scenario.step
    interval = scenario.step * scenario.record_every
    every = round(interval / step)
    every = every if every >= 1 and abs(every * step - interval) <= 1e-9 * interval else scenario.record_every
    instances = {name: replace(inst, step=scenario.own_step(name) if scenario.multiple(name) > 1 else None,
                               step_from=inst.step_from or (f"{scenario.label}: fmus.{name}.step (exported at "
                                                            f"the [export] step {step:g} s)"
                                                            if step != scenario.step else ""))
                 for name, inst in scenario.instances.items()}
    exported = replace(scenario, step=step, export_step=step, ordering="jacobi", record_every=every,
                       instances=instances)
    exported.check_rates()     # every instance's step a whole multiple of the exported step
    return exported


def check_once_per_step(scenario: Scenario) -> None:
    """Run the first :data:`CHECK_SECONDS` of ``scenario`` (as :func:`export_scenario` gives it)
    in robofmu's emulation of the once-per-step exchange; a failed run is a one-line
    RobofmuError saying why and what to do."""
    from .libcosim import simulate_once_per_step

    stop = min(scenario.stop, scenario.start + CHECK_SECONDS)
    n = round((stop - scenario.start) / scenario.step)
    period = math.lcm(*scenario.multiples.values())        # a whole number of every instance's steps
    n = max(n - n % period, min(period, scenario.n_steps))
    short = replace(scenario, stop=scenario.start + n * scenario.step) if n >= 1 else scenario
    try:
        simulate_once_per_step(short)
    except RunFailed as failure:
        reason = str(failure).splitlines()[0]
        raise RobofmuError(
            f"{scenario.label}: not exported: tools that read an SSP (libcosim, fmpy.ssp, ecos) exchange "
            f"values once per step, and at H = {scenario.step:g} s that run fails ({reason}); export at "
            f"a smaller step (--step) or set [export] step in the scenario") from None


def export_ssp(scenario: Scenario, out, check: bool = True) -> Path:
    """Write ``scenario`` as an SSP archive at ``out`` (atomically); returns the path.

    The archive declares the step of :func:`export_scenario`; with ``check`` the export is
    first run briefly in the once-per-step exchange (:func:`check_once_per_step`).
    """
    out = check_ssp_output(scenario, out)
    scenario = export_scenario(scenario)
    if check:
        check_once_per_step(scenario)
    # the archive is closed before replacing() moves it into place
    with replacing(out, inputs=scenario.input_files) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(SSD_NAME, _xml_bytes(system_structure(scenario)))
        written = set()
        for instance in scenario.instances.values():
            if fmu_path(instance) not in written:
                archive.write(instance.fmu.path, fmu_path(instance))
                written.add(fmu_path(instance))
            if instance.parameters:
                archive.writestr(ssv_path(instance.name),
                                 _xml_bytes(parameter_set(instance, system_name(scenario))))
    return out


# ------------------------------------------------------------------ checking
def validate_ssp(path) -> list[str]:
    """Validate the archive's SSD and SSVs against the SSP 1.0 schemas that fmpy ships.

    Returns the problems (empty when valid); needs lxml (a dependency of fmpy.ssp).
    """
    from lxml import etree
    import fmpy

    schema_dir = Path(fmpy.__file__).parent / "ssp" / "schema"
    schemas = {kind: etree.XMLSchema(etree.parse(str(schema_dir / name)))
               for kind, name in (("ssd", "SystemStructureDescription.xsd"),
                                  ("ssv", "SystemStructureParameterValues.xsd"))}
    problems = []
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        if SSD_NAME not in names:
            return [f"{path}: no {SSD_NAME}"]
        for name in names:
            kind = "ssd" if name.endswith(".ssd") else "ssv" if name.endswith(".ssv") else None
            if kind is None:
                continue
            document = etree.fromstring(archive.read(name))
            if not schemas[kind].validate(document):
                problems += [f"{name}:{e.line}: {e.message}" for e in schemas[kind].error_log]
    return problems


# --------------------------------------------------------------- fmpy.ssp
def fmpy_parameter_set(ssp_path):
    """The SSP's component parameter bindings as the one parameter set ``fmpy.ssp`` applies.

    ``fmpy.ssp.simulation.simulate_ssp`` does not apply the bindings in the SSD;
    it takes a ``ParameterSet`` whose names start with the component's path
    (``plant.q0[1]``). This reads the SSD with fmpy's reader (which validates it
    and the SSVs) and renames each bound parameter accordingly, its value as the number
    simulate_ssp sets (it takes a Boolean for true whenever the value is not 0.0, the text
    "false" too; an Enumeration's item name becomes its value). simulate_ssp cannot set a
    String: one that binds the FMU's own start value is left out (the FMU has it already),
    any other is a RobofmuError.
    """
    from fmpy.ssp.ssd import Parameter, ParameterSet, find_components, read_ssd

    ssd = read_ssd(str(ssp_path))
    merged = ParameterSet(name="robofmu")
    for component in find_components(ssd.system):
        for binding in component.parameterBindings:
            for values in binding.parameterValues:
                for p in values.parameters:
                    if p.type == "String" and p.value == _start_values(ssp_path, component.source).get(p.name):
                        continue
                    if p.type == "String":
                        raise RobofmuError(f"{ssp_path}: {component.name}.{p.name} is a String parameter; "
                                           "fmpy's simulate_ssp sets Real, Integer, Enumeration and Boolean "
                                           "values only")
                    parameter = Parameter(name=f"{component.name}.{p.name}")
                    parameter.type = p.type
                    parameter.value = (p.value.strip().lower() in ("true", "1") if p.type == "Boolean"
                                       else _items(ssp_path, component.source, p.name)[p.value]
                                       if p.type == "Enumeration" else p.value)
                    merged.parameters.append(parameter)
    return merged


def _model_variables(ssp_path, fmu_member: str) -> dict[str, object]:
    """The variables (fmpy's) of an FMU inside the SSP archive, by name."""
    import io

    from fmpy import read_model_description

    with zipfile.ZipFile(ssp_path) as archive:
        md = read_model_description(io.BytesIO(archive.read(fmu_member)))
    return {v.name: v for v in md.modelVariables}


def _items(ssp_path, fmu_member: str, name: str) -> dict[str, int]:
    """An Enumeration variable's items (name -> value) in an FMU inside the SSP archive."""
    return {item.name: int(item.value) for item in _model_variables(ssp_path, fmu_member)[name].declaredType.items}


def _start_values(ssp_path, fmu_member: str) -> dict[str, str | None]:
    """The start values of an FMU inside the SSP archive, by variable name."""
    return {name: v.start for name, v in _model_variables(ssp_path, fmu_member).items()}


def simulate_with_fmpy(ssp_path, stop_time: float, step_size: float,
                       start_time: float = 0.0) -> pd.DataFrame:
    """Run the SSP with ``fmpy.ssp.simulation.simulate_ssp`` and the bound parameters.

    fmpy's loop (0.3.32): every component sets its inputs, steps and reads its
    outputs, then the connections are applied, Jacobi-style; inputs start at 0
    and there is no exchange during initialisation; each row is labelled with the
    *start* time t_k of the step but holds the values at t_k + H.
    """
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import find_components, read_ssd

    for component in find_components(read_ssd(str(ssp_path)).system):
        variables = _model_variables(ssp_path, component.source)
        for connector in component.connectors:
            if variables[connector.name].type == "String":
                raise RobofmuError(f"{ssp_path}: {component.name}.{connector.name} is a String connector; "
                                   "fmpy's simulate_ssp reads and writes Real, Integer, Enumeration and "
                                   "Boolean connectors only")
    result = simulate_ssp(str(ssp_path), start_time=start_time, stop_time=stop_time,
                          step_size=step_size, parameter_set=fmpy_parameter_set(ssp_path))
    return pd.DataFrame({name: result[name] for name in result.dtype.names})
