"""``robofmu export-ssp``: a scenario as an SSP 1.0 archive, for other FMI tools.

The archive holds

* ``SystemStructure.ssd``: one ``ssd:Component`` per scenario instance (its FMU
  under ``resources/``) with a connector for every input and output of that FMU,
  one ``ssd:Connection`` per scalar connection (vector shorthand such as
  ``plant.q -> observer.q`` is expanded to ``q[1]``, ``q[2]``), the units of the
  connectors, and the default experiment (start, stop; the communication step as
  an OSP ``FixedStepAlgorithm`` annotation, which libcosim reads, and as a
  robofmu annotation with the ordering);
* ``resources/<instance>.ssv``: the instance's parameter values from the
  scenario (an SSV 1.0 parameter set, bound to its component by an
  ``ssd:ParameterBinding``; the names are the FMU variable names, as SSP
  requires for FMU components). Instances without parameters get no binding.

What the importing tools make of it (measured, see docs/interoperability.md):
libcosim reads the whole archive, parameter bindings and step included;
fmpy's ``fmpy.ssp`` reads and validates it but its ``simulate_ssp`` ignores
parameter bindings and takes a single parameter set with hierarchical names
instead, which :func:`fmpy_parameter_set` builds from the bindings.

libcosim's SSP reader (0.11) does not resolve XML namespaces: it looks for the
literal prefixes ``ssd:``, ``ssc:``, ``ssv:`` and ``osp:``, so those are the
prefixes written here.
"""
from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pandas as pd

from .errors import RobofmuError
from .scenario import Instance, Scenario

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
    "robofmu": "https://github.com/robofmu/robofmu/ssp-annotations",
}
for _prefix, _uri in NS.items():
    ET.register_namespace(_prefix, _uri)

SSD_NAME = "SystemStructure.ssd"
SCHEMAS = ("SystemStructureDescription.xsd", "SystemStructureParameterValues.xsd")
_BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


def _number(value: float) -> str:
    """Shortest text that reads back as exactly the same double (xs:double and C++ parse it)."""
    return repr(float(value))


def _system_name(scenario: Scenario) -> str:
    return scenario.path.stem if scenario.path else "robofmu"


def _ssv_name(instance: str) -> str:
    return f"resources/{instance}.ssv"


def parameter_set(instance: Instance) -> ET.Element:
    """The instance's scenario parameters as an ``ssv:ParameterSet`` (FMU variable names)."""
    root = ET.Element(_q("ssv", "ParameterSet"), {"version": "1.0", "name": instance.name})
    parameters = ET.SubElement(root, _q("ssv", "Parameters"))
    units = _variable_units(instance)
    for name, value in instance.real_parameters.items():
        p = ET.SubElement(parameters, _q("ssv", "Parameter"), {"name": name})
        attributes = {"value": _number(value)}
        if units.get(name):
            attributes["unit"] = units[name]
        ET.SubElement(p, _q("ssv", "Real"), attributes)
    for name, value in instance.string_parameters.items():
        p = ET.SubElement(parameters, _q("ssv", "Parameter"), {"name": name})
        ET.SubElement(p, _q("ssv", "String"), {"value": value})
    return root


def _variable_units(instance: Instance) -> dict[str, str]:
    return {v.name: getattr(v, "unit", None) or (v.declaredType.unit if v.declaredType else None)
            for v in instance.fmu.model_description.modelVariables}


def system_structure(scenario: Scenario) -> ET.Element:
    """The SSD of a scenario (see the module docstring)."""
    name = _system_name(scenario)
    from . import __version__ if False else None  # noqa: F401  (placeholder removed below)
