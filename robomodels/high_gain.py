"""Full-order high-gain observer of Deza & Gauthier (1991), used in Khelfi (1996) section 5.

    x_hat' = A x_hat + f(x_hat) + h(x_hat) u - S_theta^-1 H^T (H x_hat - y)

per joint block A_i = [[0, 1], [0, 0]], H_i = [1, 0] (9), (10), and S_theta the
solution of  theta S + A^T S + S A = H^T H.  For this A, H the correction gain
S_theta^-1 H^T is [2 theta, theta^2]^T: the linear error dynamics have the
double pole -theta (the paper's "poles at -30 / -60" for theta = 30 / 60).
f and h are evaluated at the estimate (x_hat, and q_hat in Phi^-1).
"""
from __future__ import annotations

import numpy as np

from . import bn2dof
from .errors import require
from .holds import check_signal, euler_view, quasi_steady_bias, step_integrals

A_JOINT = np.array([[0.0, 1.0], [0.0, 0.0]])
H_JOINT = np.array([[1.0, 0.0]])


def gauthier_S(theta: float) -> np.ndarray:
    """S_theta solving theta S + A^T S + S A = H^T H for one joint (closed form).

    Entry-wise: theta S11 = 1, theta S12 + S11 = 0, theta S22 + 2 S12 = 0.
    """
    return np.array([[1.0 / theta, -1.0 / theta**2], [-1.0 / theta**2, 2.0 / theta**3]])


def gain(theta: float) -> np.ndarray:
    """S_theta^-1 H^T = [2 theta, theta^2] (per joint)."""
    require(theta > 0 and np.isfinite(theta), f"theta = {theta}: must be a positive number")
    return (np.linalg.solve(gauthier_S(theta), H_JOINT.T)).ravel()


def state_rate_of(model: bn2dof.Coefficients, k1: float, k2: float, x_hat, inputs) -> list[float]:
    """x_hat' on floats for the stacked estimate x_hat = (q_hat, dq_hat), gain [k1, k2] per joint;
    ``inputs`` = (q1, q2, tau1, tau2), the measurement y and the torque u (the FMU's flat inputs)."""
    q_hat1, q_hat2, dq_hat1, dq_hat2 = x_hat
    q1, q2, tau1, tau2 = inputs
    e1, e2 = q_hat1 - q1, q_hat2 - q2  # H x_hat - y
    a1, a2 = bn2dof.acceleration_of(model, q_hat1, q_hat2, dq_hat1, dq_hat2, tau1, tau2)  # f + h u
    return [dq_hat1 - k1 * e1, dq_hat2 - k1 * e2, a1 - k2 * e1, a2 - k2 * e2]


def state_rate(model: bn2dof.Coefficients, k: np.ndarray, x_hat: np.ndarray, q: np.ndarray,
               tau: np.ndarray) -> np.ndarray:
    """x_hat' (arrays), correction gain k = [k1, k2]."""
    return np.array(state_rate_of(model, float(k[0]), float(k[1]), list(x_hat), [*q, *tau]))


# ---------------------------------------------------------------- the hold bias
def error_matrix(theta: float) -> np.ndarray:
    """Linear error dynamics per joint: F = A - K H_y = [[-2 theta, 1], [-theta^2, 0]], double pole -theta."""
    k = gain(theta)
    return np.array([[-k[0], 1.0], [-k[1], 0.0]])


def hold_bias(theta: float, H: float, hold: str, integrator: str = "rk4") -> float:
    """b/v of the high-gain observer at steady motion with the measurement held over H (``hold``:
    "start" y = q_k, "end" y = q_{k+1}), exact under the assumptions of
    :func:`robomodels.reduced_order.hold_bias`.

    Linear part per joint: x_hat' = F x_hat + K y_bar. The true state x = (q, v) obeys x' = A x,
    so the error eps = x_hat - x obeys over one step (s = t - t_k)
    eps' = F eps + K (y_bar - q_k - v s) with y_bar - q_k = delta = 0 (start) or v H (end).
    Exact integration, periodic steady state:

        eps = (I - e^{FH})^{-1} [ (delta - v H) G0 K + v Gs K ],   G0 = int_0^H e^{F s} ds,
                                                                  Gs = int_0^H s e^{F s} ds.

    Because F^{-1} K = -(1, 0)^T exactly, I - e^{FH} = -F G0 and the delta term is
    (delta - v H)(1, 0)^T: the hold only shifts the position estimate, and the velocity bias is
    the same for both holds; expanding, b / v = -theta^2 H^2 / 12 + O(H^3): second order in H.
    (Evaluated exactly, with matrix exponentials.) Forward Euler: eps_{k+1} = (I + H F) eps_k +
    H K (y_bar - q_k), whose fixed point (y_bar - q_k)(1, 0)^T has no velocity bias at all.
    Other signals (:data:`robomodels.holds.SIGNALS`): see :func:`hold_bias_coefficients`.
    """
    check_signal(hold, integrator)
    if integrator == "euler":
        return 0.0
    if hold not in ("start", "end"):
        return hold_bias_coefficients(theta, H, hold, integrator)[0]
    F, K = error_matrix(theta), gain(theta)
    Phi, G0, I2 = step_integrals(F, H, 3)   # I2 = int_0^H e^{F(H-s)} s ds
    delta = 0.0 if hold == "start" else H
    forcing = G0 @ K * delta - I2 @ K   # int e^{F(H-s)} K (delta - s) ds, v = 1
    return float(np.linalg.solve(np.eye(2) - Phi, forcing)[1])


def hold_bias_coefficients(theta: float, H: float, hold: str, integrator: str = "rk4") -> tuple[float, float]:
    """(beta_v, beta_a): the quasi-steady bias b = beta_v q' + beta_a q'' (see
    :func:`robomodels.reduced_order.hold_bias_coefficients` for the recursion). Exact: Phi = e^{FH},
    g_v = dv G0 K - I1 K, g_a = da G0 K - I2 K with I1 = int e^{F(H-s)} s ds, I2 = int e^{F(H-s)}
    s^2/2 ds; Euler: Phi = I + H F, g_v = H K dv, g_a = H K da - (H^2/2, 0). The hold acts like a
    delay (start) or an advance (end) of H/2: beta_a = -+ H/2, first order in H whenever the robot
    accelerates, although the steady-motion bias beta_v is second order.

    First-order signals (interpolate, extrapolate, taylor; exact integration): the same
    recursion with the forcing K e(s) of the signal's error polynomial
    (:func:`robomodels.holds.quasi_steady_bias`): beta_v = 0 and beta_a = O(H^2) (measured by the
    tests against an independent fine-step recursion). Euler: only the value at t_k enters a
    step, so they act as "start".
    """
    check_signal(hold, integrator)
    if integrator == "euler":
        hold = euler_view(hold)
    elif hold not in ("start", "end"):
        return quasi_steady_bias(error_matrix(theta), gain(theta), [0.0, 1.0], H, hold)
    dv, da = (0.0, 0.0) if hold == "start" else (H, H * H / 2)
    F, K, n = error_matrix(theta), gain(theta), 2
    if integrator == "rk4":
        Phi, G0, I1, I2 = step_integrals(F, H, 4)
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


# ------------------------------------------------------- what the study may ask
class HighGainStudy:
    """The high-gain observer FMU as the study sees it (robofmu.study.models): its design, hold
    bias, linear error dynamics and its dynamics as a block (state (q_hat, dq_hat), inputs q,
    tau, outputs q_hat, dq_hat)."""

    kind = "hgo"

    def __init__(self, theta: float, model: bn2dof.Coefficients, q_hat0, dq_hat0, integrator: str, h_int: float):
        self.pole = float(theta)
        self.k = gain(self.pole)
        self.model = model
        self.q_hat0, self.dq_hat0 = (np.asarray(v, dtype=float) for v in (q_hat0, dq_hat0))
        self.integrator, self.h_int = integrator, float(h_int)
        self.label = f"hgo theta={self.pole:g}"

    @classmethod
    def from_parameters(cls, p) -> "HighGainStudy":
        return cls(p["theta"], bn2dof.checked_coefficients(p), p["q_hat0"], p["dq_hat0"], str(p["integrator"]),
                   p["h_int"])

    def design_poles(self) -> np.ndarray:
        return np.array([-self.pole, -self.pole])

    def error_matrix(self) -> np.ndarray:
        return error_matrix(self.pole)

    def bias_coefficients(self, H: float, hold: str, integrator: str | None = None) -> tuple[float, float]:
        return hold_bias_coefficients(self.pole, H, hold, integrator or self.integrator)

    def initial_state(self, inputs) -> np.ndarray:
        return np.concatenate([self.q_hat0, self.dq_hat0])

    def equilibrium_state(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return np.concatenate([q, np.zeros(len(q))])

    def rate(self, t, x_hat, inputs) -> np.ndarray:
        return state_rate(self.model, self.k, x_hat, inputs["q"], inputs["tau"])

    def outputs(self, t, x_hat, inputs) -> dict:
        n = len(x_hat) // 2
        return {"q_hat": np.asarray(x_hat[:n], dtype=float), "dq_hat": np.asarray(x_hat[n:], dtype=float)}
