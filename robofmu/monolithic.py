"""Monolithic reference for the Khelfi scenarios: the same closed loop as one ODE.

Plant (1), observer ((14)-(16) or Deza-Gauthier), controller ((68) or (79)) and
reference are taken from a scenario (the same FMU parameters, defaults from
the FMUs' model descriptions) and integrated together by
``scipy.integrate.solve_ivp`` with tight tolerances: there is no
communication step, no sample-and-hold and no ordering. A co-simulation of the
scenario must converge to it as H -> 0.

It reuses the model functions of :mod:`robomodels` (the physics is the same
by construction); what it checks independently is the co-simulation:
the master's exchange, hold and ordering, and the FMUs' integrators.
"""
from __future__ import annotations

import re

import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from robomodels import bn2dof, control_laws, high_gain, reduced_order

from .errors import RobofmuError
from .scenario import Instance, Scenario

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


def _coefficients(p: dict) -> bn2dof.Coefficients:
    return bn2dof.Coefficients(p["phi11"], p["phi12"], p["phi22"], p["phi_c"], p["grav1"], p["grav12"],
                               p["g"], p["Fv"])


def _role(scenario: Scenario, models: tuple[str, ...]) -> tuple[str, Instance]:
    found = [(n, i) for n, i in scenario.instances.items()
             if i.fmu.model_description.coSimulation.modelIdentifier in models]
    if len(found) != 1:
        raise RobofmuError(f"{scenario.label}: the monolithic reference needs exactly one of "
                           f"{', '.join(models)}; found {len(found)}")
    return found[0]


def solve(scenario: Scenario, rtol: float = 1e-11, atol: float = 1e-11) -> pd.DataFrame:
    """The closed loop of a Khelfi scenario on the scenario's communication grid.

    Columns are named like the co-simulation's (``plant.q[1]``, ...), for the
    signals the monolithic model has: plant q, dq; observer q_hat, dq_hat;
    controller tau; reference q_ref, dq_ref, ddq_ref.
    """
    plant_name, plant = _role(scenario, ("BN2DoF",))
    obs_name, obs = _role(scenario, ("ReducedOrderObserver", "HighGainObserver"))
    ctl_name, ctl = _role(scenario, ("PDGravity", "TrajectoryTracking"))
    ref_name, ref = _role(scenario, ("Reference",))
    pp, po, pc, pr = (parameter_values(i) for i in (plant, obs, ctl, ref))
    plant_model, obs_model, ctl_model = _coefficients(pp), _coefficients(po), _coefficients(pc)
    n = bn2dof.N_JOINTS
    reduced = obs.fmu.model_description.coSimulation.modelIdentifier == "ReducedOrderObserver"
    tracking = ctl.fmu.model_description.coSimulation.modelIdentifier == "TrajectoryTracking"

    if reduced:
        design = reduced_order.design(po["R1"], po["R2"], po["N"])
        observer_state0 = reduced_order.initial_z(design, pp["q0"], po["dq_hat0"])
    else:
        k = high_gain.gain(po["theta"])
        observer_state0 = np.concatenate([po["q_hat0"], po["dq_hat0"]])

    def estimate(q, w):
        return reduced_order.estimate(design, w, q) if reduced else (w[:n], w[n:])

    def torque(t, q, dq_hat):
        q_d, dq_d, ddq_d = control_laws.reference(pr["a"], pr["b"], pr["omega"], t)
        if tracking:
            return control_laws.trajectory_tracking(ctl_model, pc["Kp"], pc["Kv"], q, dq_hat, q_d, dq_d, ddq_d)
        return control_laws.pd_gravity(ctl_model, pc["Kp"], pc["Kv"], q, dq_hat, q_d)

    def rhs(t, y):
        q, dq, w = y[:n], y[n:2 * n], y[2 * n:]
        tau = torque(t, q, estimate(q, w)[1])
        plant_rate = np.concatenate([dq, bn2dof.acceleration(plant_model, q, dq, tau)])
        if reduced:
            observer_rate = reduced_order.z_rate(design, obs_model, w, q, tau)
        else:
            observer_rate = high_gain.state_rate(obs_model, k, w, q, tau)
        return np.concatenate([plant_rate, observer_rate])

    times = scenario.start + scenario.step * np.arange(scenario.n_steps + 1)
    y0 = np.concatenate([pp["q0"], pp["dq0"], observer_state0])
    solution = solve_ivp(rhs, (times[0], times[-1]), y0, method="DOP853", t_eval=times,
                         rtol=rtol, atol=atol)
    if not solution.success:
        raise RobofmuError(f"{scenario.label}: monolithic reference failed: {solution.message}")

    columns: dict[str, np.ndarray] = {"time": times}
    rows = {name: [] for name in ("q", "dq", "q_hat", "dq_hat", "tau", "q_ref", "dq_ref", "ddq_ref")}
    for t, y in zip(times, solution.y.T):
        q, dq, w = y[:n], y[n:2 * n], y[2 * n:]
        q_hat, dq_hat = estimate(q, w)
        for name, value in zip(rows, (q, dq, q_hat, dq_hat, torque(t, q, dq_hat),
                                      *control_laws.reference(pr["a"], pr["b"], pr["omega"], t))):
            rows[name].append(value)
    owners = {"q": plant_name, "dq": plant_name, "q_hat": obs_name, "dq_hat": obs_name,
              "tau": ctl_name, "q_ref": ref_name, "dq_ref": ref_name, "ddq_ref": ref_name}
    for name, values in rows.items():
        values = np.array(values)
        for i in range(n):
            columns[f"{owners[name]}.{name}[{i + 1}]"] = values[:, i]
    return pd.DataFrame(columns)
