"""Discretization theory for the observer study: what the communication step H should do.

Three predictions, each derived below and unit-tested (tests/test_theory.py):

1. **Velocity-estimate bias at steady motion** (:func:`roo_bias`, :func:`hgo_bias`):
   an observer whose inputs are held over H does not reproduce q' exactly at
   the communication points even when its transient has died out.
2. **Step-size limit of a forward-Euler observer** (:func:`euler_step_limit`,
   :func:`observer_step_matrix`): one Euler step per H of the observer's linear
   error dynamics.
3. **Eigenvalues of the sampled linearized closed loop** (:class:`SampledLoop`):
   plant + observer + controller linearized at the set-point, discretized exactly
   the way the master and the FMUs do it (hold, ordering, RK4 substeps or one
   Euler step); the largest H with spectral radius < 1 is the predicted stability
   boundary.

Notation per joint: y = q the measurement, v = q' the velocity, t_k = k H. Over
[t_k, t_k + H] the observer's inputs are held at the values the master gives it:
``jacobi`` holds y = q_k (the plant's output at t_k); ``gauss-seidel`` with the
plant stepped before the observer (the derived order of every Khelfi scenario:
reference, plant, observer, controller) holds y = q_{k+1}. The torque is tau_k in
both orderings (the controller steps after the observer).

Common assumptions of 1: *steady motion* q(t) = q_k + v (t - t_k) with v constant
(acceleration neglected; "slow motion" relative to the observer pole), the *linear
part dominant* (the observer's model term R2 (alpha(x_hat) + b(y) u) resp.
f(x_hat) + h(x_hat) u is the true acceleration, here 0, so it drops out), and the
observer's held-input ODE integrated *exactly* (``rk4`` with h_int << 1/|pole|) or
by *one forward-Euler step* (``euler``). The bias is then linear in v; the
functions return beta = (dq_hat_k - q'_k) / v at the communication points, in the
periodic steady state.

Reduced-order observer (Khelfi (14)-(16), section 3.3; N < 0 the pole)
-----------------------------------------------------------------------
With k = R1 - N R2, L = -N^2 R2 and dq_hat = z/R2 - N y (15), and the model term
neglected, z' = N z + L y, so for y held at y_bar the step's fixed point is
z* = -L y_bar / N = N R2 y_bar and

    z_{k+1} = z* + c (z_k - z*),     c = exp(N H)  (exact)   or   c = 1 + N H  (Euler).

The output at t_{k+1} feeds the *new* measurement through (direct feedthrough):
dq_hat_{k+1} = z_{k+1}/R2 - N q_{k+1}. Writing dq_hat_k = v + b (a constant bias)
and z_k = R2 (v + b + N q_k), the periodicity condition dq_hat_{k+1} = v + b gives

    (v + b)(1 - c) = N (y_bar - q_{k+1}) + N c (q_k - y_bar).

With x = |N| H = -N H:

* jacobi (y_bar = q_k):          b / v = x / (1 - c) - 1
* gauss-seidel (y_bar = q_{k+1}): b / v = x c / (1 - c) - 1

Exact integration (c = e^{-x}): b_J / v = x/(1 - e^{-x}) - 1 = + x/2 + x^2/12 + ...,
b_GS / v = x/(e^{x} - 1) - 1 = - x/2 + x^2/12 + ...: **first order in H, opposite
signs** (jacobi over-, gauss-seidel under-estimates the speed) and b_J - b_GS = x v
exactly. Forward Euler (c = 1 - x): b_J = 0 exactly (the Euler step and the hold
at q_k cancel at first order; what remains comes from the acceleration, which the
assumptions drop), b_GS / v = -x = -|N| H, twice the rk4 value.

High-gain observer (Deza & Gauthier; gain K = [2 theta, theta^2], double pole -theta)
--------------------------------------------------------------------------------------
Linear part per joint: x_hat' = A x_hat - K (H_y x_hat - y_bar) = F x_hat + K y_bar,
F = A - K H_y = [[-2 theta, 1], [-theta^2, 0]]. The true state x = (q, v) obeys
x' = A x, so the error eps = x_hat - x obeys, over one step (s = t - t_k),

    eps' = F eps + K (y_bar - q_k - v s),   y_bar - q_k = delta = 0 (jacobi) or v H (gauss-seidel).

Exact integration over H, periodic steady state eps_{k+1} = eps_k = eps:

    eps = (I - e^{FH})^{-1} [ (delta - v H) G0 K + v Gs K ],   G0 = int_0^H e^{F s} ds,
                                                              Gs = int_0^H s e^{F s} ds.

Because F^{-1} K = -(1, 0)^T exactly, I - e^{FH} = -F G0 and the delta term is
(delta - v H) (1, 0)^T: **the ordering only shifts the position estimate**, and the
velocity bias is the same for jacobi and gauss-seidel. Expanding G0^{-1} Gs =
(H/2)(I + F H/6 + O(H^3)) gives

    eps = (delta - v H/2) (1, 0)^T - v (H^2 / 12) K + O(H^3),   so   b / v = -theta^2 H^2 / 12:

**second order in H**, negative (the estimate lags) for both orderings.
:func:`hgo_bias` evaluates the exact expression (matrix exponentials), not the series.
Forward Euler: eps_{k+1} = (I + H F) eps_k + H K (y_bar - q_k), whose fixed point is
eps = -F^{-1} K (y_bar - q_k) = (y_bar - q_k)(1, 0)^T: **no velocity bias at all**
at steady motion (again only acceleration terms remain).

Forward-Euler step limit
------------------------
One Euler step per H maps the observer's linear error dynamics e' = A_obs e to
e_{k+1} = (I + H A_obs) e_k. ROO per joint A_obs = N: |1 + N H| < 1 <=> |N| H < 2.
HGO per joint A_obs = F with the double eigenvalue -theta: I + H F has the double
eigenvalue 1 - theta H, |1 - theta H| < 1 <=> theta H < 2. (The double eigenvalue
makes I + H F non-diagonalizable: at theta H = 2 the error grows like k.)
The observer error decays per step by the spectral radius of that matrix; its
rate -ln(rho)/H (:func:`observer_rate`) is the continuous-time rate (|N|, theta)
for exact integration and -ln|1 - theta H| / H (resp. |1 + N H|) for Euler.

Sampled linearized closed loop
------------------------------
See :class:`SampledLoop`: the continuous Jacobians of the same pure functions the
FMUs use (:mod:`robomodels`) at the set-point, discretized with the FMUs' own
integrators (RK4 with ceil(H/h_int) substeps is linear at an equilibrium: one
substep of x' = A x + B u with u held is x <- R(hA) x + h S(hA) B u with
R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24 and S(z) = 1 + z/2 + z^2/6 + z^3/24), and
composed with the master's exchange. The resulting one-step matrix is checked
against finite differences of the nonlinear one-step map and of real
co-simulation steps in tests/test_theory.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from robomodels import bn2dof, control_laws, high_gain, reduced_order
from robomodels.integrate import euler as euler_step
from robomodels.integrate import rk4, substeps

ORDERINGS = ("jacobi", "gauss-seidel")
INTEGRATORS = ("rk4", "euler")


def _check(ordering: str, integrator: str) -> None:
    if ordering not in ORDERINGS:
        raise ValueError(f"ordering {ordering!r}: expected one of {', '.join(ORDERINGS)}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator {integrator!r}: expected one of {', '.join(INTEGRATORS)}")


# --------------------------------------------------------------------------- 1. bias
def roo_bias(N: float, H: float, ordering: str, integrator: str = "rk4") -> float:
    """b/v of the reduced-order observer (pole N < 0) at steady motion; see the module docstring."""
    _check(ordering, integrator)
    x = -N * H
    c = math.exp(N * H) if integrator == "rk4" else 1.0 + N * H
    if integrator == "euler" and ordering == "jacobi":
        return 0.0
    if ordering == "jacobi":
        return x / (-math.expm1(-x)) - 1.0          # x / (1 - c) - 1 with c = e^{-x}
    if integrator == "rk4":
        return x / math.expm1(x) - 1.0              # x c / (1 - c) - 1 = x / (e^x - 1) - 1
    return x * c / (1.0 - c) - 1.0                  # = -x for c = 1 - x


def roo_bias_leading(N: float, H: float, ordering: str, integrator: str = "rk4") -> float:
    """Leading term of :func:`roo_bias`: +-|N| H / 2 (rk4), 0 / -|N| H (Euler, jacobi / gauss-seidel)."""
    _check(ordering, integrator)
    x = -N * H
    if integrator == "rk4":
        return x / 2 if ordering == "jacobi" else -x / 2
    return 0.0 if ordering == "jacobi" else -x


def hgo_F(theta: float) -> np.ndarray:
    """Linear error dynamics of the high-gain observer per joint: A - K H_y, double pole -theta."""
    k = high_gain.gain(theta)
    return np.array([[-k[0], 1.0], [-k[1], 0.0]])


def hgo_bias(theta: float, H: float, ordering: str, integrator: str = "rk4") -> float:
    """b/v of the high-gain observer at steady motion, exact under the assumptions (module docstring)."""
    _check(ordering, integrator)
    if integrator == "euler":
        return 0.0
    F = hgo_F(theta)
    K = high_gain.gain(theta)
    # G0 = int_0^H e^{Fs} ds and Gs = int_0^H s e^{Fs} ds from one exponential of a block matrix:
    # d/ds [X, Y, Z] for M = [[F, I, 0], [0, 0, I], [0, 0, 0]] gives the iterated integrals.
    n = 2
    M = np.zeros((3 * n, 3 * n))
    M[:n, :n] = F
    M[:n, n:2 * n] = np.eye(n)
    M[n:2 * n, 2 * n:] = np.eye(n)
    E = expm(M * H)
    Phi = E[:n, :n]
    G0 = E[:n, n:2 * n]                       # int_0^H e^{F(H-s)} ds = int_0^H e^{F s} ds
    I2 = E[:n, 2 * n:]                        # int_0^H e^{F(H-s)} s ds
    # the forcing over the step: K (delta - v s), v = 1; int e^{F(H-s)} K (delta - s) ds
    delta = 0.0 if ordering == "jacobi" else H
    forcing = G0 @ K * delta - I2 @ K
    eps = np.linalg.solve(np.eye(n) - Phi, forcing)
    return float(eps[1])


def hgo_bias_leading(theta: float, H: float, ordering: str, integrator: str = "rk4") -> float:
    """Leading term of :func:`hgo_bias`: -theta^2 H^2 / 12 for rk4 (both orderings), 0 for Euler."""
    _check(ordering, integrator)
    return -theta**2 * H**2 / 12.0 if integrator == "rk4" else 0.0


def bias(kind: str, pole: float, H: float, ordering: str, integrator: str = "rk4") -> float:
    """b/v for ``kind`` "roo" (pole = N < 0) or "hgo" (pole = theta > 0)."""
    if kind == "roo":
        return roo_bias(pole, H, ordering, integrator)
    if kind == "hgo":
        return hgo_bias(pole, H, ordering, integrator)
    raise ValueError(f"observer kind {kind!r}: expected roo or hgo")


def bias_order(kind: str, ordering: str, integrator: str) -> int | None:
    """Order in H of the leading bias term at steady motion (None: zero under the assumptions)."""
    if kind == "roo":
        return None if (integrator == "euler" and ordering == "jacobi") else 1
    return 2 if integrator == "rk4" else None


def bias_coefficients(kind: str, pole: float, H: float, ordering: str,
                      integrator: str = "rk4") -> tuple[float, float]:
    """(beta_v, beta_a): quasi-steady velocity-estimate bias b = beta_v q' + beta_a q'' at the
    communication points, for motion with a slowly varying velocity and a constant acceleration.

    Extends the steady-motion analysis (beta_v equals :func:`bias`) to q(t_k + s) =
    q_k + v_k s + a s^2/2. Both observers' errors obey, from one communication point
    to the next, eps_{k+1} = Phi eps_k + g_v v_k + g_a a (the model term evaluates
    the true acceleration under the "linear part dominant" assumption), and v_{k+1} =
    v_k + a H; the quasi-steady solution eps_k = beta_v v_k + beta_a a gives

        beta_v = (I - Phi)^{-1} g_v,      beta_a = (I - Phi)^{-1} (g_a - H beta_v).

    *ROO* (scalar, w = z/R2, eps = w - N q - v): Phi = c, g_v = c - 1 - N H - G0 N^2 dv,
    g_a = G0 - N H^2/2 - H - G0 N^2 da, with G0 = (c - 1)/N and the held-measurement
    offset y_bar - q_k = dv v_k + da a (dv = da = 0 jacobi; dv = H, da = H^2/2
    gauss-seidel). *HGO* (exact): Phi = e^{FH}, g_v = dv G0 K - I1 K, g_a = da G0 K -
    I2 K with I1 = int e^{F(H-s)} s ds, I2 = int e^{F(H-s)} s^2/2 ds. *HGO Euler*:
    Phi = I + H F, g_v = H K dv, g_a = H K da - (H^2/2, 0).

    The hold acts like a delay of H/2 (jacobi) or an advance of H/2 (gauss-seidel) of
    the measurement: an observer that tracks q(t -+ H/2) estimates q'(t -+ H/2), so the
    high-gain observer's beta_a = -+ H/2 + O(H^2) -- *first order in H* whenever the
    robot accelerates, with opposite signs for the two orderings -- although its
    steady-motion bias beta_v is second order.
    """
    _check(ordering, integrator)
    dv, da = (0.0, 0.0) if ordering == "jacobi" else (H, H * H / 2)
    if kind == "roo":
        N = float(pole)
        c = math.exp(N * H) if integrator == "rk4" else 1.0 + N * H
        G0 = (c - 1.0) / N
        g_v = c - 1.0 - N * H - G0 * N * N * dv
        g_a = G0 - N * H * H / 2 - H - G0 * N * N * da
        beta_v = g_v / (1.0 - c)
        beta_a = (g_a - H * beta_v) / (1.0 - c)
        return float(beta_v), float(beta_a)
    if kind != "hgo":
        raise ValueError(f"observer kind {kind!r}: expected roo or hgo")
    F, K, n = hgo_F(pole), high_gain.gain(pole), 2
    if integrator == "rk4":
        M = np.zeros((4 * n, 4 * n))
        M[:n, :n] = F
        for b in range(3):
            M[b * n:(b + 1) * n, (b + 1) * n:(b + 2) * n] = np.eye(n)
        E = expm(M * H)
        Phi, G0, I1, I2 = (E[:n, b * n:(b + 1) * n] for b in range(4))
        g_v = dv * G0 @ K - I1 @ K
        g_a = da * G0 @ K - I2 @ K
    else:
        Phi = np.eye(n) + H * F
        g_v = H * K * dv
        g_a = H * K * da - np.array([H * H / 2, 0.0])
    A = np.eye(n) - Phi
    beta_v = np.linalg.solve(A, g_v)
    beta_a = np.linalg.solve(A, g_a - H * beta_v)
    return float(beta_v[1]), float(beta_a[1])


def predicted_floor(kind: str, pole: float, H: float, ordering: str, integrator: str,
                    vv: float, va: float, aa: float) -> float:
    """RMS of beta_v q' + beta_a q'' over a window, from the window's mean products
    vv = <q'.q'>, va = <q'.q''>, aa = <q''.q''> (summed over the joints)."""
    bv, ba = bias_coefficients(kind, pole, H, ordering, integrator)
    return math.sqrt(max(bv * bv * vv + 2 * bv * ba * va + ba * ba * aa, 0.0))


# ----------------------------------------------------------- 2. Euler step limit, rates
def observer_error_matrix(kind: str, pole: float) -> np.ndarray:
    """A_obs of the per-joint linear observer error dynamics e' = A_obs e."""
    if kind == "roo":
        return np.array([[float(pole)]])
    return hgo_F(pole)


def observer_step_matrix(kind: str, pole: float, H: float, integrator: str) -> np.ndarray:
    """One communication step of the observer error dynamics: e^{H A_obs} (rk4, exact) or I + H A_obs."""
    A = observer_error_matrix(kind, pole)
    return expm(A * H) if integrator == "rk4" else np.eye(len(A)) + H * A


def euler_step_limit(kind: str, pole: float) -> float:
    """Largest H with a stable forward-Euler observer: |N| H < 2 (roo), theta H < 2 (hgo)."""
    return 2.0 / abs(pole)


def continuous_rate(kind: str, pole: float) -> float:
    """Decay rate of the continuous-time observer error: |N| (roo) or theta (hgo, double pole)."""
    return abs(pole)


def observer_rate(kind: str, pole: float, H: float, integrator: str) -> float:
    """-ln(rho)/H of :func:`observer_step_matrix`: the per-step decay as a rate (<= 0: unstable)."""
    rho = max(abs(np.linalg.eigvals(observer_step_matrix(kind, pole, H, integrator))))
    return -math.log(rho) / H if rho > 0 else math.inf


def observer_error_signal(kind: str, pole: float, H: float, integrator: str, e0_velocity: float,
                          n_steps: int) -> np.ndarray:
    """Velocity error at the communication points of the linear observer error dynamics alone,
    started from a velocity error ``e0_velocity`` (position error 0, as in the Khelfi scenarios).

    Used to predict what the fitted decay rate of :func:`robofmu.metrics.decay_rate` should be:
    for the double pole of the high-gain observer, (1 + theta t) e^{-theta t} fits slower than theta.
    """
    M = observer_step_matrix(kind, pole, H, integrator)
    e = np.zeros(M.shape[0])
    e[-1] = e0_velocity
    out = np.empty(n_steps + 1)
    out[0] = e[-1]
    for k in range(n_steps):
        e = M @ e
        out[k + 1] = e[-1]
    return out


# --------------------------------------------------- 3. sampled linearized closed loop
def _rk4_linear(A: np.ndarray, B: np.ndarray, step: float, h_max: float) -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of RK4 over ``step`` in ceil(step/h_max) substeps for x' = A x + B u, u held."""
    n = substeps(step, h_max)
    h = step / n
    Z = h * A
    I = np.eye(len(A))
    Z2 = Z @ Z
    Z3 = Z2 @ Z
    R = I + Z + Z2 / 2 + Z3 / 6 + Z3 @ Z / 24
    S = I + Z / 2 + Z2 / 6 + Z3 / 24
    Bh = h * S @ B
    Ad, Bd = I, np.zeros_like(B)
    for _ in range(n):          # x_{j+1} = R x_j + Bh u
        Ad, Bd = R @ Ad, R @ Bd + Bh
    return Ad, Bd


def _jacobian(f, x0: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """Central finite differences of f at x0."""
    x0 = np.asarray(x0, dtype=float)
    f0 = np.asarray(f(x0))
    J = np.empty((len(f0), len(x0)))
    for i in range(len(x0)):
        d = np.zeros_like(x0)
        d[i] = eps * max(1.0, abs(x0[i]))
        J[:, i] = (np.asarray(f(x0 + d)) - np.asarray(f(x0 - d))) / (2 * d[i])
    return J


@dataclass
class SampledLoop:
    """Plant + observer + controller of a Khelfi set-point scenario, as the master couples them.

    State s = (q, q', w) with w the observer state (z for the reduced-order observer,
    (q_hat, dq_hat) for the high-gain observer). One communication step:

    1. at t_k the feedthrough resolution gives dq_hat_k = estimate(w_k, q_k) and
       tau_k = controller(q_k, dq_hat_k, q_d);
    2. the plant integrates [t_k, t_k+H] with tau_k held (RK4, ceil(H/h_int) substeps);
    3. the observer integrates with tau_k and y held: y = q_k (jacobi) or, in
       gauss-seidel with the plant stepped before the observer, y = q_{k+1};
       rk4 with its own h_int, or one Euler step.

    :meth:`step` is that map with the nonlinear model functions of :mod:`robomodels`;
    :meth:`matrix` its Jacobian at the set-point, built from the continuous-time
    Jacobians and the linear form of the integrators (module docstring).
    """

    kind: str                       # "roo" or "hgo"
    plant: bn2dof.Coefficients
    observer_model: bn2dof.Coefficients
    controller_model: bn2dof.Coefficients
    Kp: np.ndarray
    Kv: np.ndarray
    q_d: np.ndarray
    plant_h_int: float
    observer_h_int: float
    integrator: str
    plant_before_observer: bool
    design: reduced_order.Design | None = None
    gain: np.ndarray | None = None
    tracking: bool = False
    pole: float = float("nan")      # N (roo) or theta (hgo), of joint 1

    # ------------------------------------------------------------ construction
    @classmethod
    def from_scenario(cls, scenario) -> "SampledLoop":
        """From a loaded Khelfi scenario with a constant reference (b = 0); raises ValueError otherwise."""
        from .master import stepping_order
        from .monolithic import parameter_values

        roles = {}
        for name, inst in scenario.instances.items():
            roles[inst.fmu.model_description.coSimulation.modelIdentifier] = (name, inst)

        def role(*models):
            found = [roles[m] for m in models if m in roles]
            if len(found) != 1:
                raise ValueError(f"{scenario.label}: the sampled loop needs exactly one of {', '.join(models)}")
            return found[0]

        plant_name, plant = role("BN2DoF")
        obs_name, obs = role("ReducedOrderObserver", "HighGainObserver")
        _, ctl = role("PDGravity", "TrajectoryTracking")
        _, ref = role("Reference")
        pp, po, pc, pr = (parameter_values(i) for i in (plant, obs, ctl, ref))
        if np.any(pr["b"] != 0):
            raise ValueError(f"{scenario.label}: the reference moves (b != 0): no set-point to linearize at")

        def coefficients(p):
            return bn2dof.Coefficients(p["phi11"], p["phi12"], p["phi22"], p["phi_c"], p["grav1"],
                                       p["grav12"], p["g"], np.asarray(p["Fv"], dtype=float))

        reduced = obs.fmu.model_description.coSimulation.modelIdentifier == "ReducedOrderObserver"
        order = stepping_order(scenario)
        loop = cls(kind="roo" if reduced else "hgo", plant=coefficients(pp), observer_model=coefficients(po),
                   controller_model=coefficients(pc), Kp=np.asarray(pc["Kp"]), Kv=np.asarray(pc["Kv"]),
                   q_d=np.asarray(pr["a"], dtype=float), plant_h_int=float(pp["h_int"]),
                   observer_h_int=float(po["h_int"]), integrator=str(po["integrator"]),
                   plant_before_observer=order.index(plant_name) < order.index(obs_name),
                   tracking=ctl.fmu.model_description.coSimulation.modelIdentifier == "TrajectoryTracking")
        if reduced:
            loop.design = reduced_order.design(po["R1"], po["R2"], po["N"])
            loop.pole = float(po["N"][0])
        else:
            loop.gain = high_gain.gain(po["theta"])
            loop.pole = float(po["theta"])
        return loop

    # -------------------------------------------------------------- the model
    @property
    def n(self) -> int:
        return bn2dof.N_JOINTS

    def estimate(self, w: np.ndarray, q: np.ndarray) -> np.ndarray:
        if self.kind == "roo":
            return reduced_order.estimate(self.design, w, q)[1]
        return w[self.n:]

    def torque(self, q: np.ndarray, dq_hat: np.ndarray) -> np.ndarray:
        zero = np.zeros(self.n)
        if self.tracking:
            return control_laws.trajectory_tracking(self.controller_model, self.Kp, self.Kv, q, dq_hat,
                                                    self.q_d, zero, zero)
        return control_laws.pd_gravity(self.controller_model, self.Kp, self.Kv, q, dq_hat, self.q_d)

    def plant_rate(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        q, dq = x[:self.n], x[self.n:]
        return np.concatenate([dq, bn2dof.acceleration(self.plant, q, dq, tau)])

    def observer_rate(self, w: np.ndarray, y: np.ndarray, tau: np.ndarray) -> np.ndarray:
        if self.kind == "roo":
            return reduced_order.z_rate(self.design, self.observer_model, w, y, tau)
        return high_gain.state_rate(self.observer_model, self.gain, w, y, tau)

    def equilibrium(self) -> np.ndarray:
        """(q_d, 0, w*) with w* the observer state that estimates q' = 0 at q = q_d."""
        q = self.q_d
        if self.kind == "roo":
            w = reduced_order.initial_z(self.design, q, np.zeros(self.n))
        else:
            w = np.concatenate([q, np.zeros(self.n)])
        return np.concatenate([q, np.zeros(self.n), w])

    def _split(self, s):
        return s[:2 * self.n], s[2 * self.n:]

    def step(self, s: np.ndarray, H: float, ordering: str, integrator: str | None = None) -> np.ndarray:
        """One co-simulation step of the nonlinear loop (the master's algorithm, see the class docstring)."""
        integrator = integrator or self.integrator
        _check(ordering, integrator)
        x, w = self._split(np.asarray(s, dtype=float))
        q = x[:self.n]
        tau = self.torque(q, self.estimate(w, q))
        x_next = rk4(lambda t, xx: self.plant_rate(xx, tau), 0.0, x, H, self.plant_h_int)
        y = x_next[:self.n] if (ordering == "gauss-seidel" and self.plant_before_observer) else q

        def rate(t, ww):
            return self.observer_rate(ww, y, tau)

        if integrator == "rk4":
            w_next = rk4(rate, 0.0, w, H, self.observer_h_int)
        else:
            w_next = euler_step(rate, 0.0, w, H)
        return np.concatenate([x_next, w_next])

    # --------------------------------------------------------- linearization
    def continuous_jacobians(self) -> dict[str, np.ndarray]:
        """Jacobians at the set-point of the plant, observer and controller functions."""
        s0 = self.equilibrium()
        x0, w0 = self._split(s0)
        q0 = x0[:self.n]
        tau0 = self.torque(q0, self.estimate(w0, q0))
        n = self.n
        return {
            "Ap": _jacobian(lambda x: self.plant_rate(x, tau0), x0),
            "Bp": _jacobian(lambda u: self.plant_rate(x0, u), tau0),
            "Aw": _jacobian(lambda w: self.observer_rate(w, q0, tau0), w0),
            "Bwy": _jacobian(lambda y: self.observer_rate(w0, y, tau0), q0),
            "Bwu": _jacobian(lambda u: self.observer_rate(w0, q0, u), tau0),
            "Cw": _jacobian(lambda w: self.estimate(w, q0), w0),
            "Dwy": _jacobian(lambda y: self.estimate(w0, y), q0),
            "Kq": _jacobian(lambda q: self.torque(q, np.zeros(n)), q0),
            "Kdq": _jacobian(lambda d: self.torque(q0, d), np.zeros(n)),
        }

    def matrix(self, H: float, ordering: str, integrator: str | None = None,
               jacobians: dict | None = None) -> np.ndarray:
        """The one-step matrix of the sampled loop linearized at the set-point."""
        integrator = integrator or self.integrator
        _check(ordering, integrator)
        J = jacobians or self.continuous_jacobians()
        n = self.n
        nw = J["Aw"].shape[0]
        Cq = np.hstack([np.eye(n), np.zeros((n, n))])             # q = Cq x
        # tau_k = Kq q_k + Kdq dq_hat_k,  dq_hat_k = Cw w_k + Dwy q_k
        T_x = (J["Kq"] + J["Kdq"] @ J["Dwy"]) @ Cq                 # d tau / d x
        T_w = J["Kdq"] @ J["Cw"]                                   # d tau / d w
        Adp, Bdp = _rk4_linear(J["Ap"], J["Bp"], H, self.plant_h_int)
        B_obs = np.hstack([J["Bwy"], J["Bwu"]])
        if integrator == "rk4":
            Adw, Bdw = _rk4_linear(J["Aw"], B_obs, H, self.observer_h_int)
        else:
            Adw, Bdw = np.eye(nw) + H * J["Aw"], H * B_obs
        Bdwy, Bdwu = Bdw[:, :n], Bdw[:, n:]
        # plant: x+ = Adp x + Bdp tau
        X_x = Adp + Bdp @ T_x
        X_w = Bdp @ T_w
        # the observer's held y: q_k, or q_{k+1} = Cq x+
        if ordering == "gauss-seidel" and self.plant_before_observer:
            Y_x, Y_w = Cq @ X_x, Cq @ X_w
        else:
            Y_x, Y_w = Cq, np.zeros((n, nw))
        W_x = Bdwy @ Y_x + Bdwu @ T_x
        W_w = Adw + Bdwy @ Y_w + Bdwu @ T_w
        return np.block([[X_x, X_w], [W_x, W_w]])

    def spectral_radius(self, H: float, ordering: str, integrator: str | None = None,
                        jacobians: dict | None = None) -> float:
        return float(max(abs(np.linalg.eigvals(self.matrix(H, ordering, integrator, jacobians)))))

    def stability_boundary(self, ordering: str, integrator: str | None = None, H_min: float = 1e-4,
                           H_max: float = 1.0, points: int = 200, rtol: float = 1e-4) -> float:
        """Largest H in [H_min, H_max] below which every scanned H has spectral radius < 1.

        A log-spaced scan finds the first H with rho >= 1; bisection refines it. Returns
        H_max when no scanned H is unstable, NaN when H_min is already unstable.
        """
        J = self.continuous_jacobians()
        grid = np.geomspace(H_min, H_max, points)
        rho = [self.spectral_radius(h, ordering, integrator, J) for h in grid]
        unstable = [i for i, r in enumerate(rho) if r >= 1.0]
        if not unstable:
            return float(H_max)
        i = unstable[0]
        if i == 0:
            return float("nan")
        lo, hi = grid[i - 1], grid[i]
        while hi - lo > rtol * lo:
            mid = 0.5 * (lo + hi)
            if self.spectral_radius(mid, ordering, integrator, J) < 1.0:
                lo = mid
            else:
                hi = mid
        return float(lo)
