"""The conditions and bounds of Theorem 6.3 of Humaloja et al., as numbers and along a run.

The FMUs check the gain conditions of Lemmas 5.1/5.2 (:mod:`robomodels.vdc`); this module
evaluates what the proof of Theorem 6.3 needs besides them, from the gains, the robot model
and the initial state, and the Lyapunov inequalities along recorded signals (numpy, for the
study and the tests; nothing here runs inside an FMU):

* :func:`inertia_bounds` -- alpha_m, alpha_M of (41); :func:`transform_bound` -- M_U of (41);
* :func:`attraction_radius` -- the right side of (41) (derived, see there: the OCR misplaces
  the square root); :func:`region_warning` -- what a run starting outside it is told;
* :func:`velocity_bounds` -- sup ||^{B_i}V|| that the proof guarantees from ||x(0)||: the
  velocity bound M_v,i derived from the gains and the initial state instead of fitted to a run;
* :func:`rate_constants` -- M_i,1, M_i,2, m_i of Lemmas 5.1/5.2 and alpha_p of the proof;
* :func:`error_vector` -- x of (41); :func:`virtual_power_flows` -- p_B,i, p_T,i of (6) for
  required-minus-actual quantities; :func:`subsystem_functions` -- v_B,i (35), v_a,i (39) and
  the right sides of (36), (40).

Vectors of a run are arrays over time: link quantities (T, n, 3) in the planar components
(x, y, omega) of :mod:`robomodels.vdc`, joint quantities (T, n).
"""
from __future__ import annotations

import math

import numpy as np

from . import vdc


def inertia_bounds(chain: vdc.Chain, ell) -> tuple[float, float]:
    """(alpha_m, alpha_M) of (41): min/max over i of {eig M_B,i, I_m,i} / {eig M_B,i, I_m,i + 1/ell_i}."""
    ell = np.asarray(ell, dtype=float)
    eig = np.linalg.eigvalsh(chain.M)
    alpha_m = float(min(eig.min(), chain.I_m.min()))
    alpha_M = float(max(eig.max(), (chain.I_m + 1.0 / ell).max()))
    return alpha_m, alpha_M


def transform_bound(chain: vdc.Chain) -> float:
    """M_U of (41): max{1, ||^{B_{i-1}}U_{B_i}||} (spectral norms; they do not depend on q_i,
    since ^{B_{i-1}}U_{B_i} = [[I, 0], [(0, l_{i-1}), 1]] times a rotation)."""
    norms = [np.linalg.norm(vdc.chain_transform(l_prev, 0.0), 2) for l_prev in [0.0] + chain.l[:-1].tolist()]
    return float(max([1.0] + norms))


def _gain_sums(chain, ell, lam, dq_d_max):
    """Per link i: sum_{k<=i} M_U^k M'_d,k and sum_{k<=i} M_U^k 16 lambda_k / (4 lambda_k - 1/alpha_M)."""
    lam, dq_d_max = (np.asarray(v, dtype=float) for v in (lam, dq_d_max))
    _, alpha_M = inertia_bounds(chain, ell)
    powers = transform_bound(chain) ** np.arange(1, chain.n + 1)
    return (np.cumsum(powers * dq_d_max),
            np.cumsum(powers * 16.0 * lam / (4.0 * lam - 1.0 / alpha_M)))


def attraction_radius(chain: vdc.Chain, L_B, K_B, ell, lam, dq_d_max) -> float:
    """The right side of (41): the ||x(0)|| below which Theorem 6.3 guarantees convergence.

    Derived from the last lines of the proof (the OCR of (41) puts sqrt(alpha_m / alpha_M) on
    the velocity limit only, which for the paper's own numbers makes the region empty): the
    proof needs sup ||^{B_i}V|| (:func:`velocity_bounds`) below the limit
    (sqrt(1 + 2 L_B - K_B) - 1) / M_c of (44), i.e.

        ||x(0)|| < sqrt(alpha_m / alpha_M) (limit_i - sum_k M_U^k M'_d,k)
                   / (1 + sum_k M_U^k 16 lambda_k / (4 lambda_k - 1/alpha_M)),  min over i.

    ``dq_d_max`` are the bounds M'_d,i >= |qdot_d,i| of Assumption 6.1. Section 7's numbers
    give 0.093 (alpha_m = 0.1, alpha_M = 2.618, M_U = 1.618).
    """
    alpha_m, alpha_M = inertia_bounds(chain, ell)
    limit = vdc.velocity_limit(L_B, K_B, chain.M_c)
    feedforward, growth = _gain_sums(chain, ell, lam, dq_d_max)
    return float(np.min(math.sqrt(alpha_m / alpha_M) * (limit - feedforward) / (1.0 + growth)))


def velocity_bounds(chain: vdc.Chain, ell, lam, dq_d_max, x0_norm: float) -> np.ndarray:
    """sup_t ||^{B_i}V|| per link as the proof of Theorem 6.3 bounds it from ||x(0)||:

        sum_k M_U^k M'_d,k + sqrt(alpha_M / alpha_m) ||x(0)|| (1 + sum_k M_U^k 16 lambda_k / (4 lambda_k - 1/alpha_M)).

    The velocity bound M_v,i of (23), (44) derived from the gains and the initial state (valid
    when x(0) is in the region (41); outside it the proof gives no bound at all).
    """
    alpha_m, alpha_M = inertia_bounds(chain, ell)
    feedforward, growth = _gain_sums(chain, ell, lam, dq_d_max)
    return feedforward + math.sqrt(alpha_M / alpha_m) * float(x0_norm) * (1.0 + growth)


def rate_constants(chain: vdc.Chain, L_B, K_B, ell, k, V_bound) -> dict:
    """The constants of Lemmas 5.1/5.2 for velocity bounds M_v,i = ``V_bound`` (Assumption 6.2):

    * M_i,1 = (K_B,i - 1)/2 and M_i,2 = L_B,i - M_c M_v (1 + M_c M_v / 2) - K_B,i / 2 (scalars
      times I; the last line of Appendix A);
    * m_i = I_m,i L_i - (m_c,i^2 + k_i)/2 (Appendix B), and k_i/2, the weight of
      (qdot_r - qdot)^2 in (40) (the sum after (42) writes k_i, the lemma proves k_i/2);
    * alpha_p = min of all of these and 1/2: v' <= -alpha_p ||x||^2 in the proof of Theorem 6.3.
    """
    L_B, K_B, ell, k, V_bound = (np.asarray(v, dtype=float) for v in (L_B, K_B, ell, k, V_bound))
    x = chain.M_c * V_bound
    M1 = (K_B - 1.0) / 2.0
    M2 = L_B - x * (1.0 + 0.5 * x) - 0.5 * K_B
    m = chain.I_m * chain.joint_observer_gain(ell) - (chain.m_c ** 2 + k) / 2.0
    alpha_p = float(min(M1.min(), M2.min(), m.min(), (k / 2.0).min(), 0.5))
    return {"M1": M1, "M2": M2, "m": m, "k_half": k / 2.0, "alpha_p": alpha_p}


def error_vector(ell, V_r, V, V_hat, dq_r, dq, dq_hat, q_hat, q) -> np.ndarray:
    """x of (41) along a run, shape (T, 9 n): per link/joint V_r - V, V_hat - V (3 each),
    qdot_r - qdot, qdot_hat - qdot and s = (qdot_hat - qdot) + ell (q_hat - q)."""
    ell = np.asarray(ell, dtype=float)
    e_dq = np.asarray(dq_hat) - dq
    s = e_dq + ell * (np.asarray(q_hat) - q)
    T = len(s)
    return np.concatenate([(np.asarray(V_r) - V).reshape(T, -1), (np.asarray(V_hat) - V).reshape(T, -1),
                           np.asarray(dq_r) - dq, e_dq, s], axis=1)


def region_warning(radius: float, x0_norm: float) -> str | None:
    """The warning when a run starts outside the region (41), with the numbers; None inside.
    It reads after the scenario's name: "<scenario> starts outside ..."."""
    if x0_norm < radius:
        return None
    ratio = x0_norm / radius
    times = f"{ratio:.3g}" if ratio < 1000 else f"{ratio:.0f}"
    return (f"starts outside Theorem 6.3's guaranteed region (41): ||x(0)|| = {x0_norm:.3g} "
            f"{'>' if x0_norm > radius else '='} {radius:.3g} ({times}x); "
            f"convergence is not guaranteed by the theorem")


def virtual_power_flows(chain: vdc.Chain, q, dV, dF) -> tuple[np.ndarray, np.ndarray]:
    """(p_B, p_T), each (T, n): the VPFs (6) at {B_i} and {T_i} of required-minus-actual link
    velocities ``dV`` = ^{B_i}V_r - ^{B_i}V and forces ``dF`` = ^{B_i}F_r - ^{B_i}F.

    ^{T_i}V = ^{B_i}U_{T_i}^T ^{B_i}V (9), (31); ^{T_i}F = ^{T_i}U_{B_{i+1}} ^{B_{i+1}}F (the
    force across joint i+1, as (13), (38c)); ^{T_n}F = ^{T_n}F_r = 0, so p_T,n = 0.
    ^{B_0}V = ^{B_0}V_r = 0, so p_B,0 = 0 and is not returned.
    """
    q, dV, dF = (np.asarray(v, dtype=float) for v in (q, dV, dF))
    T, n = q.shape
    p_B = np.einsum("tia,tia->ti", dV, dF)
    p_T = np.zeros((T, n))
    for i in range(n - 1):
        U_link = vdc.link_transform(float(chain.l[i]))
        dV_T = dV[:, i] @ U_link                                   # U^T v, row-wise
        c, s = np.cos(q[:, i + 1]), np.sin(q[:, i + 1])
        f = dF[:, i + 1]
        dF_T = np.stack([c * f[:, 0] - s * f[:, 1], s * f[:, 0] + c * f[:, 1], f[:, 2]], axis=1)
        p_T[:, i] = np.einsum("ta,ta->t", dV_T, dF_T)
    return p_B, p_T


def subsystem_functions(chain: vdc.Chain, ell, V_r, V, V_hat, dq_r, dq, dq_hat, q_hat, q) -> tuple:
    """(v_B, v_a), each (T, n): v_B,i of (35) = (34) + (19) and v_a,i of (39)
    (s_i = (qdot_hat - qdot) + ell (q_hat - q), as before (27)); their sum over i is v of (42)."""
    ell = np.asarray(ell, dtype=float)
    e_r, e_o = np.asarray(V_r) - V, np.asarray(V_hat) - V
    v_B = 0.5 * (np.einsum("tia,iab,tib->ti", e_r, chain.M, e_r) + np.einsum("tia,iab,tib->ti", e_o, chain.M, e_o))
    e_q, e_dq = np.asarray(q_hat) - q, np.asarray(dq_hat) - dq
    s = e_dq + ell * e_q
    v_a = 0.5 * chain.I_m * ((np.asarray(dq_r) - dq) ** 2 + e_dq ** 2 + s ** 2) + 0.5 * ell * e_q ** 2
    return v_B, v_a


def subsystem_bounds(constants: dict, ell, V_r, V, V_hat, dq_r, dq, dq_hat, q_hat, q, p_B, p_T) -> tuple:
    """The right sides of (36) and (40), each (T, n), with ``constants`` from :func:`rate_constants`:

    (36) -M_i,1 ||V_r - V||^2 - M_i,2 ||V_hat - V||^2 + p_B,i - p_T,i
    (40) -k_i/2 (qdot_r - qdot)^2 - m_i (qdot_hat - qdot)^2 - s_i^2/2 + p_A,i-1 - p_B,i
         with p_A,0 = p_B,0 = 0 and p_A,i = p_T,i.
    """
    ell = np.asarray(ell, dtype=float)
    e_r = np.sum((np.asarray(V_r) - V) ** 2, axis=-1)
    e_o = np.sum((np.asarray(V_hat) - V) ** 2, axis=-1)
    link = -constants["M1"] * e_r - constants["M2"] * e_o + p_B - p_T
    e_dq = np.asarray(dq_hat) - dq
    s = e_dq + ell * (np.asarray(q_hat) - q)
    p_A = np.concatenate([np.zeros((len(p_T), 1)), p_T[:, :-1]], axis=1)
    joint = (-constants["k_half"] * (np.asarray(dq_r) - dq) ** 2 - constants["m"] * e_dq ** 2 - 0.5 * s ** 2
             + p_A - p_B)
    return link, joint


# ------------------------------------------- the observers' error dynamics with stand-ins


def _integrate_recorded(t, y0, rate):
    """RK4 on the recorded time grid t for y' = rate(k, w, y), the recorded signals taken
    linear between points k and k+1 (w in [0, 1] the position in the interval)."""
    y = np.array(y0, dtype=float)
    out = [y]
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        k1 = rate(k, 0.0, y)
        k2 = rate(k, 0.5, y + 0.5 * h * k1)
        k3 = rate(k, 0.5, y + 0.5 * h * k2)
        k4 = rate(k, 1.0, y + h * k3)
        y = y + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
        out.append(y)
    return np.array(out)


def link_observer_forced_error(chain: vdc.Chain, L_B, t, eps, omega_hat) -> np.ndarray:
    """The part of eta = V_hat - V_r that the control error eps = V_r - V drives, (T, n, 3).

    With the stand-in F_ff = M_B d/dt V_r + C_B(omega_hat) V_r + G_B for F* in (17b) and the
    link model (11), the link observer's error delta = V_hat - V obeys
        M_B delta' = -(L_B + C_B(omega_hat)) delta + M_B eps' + C_B(omega_hat) eps,
    i.e. for eta = delta - eps:  M_B eta' = -(L_B + C_B(omega_hat)) eta - L_B eps.
    It is (18) with the forcing of the control error: what is left after subtracting this
    forced part from the measured eta is the homogeneous response to the initial error, for
    which v = eta^T M_B eta / 2 has v' = -L_B ||eta||^2 exactly (C_B is skew, (5a)): it decays
    at least at the rate L_B / max eig M_B (:func:`link_observer_rate`), which is (24) with
    M_c M_v = 0. This integrates M_B eta_f' = ... from eta_f(0) = 0 along the recorded eps and
    omega_hat (C_B(omega_hat) of (47) with omega_hat linear between recorded points).
    """
    L_B = np.asarray(L_B, dtype=float)
    eps, omega_hat = np.asarray(eps, dtype=float), np.asarray(omega_hat, dtype=float)

    def rate(k, w, eta):
        e = (1.0 - w) * eps[k] + w * eps[k + 1] if w else eps[k]
        omega = (1.0 - w) * omega_hat[k] + w * omega_hat[k + 1] if w else omega_hat[k]
        return chain.minv_times(-L_B[:, None] * (eta + e) - chain.coriolis_times(omega, eta))

    return _integrate_recorded(t, np.zeros(eps.shape[1:]), rate)


def link_observer_rate(chain: vdc.Chain, L_B) -> np.ndarray:
    """The decay rate of the link observer's homogeneous error, L_B,i / max eig M_B,i (1/s):
    the slowest eigenvalue of M_B^-1 L_B (76.4 1/s for section 7)."""
    return np.asarray(L_B, dtype=float) / np.linalg.eigvalsh(chain.M).max(axis=1)


def joint_observer_forced_error(chain: vdc.Chain, ell, t, tau_a_error, dq) -> np.ndarray:
    """The part of e = q_hat - q that the stand-in's error drives, (T, n).

    With a stand-in tau_a,s for tau_a in (25b) (the shipped scenarios: tau - I_m qddot_r -
    f_c(qdot_r), the controller's tau_a_cmd), subtracting (15) gives (26) with a forcing:
        I_m e'' + (I_m L + f_c'(qdot)) e' + ell e = tau_a - tau_a,s
    (friction linearized at the true qdot, L = ell + 1/I_m). This integrates it from rest along
    the recorded ``tau_a_error`` = tau_a - tau_a,s and qdot; the rest of the measured e is the
    response to the initial error, decaying at the slower root of (26) (:func:`joint_observer_rate`).
    """
    ell = np.asarray(ell, dtype=float)
    L, Im = chain.joint_observer_gain(ell), chain.I_m
    slope = chain.m_c / np.cosh(np.asarray(dq, dtype=float) / chain.dq_c) ** 2   # f_c'(qdot)
    forcing = np.asarray(tau_a_error, dtype=float)

    def rate(k, w, y):
        d = (1.0 - w) * forcing[k] + w * forcing[k + 1] if w else forcing[k]
        phi = (1.0 - w) * slope[k] + w * slope[k + 1] if w else slope[k]
        e, de = y
        return np.array([de, (d - (Im * L + phi) * de - ell * e) / Im])

    return _integrate_recorded(t, np.zeros((2, len(ell))), rate)[:, 0]


def joint_observer_rate(chain: vdc.Chain, ell) -> np.ndarray:
    """The slower root of (26) linearized at rest, I_m s^2 + (I_m L + m_c) s + ell = 0 (1/s):
    9.50 1/s for section 7 (ell = 200, I_m = 0.1, m_c = 1)."""
    ell = np.asarray(ell, dtype=float)
    b = chain.I_m * chain.joint_observer_gain(ell) + chain.m_c
    return (b - np.sqrt(b * b - 4.0 * chain.I_m * ell)) / (2.0 * chain.I_m)


def decay_rate(t, values, start: float, stop: float) -> float:
    """The exponential rate (1/s) of ``values`` (a positive signal) fitted over [start, stop]."""
    t = np.asarray(t, dtype=float)
    window = (t >= start) & (t <= stop)
    return float(-np.polyfit(t[window], np.log(np.asarray(values, dtype=float)[window]), 1)[0])
