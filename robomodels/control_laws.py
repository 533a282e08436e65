"""Observer-based control laws of Khelfi et al. (1996), section 4, and the reference q_d(t)."""
from __future__ import annotations

import math

import numpy as np

from . import bn2dof
from .errors import require


def check_gains(Kp: np.ndarray, Kv: np.ndarray) -> None:
    """Kp, Kv are diagonal positive definite (section 4.1); zero is allowed for experiments."""
    for name, gains in (("Kp", Kp), ("Kv", Kv)):
        for i, value in enumerate(gains):
            require(value >= 0 and np.isfinite(value), f"{name}[{i + 1}] = {value}: gains must be >= 0")


def pd_gravity_of(model: bn2dof.Coefficients, Kp, Kv, q, dq_hat, q_d) -> list[float]:
    """(68) on floats: Gamma = G(q) - Kp (q - q_d) - Kv q_hat'."""
    g1, g2 = bn2dof.gravity_of(model, q[0], q[1])
    return [g1 - Kp[0] * (q[0] - q_d[0]) - Kv[0] * dq_hat[0],
            g2 - Kp[1] * (q[1] - q_d[1]) - Kv[1] * dq_hat[1]]


def trajectory_tracking_of(model: bn2dof.Coefficients, Kp, Kv, q, dq_hat, q_d, dq_d, ddq_d) -> list[float]:
    """(79) on floats, with the estimate q_hat' in place of q' wherever it appears:
    Gamma = Phi(q) q_d'' + C(q, q_hat') q_d' + Fv q_d' + G(q) - Kp (q - q_d) - Kv (q_hat' - q_d')."""
    m11, m12, m22 = bn2dof.inertia_of(model, q[1])
    c1, c2 = bn2dof.coriolis_product_of(model, q[1], dq_hat[0], dq_hat[1], dq_d[0], dq_d[1])
    g1, g2 = bn2dof.gravity_of(model, q[0], q[1])
    fv1, fv2 = model.Fv
    return [m11 * ddq_d[0] + m12 * ddq_d[1] + c1 + fv1 * dq_d[0] + g1
            - Kp[0] * (q[0] - q_d[0]) - Kv[0] * (dq_hat[0] - dq_d[0]),
            m12 * ddq_d[0] + m22 * ddq_d[1] + c2 + fv2 * dq_d[1] + g2
            - Kp[1] * (q[1] - q_d[1]) - Kv[1] * (dq_hat[1] - dq_d[1])]


def pd_gravity(model: bn2dof.Coefficients, Kp, Kv, q, dq_hat, q_d) -> np.ndarray:
    """(68) (arrays)."""
    return np.array(pd_gravity_of(model, Kp, Kv, q, dq_hat, q_d))


def trajectory_tracking(model: bn2dof.Coefficients, Kp, Kv, q, dq_hat, q_d, dq_d, ddq_d) -> np.ndarray:
    """(79) with q_hat' for q' (arrays)."""
    return np.array(trajectory_tracking_of(model, Kp, Kv, q, dq_hat, q_d, dq_d, ddq_d))


def reference_of(a, b, omega, t: float) -> tuple[list[float], list[float], list[float]]:
    """q_d(t) = a - b cos(omega t) and its analytic first and second derivatives, on floats.

    b = 0 gives the constant set-point a; Khelfi section 5 and Humaloja section 7
    use a = 0.8, b = 1, omega = (pi/4, pi/5).
    """
    q_d, dq_d, ddq_d = [], [], []
    for a_i, b_i, w_i in zip(a, b, omega):
        c, s = math.cos(w_i * t), math.sin(w_i * t)
        q_d.append(a_i - b_i * c)
        dq_d.append(b_i * w_i * s)
        ddq_d.append(b_i * w_i * w_i * c)
    return q_d, dq_d, ddq_d


def reference_derivative_of(a, b, omega, t: float, n: int) -> list[float]:
    """The n-th time derivative of q_d(t) = a - b cos(omega t) on floats (n = 0: q_d itself),
    -b omega^n cos(omega t + n pi/2) written out per n mod 4; n = 1, 2 give the bits of
    :func:`reference_of`."""
    out = []
    for a_i, b_i, w_i in zip(a, b, omega):
        c, s = math.cos(w_i * t), math.sin(w_i * t)
        if n == 0:
            out.append(a_i - b_i * c)
            continue
        scale = b_i * w_i if n == 1 else b_i * w_i * w_i if n == 2 else b_i * w_i ** n
        out.append((-scale * c, scale * s, scale * c, -scale * s)[n % 4])
    return out


def reference(a, b, omega, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q_d(t), q_d'(t), q_d''(t) (arrays)."""
    return tuple(np.array(v) for v in reference_of(a, b, omega, t))


# ------------------------------------------------------- what the study may ask
class StaticBlock:
    """A block without state (its outputs are functions of time and inputs)."""

    integrator = "rk4"
    h_int = float("inf")

    def initial_state(self, inputs) -> np.ndarray:
        return np.zeros(0)

    def equilibrium_state(self, q) -> np.ndarray:
        return np.zeros(0)

    def rate(self, t, x, inputs) -> np.ndarray:
        return np.zeros(0)


class _ControlLaw(StaticBlock):
    """A controller FMU as the study sees it: tau is its control law of the inputs q, dq_hat,
    q_ref (and dq_ref, ddq_ref), with its own robot model and gains."""

    def __init__(self, model: bn2dof.Coefficients, Kp, Kv):
        check_gains(Kp, Kv)
        self.model = model
        self.Kp, self.Kv = (np.asarray(v, dtype=float) for v in (Kp, Kv))

    @classmethod
    def from_parameters(cls, p):
        return cls(bn2dof.checked_coefficients(p), p["Kp"], p["Kv"])


class PDGravityStudy(_ControlLaw):
    def outputs(self, t, x, u) -> dict:
        return {"tau": pd_gravity(self.model, self.Kp, self.Kv, u["q"], u["dq_hat"], u["q_ref"])}


class TrajectoryTrackingStudy(_ControlLaw):
    def outputs(self, t, x, u) -> dict:
        return {"tau": trajectory_tracking(self.model, self.Kp, self.Kv, u["q"], u["dq_hat"], u["q_ref"],
                                           u["dq_ref"], u["ddq_ref"])}


class ReferenceStudy(StaticBlock):
    """The Reference FMU as the study sees it: q_d(t) and its derivatives; a set-point when b = 0."""

    def __init__(self, a, b, omega):
        self.a, self.b, self.omega = (np.asarray(v, dtype=float) for v in (a, b, omega))

    @classmethod
    def from_parameters(cls, p) -> "ReferenceStudy":
        return cls(p["a"], p["b"], p["omega"])

    def set_point(self) -> np.ndarray | None:
        """The constant q_d, or None if the reference moves."""
        return self.a.copy() if np.all(self.b == 0) else None

    def frozen_at(self, t: float) -> "ReferenceStudy":
        """The set-point reference at q_d(t): where the sampled closed loop of a moving reference
        is linearized (at rest at the trajectory's point t)."""
        return ReferenceStudy(np.array(reference_derivative_of(self.a, self.b, self.omega, t, 0)),
                              np.zeros_like(self.b), self.omega)

    def output_derivatives(self, t, x, u, order: int) -> dict:
        return {name: np.array(reference_derivative_of(self.a, self.b, self.omega, t, order + n))
                for n, name in enumerate(("q_ref", "dq_ref", "ddq_ref"))}

    def outputs(self, t, x, u) -> dict:
        q_d, dq_d, ddq_d = reference(self.a, self.b, self.omega, t)
        return {"q_ref": q_d, "dq_ref": dq_d, "ddq_ref": ddq_d}
