"""Discretization theory for the observer study: what the communication step H should do.

Three predictions, unit-tested in tests/test_theory.py, each asked of the models
(:mod:`robofmu.study.models`), so that any observer offering the pieces gets them:

1. **Velocity-estimate bias** (the observer's ``bias_coefficients``; for the Khelfi observers
   :func:`robomodels.reduced_order.hold_bias_coefficients` and
   :func:`robomodels.high_gain.hold_bias_coefficients`, with their derivations): an observer
   whose inputs are held over H does not reproduce q' exactly at the communication points even
   when its transient has died out. :func:`predicted_floor` turns it into the error floor.
2. **Step-size limit of a forward-Euler observer** (:func:`euler_step_limit`,
   :func:`observer_step_matrix`): one Euler step per H of the observer's linear error dynamics
   e' = A_obs e maps it to e_{k+1} = (I + H A_obs) e_k, stable iff |1 + H p| < 1 for every
   design pole p: H < 2/|p| for a real pole (|N| H < 2 for the reduced-order observer, theta H
   < 2 for the high-gain observer's double pole, where I + H F is not diagonalizable and the
   error grows like k at theta H = 2). The error decays per step by the spectral radius of that
   matrix; its rate -ln(rho)/H (:func:`observer_rate`) is the continuous-time rate for exact
   integration.
3. **Eigenvalues of the sampled linearized closed loop** (:class:`SampledLoop`): every block
   (plant, observer, controller, reference) linearized at the set-point (for a moving reference:
   at rest at its initial point, the reference's ``frozen_at``), discretized the way the FMUs
   integrate (RK4 substeps or one Euler step), composed by executing the coupling algorithm's
   own call plan with its holds (:mod:`robofmu.study.model_loop`); the largest H with spectral
   radius < 1 is the predicted stability boundary. A first-order hold extrapolates some signal
   in every loop (at least the controller's torque, which is sampled last), and extrapolation
   amplifies the loop's fast modes (the line through y_k, y_{k-1} doubles a sample-to-sample
   oscillation): the boundary moves to smaller H than the zero-order hold's.

**Two rates** (multi-rate scenarios, e.g. the observer at H_o and the controller at
H_c = m H_o): the plan's rates make :class:`SampledLoop`'s map the *lifted* map over H_c (the
plan's period: m base steps from a point where every FMU exchanges; the controller's torque
held over H_c, the observer stepping m times with q held over H_o each), so its spectral radius
and :meth:`SampledLoop.stability_boundary` (scanned in the base step with the ratio m fixed)
give the stability boundary in the (H_o, H_c) plane along the line H_c = m H_o. The hold bias
is the observer's own: ``bias_coefficients(H_o, ...)``, as the observer's inputs are held over
its own step only; :func:`predicted_error_integral` turns it into the integral of the
velocity error (the torque's hold over H_c reaches plant and observer alike and adds no bias).

The hold (:func:`measurement_hold`): what the observer's measurement q is over [t_k, t_k + H],
as the coupling algorithm's plan gives it (:mod:`robomodels.holds`): under a zero-order hold
q_k ("start": jacobi, or an observer stepping before the plant) or q_{k+1} ("end": gauss-seidel
with the plant stepped first, the derived order of every Khelfi scenario); under the other
holds the polynomial of its samples ("interpolate", "extrapolate", "extrapolate-2") or of the
plant's own derivative ("taylor"). Every prediction takes the hold: ``hold`` None is the
scenario's own, a name of :data:`robomodels.holds.HOLDS` replaces every connection's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from robomodels.integrate import METHODS

from ..cosim.coupling import for_ordering
from ..cosim.scenario import ORDERINGS, Scenario, with_overrides
from ..errors import RobofmuError
from .model_loop import LinearLoop, ModelLoop, resolved_at_start
from .models import StudyModel, by_role, study_models, with_role

INTEGRATORS = METHODS
NEUTRAL = 1e-9      # |eigenvalue - 1| below which a mode of the sampled loop does not move at all


def _check(ordering: str, integrator: str) -> None:
    if ordering not in ORDERINGS:
        raise ValueError(f"ordering {ordering!r}: expected one of {', '.join(ORDERINGS)}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator {integrator!r}: expected one of {', '.join(INTEGRATORS)}")


def held(scenario: Scenario, hold: str | None) -> Scenario:
    """The scenario with every connection under ``hold`` (None: as it is)."""
    return scenario if hold is None else with_overrides(scenario, hold=hold)


def measurement_hold(scenario: Scenario, ordering: str, hold: str | None = None) -> str:
    """The signal (:data:`robomodels.holds.SIGNALS`) the observer's measurement q sees in the plan
    of ``ordering`` under ``hold``: e.g. "end" when the observer steps after the plant under
    gauss-seidel with a zero-order hold (it holds q_{k+1}), "start" under jacobi (q_k); needs
    instances with the roles plant and observer, and one connection plant -> observer.q."""
    plan = for_ordering(ordering).plan(held(scenario, hold))
    observer = with_role(scenario, "observer").instance
    signals = {plan.notes["signals"][f"{c.target}.{c.input}"] for c in scenario.connections
               if c.target == observer and c.input.partition("[")[0] == "q"}
    if len(signals) != 1:
        raise ValueError(f"{scenario.label}: the observer's q sees {sorted(signals) or 'no'} signals, expected one")
    return signals.pop()


def start_warnings(scenario: Scenario) -> list[str]:
    """What the models say about the run's initial point (a study object's ``start_warnings``,
    :mod:`robofmu.study.models`), each reading after the scenario's name ("starts outside ...").
    The initial point is the models' own: every block initialised and the exchange at the start
    resolved (:func:`~robofmu.study.model_loop.resolved_at_start`), as the co-simulation's first
    point. Nothing is said when no model asks, or when not every instance offers its block."""
    try:
        models = study_models(scenario)
    except (ValueError, RobofmuError):      # parameters bad for the study: the run itself will say so
        return []
    if not any(m.offers("start_warnings") for m in models.values()) or not all(m.is_block for m in models.values()):
        return []
    loop = resolved_at_start(scenario, [m.study for m in models.values()])
    roles = by_role(models)
    index = list(models)
    start = {role: loop.output_dict(index.index(m.instance), scenario.start) for role, m in roles.items()}
    studies = {role: m.study for role, m in roles.items()}
    return [warning for m in models.values() if m.offers("start_warnings")
            for warning in m.study.start_warnings(start, studies)]


# --------------------------------------------------------------------------- 1. bias
def predicted_floor(observer, H: float, hold: str, integrator: str, vv: float, va: float, aa: float) -> float:
    """RMS of beta_v q' + beta_a q'' over a window, from the window's mean products
    vv = <q'.q'>, va = <q'.q''>, aa = <q''.q''> (summed over the joints)."""
    bv, ba = observer.bias_coefficients(H, hold, integrator)
    return math.sqrt(max(bv * bv * vv + 2 * bv * ba * va + ba * ba * aa, 0.0))


def predicted_error_integral(reference, observer, H: float, hold: str, integrator: str,
                             t_max: float | None = None) -> float:
    """The integral of ||dq_hat - dq|| that the hold bias predicts for an observer exchanging at
    its own step H: the reference's (continuous-time) error e(t) plus the quasi-steady bias
    beta_v q'(t) + beta_a q''(t) of :func:`predicted_floor` at every point, integrated over the
    reference frame's time (up to ``t_max``). In a multi-rate run H is the observer's own step
    (its measurement held over H), whatever the controller's."""
    from .metrics import integral_abs, signal_columns

    columns = signal_columns(reference)
    t = reference["time"].to_numpy(dtype=float)
    keep = t <= (t[-1] if t_max is None else t_max) + 1e-12
    V = reference[columns["dq"]].to_numpy(dtype=float)
    E = reference[columns["dq_hat"]].to_numpy(dtype=float) - V
    bv, ba = observer.bias_coefficients(H, hold, integrator)
    predicted = E + bv * V + ba * np.gradient(V, t, axis=0)
    return integral_abs(t[keep], np.linalg.norm(predicted[keep], axis=1))


# ----------------------------------------------------------- 2. Euler step limit, rates
def observer_step_matrix(A_obs: np.ndarray, H: float, integrator: str) -> np.ndarray:
    """One communication step of the observer error dynamics: e^{H A_obs} (rk4, exact) or I + H A_obs."""
    from scipy.linalg import expm

    A_obs = np.atleast_2d(np.asarray(A_obs, dtype=float))
    return expm(A_obs * H) if integrator == "rk4" else np.eye(len(A_obs)) + H * A_obs


def euler_step_limit(poles) -> float:
    """Largest H with a stable forward-Euler observer: min over the design poles p of 2/|p|
    (real p) or -2 Re p / |p|^2."""
    limits = [2.0 / abs(p.real) if p.imag == 0 else -2.0 * p.real / abs(p) ** 2
              for p in np.asarray(poles, dtype=complex)]
    return float(min(limits))


def observer_rate(A_obs: np.ndarray, H: float, integrator: str) -> float:
    """-ln(rho)/H of :func:`observer_step_matrix`: the per-step decay as a rate (<= 0: unstable)."""
    rho = max(abs(np.linalg.eigvals(observer_step_matrix(A_obs, H, integrator))))
    return -math.log(rho) / H if rho > 0 else math.inf


def observer_error_signal(A_obs: np.ndarray, H: float, integrator: str, e0_velocity: float,
                          n_steps: int) -> np.ndarray:
    """Velocity error at the communication points of the linear observer error dynamics alone,
    started from a velocity error ``e0_velocity`` (position error 0, as in the Khelfi scenarios).

    Used to predict what the fitted decay rate of :func:`robofmu.study.metrics.decay_rate` should
    be: for the double pole of the high-gain observer, (1 + theta t) e^{-theta t} fits slower than
    theta.
    """
    M = observer_step_matrix(A_obs, H, integrator)
    e = np.zeros(M.shape[0])
    e[-1] = e0_velocity
    out = np.empty(n_steps + 1)
    out[0] = e[-1]
    for k in range(n_steps):
        e = M @ e
        out[k + 1] = e[-1]
    return out


# --------------------------------------------------- 3. sampled linearized closed loop
@dataclass
class SampledLoop:
    """A set-point scenario's closed loop as the master couples it, over the models' own maps.

    State s: the blocks' states in the scenario's instance order (for the Khelfi scenarios
    (q, q', w) with w the observer state). :meth:`step` is one co-simulation step of the
    nonlinear blocks (the exchange at t_k, then the coupling algorithm's step plan);
    :meth:`matrix` its Jacobian at the set-point, by the same plan over the linearized blocks.
    """

    scenario: Scenario
    models: dict[str, StudyModel]
    observer_index: int
    set_point: np.ndarray
    _plans: dict = field(default_factory=dict, repr=False)
    _linear: LinearLoop | None = field(default=None, repr=False)

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "SampledLoop":
        """Every instance must offer its block and the reference a set-point; ValueError naming
        what is missing otherwise."""
        models = study_models(scenario)
        for m in models.values():
            if not m.is_block:
                raise ValueError(f"{scenario.label}: {m.instance} ({m.model}) does not offer its dynamics "
                                 "(initial_state, equilibrium_state, rate, outputs, integrator)")
        reference = with_role(scenario, "reference", models)
        set_point = reference.study.set_point() if reference.offers("set_point") else None
        if set_point is None and reference.offers("frozen_at"):
            # a moving reference: the loop at rest at the trajectory's initial point
            models[reference.instance] = replace(reference, study=reference.study.frozen_at(scenario.start))
            set_point = models[reference.instance].study.set_point()
        if set_point is None:
            raise ValueError(f"{scenario.label}: the reference moves: no set-point to linearize at")
        observer = with_role(scenario, "observer", models)
        return cls(scenario, models, list(models).index(observer.instance), np.asarray(set_point, dtype=float))

    # ------------------------------------------------------------ the pieces
    @property
    def observer(self):
        return list(self.models.values())[self.observer_index].study

    @property
    def kind(self) -> str:
        return getattr(self.observer, "kind", "")

    @property
    def pole(self) -> float:
        return float(getattr(self.observer, "pole", math.nan))

    @property
    def integrator(self) -> str:
        return self.observer.integrator

    def _plan(self, ordering: str, hold: str | None = None):
        if (ordering, hold) not in self._plans:
            self._plans[(ordering, hold)] = for_ordering(ordering).plan(held(self.scenario, hold))
        return self._plans[(ordering, hold)]

    def _model_loop(self, ordering: str, integrator: str | None, hold: str | None = None) -> ModelLoop:
        """A ModelLoop of the plan of ``ordering`` and ``hold``, every block at the set-point."""
        blocks = [m.study for m in self.models.values()]
        loop = ModelLoop(self.scenario, blocks, self._plan(ordering, hold),
                         {self.observer_index: integrator or self.integrator})
        loop.x = [np.asarray(b.equilibrium_state(self.set_point), dtype=float) for b in blocks]
        return loop

    def equilibrium(self, ordering: str = "jacobi", hold: str | None = None) -> np.ndarray:
        """Every block at rest at the set-point (the observer estimating q' = 0 at q = q_d), and
        the plan's sample history (:func:`~robofmu.study.model_loop.memory_slots`) at its values
        there: the state of :meth:`step`."""
        loop = self._model_loop(ordering, None, hold)
        return np.concatenate([loop.state(), loop.memory_at_rest(self.scenario.start)])

    def step(self, s: np.ndarray, H: float, ordering: str, integrator: str | None = None,
             hold: str | None = None) -> np.ndarray:
        """One co-simulation step of the nonlinear loop from the state s (blocks' states, then the
        plan's sample history: :meth:`equilibrium`'s layout) by the master's algorithm."""
        integrator = integrator or self.integrator
        _check(ordering, integrator)
        return self._model_loop(ordering, integrator, hold).one_step(np.asarray(s, dtype=float),
                                                                     self.scenario.start, H)

    # --------------------------------------------------------- linearization
    def continuous_jacobians(self) -> LinearLoop:
        """The blocks' continuous Jacobians at the set-point (state and inputs of the resolved
        exchange there)."""
        if self._linear is None:
            loop = self._model_loop("jacobi", None, "zero-order")
            loop.run(self._plan("jacobi", "zero-order").initialize, self.scenario.start)
            self._linear = LinearLoop(loop, self.scenario.start)
        return self._linear

    def matrix(self, H: float, ordering: str, integrator: str | None = None,
               jacobians: LinearLoop | None = None, hold: str | None = None) -> np.ndarray:
        """The one-step matrix of the sampled loop linearized at the set-point."""
        integrator = integrator or self.integrator
        _check(ordering, integrator)
        linear = jacobians or self.continuous_jacobians()
        integrators = {i: (integrator if i == self.observer_index else m.study.integrator)
                       for i, m in enumerate(self.models.values())}
        return linear.one_step_matrix(self._plan(ordering, hold), H, integrators)

    def spectral_radius(self, H: float, ordering: str, integrator: str | None = None,
                        jacobians: LinearLoop | None = None, hold: str | None = None) -> float:
        """The largest |eigenvalue| of :meth:`matrix` over the modes that move: eigenvalues within
        :data:`NEUTRAL` of 1 are left out (states nothing feeds back, e.g. the VDC plant's
        quasi-coordinates ^{B_i}P and the link observers' P_hat - P offset, Humaloja Remark 6.4:
        exactly 1 at every H; a Khelfi loop has none)."""
        eigenvalues = np.linalg.eigvals(self.matrix(H, ordering, integrator, jacobians, hold))
        moving = eigenvalues[np.abs(eigenvalues - 1.0) > NEUTRAL]
        return float(max(abs(moving))) if len(moving) else 0.0

    def stability_boundary(self, ordering: str, integrator: str | None = None, H_min: float = 1e-4,
                           H_max: float = 1.0, points: int = 200, rtol: float = 1e-4,
                           hold: str | None = None) -> float:
        """Largest H in [H_min, H_max] below which every scanned H has spectral radius < 1.

        A log-spaced scan finds the first H with rho >= 1; bisection refines it. Returns
        H_max when no scanned H is unstable, NaN when H_min is already unstable.
        """
        J = self.continuous_jacobians()
        grid = np.geomspace(H_min, H_max, points)
        rho = [self.spectral_radius(h, ordering, integrator, J, hold) for h in grid]
        unstable = [i for i, r in enumerate(rho) if r >= 1.0]
        if not unstable:
            return float(H_max)
        i = unstable[0]
        if i == 0:
            return float("nan")
        lo, hi = grid[i - 1], grid[i]
        while hi - lo > rtol * lo:
            mid = 0.5 * (lo + hi)
            if self.spectral_radius(mid, ordering, integrator, J, hold) < 1.0:
                lo = mid
            else:
                hi = mid
        return float(lo)
