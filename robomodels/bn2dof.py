"""The 2-DoF robot of Khelfi et al. (1996), Appendix (Berghuis & Nijmeijer, 1993).

Robot dynamics (1):  Phi(q) q'' + C(q, q') q' + Fv q' + G(q) = Gamma.

The appendix gives numbers only:

    Phi(q) = [[8.77 + 1.02 cos q2, 0.76 + 0.51 cos q2],
              [0.76 + 0.51 cos q2, 0.62             ]]
    C(q, q') = [[-0.51 sin q2 q2', -0.51 sin q2 (q1' + q2')],
                [ 0.51 sin q2 q1',  0                     ]]
    G(q) = 10 [7.6 sin q1 + 0.63 sin(q1 + q2), 0.63 sin(q1 + q2)]

We keep that structure and name its coefficients (:class:`Coefficients`) so
that an observer or controller can carry a model that differs from the plant's:
Phi11 = phi11 + 2 phi_c cos q2, Phi12 = phi12 + phi_c cos q2, Phi22 = phi22,
C from the Christoffel symbols of Phi (which reproduces the appendix's C with
phi_c = 0.51), G = g [grav1 sin q1 + grav12 sin(q1+q2), grav12 sin(q1+q2)].
The appendix's factor 10 is the gravity constant ``g``. Viscous friction
Fv = diag(Fv1, Fv2) is not in the appendix; it is ours (default 1, 1).

The matrix functions (inertia, coriolis, gravity, ...) take numpy arrays and
serve the tests and the master's reference; the dynamics that the FMUs
integrate, :func:`acceleration_of`, is written on plain floats: for a 2x2
system the closed-form expressions are both the clearest and, run several
times per communication step in every FMU, many times faster than numpy on
2-element arrays. The tests check it against the matrix form of (1).
"""
from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np

from .errors import require

N_JOINTS = 2


@dataclass(frozen=True)
class Coefficients:
    """Inertia and gravity coefficients of the appendix robot (SI units)."""

    phi11: float = 8.77   # kg.m2, constant part of Phi11
    phi12: float = 0.76   # kg.m2, constant part of Phi12
    phi22: float = 0.62   # kg.m2, Phi22
    phi_c: float = 0.51   # kg.m2, cos(q2) coefficient (2 phi_c in Phi11)
    grav1: float = 7.6    # kg.m, sin(q1) coefficient of G1 / g
    grav12: float = 0.63  # kg.m, sin(q1+q2) coefficient / g
    g: float = 10.0       # m/s2, gravity constant (the appendix's factor 10)
    Fv: tuple[float, ...] = (1.0, 1.0)  # N.m.s/rad, diag(Fv)


# The names of the coefficients, as the parameters of every FMU that carries this robot model
# (the FMU authoring layer declares them, robofmu.authoring.khelfi_fmu).
COEFFICIENT_NAMES = ("phi11", "phi12", "phi22", "phi_c", "grav1", "grav12", "g", "Fv")


def checked_coefficients(values) -> Coefficients:
    """The robot model from a mapping of :data:`COEFFICIENT_NAMES` to values (``Fv`` a
    vector), after checking it (raises ModelError naming the parameter)."""
    for name in COEFFICIENT_NAMES[:-1]:
        require(np.isfinite(values[name]), f"{name} = {values[name]}: must be finite")
    require(np.all(np.asarray(values["Fv"]) >= 0), f"Fv = {list(values['Fv'])}: friction must be >= 0")
    model = Coefficients(*(float(values[name]) for name in COEFFICIENT_NAMES[:-1]),
                         tuple(map(float, values["Fv"])))
    require(inertia_positive_definite(model),
            "phi11, phi12, phi22, phi_c: the inertia matrix Phi(q) is not positive definite for every q")
    return model


def inertia_positive_definite(model: Coefficients) -> bool:
    """P1 (2) for every q, exactly: Phi depends on c = cos q2 only; det Phi(c) is a concave
    quadratic in c (leading coefficient -phi_c^2), so it is positive on [-1, 1] iff it is at
    c = +-1; with Phi22 > 0 that makes Phi positive definite."""
    def det(c):
        return (model.phi11 + 2 * model.phi_c * c) * model.phi22 - (model.phi12 + model.phi_c * c) ** 2

    return model.phi22 > 0 and det(1.0) > 0 and det(-1.0) > 0


def inertia_of(model: Coefficients, q2: float) -> tuple[float, float, float]:
    """(Phi11, Phi12, Phi22) of the appendix's Phi(q) (it depends on q2 only)."""
    c2 = math.cos(q2)
    return (model.phi11 + 2.0 * model.phi_c * c2, model.phi12 + model.phi_c * c2, model.phi22)


def coriolis_product_of(model: Coefficients, q2: float, x1: float, x2: float,
                        y1: float, y2: float) -> tuple[float, float]:
    """C(q, x) y with the appendix's C(q, x) = [[-h x2, -h (x1 + x2)], [h x1, 0]], h = phi_c sin q2."""
    h = model.phi_c * math.sin(q2)
    return (-h * (x2 * y1 + (x1 + x2) * y2), h * x1 * y1)


def gravity_of(model: Coefficients, q1: float, q2: float) -> tuple[float, float]:
    """G(q), appendix."""
    s12 = model.grav12 * math.sin(q1 + q2)
    return (model.g * (model.grav1 * math.sin(q1) + s12), model.g * s12)


def inertia(model: Coefficients, q: np.ndarray) -> np.ndarray:
    """Phi(q), appendix (matrix)."""
    m11, m12, m22 = inertia_of(model, q[1])
    return np.array([[m11, m12], [m12, m22]])


def coriolis(model: Coefficients, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """C(q, q'), appendix (Christoffel form, so that P2 and P3 hold) (matrix)."""
    h = model.phi_c * np.sin(q[1])
    return np.array([[-h * dq[1], -h * (dq[0] + dq[1])], [h * dq[0], 0.0]])


def gravity(model: Coefficients, q: np.ndarray) -> np.ndarray:
    """G(q), appendix (array)."""
    return np.array(gravity_of(model, q[0], q[1]))


def potential_energy(model: Coefficients, q: np.ndarray) -> float:
    """U(q) with dU/dq = G(q) (zero at q1 = pi/2, q2 = 0; only differences matter)."""
    return -model.g * (model.grav1 * np.cos(q[0]) + model.grav12 * np.cos(q[0] + q[1]))


def kinetic_energy(model: Coefficients, q: np.ndarray, dq: np.ndarray) -> float:
    return 0.5 * float(dq @ inertia(model, q) @ dq)


def inverse_inertia(model: Coefficients, q: np.ndarray) -> np.ndarray:
    """Phi(q)^-1 in closed form; its rows are the b_i(y) of (12)."""
    a, b, d = inertia_of(model, q[1])
    return np.array([[d, -b], [-b, a]]) / (a * d - b * b)


def acceleration_of(model: Coefficients, q1: float, q2: float, dq1: float, dq2: float,
                    tau1: float, tau2: float) -> tuple[float, float]:
    """q'' from (1) on floats: Phi(q)^-1 (Gamma - C(q, q') q' - Fv q' - G(q)), Phi^-1 in closed form."""
    phi11, phi12, phi22 = inertia_of(model, q2)
    c1, c2 = coriolis_product_of(model, q2, dq1, dq2, dq1, dq2)
    g1, g2 = gravity_of(model, q1, q2)
    fv1, fv2 = model.Fv
    r1 = tau1 - c1 - fv1 * dq1 - g1
    r2 = tau2 - c2 - fv2 * dq2 - g2
    det = phi11 * phi22 - phi12 * phi12
    return (phi22 * r1 - phi12 * r2) / det, (phi11 * r2 - phi12 * r1) / det


def acceleration(model: Coefficients, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """q'' from (1): alpha(x) + Phi^-1(q) Gamma (arrays)."""
    return np.array(acceleration_of(model, q[0], q[1], dq[0], dq[1], tau[0], tau[1]))


def drift_acceleration(model: Coefficients, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """alpha(x) of (11): Phi^-1 (-C(q,q')q' - Fv q' - G(q)), the acceleration at zero torque."""
    return acceleration(model, q, dq, (0.0, 0.0))


def bounds_of_inertia(model: Coefficients, samples: int = 721) -> tuple[float, float]:
    """(phi_1, phi_2) of P1 (2): extreme eigenvalues of Phi(q) over q2 (Phi depends on q2 only)."""
    eig = [np.linalg.eigvalsh(inertia(model, np.array([0.0, q2])))
           for q2 in np.linspace(-np.pi, np.pi, samples)]
    return float(min(e[0] for e in eig)), float(max(e[1] for e in eig))


# ------------------------------------------------------- what the study may ask
class BN2DoFStudy:
    """The BN2DoF plant FMU as the study sees it (robofmu.study.models): its dynamics as a block
    (state x = (q, q'), input tau, outputs q and dq), integrated with RK4 in steps <= h_int."""

    integrator = "rk4"

    def __init__(self, model: Coefficients, q0, dq0, h_int: float):
        self.model = model
        self.q0, self.dq0 = (np.asarray(v, dtype=float) for v in (q0, dq0))
        self.h_int = float(h_int)

    @classmethod
    def from_parameters(cls, p) -> "BN2DoFStudy":
        return cls(checked_coefficients(p), p["q0"], p["dq0"], p["h_int"])

    def initial_state(self, inputs) -> np.ndarray:
        return np.concatenate([self.q0, self.dq0])

    def equilibrium_state(self, q) -> np.ndarray:
        """At rest at q."""
        q = np.asarray(q, dtype=float)
        return np.concatenate([q, np.zeros(len(q))])

    def rate(self, t, x, inputs) -> np.ndarray:
        q, dq = x[:N_JOINTS], x[N_JOINTS:]
        return np.concatenate([dq, acceleration(self.model, q, dq, inputs["tau"])])

    def outputs(self, t, x, inputs) -> dict:
        return {"q": np.asarray(x[:N_JOINTS], dtype=float), "dq": np.asarray(x[N_JOINTS:], dtype=float)}

    def output_derivatives(self, t, x, inputs, order: int) -> dict:
        """Order 1, as the FMU gives them: q' = dq, dq' = the acceleration at the current torque."""
        rates = self.rate(t, x, inputs)
        return {"q": rates[:N_JOINTS], "dq": rates[N_JOINTS:]}
