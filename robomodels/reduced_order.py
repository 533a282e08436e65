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

from dataclasses import dataclass

import numpy as np

from . import bn2dof
from .errors import require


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


def z_rate_of(d: Design, model: bn2dof.Coefficients, z, q, tau) -> list[float]:
    """z' of (14) on floats, with g and j of (18), (19) from the observer's own robot model.

    g_i + j_i u = R_i2 (alpha_i(x_hat) + b_i(y) u) (section 3.3), and as q_hat = y
    (15) that is R_i2 times the model's acceleration at (y, dq_hat) under u.
    The observer's model is the 2-DoF appendix robot.
    """
    (n1, l1, r1, _), (n2, l2, r2, _) = d.per_joint
    q1, q2 = q
    dq_hat1, dq_hat2 = velocity_estimate_of(d, z, q)                      # (15)
    a1, a2 = bn2dof.acceleration_of(model, q1, q2, dq_hat1, dq_hat2, tau[0], tau[1])
    return [n1 * z[0] + l1 * q1 + r1 * a1, n2 * z[1] + l2 * q2 + r2 * a2]


def z_rate(d: Design, model: bn2dof.Coefficients, z: np.ndarray, q: np.ndarray,
           tau: np.ndarray) -> np.ndarray:
    """z' of (14) (arrays)."""
    return np.array(z_rate_of(d, model, list(z), list(q), list(tau)))
