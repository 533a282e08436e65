"""A call plan executed over the models' own functions instead of FMUs.

The study's sampled-loop theory and monolithic reference use the very plan the master runs
(:mod:`robofmu.cosim.coupling`), executed here over the blocks the models offer
(:mod:`robofmu.study.models`: ``initial_state``, ``rate``, ``outputs``, ``integrator``):

* :class:`ModelLoop`: the nonlinear maps. A GET evaluates the block's outputs at its state and
  inputs (in initialisation mode at the state its inputs imply, as the FMUs do), a SET writes
  the block's inputs, a DO_STEP integrates the block over the step with its inputs held (RK4
  in ceil(H/h_int) substeps, or one Euler step: the FMUs' integrators), a COPY copies slots.
  The holds' actions as the FMUs answer them (:class:`~robofmu.authoring.robot_fmu.RobotFmu`):
  SET_REAL_INPUT_DERIVATIVES gives the next step the input polynomial
  :func:`robomodels.holds.taylor` (a SET resets it), after which the inputs hold their value at
  the step's end; GET_REAL_OUTPUT_DERIVATIVES is the block's ``output_derivatives(t, x, inputs,
  order)`` if it offers it, else the outputs' derivative along the state's rate (central
  differences, inputs held).
* :class:`LinearLoop`: the same plan over the blocks linearized at an operating point, values
  being rows over the deviation of the whole state vector: its result is the Jacobian of
  ModelLoop's one-step map, built from each block's continuous Jacobians and the linear form of
  its integrator.

The plan's skip rules are optimisations that change nothing a block sees, so both execute
every action. A plan with holds keeps samples of past steps in bus slots (:func:`memory_slots`):
they are part of the one-step map's state, after the blocks' states. Variables are matched by value reference to the blocks' inputs and outputs by
FMU variable name (``q[2]`` is element 2 of the block's ``q``).
"""
from __future__ import annotations

import re

import numpy as np

from robomodels.holds import taylor
from robomodels.integrate import euler, rk4, substeps

from ..cosim.plan import Action, CallPlan, Kind
from ..cosim.scenario import Scenario

_ELEMENT = re.compile(r"^(.*)\[(\d+)\]$")


def exchange_of(plan: CallPlan) -> tuple[Action, ...]:
    """The exchange at a communication point t: the initialisation resolution and the output
    derivatives the holds read (got after initialisation and at the end of every step)."""
    return plan.initialize + tuple(a for a in plan.after_initialize if a.kind == Kind.GET_REAL_OUTPUT_DERIVATIVES)


def memory_slots(plan: CallPlan) -> list[int]:
    """Bus slots a step reads before the exchange or the step itself wrote them: the holds'
    sample history (none for a zero-order plan)."""
    written, memory = set(), []
    for a in exchange_of(plan) + plan.step:
        reads = a.slots if a.kind in (Kind.SET_REAL, Kind.SET_REAL_INPUT_DERIVATIVES, Kind.COPY) else ()
        for slot in reads:
            if slot not in written and slot not in memory:
                memory.append(slot)
        written.update(a.targets if a.kind == Kind.COPY else
                       a.slots if a.kind in (Kind.GET_REAL, Kind.GET_REAL_OUTPUT_DERIVATIVES) else ())
    return sorted(memory)


def stencil_values(a: Action, bus: np.ndarray, h: float) -> list[float]:
    """The values of a SET_REAL_INPUT_DERIVATIVES, with the executors' arithmetic (the sum in the
    order of the weights from 0.0, then / h^power); ``bus`` may hold rows (linear form)."""
    width = len(a.weights)
    scale = 1.0 if a.power == 0 else h if a.power == 1 else h * h
    values = []
    for j in range(len(a.vrs)):
        total = 0.0
        for m, weight in enumerate(a.weights):
            total = total + weight * bus[a.slots[j * width + m]]
        values.append(total / scale)
    return values


def _element(name: str) -> tuple[str, int | None]:
    match = _ELEMENT.match(name)
    return (match.group(1), int(match.group(2)) - 1) if match else (name, None)


class _Signals:
    """One instance's inputs (or outputs) as a flat vector, keyed by value reference, and as the
    dict by base name the blocks read."""

    def __init__(self, fmu, causality: str):
        self.names = [n for n, v in fmu.variables.items() if v.causality == causality]
        self.position = {fmu.variables[n].value_reference: k for k, n in enumerate(self.names)}
        groups: dict[str, tuple[list[int], list[int]]] = {}
        self.scalars: set[str] = set()
        for k, name in enumerate(self.names):
            base, index = _element(name)
            if index is None:
                self.scalars.add(base)
                index = 0
            positions, indices = groups.setdefault(base, ([], []))
            positions.append(k)
            indices.append(index)
        # per base: (positions in the flat vector, element indices, size of the base's vector)
        self.groups = {base: (np.array(pos), np.array(idx), max(idx) + 1) for base, (pos, idx) in groups.items()}
        # the usual layout: each vector's elements 1..n in a row, the vectors one after another
        flat = [k for positions, indices, size in self.groups.values() for k in positions]
        self.slices = None
        if flat == list(range(len(self.names))) and all(
                list(indices) == list(range(size)) for _, indices, size in self.groups.values()):
            bounds = np.cumsum([0] + [size for _, _, size in self.groups.values()])
            self.slices = {base: (int(a), int(b)) for base, a, b in zip(self.groups, bounds[:-1], bounds[1:])}
        start = {v.name: v.start for v in fmu.model_description.modelVariables}
        self.start = np.array([float(start.get(n) or 0.0) for n in self.names])

    def as_dict(self, flat) -> dict:
        if self.slices is not None:
            return {base: (float(flat[a]) if base in self.scalars else flat[a:b].copy())
                    for base, (a, b) in self.slices.items()}
        out = {}
        for base, (positions, indices, size) in self.groups.items():
            if base in self.scalars:
                out[base] = float(flat[positions[0]])
            else:
                values = np.zeros(size)
                values[indices] = flat[positions]
                out[base] = values
        return out

    def flatten(self, values: dict) -> np.ndarray:
        if self.slices is not None:
            return np.concatenate([np.atleast_1d(values[base]) for base in self.slices]).astype(float, copy=False)
        out = np.empty(len(self.names))
        for base, (positions, indices, _) in self.groups.items():
            out[positions] = np.asarray(values[base], dtype=float).reshape(-1)[indices]
        return out


class ModelLoop:
    """The nonlinear co-simulation over the blocks (see the module docstring).

    ``blocks``: one study object per instance, in the scenario's order; ``integrators``
    overrides a block's integrator by instance index.
    """

    def __init__(self, scenario: Scenario, blocks: list, plan: CallPlan, integrators: dict[int, str] | None = None):
        self.blocks = blocks
        self.plan = plan
        fmus = [inst.fmu for inst in scenario.instances.values()]
        self.inputs = [_Signals(f, "input") for f in fmus]
        self.outputs = [_Signals(f, "output") for f in fmus]
        self.u = [s.start.copy() for s in self.inputs]
        self.x: list[np.ndarray | None] = [None] * len(blocks)
        self.integrators = {i: (integrators or {}).get(i, b.integrator) for i, b in enumerate(blocks)}
        self.bus = np.zeros(max(1, plan.n_slots))
        self.initializing = False
        self._cache: dict[int, np.ndarray] = {}        # outputs per instance, until its inputs or state change
        self._input_dicts: dict[int, dict] = {}        # inputs per instance as the block reads them
        self._actions: dict[int, tuple] = {}
        # input derivatives for the next step, per instance: (d1, d2) over its inputs
        self.derivatives: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.memory = memory_slots(plan)

    # ------------------------------------------------------------ the blocks
    def _inputs(self, i: int) -> dict:
        if i not in self._input_dicts:
            self._input_dicts[i] = self.inputs[i].as_dict(self.u[i])
        return self._input_dicts[i]

    def _outputs(self, i: int, t: float) -> np.ndarray:
        if i not in self._cache:
            u = self._inputs(i)
            x = self.blocks[i].initial_state(u) if self.initializing else self.x[i]
            self._cache[i] = self.outputs[i].flatten(self.blocks[i].outputs(t, x, u))
        return self._cache[i]

    def _step(self, i: int, t: float, h: float) -> None:
        block, x = self.blocks[i], self.x[i]
        derivatives = self.derivatives.pop(i, None)
        if len(x):
            if derivatives is None:
                u = self._inputs(i)

                def rate(s, state):
                    return block.rate(s, state, u)
            else:
                signals, u0, (d1, d2) = self.inputs[i], self.u[i], derivatives

                def rate(s, state):   # the FMU's input polynomial (robomodels.holds.taylor)
                    return block.rate(s, state, signals.as_dict(np.array(
                        [taylor(a, b, c, s - t) for a, b, c in zip(u0, d1, d2)])))

            self.x[i] = (rk4(rate, t, x, h, block.h_int) if self.integrators[i] == "rk4" else euler(rate, t, x, h))
        if derivatives is not None:       # the inputs hold their value at the step's end
            self.u[i] = np.array([taylor(a, b, c, h) for a, b, c in zip(self.u[i], *derivatives)])
            self._input_dicts.pop(i, None)

    def _output_derivatives(self, i: int, t: float, order: int) -> np.ndarray:
        block, u = self.blocks[i], self._inputs(i)
        if hasattr(block, "output_derivatives"):
            return self.outputs[i].flatten(block.output_derivatives(t, self.x[i], u, order))
        if order != 1:
            raise ValueError(f"{self.plan.instances[i]}: output derivatives of order {order} need the block's "
                             "output_derivatives")
        x = np.asarray(self.x[i], dtype=float)
        f = np.asarray(block.rate(t, x, u), dtype=float)
        eps = 1e-6
        ahead, behind = (self.outputs[i].flatten(block.outputs(t, x + sign * eps * f, u)) for sign in (1, -1))
        return (ahead - behind) / (2 * eps)

    def _compiled(self, a: Action) -> tuple:
        """(kind, instance, positions in the block's signals, bus slots) of an action, once."""
        key = id(a)
        if key not in self._actions:
            reads_outputs = a.kind in (Kind.GET_REAL, Kind.GET_REAL_OUTPUT_DERIVATIVES)
            signals = (self.outputs if reads_outputs else self.inputs)[a.instance] \
                if a.kind != Kind.COPY and a.kind != Kind.DO_STEP and a.kind in Kind._value2member_map_ else None
            positions = np.array([signals.position[vr] for vr in a.vrs], dtype=int) if signals else a.targets
            self._actions[key] = (a, a.kind, a.instance, np.array(positions, dtype=int),
                                  np.array(a.slots, dtype=int))
        return self._actions[key]

    def act(self, a: Action, t: float, h: float) -> None:
        a, kind, i, positions, slots = self._compiled(a)
        if kind == Kind.GET_REAL:
            self.bus[slots] = self._outputs(i, t)[positions]
        elif kind == Kind.SET_REAL:
            self.u[i][positions] = self.bus[slots]
            self._cache.pop(i, None)
            self._input_dicts.pop(i, None)
            if i in self.derivatives:                  # a new value resets its derivatives (FMI 2.0)
                for d in self.derivatives[i]:
                    d[positions] = 0.0
        elif kind == Kind.SET_REAL_INPUT_DERIVATIVES:
            d = self.derivatives.setdefault(i, (np.zeros(len(self.u[i])), np.zeros(len(self.u[i]))))
            d[a.order - 1][positions] = stencil_values(a, self.bus, a.every * h)   # over its own step
        elif kind == Kind.GET_REAL_OUTPUT_DERIVATIVES:
            self.bus[slots] = self._output_derivatives(i, t, a.order)[positions]
        elif kind == Kind.DO_STEP:
            if a.every > 1:                            # its own step, ending at t + h (plan.py)
                self._step(i, t - a.at * h, a.every * h)
            else:
                self._step(i, t, h)
            self._cache.pop(i, None)
        elif kind == Kind.COPY:
            self.bus[positions] = self.bus[slots]
        else:
            raise ValueError(f"{self.plan.algorithm} plan: action kind {kind!r} cannot be run over the models")

    def run(self, actions, t: float, h: float = 0.0, k: int = -1) -> None:
        """The actions at t; at base step k >= 0 only those due there (rates, plan.py)."""
        for a in actions:
            if a.every == 1 or k < 0 or k % a.every == a.at:
                self.act(a, t, h)

    # ------------------------------------------------------------ life cycle
    def initialize(self, t0: float) -> None:
        """As the master initialises FMUs: the plan's initialisation exchange with the states
        following the inputs, then the states fixed, then the exchange after initialisation."""
        self.initializing = True
        self._cache.clear()
        self.run(self.plan.initialize, t0)
        self.x = [np.asarray(b.initial_state(self._inputs(i)), dtype=float) for i, b in enumerate(self.blocks)]
        self.initializing = False
        self._cache.clear()
        self.run(self.plan.after_initialize, t0)

    @property
    def sizes(self) -> list[int]:
        return [len(x) for x in self.x]

    def state(self) -> np.ndarray:
        return np.concatenate([np.asarray(x, dtype=float) for x in self.x])

    def set_state(self, s: np.ndarray) -> None:
        k = 0
        for i, n in enumerate(self.sizes):
            self.x[i] = np.asarray(s[k:k + n], dtype=float)
            k += n
        self._cache.clear()

    def rates(self, t: float) -> np.ndarray:
        return np.concatenate([np.asarray(b.rate(t, self.x[i], self._inputs(i)), dtype=float) if len(self.x[i])
                               else np.zeros(0) for i, b in enumerate(self.blocks)])

    def one_step(self, s: np.ndarray, t: float, h: float) -> np.ndarray:
        """From the states s at t (the blocks', then the :func:`memory_slots`): the exchange at t
        (:func:`exchange_of`: for Jacobi and Gauss-Seidel the full feedthrough resolution), then
        one step of the plan; for a multi-rate plan its period of base steps (the lifted map over
        the slowest FMU's step, from a point where every FMU exchanges)."""
        n = sum(self.sizes)
        self.set_state(s[:n])
        self.bus[self.memory] = s[n:]
        self.derivatives.clear()
        self.run(exchange_of(self.plan), t)
        for k in range(self.plan.period):              # multi-rate: the lifted map over the period
            self.run(self.plan.step, t + k * h, h, k)
        return np.concatenate([self.state(), self.bus[self.memory]])

    def memory_at_rest(self, t: float) -> np.ndarray:
        """The memory slots after the exchange at t with the blocks' states now, filled as after
        initialisation (the history of signals constant so far)."""
        self.run(exchange_of(self.plan), t)
        self.run([a for a in self.plan.after_initialize if a.kind == Kind.COPY], t)
        return self.bus[self.memory].copy()

    def output_names(self) -> list[str]:
        """``instance.variable`` of every output of every instance, in :meth:`output_values` order."""
        return [f"{instance}.{n}" for instance, signals in zip(self.plan.instances, self.outputs)
                for n in signals.names]

    def output_values(self, t: float) -> np.ndarray:
        """Every output of every instance at the current states and inputs."""
        return np.concatenate([self._outputs(i, t) for i in range(len(self.blocks))])

    def output_dict(self, i: int, t: float) -> dict:
        """Instance i's outputs at the current states and inputs, by base name (vectors as arrays)."""
        return self.outputs[i].as_dict(self._outputs(i, t))


def resolved_at_start(scenario: Scenario, blocks: list) -> ModelLoop:
    """The blocks wired by the scenario's connections, initialised as the master does and the
    exchange at the start time resolved in feedthrough order (the Jacobi plan's, without holds):
    the loop's first point, as the monolithic reference starts from it."""
    from ..cosim.coupling import Jacobi
    from ..cosim.scenario import with_overrides

    plan = Jacobi().plan(with_overrides(scenario, hold="zero-order"))   # only its resolution is used: no hold
    loop = ModelLoop(scenario, blocks, plan)
    loop.initialize(scenario.start)
    loop.run(plan.initialize, scenario.start)
    return loop


def jacobian(f, x0: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """Central finite differences of f at x0 (steps eps max(1, |x0_i|))."""
    x0 = np.asarray(x0, dtype=float)
    f0 = np.asarray(f(x0))
    J = np.empty((len(f0), len(x0)))
    for i in range(len(x0)):
        d = np.zeros_like(x0)
        d[i] = eps * max(1.0, abs(x0[i]))
        J[:, i] = (np.asarray(f(x0 + d)) - np.asarray(f(x0 - d))) / (2 * d[i])
    return J


def rk4_linear_polynomial(A: np.ndarray, B: np.ndarray, step: float, h_max: float) -> tuple[np.ndarray, ...]:
    """(Ad, B0, B1, B2) of RK4 over ``step`` in ceil(step/h_max) substeps for x' = A x + B u(w),
    u(w) = u + w d1 + w^2 d2 / 2 (w from the step's start): x_new = Ad x + B0 u + B1 d1 + B2 d2.
    The RK4 recursion itself run on the matrix [x | u | d1 | d2] of the step's start."""
    n, m = B.shape
    k = substeps(step, h_max)
    h = step / k
    Phi = np.hstack([np.eye(n), np.zeros((n, 3 * m))])

    def inputs(w):
        return np.hstack([np.zeros((m, n)), np.eye(m), w * np.eye(m), 0.5 * w * w * np.eye(m)])

    for j in range(k):
        w = j * h
        k1 = A @ Phi + B @ inputs(w)
        k2 = A @ (Phi + 0.5 * h * k1) + B @ inputs(w + 0.5 * h)
        k3 = A @ (Phi + 0.5 * h * k2) + B @ inputs(w + 0.5 * h)
        k4 = A @ (Phi + h * k3) + B @ inputs(w + h)
        Phi = Phi + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
    return Phi[:, :n], Phi[:, n:n + m], Phi[:, n + m:n + 2 * m], Phi[:, n + 2 * m:]


def rk4_linear(A: np.ndarray, B: np.ndarray, step: float, h_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of RK4 over ``step`` in ceil(step/h_max) substeps for x' = A x + B u, u held: one
    substep is x <- R(hA) x + h S(hA) B u with R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 and
    S(z) = 1 + z/2 + z^2/6 + z^3/24."""
    n = substeps(step, h_max)
    h = step / n
    Z = h * A
    eye = np.eye(len(A))
    Z2 = Z @ Z
    Z3 = Z2 @ Z
    R = eye + Z + Z2 / 2 + Z3 / 6 + Z3 @ Z / 24
    S = eye + Z / 2 + Z2 / 6 + Z3 / 24
    Bh = h * S @ B
    Ad, Bd = eye, np.zeros_like(B)
    for _ in range(n):          # x_{j+1} = R x_j + Bh u
        Ad, Bd = R @ Ad, R @ Bd + Bh
    return Ad, Bd


class LinearLoop:
    """The plan over the blocks linearized at the operating point of ``model_loop`` (its states
    and inputs now): continuous Jacobians A = df/dx, B = df/du, C = dg/dx, D = dg/du of each
    block by central differences."""

    def __init__(self, model_loop: ModelLoop, t: float = 0.0):
        self.loop = model_loop
        self.jacobians = []
        for i, block in enumerate(model_loop.blocks):
            x0, u0 = np.asarray(model_loop.x[i], dtype=float), model_loop.u[i].copy()
            inputs, outputs = model_loop.inputs[i], model_loop.outputs[i]

            def f(x, u, block=block, inputs=inputs):
                return np.asarray(block.rate(t, x, inputs.as_dict(u)), dtype=float)

            def g(x, u, block=block, inputs=inputs, outputs=outputs):
                return outputs.flatten(block.outputs(t, x, inputs.as_dict(u)))

            nx, nu, ny = len(x0), len(u0), len(outputs.names)
            self.jacobians.append({
                "A": jacobian(lambda x: f(x, u0), x0) if nx else np.zeros((0, 0)),
                "B": jacobian(lambda u: f(x0, u), u0) if nx and nu else np.zeros((nx, nu)),
                "C": jacobian(lambda x: g(x, u0), x0) if nx else np.zeros((ny, 0)),
                "D": jacobian(lambda u: g(x0, u), u0) if nu else np.zeros((ny, 0)),
            })

    def one_step_matrix(self, plan: CallPlan, h: float, integrators: dict[int, str]) -> np.ndarray:
        """d s_{k+1} / d s_k of :meth:`ModelLoop.one_step` for ``plan`` (s: the blocks' states,
        then the plan's :func:`memory_slots`); for a multi-rate plan over its period (the lifted
        map: an FMU with a rate steps over its own step with its own discretization)."""
        loop, J = self.loop, self.jacobians
        sizes = loop.sizes
        memory = memory_slots(plan)
        n = sum(sizes) + len(memory)
        offsets = np.cumsum([0] + sizes)
        X = [np.eye(n)[offsets[i]:offsets[i + 1]] for i in range(len(sizes))]
        U = [np.zeros((len(u), n)) for u in loop.u]
        D: dict[int, list[np.ndarray]] = {}                # pending input derivatives (rows), per instance
        bus = np.zeros((max(1, plan.n_slots), n))
        bus[memory] = np.eye(n)[offsets[-1]:]
        discrete: dict[tuple[int, bool, int], tuple] = {}
        h_base = h

        def step_maps(i: int, polynomial: bool, every: int = 1) -> tuple:
            if (i, polynomial, every) not in discrete:
                h = h_base * every                        # the instance's own step
                A, B = J[i]["A"], J[i]["B"]
                if integrators[i] == "euler":            # one Euler step reads the inputs at t only
                    maps = (np.eye(len(A)) + h * A, h * B) + ((0 * B, 0 * B) if polynomial else ())
                elif polynomial:
                    maps = rk4_linear_polynomial(A, B, h, loop.blocks[i].h_int)
                else:
                    maps = rk4_linear(A, B, h, loop.blocks[i].h_int)
                discrete[(i, polynomial, every)] = maps
            return discrete[(i, polynomial, every)]

        def act(a: Action) -> None:
            i = a.instance
            if a.kind in (Kind.GET_REAL, Kind.GET_REAL_OUTPUT_DERIVATIVES):
                Y = J[i]["C"] @ X[i] + J[i]["D"] @ U[i]
                if a.kind == Kind.GET_REAL_OUTPUT_DERIVATIVES:     # d/dt of the outputs, inputs held
                    if a.order != 1:
                        raise ValueError(f"{plan.algorithm} plan: output derivatives of order {a.order} "
                                         "cannot be linearized")
                    Y = J[i]["C"] @ (J[i]["A"] @ X[i] + J[i]["B"] @ U[i])
                position = loop.outputs[i].position
                for vr, slot in zip(a.vrs, a.slots):
                    bus[slot] = Y[position[vr]]
            elif a.kind == Kind.SET_REAL:
                position = loop.inputs[i].position
                for vr, slot in zip(a.vrs, a.slots):
                    U[i][position[vr]] = bus[slot]
                    for d in D.get(i, ()):
                        d[position[vr]] = 0.0
            elif a.kind == Kind.SET_REAL_INPUT_DERIVATIVES:
                position = loop.inputs[i].position
                d = D.setdefault(i, [np.zeros_like(U[i]), np.zeros_like(U[i])])[a.order - 1]
                for vr, value in zip(a.vrs, stencil_values(a, bus, a.every * h)):
                    d[position[vr]] = value
            elif a.kind == Kind.DO_STEP:
                pending = D.pop(i, None)
                if sizes[i]:
                    if pending is None:
                        Ad, Bd = step_maps(i, False, a.every)
                        X[i] = Ad @ X[i] + Bd @ U[i]
                    else:
                        Ad, B0, B1, B2 = step_maps(i, True, a.every)
                        X[i] = Ad @ X[i] + B0 @ U[i] + B1 @ pending[0] + B2 @ pending[1]
                if pending is not None:                # the inputs hold their value at the step's end
                    own = a.every * h
                    U[i] = U[i] + own * (pending[0] + own * (0.5 * pending[1]))
            elif a.kind == Kind.COPY:
                bus[list(a.targets)] = bus[list(a.slots)]
            else:
                raise ValueError(f"{plan.algorithm} plan: action kind {a.kind!r} cannot be linearized")

        for a in exchange_of(plan):
            act(a)
        for k in range(plan.period):                   # multi-rate: the lifted map over the period
            for a in plan.step:
                if a.every == 1 or k % a.every == a.at:
                    act(a)
        return np.vstack(X + [bus[memory]])
