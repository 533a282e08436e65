"""Monolithic reference: a scenario's closed loop as one ODE, with no communication step.

Every instance is asked for its block (:mod:`robofmu.study.models`: the same pure functions of
:mod:`robomodels` the FMUs run, with the instance's parameters); the blocks are wired by the
scenario's own connections, evaluated in the feedthrough order of the master's exchange
(the Jacobi plan's resolution, executed by :class:`~robofmu.study.model_loop.ModelLoop`), and
their states integrated together by ``scipy.integrate.solve_ivp`` with tight tolerances: no
sample-and-hold and no ordering. A co-simulation of the scenario must converge to it as H -> 0.

It shares the physics with the FMUs by construction; what it checks independently is the
co-simulation: the master's exchange, hold and ordering, and the FMUs' integrators.

``sampled`` (multi-rate scenarios): the monolithic *sampled-data* reference. The named instances
(a digital controller) are sampled at their own communication step H_s (the scenario's
``[fmus.<name>] step``): at each t_j = start + j H_s the whole exchange is resolved, then those
instances' outputs and inputs are held until t_{j+1}, while everything else stays continuous
(one ``solve_ivp`` per sampling interval, as the forcing jumps at the sampling instants). A
multi-rate co-simulation with the sampled instances at H_s and the others at a base step h
converges to it as h -> 0 with H_s fixed.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from ..cosim.scenario import Scenario
from ..errors import RobofmuError
from .model_loop import resolved_at_start
from .models import study_models


def solve(scenario: Scenario, rtol: float = 1e-11, atol: float = 1e-11, sampled: tuple[str, ...] = ()) -> pd.DataFrame:
    """The closed loop on the scenario's communication grid: ``time`` and every output of every
    instance, named like the co-simulation's columns (``plant.q[1]``, ...); ``sampled``:
    instances sampled and held at their own step (module docstring)."""
    models = study_models(scenario)
    missing = [f"{m.instance} ({m.model})" for m in models.values() if not m.is_block]
    if missing:
        raise RobofmuError(f"{scenario.label}: the monolithic reference needs every model's dynamics; "
                           f"not offered by {', '.join(missing)}")
    loop = resolved_at_start(scenario, [m.study for m in models.values()])
    resolve = loop.plan.initialize
    held_instances = {loop.plan.instances.index(name) for name in sampled}
    # between sampling instants the sampled instances are neither read nor set: their outputs
    # (bus slots) and inputs stay at the values of the last instant
    between = tuple(a for a in resolve if a.instance not in held_instances)
    interval = _sampling_interval(scenario, sampled)

    def rhs(t, y):
        loop.set_state(y)
        loop.run(between, t)
        return loop.rates(t)

    times = scenario.start + scenario.step * np.arange(scenario.n_steps + 1)
    per_interval = round(interval / scenario.step)
    rows = np.empty((len(times), len(loop.output_names())))
    y = loop.state()
    for first in range(0, len(times) - 1, per_interval):
        last = min(first + per_interval, len(times) - 1)
        loop.set_state(y)
        loop.run(resolve, times[first])          # the sampling instant: everything resolved
        rows[first] = loop.output_values(times[first])
        solution = solve_ivp(rhs, (times[first], times[last]), y, method="DOP853",
                             t_eval=times[first:last + 1], rtol=rtol, atol=atol)
        if not solution.success:
            raise RobofmuError(f"{scenario.label}: monolithic reference failed: {solution.message}")
        for k, state in zip(range(first + 1, last + 1), solution.y.T[1:]):
            loop.set_state(state)
            loop.run(between if k < last else resolve, times[k])
            rows[k] = loop.output_values(times[k])
        y = solution.y[:, -1]
    frame = pd.DataFrame(rows, columns=loop.output_names())
    frame.insert(0, "time", times)
    return frame


def _sampling_interval(scenario: Scenario, sampled: tuple[str, ...]) -> float:
    """The one communication step of the sampled instances (the whole run when there are none)."""
    if not sampled:
        return scenario.stop - scenario.start
    unknown = [name for name in sampled if name not in scenario.instances]
    if unknown:
        raise RobofmuError(f"{scenario.label}: sampled instances {unknown}: no such instance "
                           f"(instances: {', '.join(scenario.instances)})")
    steps = {scenario.own_step(name) for name in sampled}
    if len(steps) != 1:
        raise RobofmuError(f"{scenario.label}: the sampled instances {', '.join(sampled)} have different steps "
                           f"({', '.join(f'{h:g}' for h in sorted(steps))} s): one sampling rate is supported")
    return steps.pop()
