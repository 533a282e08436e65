"""Reduced-order observer of Khelfi et al. (1996), section 3, per joint i.

Observer (14)-(16), with x_i = (q_i, q_i') and y_i = q_i:

    z' = N z + L y + g(z, y) + j(y) u                 (14)
    x_hat = M z + E y                                 (15)
    z -> T x                                          (16)

Design procedure of section 3.3, per joint, from the design parameters
R_i = [R_i1, R_i2] (R_i2 != 0 so that [R_i; H_i] is regular) and the pole N_i:

    k_i = R_i1 - N_i R_i2                             from (42)  N_i = (R_i1 - k_i)/R_i2
    T_i = [R_i1 - k_i, R_i2]                          (40)
    M_i = [0, 1/R_i2]^T                               (41)
    E_i = [1, -N_i]^T                                 (65)
    L_i = -(R_i1 - k_i)^2 / R_i2                      (66)
    g_i(z, y) = R_i2 alpha_i(x_hat)                   (18) with (11), section 3.3
    j_i(y) = R_i2 b_i(y)                              (19) with (12), section 3.3

The OCR of (18) reads ``T_i f_i(x)``: the observer cannot evaluate f at the
unknown x, and the proof's (27), (43) and (47) compare f(x_hat) with f(x), so
g is evaluated at the estimate x_hat (as Remark 4 writes it, g = T f(x_hat)).

The error e = z - T x then obeys e' = N e + R (alpha(x_hat) - alpha(x)) (27),
(43), and q_hat' - q' = e / R_i2 (69): near the true state the velocity error
decays at the rate N_i.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import bn2dof
from .errors import require
from .holds import check_signal, euler_view, quasi_steady_bias


@dataclass(frozen=True)
class Design:
    """The matrices of section 3.3 for every joint (one entry per joint)."""

    R1: np.ndarray  # R_i1 (39)
    R2: np.ndarray  # R_i2 (39)
    N: np.ndarray   # N_i, the observer pole (36), (42)
    k: np.ndarray   # k_i (32), from (42)
    T: np.ndarray   # rows T_i (40), shape (n, 2)
    M: np.ndarray   # rows M_i^T (41), shape (n, 2)
    E: np.ndarray   # rows E_i^T (65), shape (n, 2)
    L: np.ndarray   # L_i (66)
    per_joint: tuple[tuple[float, float, float, float], ...]  # (N_i, L_i, R_i2, 1/R_i2) as floats


def design(R1, R2, N) -> Design:
    """Section 3.3 for given R_i1, R_i2 and poles N_i (raises ModelError on bad values)."""
    R1, R2, N = (np.asarray(v, dtype=float) for v in (R1, R2, N))
    for i in range(len(N)):
        require(np.isfinite(R1[i]), f"R1[{i + 1}] = {R1[i]}: must be finite")
        require(R2[i] != 0 and np.isfinite(R2[i]),
                f"R2[{i + 1}] = {R2[i]}: must be nonzero so that [R_i; H_i] is regular (32)")
        require(N[i] < 0, f"N[{i + 1}] = {N[i]}: the observer pole must be negative (21)")
    k = R1 - N * R2                                   # (42) solved for k_i
    T = np.column_stack([R1 - k, R2])                 # (40)
    M = np.column_stack([np.zeros_like(R2), 1.0 / R2])  # (41)
    E = np.column_stack([np.ones_like(N), -N])        # (65)
    L = -(R1 - k) ** 2 / R2                           # (66)
    per_joint = tuple((float(n), float(l), float(r), 1.0 / float(r)) for n, l, r in zip(N, L, R2))
    return Design(R1, R2, N, k, T, M, E, L, per_joint)


def initial_z(d: Design, q: np.ndarray, dq_hat: np.ndarray) -> np.ndarray:
    """z(0) = T x_hat(0) with x_hat(0) = (q(0), dq_hat0): the inverse of (15)."""
    return d.T[:, 0] * q + d.T[:, 1] * dq_hat


def velocity_estimate_of(d: Design, z, q) -> list[float]:
    """dq_hat = M_i2 z_i + E_i2 y_i = z_i / R_i2 - N_i q_i (15), on floats."""
    return [m * z_i - n * q_i for (n, _, _, m), z_i, q_i in zip(d.per_joint, z, q)]


def estimate(d: Design, z: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q_hat, dq_hat) = x_hat = M z + E y (15). q_hat = q exactly (E_i1 = 1, M_i1 = 0)."""
    q_hat = d.M[:, 0] * z + d.E[:, 0] * q
    dq_hat = d.M[:, 1] * z + d.E[:, 1] * q
    return q_hat, dq_hat


def z_rate_of(d: Design, model: bn2dof.Coefficients, z, inputs) -> list[float]:
    """z' of (14) on floats, with g and j of (18), (19) from the observer's own robot model;
    ``inputs`` = (q1, q2, tau1, tau2), the measurement y and the torque u (the FMU's flat inputs).

    g_i + j_i u = R_i2 (alpha_i(x_hat) + b_i(y) u) (section 3.3), and as q_hat = y
    (15) that is R_i2 times the model's acceleration at (y, dq_hat) under u.
    The observer's model is the 2-DoF appendix robot.
    """
    (n1, l1, r1, _), (n2, l2, r2, _) = d.per_joint
    q1, q2, tau1, tau2 = inputs
    dq_hat1, dq_hat2 = velocity_estimate_of(d, z, inputs)                 # (15): zips q only
    a1, a2 = bn2dof.acceleration_of(model, q1, q2, dq_hat1, dq_hat2, tau1, tau2)
    return [n1 * z[0] + l1 * q1 + r1 * a1, n2 * z[1] + l2 * q2 + r2 * a2]


def z_rate(d: Design, model: bn2dof.Coefficients, z: np.ndarray, q: np.ndarray,
           tau: np.ndarray) -> np.ndarray:
    """z' of (14) (arrays)."""
    return np.array(z_rate_of(d, model, list(z), [*q, *tau]))


# ---------------------------------------------------------------- the hold bias
def hold_bias(N: float, H: float, hold: str, integrator: str = "rk4") -> float:
    """b/v: the velocity-estimate bias at steady motion when the measurement is held over H.

    ``hold`` is the signal the observer sees over [t_k, t_k + H] (:data:`robomodels.holds.SIGNALS`):
    "start" y = q_k (a co-simulation in Jacobi order), "end" y = q_{k+1} (Gauss-Seidel with the
    plant stepped first); every first-order signal (interpolate, extrapolate, ...) reproduces a
    steady motion exactly and has no steady-motion bias (0.0 under exact integration; under
    Euler it acts as "start", :func:`robomodels.holds.euler_view`). Assumptions: steady motion q(t) = q_k + v (t - t_k), the model term of (14)
    neglected (it is the true acceleration, here 0), the held-input ODE integrated exactly
    (``rk4``) or by one forward-Euler step (``euler``).

    With k = R1 - N R2, L = -N^2 R2 and dq_hat = z/R2 - N y (15), z' = N z + L y, so for y held
    at y_bar the step's fixed point is z* = -L y_bar / N = N R2 y_bar and

        z_{k+1} = z* + c (z_k - z*),     c = exp(N H)  (exact)   or   c = 1 + N H  (Euler).

    The output at t_{k+1} feeds the new measurement through: dq_hat_{k+1} = z_{k+1}/R2 - N q_{k+1}.
    Writing dq_hat_k = v + b and z_k = R2 (v + b + N q_k), periodicity gives
    (v + b)(1 - c) = N (y_bar - q_{k+1}) + N c (q_k - y_bar). With x = |N| H:

    * start (y_bar = q_k):   b / v = x / (1 - c) - 1
    * end (y_bar = q_{k+1}): b / v = x c / (1 - c) - 1

    Exact integration (c = e^{-x}): start x/(1 - e^{-x}) - 1 = +x/2 + x^2/12 + ..., end
    x/(e^x - 1) - 1 = -x/2 + x^2/12 + ...: first order in H, opposite signs, and their
    difference is x exactly. Forward Euler (c = 1 - x): start 0 exactly, end -x.
    """
    check_signal(hold, integrator)
    if integrator == "euler":
        hold = euler_view(hold)
    if hold not in ("start", "end"):
        return hold_bias_coefficients(N, H, hold, integrator)[0]
    x = -N * H
    c = math.exp(N * H) if integrator == "rk4" else 1.0 + N * H
    if integrator == "euler" and hold == "start":
        return 0.0
    if hold == "start":
        return x / (-math.expm1(-x)) - 1.0          # x / (1 - c) - 1 with c = e^{-x}
    if integrator == "rk4":
        return x / math.expm1(x) - 1.0              # x c / (1 - c) - 1 = x / (e^x - 1) - 1
    return x * c / (1.0 - c) - 1.0                  # = -x for c = 1 - x


def hold_bias_coefficients(N: float, H: float, hold: str, integrator: str = "rk4") -> tuple[float, float]:
    """(beta_v, beta_a): the quasi-steady bias b = beta_v q' + beta_a q'' at the communication
    points for motion with a slowly varying velocity and constant acceleration (beta_v equals
    :func:`hold_bias`).

    The error eps = w - N q - v (w = z/R2) obeys, per step, eps_{k+1} = c eps_k + g_v v_k + g_a a
    with G0 = (c - 1)/N, g_v = c - 1 - N H - G0 N^2 dv, g_a = G0 - N H^2/2 - H - G0 N^2 da, where
    the held measurement is y_bar - q_k = dv v_k + da a (start: dv = da = 0; end: dv = H,
    da = H^2/2); with v_{k+1} = v_k + a H the quasi-steady solution eps_k = beta_v v_k + beta_a a is
    beta_v = g_v / (1 - c), beta_a = (g_a - H beta_v) / (1 - c). The hold acts like a delay
    (start) or an advance (end) of H/2 of the measurement: beta_a = -+ H/2 + O(H^2).

    **First-order holds** (exact integration). The signals interpolate, extrapolate and taylor
    (output derivatives) reproduce q_k + v s exactly; for q'' = a their error over the step is
    e(s) = a (sigma H s/2 - s^2/2) with sigma = +1 (interpolate: the chord, a s (H - s)/2),
    -1 (extrapolate: the line through q_k, q_{k-1}, -a s (H + s)/2), 0 (taylor: q_k + q'_k s).
    The error obeys eps' = N eps - N^2 e(s) (the model term is the true acceleration), so
    g_v = 0 and, with I_m = int_0^H e^{N(H-s)} s^m ds, I_1 = (c - 1 - x)/N^2,
    I_2 = (2 (c - 1 - x) - x^2)/N^3 (x = N H here, c = e^x):

        beta_v = 0,   beta_a = g_a / (1 - c),   g_a = [(c - 1 - x)(1 - sigma x/2) - x^2/2] / N

    and expanding, beta_a = N H^2/12 (interpolate), -5 N H^2/12 (extrapolate), -N H^2/6
    (taylor), each + O(H^3): the bias is second order in H (for N = -30, H = 1 ms:
    -2.5e-6, +1.25e-5, +5e-6 s^2 times q''). The second-order extrapolation reproduces a
    constant acceleration too (beta_v = beta_a = 0: its bias is O(H^3) times the jerk, not
    modelled). Under forward Euler only the value at t_k enters a step: every such signal acts
    as "start".
    """
    check_signal(hold, integrator)
    if integrator == "euler":
        hold = euler_view(hold)
    N = float(N)
    if hold in _FIRST_ORDER_SIGMA:
        x = N * H
        c1x = math.expm1(x) - x                     # c - 1 - x, without cancellation in c - 1
        g_a = (c1x * (1.0 - _FIRST_ORDER_SIGMA[hold] * x / 2) - x * x / 2) / N
        return 0.0, float(g_a / -math.expm1(x))
    if hold not in ("start", "end"):
        return quasi_steady_bias([[N]], [-N * N], [1.0], H, hold)
    dv, da = (0.0, 0.0) if hold == "start" else (H, H * H / 2)
    c = math.exp(N * H) if integrator == "rk4" else 1.0 + N * H
    G0 = (c - 1.0) / N
    g_v = c - 1.0 - N * H - G0 * N * N * dv
    g_a = G0 - N * H * H / 2 - H - G0 * N * N * da
    beta_v = g_v / (1.0 - c)
    beta_a = (g_a - H * beta_v) / (1.0 - c)
    return float(beta_v), float(beta_a)


_FIRST_ORDER_SIGMA = {"interpolate": 1.0, "extrapolate": -1.0, "taylor": 0.0}


# ------------------------------------------------------- what the study may ask
class ReducedOrderStudy:
    """The reduced-order observer FMU as the study sees it (robofmu.study.models): its design,
    its hold bias, its linear error dynamics and its dynamics as a block (state z, inputs q and
    tau, outputs q_hat and dq_hat)."""

    kind = "roo"

    def __init__(self, design_: Design, model: bn2dof.Coefficients, dq_hat0, integrator: str, h_int: float):
        self.design, self.model = design_, model
        self.dq_hat0 = np.asarray(dq_hat0, dtype=float)
        self.integrator, self.h_int = integrator, float(h_int)
        self.pole = float(design_.N[0])                 # of joint 1, the one the study reports
        self.label = f"roo N={self.pole:g}"

    @classmethod
    def from_parameters(cls, p) -> "ReducedOrderStudy":
        return cls(design(p["R1"], p["R2"], p["N"]), bn2dof.checked_coefficients(p), p["dq_hat0"],
                   str(p["integrator"]), p["h_int"])

    # design and theory
    def design_poles(self) -> np.ndarray:
        return np.asarray(self.design.N, dtype=float)

    def error_matrix(self) -> np.ndarray:
        """A_obs of joint 1's linear velocity-error dynamics e' = A_obs e (e' = N e, (43))."""
        return np.array([[self.pole]])

    def bias_coefficients(self, H: float, hold: str, integrator: str | None = None) -> tuple[float, float]:
        return hold_bias_coefficients(self.pole, H, hold, integrator or self.integrator)

    # the block
    def initial_state(self, inputs) -> np.ndarray:
        return initial_z(self.design, np.asarray(inputs["q"], dtype=float), self.dq_hat0)

    def equilibrium_state(self, q) -> np.ndarray:
        """z that estimates q' = 0 at the measurement q."""
        return initial_z(self.design, np.asarray(q, dtype=float), np.zeros(len(self.dq_hat0)))

    def rate(self, t, z, inputs) -> np.ndarray:
        return z_rate(self.design, self.model, z, inputs["q"], inputs["tau"])

    def outputs(self, t, z, inputs) -> dict:
        q_hat, dq_hat = estimate(self.design, z, np.asarray(inputs["q"], dtype=float))
        return {"q_hat": q_hat, "dq_hat": dq_hat}
