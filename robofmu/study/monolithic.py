"""Monolithic reference: a scenario's closed loop as one ODE, with no communication step.

Every instance is asked for its block (:mod:`robofmu.study.models`: the same pure functions of
:mod:`robomodels` the FMUs run, with the instance's parameters); the blocks are wired by the
scenario's own connections, evaluated in the feedthrough order of the master's exchange
(the Jacobi plan's resolution, executed by :class:`~robofmu.study.model_loop.ModelLoop`), and
their states integrated together by ``scipy.integrate.solve_ivp`` with tight tolerances: no
sample-and-hold and no ordering. A co-simulation of the scenario must converge to it as H -> 0.

It shares the physics with the FMUs by construction; what it checks independently is the
co-simulation: the master's exchange, hold and ordering, and the FMUs' integrators.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from ..cosim.coupling import Jacobi
from ..cosim.scenario import Scenario, with_overrides
from ..errors import RobofmuError
from .model_loop import ModelLoop
from .models import study_models


def solve(scenario: Scenario, rtol: float = 1e-11, atol: float = 1e-11) -> pd.DataFrame:
    """The closed loop on the scenario's communication grid: ``time`` and every output of every
    instance, named like the co-simulation's columns (``plant.q[1]``, ...)."""
    models = study_models(scenario)
    missing = [f"{m.instance} ({m.model})" for m in models.values() if not m.is_block]
    if missing:
        raise RobofmuError(f"{scenario.label}: the monolithic reference needs every model's dynamics; "
                           f"not offered by {', '.join(missing)}")
    plan = Jacobi().plan(with_overrides(scenario, hold="zero-order"))   # only its resolution is used: no hold
    loop = ModelLoop(scenario, [m.study for m in models.values()], plan)
    loop.initialize(scenario.start)
    resolve = plan.initialize

    def rhs(t, y):
        loop.set_state(y)
        loop.run(resolve, t)
        return loop.rates(t)

    times = scenario.start + scenario.step * np.arange(scenario.n_steps + 1)
    solution = solve_ivp(rhs, (times[0], times[-1]), loop.state(), method="DOP853", t_eval=times,
                         rtol=rtol, atol=atol)
    if not solution.success:
        raise RobofmuError(f"{scenario.label}: monolithic reference failed: {solution.message}")
    rows = np.empty((len(times), len(loop.output_names())))
    for k, (t, y) in enumerate(zip(times, solution.y.T)):
        loop.set_state(y)
        loop.run(resolve, t)
        rows[k] = loop.output_values(t)
    frame = pd.DataFrame(rows, columns=loop.output_names())
    frame.insert(0, "time", times)
    return frame
