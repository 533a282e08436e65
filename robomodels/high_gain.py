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


def state_rate_of(model: bn2dof.Coefficients, k1: float, k2: float, x_hat, q, tau) -> list[float]:
    """x_hat' on floats for the stacked estimate x_hat = (q_hat, dq_hat), gain [k1, k2] per joint."""
    q_hat1, q_hat2, dq_hat1, dq_hat2 = x_hat
    e1, e2 = q_hat1 - q[0], q_hat2 - q[1]  # H x_hat - y
    a1, a2 = bn2dof.acceleration_of(model, q_hat1, q_hat2, dq_hat1, dq_hat2, tau[0], tau[1])  # f + h u
    return [dq_hat1 - k1 * e1, dq_hat2 - k1 * e2, a1 - k2 * e1, a2 - k2 * e2]


def state_rate(model: bn2dof.Coefficients, k: np.ndarray, x_hat: np.ndarray, q: np.ndarray,
               tau: np.ndarray) -> np.ndarray:
    """x_hat' (arrays), correction gain k = [k1, k2]."""
    return np.array(state_rate_of(model, float(k[0]), float(k[1]), list(x_hat), list(q), list(tau)))
