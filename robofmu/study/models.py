"""How the study asks a model what it needs.

Every robofmu FMU says in its model description what it is to the study and which class of
the model math answers the study's questions (a vendor annotation written by
:mod:`robofmu.authoring.robot_fmu`)::

    <VendorAnnotations><Tool name="robofmu">
      <Study role="observer" interface="robomodels.reduced_order:ReducedOrderStudy"/>
    </Tool></VendorAnnotations>

The co-simulation core carries that annotation as opaque data
(``FmuInfo.tool_annotations``); :func:`study_model` turns a scenario instance -- the
annotation plus the instance's parameter values (:func:`parameter_values`) -- into the study
object ``Class.from_parameters(values)``. Nothing in the study looks a model up by name: a new
observer whose FMU names its own class appears in sweeps and reports as it is.

What the study may ask (every item optional; the study leaves out what a model does not offer):

* every role, for the monolithic reference and the sampled-loop theory (a *block*):
  ``initial_state(inputs)``, ``equilibrium_state(q)`` (at rest at the joint angles q),
  ``rate(t, state, inputs)``, ``outputs(t, state, inputs)`` (a dict by output base name),
  ``integrator`` ("rk4" with steps <= ``h_int``, or "euler"); inputs are a dict by input base
  name (vectors as arrays), exactly the FMU's variables; optionally
  ``output_derivatives(t, state, inputs, order)`` (what the FMU's fmi2GetRealOutputDerivatives
  gives; else the study differentiates the outputs along the state's rate);
* an observer: ``label``, ``kind``, ``pole`` (for the report; else the model identifier and NaN),
  ``integrator``, ``design_poles()``, ``error_matrix()`` (joint 1's linear velocity-error
  dynamics), ``bias_coefficients(H, hold, integrator)`` (the quasi-steady hold bias; ``hold``
  the signal the observer's measurement sees, :data:`robomodels.holds.SIGNALS`: "start", "end",
  "interpolate", ..., see :func:`robofmu.study.theory.measurement_hold`);
* any role: ``start_warnings(start, models)``: warnings about the run's initial point, each
  a phrase that reads after the scenario's name ("starts outside Theorem 6.3's guaranteed
  region (41): ..."); ``start`` is every role's outputs at the start time by base name,
  ``models`` every role's study object (roles held by one instance each;
  :func:`robofmu.study.theory.start_warnings` asks, ``robofmu run`` and ``robofmu sweep``
  print them);
* a reference: ``set_point()`` (the constant q_d, or None when it moves) and ``frozen_at(t)``
  (a set-point reference at its value at t: where the sampled loop of a moving reference is
  linearized).
"""
from __future__ import annotations

import importlib
import math
import re
from dataclasses import dataclass

import numpy as np

from ..cosim.scenario import Instance, Scenario
from ..errors import RobofmuError

ROLES = ("plant", "observer", "controller", "reference")
BLOCK = ("initial_state", "equilibrium_state", "rate", "outputs", "integrator")
_ELEMENT = re.compile(r"^(.*)\[(\d+)\]$")


def parameter_values(instance: Instance) -> dict[str, object]:
    """An instance's parameters by base name (vectors as arrays): FMU defaults, then the scenario's."""
    values: dict[str, dict[int, float] | float | str] = {}
    md = instance.fmu.model_description
    given = {**instance.real_parameters, **instance.string_parameters}
    for v in md.modelVariables:
        if v.causality != "parameter":
            continue
        value = given.get(v.name, v.start)
        if v.type == "Real":
            value = float(value)
        match = _ELEMENT.match(v.name)
        if match:
            values.setdefault(match.group(1), {})[int(match.group(2))] = value
        else:
            values[v.name] = value
    return {k: (np.array([v[i] for i in sorted(v)]) if isinstance(v, dict) else v)
            for k, v in values.items()}


@dataclass
class StudyModel:
    """One scenario instance as the study sees it."""

    instance: str
    model: str                 # the FMU's model identifier (a label, never a key)
    role: str | None
    interface: str | None
    study: object | None       # the study object, or None when the FMU names no interface

    def offers(self, *names: str) -> bool:
        return self.study is not None and all(hasattr(self.study, n) for n in names)

    @property
    def is_block(self) -> bool:
        return self.offers(*BLOCK)


def _factory(interface: str, where: str):
    module, _, name = interface.partition(":")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as error:
        raise RobofmuError(f"{where}: study interface {interface!r} not found ({error})") from None


def study_model(name: str, instance: Instance) -> StudyModel:
    """The instance as the study sees it (raises RobofmuError when the interface cannot be
    imported, ValueError/ModelError when the parameters are bad for it)."""
    annotation = dict(instance.fmu.tool_annotations.get("robofmu", ()))
    study = annotation.get("Study", {})
    model = instance.fmu.model_description.coSimulation.modelIdentifier
    interface = study.get("interface")
    obj = None
    if interface:
        obj = _factory(interface, f"{name} ({model})").from_parameters(parameter_values(instance))
    return StudyModel(name, model, study.get("role"), interface, obj)


def study_models(scenario: Scenario) -> dict[str, StudyModel]:
    """Every instance of a scenario as the study sees it, in the scenario's order."""
    return {name: study_model(name, inst) for name, inst in scenario.instances.items()}


def with_role(scenario: Scenario, role: str, models: dict[str, StudyModel] | None = None) -> StudyModel:
    """The one instance with ``role``; ValueError naming the role when there is none or several."""
    models = models or study_models(scenario)
    found = [m for m in models.values() if m.role == role]
    if len(found) != 1:
        raise ValueError(f"{scenario.label}: expected one instance with the role {role!r}, found "
                         f"{len(found)} ({', '.join(m.instance for m in found) or 'none'})")
    return found[0]


def by_role(models: dict[str, StudyModel]) -> dict[str, StudyModel]:
    """The instances by role, for the roles that one instance each holds."""
    roles = [m.role for m in models.values()]
    return {m.role: m for m in models.values() if m.role and roles.count(m.role) == 1}


@dataclass(frozen=True)
class ObserverInfo:
    """What the sweep's metrics rows and the report say about a scenario's observer."""

    label: str
    kind: str
    pole: float
    integrator: str

    def row(self) -> dict:
        return {"observer": self.label, "kind": self.kind, "pole": self.pole, "integrator": self.integrator}


def describe_observer(scenario: Scenario) -> ObserverInfo:
    """Label, kind, pole and integrator of the scenario's observer, as far as it says."""
    try:
        observer = with_role(scenario, "observer")
    except ValueError:
        return ObserverInfo("", "", math.nan, "")
    study = observer.study
    integrator = str(getattr(study, "integrator", "") or parameter_values(scenario.instances[observer.instance])
                     .get("integrator", ""))
    return ObserverInfo(getattr(study, "label", observer.model), getattr(study, "kind", observer.model),
                        float(getattr(study, "pole", math.nan)), integrator)
