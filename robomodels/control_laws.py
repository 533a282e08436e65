"""Observer-based control laws of Khelfi et al. (1996), section 4, and the reference q_d(t)."""
from __future__ import annotations

import numpy as np

from . import bn2dof
from .fmi import require


def check_gains(Kp: np.ndarray, Kv: np.ndarray) -> None:
    """Kp, Kv are diagonal positive definite (section 4.1); zero is allowed for experiments."""
    for name, gains in (("Kp", Kp), ("Kv", Kv)):
        for i, value in enumerate(gains):
            require(value >= 0 and np.isfinite(value), f"{name}[{i + 1}] = {value}: gains must be >= 0")


def pd_gravity(model: bn2dof.Coefficients, Kp, Kv, q, dq_hat, q_d) -> np.ndarray:
    """(68): Gamma = G(q) - Kp (q - q_d) - Kv q_hat'."""
    return bn2dof.gravity(model, q) - Kp * (q - q_d) - Kv * dq_hat


def trajectory_tracking(model: bn2dof.Coefficients, Kp, Kv, q, dq_hat, q_d, dq_d, ddq_d) -> np.ndarray:
    """(79) with the estimate q_hat' in place of q' wherever it appears:
    Gamma = Phi(q) q_d'' + C(q, q_hat') q_d' + Fv q_d' + G(q) - Kp (q - q_d) - Kv (q_hat' - q_d')."""
    return (bn2dof.inertia(model, q) @ ddq_d + bn2dof.coriolis(model, q, dq_hat) @ dq_d
            + model.Fv * dq_d + bn2dof.gravity(model, q) - Kp * (q - q_d) - Kv * (dq_hat - dq_d))


def reference(a, b, omega, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q_d(t) = a - b cos(omega t) and its analytic first and second derivatives.

    b = 0 gives the constant set-point a; Khelfi section 5 and Humaloja section 7
    use a = 0.8, b = 1, omega = (pi/4, pi/5).
    """
    c, s = np.cos(omega * t), np.sin(omega * t)
    return a - b * c, b * omega * s, b * omega**2 * c
