"""The VDC models (robomodels.vdc) as the study sees them (robofmu.study.models): the plant,
the decentralized observers and the controller as blocks (for the sampled closed loop and the
monolithic reference), and the observers' hold-bias theory.

**Hold bias of the joint observer (25).** With e = q_hat - q and zeta = z - q', the measured q
seen over a step as q + delta(s) (the hold's error, :func:`robomodels.holds.measurement_error`),
and the friction linearized with slope phi = f_c'(q') (the joint dynamics (15) cancel the model
terms exactly, tau and tau_a as the plant has them; the shipped scenarios' stand-in for tau_a
adds a forcing that does not depend on the hold, :func:`robomodels.vdc_theory.joint_observer_forced_error`):

    e'    = zeta - L e + L delta
    zeta' = ((phi L - ell) e - phi zeta + (ell - phi L) delta) / I_m

and the velocity estimate at a communication point (where the master sets the exact q) is
q' + zeta - L e. So F = [[-L, 1], [(phi L - ell)/I_m, -phi/I_m]], K = (L, (ell - phi L)/I_m),
C = (-L, 1); the poles are the roots of s^2 + (ell + (1 + phi)/I_m) s + ell/I_m (the paper's (26)):
for ell = 200, I_m = 0.1 about -10 and -210. Like the reduced-order observer the output feeds
the held q through with the high gain L = ell + 1/I_m, so a zero-order hold leaves a first-order
bias (about L H/2 q'), every first-order hold a second-order one
(:func:`robomodels.holds.quasi_steady_bias`, which does the algebra). phi is taken at rest,
phi = Fc/dq_c (the largest slope of tanh friction); tau_a's own hold is left out (it enters
through 1/I_m, not through the high gain).

**Hold bias of the link observer (17).** With the velocity error eps = Z - Gamma (P_hat - P) - V,
Gamma = M_B^-1 L_B and the Coriolis terms linearized at rest (zero), the held P = P + delta (P
computed from the held q, robomodels.vdc_sensing) gives
eps' = -Gamma eps - Gamma^2 delta: per link the reduced-order observer's structure with the
matrix pole -Gamma (:func:`link_bias_coefficients`; Gamma's eigenvalues go up to ~520 1/s for the
paper's numbers). F*'s hold is left out (it enters through M_B^-1, not the gain).

**Theorem 6.3's region (41) at the start** (:meth:`VDCControllerStudy.region_41`, the
controller's ``start_warnings``): x(0) of (41) from the loop's signals at the start time, the radius from
the plant's robot model, the observers' and the controller's gains and the reference's speed
bound |q_d'| <= |b| omega (M'_d of Assumption 6.1), :mod:`robomodels.vdc_theory`.
"""
from __future__ import annotations

from itertools import accumulate

import numpy as np

from . import control_laws, vdc, vdc_sensing, vdc_theory
from .holds import euler_view, quasi_steady_bias, check_signal


def chain_from(p) -> vdc.Chain:
    """The robot model from an FMU's parameter values (raises ValueError naming a parameter)."""
    return vdc.make_chain(p["l"], p["m"], p["I"], p["I_m"], p["Fc"], p["dq_c"], p["g"])


def _P_at_rest(q) -> np.ndarray:
    """^{B_i}P of a chain that started at rest at q: (0, 0, theta_i) per link."""
    P = np.zeros((len(q), 3))
    P[:, 2] = np.cumsum(q)
    return P


class VDCRobotStudy:
    """The VDC plant as a block: state (q, qdot, ^{B_i}P), input tau, the FMU's outputs."""

    integrator = "rk4"

    def __init__(self, chain: vdc.Chain, q0, dq0, h_int: float = 1e-3):
        self.chain = chain
        self.q0, self.dq0 = (np.asarray(v, dtype=float) for v in (q0, dq0))
        self.h_int = float(h_int)

    @classmethod
    def from_parameters(cls, p) -> "VDCRobotStudy":
        return cls(chain_from(p), p["q0"], p["dq0"], p["h_int"])

    def initial_state(self, inputs) -> np.ndarray:
        return np.concatenate([self.q0, self.dq0, _P_at_rest(self.q0).ravel()])

    def equilibrium_state(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return np.concatenate([q, np.zeros(len(q)), _P_at_rest(q).ravel()])

    def rate(self, t, x, inputs) -> np.ndarray:
        n = self.chain.n
        x = np.asarray(x, dtype=float).tolist()
        dq = x[n:2 * n]
        ddq, Vx, Vy, _ = self.chain.plant_rates(x[:n], dq, np.asarray(inputs["tau"], dtype=float).tolist())
        # d/dt ^{B_i}P = ^{B_i}V = (V_x, V_y, omega_i = qdot_1 + ... + qdot_i), per link
        return np.array(dq + ddq + [c for v in zip(Vx, Vy, accumulate(dq)) for c in v])

    def outputs(self, t, x, inputs) -> dict:
        n = self.chain.n
        x = np.asarray(x, dtype=float)
        signals = self.chain.plant_signals(x[:n], x[n:2 * n], inputs["tau"])
        P, V, F = x[2 * n:].reshape(n, 3), signals["V"], signals["F_star"]
        return {"q": x[:n], "dq": x[n:2 * n], "tau_a": signals["tau_a"],
                "Fstar_x": F[:, 0], "Fstar_y": F[:, 1], "Fstar_m": F[:, 2],
                "P_x": P[:, 0], "P_y": P[:, 1], "P_phi": P[:, 2],
                "V_x": V[:, 0], "V_y": V[:, 1], "V_omega": V[:, 2]}


class VDCObserverStudy:
    """The decentralized observers (17), (25) as a block (state (q_hat, z, ^{B_i}P_hat, ^{B_i}Z),
    the FMU's inputs and outputs; G_B from the measured q) and their theory (module docstring)."""

    kind = "vdc"

    def __init__(self, chain: vdc.Chain, ell, L_B, integrator: str, h_int: float = 1e-3, q_hat0=None,
                 dq_hat0=None):
        self.chain = chain
        self.ell, self.L_B = (np.asarray(v, dtype=float) for v in (ell, L_B))
        self.integrator, self.h_int = integrator, float(h_int)
        n = chain.n
        self.q_hat0 = np.zeros(n) if q_hat0 is None else np.asarray(q_hat0, dtype=float)
        self.dq_hat0 = np.zeros(n) if dq_hat0 is None else np.asarray(dq_hat0, dtype=float)
        self.L = chain.joint_observer_gain(self.ell)
        self.gains = (self.L.tolist(), self.ell.tolist(), self.L_B.tolist())
        self.pole = float(-min(abs(np.linalg.eigvals(self.error_matrix()))))   # the slower joint pole
        self.label = f"vdc ell={self.ell[0]:g} L_B={self.L_B[0]:g}"
        self._start(np.zeros(n))

    @classmethod
    def from_parameters(cls, p) -> "VDCObserverStudy":
        return cls(chain_from(p), p["ell"], p["L_B"], str(p["integrator"]), p.get("h_int", 1e-3),
                   p.get("q_hat0"), p.get("dq_hat0"))

    # theory
    def error_matrix(self, joint: int = 0) -> np.ndarray:
        """F of the joint observer's linear error (e, zeta) (module docstring), friction at rest."""
        L, ell, Im = self.L[joint], self.ell[joint], float(self.chain.I_m[joint])
        phi = float(self.chain.m_c[joint])
        return np.array([[-L, 1.0], [(phi * L - ell) / Im, -phi / Im]])

    def design_poles(self) -> np.ndarray:
        """The joint observers' poles and the link observers' (the eigenvalues of -M_B^-1 L_B)."""
        joints = np.concatenate([np.linalg.eigvals(self.error_matrix(i)) for i in range(self.chain.n)])
        links = np.concatenate([np.linalg.eigvals(-self.link_gain(i)) for i in range(self.chain.n)])
        return np.concatenate([joints, links])

    def link_gain(self, link: int) -> np.ndarray:
        """Gamma_i = M_B,i^-1 L_B,i of (17a)."""
        return self.L_B[link] * np.linalg.inv(self.chain.M[link])

    def bias_coefficients(self, H: float, hold: str, integrator: str | None = None) -> tuple[float, float]:
        """(beta_v, beta_a) of joint 1's velocity estimate under the measurement signal ``hold``
        (:data:`robomodels.holds.SIGNALS`), exact integration or forward Euler."""
        integrator = integrator or self.integrator
        check_signal(hold, integrator)
        L, ell, Im, phi = self.L[0], self.ell[0], float(self.chain.I_m[0]), float(self.chain.m_c[0])
        K = [L, (ell - phi * L) / Im]
        return quasi_steady_bias(self.error_matrix(), K, [-L, 1.0], H,
                                 euler_view(hold) if integrator == "euler" else hold, integrator, image=[1.0, 0.0])

    def link_bias_coefficients(self, link: int, H: float, hold: str, integrator: str | None = None):
        """(B_v, B_a), 3x3: the bias of link ``link``'s V_hat (17a), B_v V + B_a V', under the
        measurement signal ``hold`` of P (module docstring)."""
        integrator = integrator or self.integrator
        check_signal(hold, integrator)
        Gamma = self.link_gain(link)
        K = -Gamma @ Gamma
        signal = euler_view(hold) if integrator == "euler" else hold
        B = np.zeros((2, 3, 3))
        for i in range(3):
            for j in range(3):
                B[:, i, j] = quasi_steady_bias(-Gamma, K[:, j], np.eye(3)[i], H, signal, integrator,
                                               image=-Gamma[:, j])
        return B[0], B[1]

    # the block. ^{B_i}P comes from the measured q as in the FMU (robomodels.vdc_sensing), but a
    # block has no memory of the path: P is the chord from the q the block started at (or is
    # linearized about), exact to first order about that point (what the sampled loop's
    # linearization at rest uses), not along large motions, which the FMU accumulates chord by chord.
    def _start(self, q) -> vdc_sensing.LinkPositions:
        self._positions = vdc_sensing.LinkPositions(self.chain.l.tolist(), np.asarray(q, dtype=float).tolist())
        return self._positions

    def initial_state(self, inputs) -> np.ndarray:
        q = np.asarray(inputs["q"], dtype=float)
        P = np.array(self._start(q).P).T
        z0 = self.dq_hat0 + self.L * (self.q_hat0 - q)
        return np.concatenate([self.q_hat0, z0, P.ravel(), self.chain.outward(q, self.dq_hat0).ravel()])

    def equilibrium_state(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        self._start(q)
        return np.concatenate([q, np.zeros(len(q)), _P_at_rest(q).ravel(), np.zeros(3 * len(q))])

    def _measurements(self, inputs):
        as_list = lambda name: np.asarray(inputs[name], dtype=float).tolist()   # noqa: E731
        q = as_list("q")
        P = np.array(self._positions.at(q)).T
        F = np.stack([inputs["Fstar_x"], inputs["Fstar_y"], inputs["Fstar_m"]], axis=1)
        return q, as_list("tau"), as_list("tau_a"), F.ravel().tolist(), P

    def rate(self, t, x, inputs) -> np.ndarray:
        q, tau, tau_a, F_star, P = self._measurements(inputs)
        return self.chain.observer_rates(x, q, tau, tau_a, F_star, P, self.ell, self.L_B)   # G_B from q

    def outputs(self, t, x, inputs) -> dict:
        q, _, _, _, P = self._measurements(inputs)
        q_hat, dq_hat, V_hat = self.chain.observer_outputs(x, q, P, self.ell, self.L_B)
        return {"q_hat": q_hat, "dq_hat": dq_hat, "V_hat_x": V_hat[:, 0], "V_hat_y": V_hat[:, 1],
                "V_hat_omega": V_hat[:, 2]}


class VDCControllerStudy(control_laws.StaticBlock):
    """The VDC controller as a block: (29)-(33), (37)-(38) of its inputs (robomodels.vdc.control)."""

    def __init__(self, chain: vdc.Chain, lam, K_B, k):
        self.chain = chain
        self.lam, self.K_B, self.k = (np.asarray(v, dtype=float) for v in (lam, K_B, k))

    @classmethod
    def from_parameters(cls, p) -> "VDCControllerStudy":
        return cls(chain_from(p), p["lam"], p["K_B"], p["k"])

    def region_41(self, start: dict, models: dict) -> tuple[float, float] | None:
        """(||x(0)||, the radius of (41)) of this controller's loop, or None when it is not a VDC
        loop this can evaluate.

        ``models``: the study objects by role (plant, observer, reference); ``start``: each
        role's outputs at the start time by base name (vectors as arrays: the co-simulation's
        first point, or the models' own resolution of it, :mod:`robofmu.study.models`). x(0) as
        :func:`robomodels.vdc_theory.error_vector`; the radius
        :func:`~robomodels.vdc_theory.attraction_radius` with the plant's robot model, the
        observer's L_B, ell, this controller's K_B, lambda and M'_d,i = |b_i| omega_i, the bound
        of the reference q_d = a - b cos(omega t) (:class:`robomodels.control_laws.ReferenceStudy`).
        """
        plant, observer, reference = (models.get(r) for r in ("plant", "observer", "reference"))
        if not (isinstance(plant, VDCRobotStudy) and isinstance(observer, VDCObserverStudy)
                and isinstance(reference, control_laws.ReferenceStudy)
                and all(r in start for r in ("plant", "observer", "controller"))):
            return None

        def link(role, prefix):          # (1, n, 3): one point in time
            return np.stack([start[role][f"{prefix}_{c}"] for c in ("x", "y", "omega")], axis=-1)[None]

        def joint(role, name):           # (1, n)
            return np.asarray(start[role][name], dtype=float)[None]

        x = vdc_theory.error_vector(observer.ell, link("controller", "V_r"), link("plant", "V"),
                                    link("observer", "V_hat"), joint("controller", "dq_r"), joint("plant", "dq"),
                                    joint("observer", "dq_hat"), joint("observer", "q_hat"), joint("plant", "q"))
        radius = vdc_theory.attraction_radius(plant.chain, observer.L_B, self.K_B, observer.ell, self.lam,
                                              np.abs(reference.b) * np.abs(reference.omega))
        return float(np.linalg.norm(x[0])), radius

    def start_warnings(self, start: dict, models: dict) -> list[str]:
        """Theorem 6.3 guarantees convergence only from inside the region (41): a run starting
        outside it is told so, with the numbers (:meth:`region_41`)."""
        region = self.region_41(start, models)
        message = region and vdc_theory.region_warning(region[1], region[0])
        return [message] if message else []

    def outputs(self, t, x, u) -> dict:
        V_hat = np.stack([u["V_hat_x"], u["V_hat_y"], u["V_hat_omega"]], axis=1)
        out = vdc.control(self.chain, self.lam, self.K_B, self.k, u["q"], u["q_hat"], u["dq_hat"], V_hat,
                          u["q_ref"], u["dq_ref"], u["ddq_ref"])
        return {"tau": out.tau, "dq_r": out.dq_r, "V_r_x": out.V_r[:, 0], "V_r_y": out.V_r[:, 1],
                "V_r_omega": out.V_r[:, 2], "tau_a_r": out.tau_a_r, "tau_a_cmd": out.tau_a_cmd,
                "Fstar_ff_x": out.F_ff[:, 0], "Fstar_ff_y": out.F_ff[:, 1], "Fstar_ff_m": out.F_ff[:, 2]}
