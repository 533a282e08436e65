"""The VDC algebra of robomodels.vdc (Humaloja et al., sections 2-6) as pure functions.

* (5a)-(5c) for C_B of (47); the force/moment transformation matrices U of (3);
* the recursions' closed-form U^T v / U f against the 3x3 matrices (through (8), (12)-(13));
* the link-level plant (8), (11)-(15) against a joint-space Lagrangian model
  M(q) qddot + c(q, qdot) + g(q) + I_m qddot + f_c(qdot) = tau derived independently
  here from the world-frame positions of the point masses (no link frames, no U);
* the observer error dynamics (18), (26) and the identity I_m s' = -[f_c(qdot_hat) -
  f_c(qdot)] - s; the required velocities (30) and their derivative;
* the gain conditions of Lemmas 5.1, 5.2 and (44).
"""
import math

import numpy as np
import pytest

from robomodels import vdc
from robomodels.integrate import euler, rk4

RNG_SEEDS = range(5)


def random_chain(n, rng, g=9.81):
    return vdc.make_chain(rng.uniform(0.3, 2.0, n), rng.uniform(0.3, 3.0, n), rng.uniform(0.05, 2.0, n),
                          rng.uniform(0.05, 0.5, n), rng.uniform(0.0, 2.0, n), rng.uniform(0.2, 3.0, n), g)


def paper_chain(n=2):
    return vdc.make_chain([1.0] * n, [1.0] * n, [1.0] * n, [0.1] * n)


# ------------------------------------------------------------- (5a)-(5c), (47)
def test_paper_matrices_47():
    np.testing.assert_array_equal(vdc.mass_matrix(1.0, 1.0, 1.0), [[1, 0, 0], [0, 1, 1], [0, 1, 2]])
    np.testing.assert_array_equal(vdc.coriolis_matrix(1.0, 1.0, 1.0), [[0, -1, -1], [1, 0, 0], [1, 0, 0]])
    assert vdc.gravity_vector(1.0, 1.0, 9.81, 0.3)[2] == pytest.approx(9.81 * math.cos(0.3))


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_coriolis_properties_5abc(seed):
    rng = np.random.default_rng(seed)
    m, l = rng.uniform(0.1, 3, 2)
    w1, w2, a1, a2 = rng.normal(size=4)
    C1 = vdc.coriolis_matrix(m, l, w1)
    np.testing.assert_allclose(C1.T, -C1, atol=0)                                     # (5a)
    np.testing.assert_allclose(vdc.coriolis_matrix(m, l, a1 * w1 + a2 * w2),
                               a1 * C1 + a2 * vdc.coriolis_matrix(m, l, w2), atol=1e-12)  # (5b)
    M_c = vdc.coriolis_bound(m, l)
    assert np.linalg.norm(C1, 2) <= M_c * abs(w1) * (1 + 1e-12)                          # (5c)
    assert np.linalg.norm(C1, 2) == pytest.approx(M_c * abs(w1), rel=1e-12)              # tight
    assert np.all(np.linalg.eigvalsh(vdc.mass_matrix(m, l, 0.5)) > 0)


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_newton_euler_of_a_planar_body(seed):
    """M_B V' + C_B(omega) V of (47) is the rate of momentum of the body in its own moving frame."""
    rng = np.random.default_rng(seed)
    m, l, I = rng.uniform(0.2, 2, 3)
    V, dV = rng.normal(size=3), rng.normal(size=3)
    vx, vy, w = V
    ax, ay, dw = dV
    # momentum p = m (v + w z x c), c = (l, 0); h_O = I w + m l (vy + w l); body-frame rates:
    fx = m * ax - w * m * (vy + w * l)
    fy = m * (ay + dw * l) + w * m * vx
    mz = I * dw + m * l * (ay + dw * l) + m * l * w * vx    # dh_O/dt + (v x p)_z
    lhs = vdc.mass_matrix(m, l, I) @ dV + vdc.coriolis_matrix(m, l, w) @ V
    np.testing.assert_allclose(lhs, [fx, fy, mz], atol=1e-12)
    # kinetic energy 1/2 V^T M_B V = 1/2 m |v_c|^2 + 1/2 I w^2
    assert 0.5 * V @ vdc.mass_matrix(m, l, I) @ V == pytest.approx(
        0.5 * m * (vx ** 2 + (vy + w * l) ** 2) + 0.5 * I * w ** 2, rel=1e-12)


# ------------------------------------------------------------------------ U (3)
@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_transform_matrices(seed):
    rng = np.random.default_rng(seed)
    (r1x, r1y, p1), (r2x, r2y, p2) = rng.normal(size=(2, 3))
    U_AB = vdc.transform(r1x, r1y, p1)
    U_BC = vdc.transform(r2x, r2y, p2)
    # composition: {C} at r1 + R(p1) r2 in {A}, rotated by p1 + p2
    r = np.array([r1x, r1y]) + vdc.rotation(p1) @ [r2x, r2y]
    np.testing.assert_allclose(U_AB @ U_BC, vdc.transform(r[0], r[1], p1 + p2), atol=1e-12)
    # power is frame invariant: (B V)^T (B F) = (A V)^T (A F) with B V = U^T A V, A F = U B F
    V_A, F_B = rng.normal(size=3), rng.normal(size=3)
    assert (U_AB.T @ V_A) @ F_B == pytest.approx(V_A @ (U_AB @ F_B), rel=1e-12)
    # rigid-body velocity: v_B = R^T (v_A + w z x r), w_B = w_A
    v = vdc.rotation(p1).T @ (V_A[:2] + V_A[2] * np.array([-r1y, r1x]))
    np.testing.assert_allclose(U_AB.T @ V_A, [v[0], v[1], V_A[2]], atol=1e-12)
    # moment transfer: m_A = m_B + r x f_A
    f_A = vdc.rotation(p1) @ F_B[:2]
    np.testing.assert_allclose(U_AB @ F_B, [f_A[0], f_A[1], F_B[2] + r1x * f_A[1] - r1y * f_A[0]],
                               atol=1e-12)
    # the chain's transform ^{B_{i-1}}U_{B_i} = ^{B_{i-1}}U_{T_{i-1}} ^{T_{i-1}}U_{B_i}
    np.testing.assert_allclose(vdc.link_transform(r1x) @ vdc.joint_transform(p2),
                               vdc.chain_transform(r1x, p2), atol=1e-15)


# --------------------------------------------------- the independent Lagrangian
def lagrangian_model(chain, q, dq):
    """M, c, g from the world-frame positions p_i = sum_{k<=i} l_k (cos theta_k, sin theta_k)
    of the point masses and theta_i = q_1 + ... + q_i; T = sum 1/2 m |p'|^2 + 1/2 I theta'^2,
    U = sum m g p_y. c = sum_i m_i Jp_i^T (p_i'' at qddot = 0)."""
    n = len(q)
    th, dth = np.cumsum(q), np.cumsum(dq)
    e = np.stack([np.cos(th), np.sin(th)], axis=1)
    e_perp = np.stack([-np.sin(th), np.cos(th)], axis=1)
    Jp = np.zeros((n, 2, n))
    Jt = np.tril(np.ones((n, n)))
    for i in range(n):
        for j in range(i + 1):
            Jp[i, :, j] = sum(chain.l[k] * e_perp[k] for k in range(j, i + 1))
    M = sum(chain.m[i] * Jp[i].T @ Jp[i] + chain.I[i] * np.outer(Jt[i], Jt[i]) for i in range(n))
    c = sum(chain.m[i] * Jp[i].T @ -sum(chain.l[k] * dth[k] ** 2 * e[k] for k in range(i + 1))
            for i in range(n))
    g = sum(chain.m[i] * chain.g * Jp[i][1] for i in range(n))
    return M, c, g


def lagrangian_M(chain, q):
    return lagrangian_model(chain, q, np.zeros_like(q))[0]


@pytest.mark.parametrize("n", [2, 4])
@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_link_level_model_equals_lagrangian(n, seed):
    rng = np.random.default_rng(100 * n + seed)
    chain = random_chain(n, rng)
    q, dq = rng.uniform(-np.pi, np.pi, n), rng.normal(0, 2, n)
    M, c, g = chain.joint_space_model(q, dq)
    M_ref, c_ref, g_ref = lagrangian_model(chain, q, dq)
    np.testing.assert_allclose(M, M_ref, atol=1e-12 * np.abs(M_ref).max())
    np.testing.assert_allclose(g, g_ref, atol=1e-12 * np.abs(g_ref).max())
    np.testing.assert_allclose(c, c_ref, atol=1e-11 * (1 + np.abs(c_ref).max()))
    # c from the Euler-Lagrange equations with the Christoffel symbols of M(q) (central differences)
    h = 1e-6
    dM = [(lagrangian_M(chain, q + h * ek) - lagrangian_M(chain, q - h * ek)) / (2 * h) for ek in np.eye(n)]
    M_dot = sum(dM[k] * dq[k] for k in range(n))
    c_el = M_dot @ dq - 0.5 * np.array([dq @ dM[k] @ dq for k in range(n)])
    np.testing.assert_allclose(c, c_el, atol=1e-6 * (1 + np.abs(c_el).max()))
    # the paper's example: M_B of (47) with m = l = I = 1 -> M(q) at q2 = 0
    if seed == 0 and n == 2:
        M2, _, g2 = paper_chain().joint_space_model(np.zeros(2), np.zeros(2))
        np.testing.assert_allclose(M2, [[7.0, 3.0], [3.0, 2.0]], atol=1e-12)
        np.testing.assert_allclose(g2, [3 * 9.81, 9.81], atol=1e-12)


@pytest.mark.parametrize("n", [2, 4, 16])
def test_plant_signals_are_the_vdc_recursions(n):
    """qddot solves (15) with tau_a of (14); F* is (11); tau_a by the backward recursion (12)-(13)."""
    rng = np.random.default_rng(7 + n)
    chain = random_chain(n, rng)
    q, dq, tau = rng.uniform(-3, 3, n), rng.normal(0, 2, n), rng.normal(0, 10, n)
    s = chain.plant_signals(q, dq, tau)
    M, c, g = lagrangian_model(chain, q, dq)
    ddq = s["ddq"]
    # (15): tau = I_m qddot + f_c(qdot) + tau_a, and tau_a = M qddot + c + g (Lagrange)
    np.testing.assert_allclose(chain.I_m * ddq + chain.friction(dq) + s["tau_a"], tau, atol=1e-10)
    np.testing.assert_allclose(s["tau_a"], M @ ddq + c + g, atol=1e-10)
    # (8) and its derivative: V from the outward recursion, dV from outward_with the rate
    V, dV = chain.outward(q, dq, ddq, dq)
    np.testing.assert_allclose(s["V"], V, atol=1e-12)
    np.testing.assert_allclose(s["dV"], dV, atol=1e-10)
    # (11): F* = M_B dV + C_B(omega) V + G_B with the 3x3 matrices
    for i in range(n):
        F = (vdc.mass_matrix(chain.m[i], chain.l[i], chain.I[i]) @ dV[i]
             + vdc.coriolis_matrix(chain.m[i], chain.l[i], V[i, 2]) @ V[i]
             + vdc.gravity_vector(chain.m[i], chain.l[i], chain.g, np.cumsum(q)[i]))
        np.testing.assert_allclose(s["F_star"][i], F, atol=1e-10)
    # (12)-(13) with explicit matrices: B_iF = B_iF* + B_iU_{B_{i+1}} B_{i+1}F, T_nF = 0
    l_prev = np.concatenate([[0.0], chain.l[:-1]])
    F = np.zeros(3)
    for i in range(n - 1, -1, -1):
        F = s["F_star"][i] + (vdc.chain_transform(l_prev[i + 1], q[i + 1]) @ F if i + 1 < n else 0)
        assert s["tau_a"][i] == pytest.approx(F @ vdc.Z_TAU, abs=1e-10)                # (14)


@pytest.mark.parametrize("n", [2, 4])
def test_link_velocity_is_the_world_velocity_in_the_link_frame(n):
    """(8): ^{B_i}V = (R(theta_i)^T p_i', theta_i') for the origin p_i of {B_i} (joint i)."""
    rng = np.random.default_rng(n)
    chain = random_chain(n, rng)
    q, dq = rng.uniform(-3, 3, n), rng.normal(size=n)
    V = chain.outward(q, dq)
    th, dth = np.cumsum(q), np.cumsum(dq)
    for i in range(n):
        v = sum(chain.l[k] * dth[k] * np.array([-np.sin(th[k]), np.cos(th[k])]) for k in range(i))
        v = vdc.rotation(th[i]).T @ v if i else np.zeros(2)
        np.testing.assert_allclose(V[i], [v[0], v[1], dth[i]], atol=1e-12)


@pytest.mark.parametrize("n", [2, 4])
def test_power_balance_of_the_chain(n):
    """sum_i V_i^T F*_i = qdot^T tau_a: the VPFs of (6) cancel along the chain (Theorem 6.3's idea)."""
    rng = np.random.default_rng(40 + n)
    chain = random_chain(n, rng)
    q, dq, tau = rng.uniform(-3, 3, n), rng.normal(size=n), rng.normal(size=n)
    s = chain.plant_signals(q, dq, tau)
    assert np.sum(s["V"] * s["F_star"]) == pytest.approx(dq @ s["tau_a"], rel=1e-10)


# --------------------------------------------------------------------- observers
@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_observer_error_dynamics_18_26(seed):
    """The observers' rates against the error dynamics (18), (26) and I_m s' = -df - s."""
    n = 4
    rng = np.random.default_rng(seed)
    chain = random_chain(n, rng)
    ell, L_B = rng.uniform(10, 300, n), rng.uniform(10, 300, n)
    L = chain.joint_observer_gain(ell)
    q, dq, tau = rng.uniform(-3, 3, n), rng.normal(size=n), rng.normal(0, 5, n)
    plant = chain.plant_signals(q, dq, tau)
    x = rng.normal(size=8 * n)            # arbitrary observer state
    P = rng.normal(size=3 * n)
    rates = chain.observer_rates(x, q, tau, plant["tau_a"], plant["F_star"], P, ell, L_B)
    _, dq_hat, V_hat = chain.observer_outputs(x, q, P, ell, L_B)
    q_hat, z = x[:n], x[n:2 * n]
    P_hat, Z = x[2 * n:5 * n].reshape(n, 3), x[5 * n:].reshape(n, 3)
    np.testing.assert_allclose(dq_hat, z - L * (q_hat - q), atol=1e-12)                  # (25a)
    np.testing.assert_allclose(rates[:n], dq_hat, atol=1e-12)
    # (26): with qddot_hat = z' - L (qdot_hat - qdot)
    ddq_hat = rates[n:2 * n] - L * (dq_hat - dq)
    e, de = q_hat - q, dq_hat - dq
    df = chain.friction(dq_hat) - chain.friction(dq)
    np.testing.assert_allclose(chain.I_m * (ddq_hat - plant["ddq"]), -df - (chain.I_m * ell + 1) * de - ell * e,
                               atol=1e-9)
    s = de + ell * e
    ds = (ddq_hat - plant["ddq"]) + ell * de
    np.testing.assert_allclose(chain.I_m * ds, -df - s, atol=1e-9)
    # (17a): V_hat = P_hat' = Z - M^-1 L_B (P_hat - P)
    np.testing.assert_allclose(V_hat, Z - L_B[:, None] * chain.minv_times(P_hat - P.reshape(n, 3)), atol=1e-10)
    np.testing.assert_allclose(rates[2 * n:5 * n].reshape(n, 3), V_hat, atol=1e-12)
    # (18) with V_hat' = Z' - M^-1 L_B (V_hat - V)
    dV_hat = rates[5 * n:].reshape(n, 3) - L_B[:, None] * chain.minv_times(V_hat - plant["V"])
    lhs = chain.mass_times(dV_hat - plant["dV"])
    rhs = (chain.coriolis_times(plant["V"][:, 2], plant["V"]) - chain.coriolis_times(V_hat[:, 2], V_hat)
           - L_B[:, None] * (V_hat - plant["V"]))
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)
    # (22): e^T (C(w)V - C(w_hat)V_hat) = e^T C(w - w_hat) V
    eV = V_hat - plant["V"]
    assert np.sum(eV * (chain.coriolis_times(plant["V"][:, 2], plant["V"])
                        - chain.coriolis_times(V_hat[:, 2], V_hat))) == pytest.approx(
        np.sum(eV * chain.coriolis_times(plant["V"][:, 2] - V_hat[:, 2], plant["V"])), rel=1e-9, abs=1e-9)


# --------------------------------------------------------------------- control
@pytest.mark.parametrize("n", [2, 4])
def test_required_velocities_and_their_derivative(n):
    """(29)-(30): V_r by the outward recursion; dV_r/dt is the exact derivative when the estimates
    are exact (dq_hat = dq), checked by differentiating along a trajectory numerically."""
    rng = np.random.default_rng(n)
    chain = random_chain(n, rng)
    lam, K_B, k = np.full(n, 10.0), np.full(n, 100.0), np.full(n, 10.0)
    a, b, w = rng.normal(size=n), rng.normal(size=n), rng.uniform(0.3, 1, n)

    def at(t):
        q = 0.3 * np.sin(1.3 * t + np.arange(n)) + 0.2 * t
        dq = 0.39 * np.cos(1.3 * t + np.arange(n)) + 0.2
        q_hat = q + 0.01 * np.cos(t)                  # an observer with a position error ...
        dq_hat = 0.39 * np.cos(1.3 * t + np.arange(n)) + 0.2 - 0.01 * np.sin(t)   # ... and its derivative
        q_d, dq_d, ddq_d = a - b * np.cos(w * t), b * w * np.sin(w * t), b * w ** 2 * np.cos(w * t)
        return q, dq, q_hat, dq_hat, q_d, dq_d, ddq_d

    def control_at(t, use_true_dq=True):
        q, dq, q_hat, dq_hat, q_d, dq_d, ddq_d = at(t)
        out = vdc.control(chain, lam, K_B, k, q, q_hat, dq_hat, chain.outward(q, dq), q_d, dq_d, ddq_d)
        return out

    t, h = 0.7, 1e-6
    out = control_at(t)
    q, dq, q_hat, dq_hat, q_d, dq_d, ddq_d = at(t)
    np.testing.assert_allclose(out.dq_r, dq_d + lam * (q_d - q_hat), atol=1e-12)
    np.testing.assert_allclose(out.V_r, chain.outward(q, out.dq_r), atol=1e-12)
    np.testing.assert_allclose(out.ddq_r, (control_at(t + h).dq_r - control_at(t - h).dq_r) / (2 * h), atol=1e-6)
    # dV_r uses dq_hat for d/dt U(q): compare with the numerical derivative along V_r(q(t)) where
    # the stand-in differs from qdot by the observer's velocity error 0.01 sin t ... so use an
    # observer with exact velocity for this check:
    V_num = (control_at(t + h).V_r - control_at(t - h).V_r) / (2 * h)
    V_r, dV_r = chain.outward(q, out.dq_r, out.ddq_r, dq)
    np.testing.assert_allclose(dV_r, V_num, atol=1e-6)
    # the law (38b), (32)-(33) with matrices
    F_r = np.zeros(3)
    l_prev = np.concatenate([[0.0], chain.l[:-1]])
    V_hat = chain.outward(q, dq)
    for i in range(n - 1, -1, -1):
        F_star = (vdc.mass_matrix(chain.m[i], chain.l[i], chain.I[i]) @ out.dV_r[i]
                  + vdc.coriolis_matrix(chain.m[i], chain.l[i], V_hat[i, 2]) @ out.V_r[i]
                  + vdc.gravity_vector(chain.m[i], chain.l[i], chain.g, np.cumsum(q)[i])
                  + K_B[i] * (out.V_r[i] - V_hat[i]))
        F_r = F_star + (vdc.chain_transform(l_prev[i + 1], q[i + 1]) @ F_r if i + 1 < n else 0)
        assert out.tau_a_r[i] == pytest.approx(F_r[2], abs=1e-9)
    np.testing.assert_allclose(out.tau, chain.I_m * out.ddq_r + chain.friction(out.dq_r) + out.tau_a_r
                               + k * (out.dq_r - dq_hat), atol=1e-9)


@pytest.mark.parametrize("n", [2, 4])
def test_exact_estimates_reduce_the_law_to_inverse_dynamics(n):
    """With exact observers and zero errors (V = V_r), tau is the plant's inverse dynamics for qddot_r."""
    rng = np.random.default_rng(3 + n)
    chain = random_chain(n, rng)
    q, dq, ddq = rng.uniform(-2, 2, n), rng.normal(size=n), rng.normal(size=n)
    lam = np.full(n, 10.0)
    # choose the reference so that qdot_r = qdot, qddot_r = qddot with q_hat = q, dq_hat = dq
    q_d, dq_d = q, dq
    ddq_d = ddq
    out = vdc.control(chain, lam, np.full(n, 100.0), np.full(n, 10.0), q, q, dq, chain.outward(q, dq),
                      q_d, dq_d, ddq_d)
    s = chain.plant_signals(q, dq, out.tau)
    np.testing.assert_allclose(s["ddq"], ddq, atol=1e-9)


# --------------------------------------------------------------- gain conditions
def test_paper_gains_satisfy_the_lemmas():
    chain = paper_chain()
    ones = np.ones(2)
    assert vdc.gain_condition_violations(chain, 200 * ones, 100 * ones, 200 * ones, 10 * ones, 10 * ones,
                                         5 * ones) == []
    assert vdc.observer_condition_violations(chain, 200 * ones, 200 * ones, 5 * ones) == []
    # (44): M_c = sqrt(2), so the paper's gains allow ||V|| < (sqrt(301) - 1)/sqrt(2)
    assert vdc.velocity_limit(200.0, 100.0, math.sqrt(2)) == pytest.approx((math.sqrt(301) - 1) / math.sqrt(2))
    assert float(vdc.velocity_limit(200.0, 100.0, math.sqrt(2))) == pytest.approx(11.5607, abs=1e-4)


def test_the_conditions_are_per_link_so_they_do_not_change_with_n():
    """Same per-link model and gains: the same conditions (and messages) for every link, any n."""
    for n in (2, 4, 7):
        chain = paper_chain(n)
        ones = np.ones(n)
        assert vdc.gain_condition_violations(chain, 200 * ones, 100 * ones, 200 * ones, 10 * ones,
                                             10 * ones, 5 * ones) == []
        bad = vdc.gain_condition_violations(chain, 200 * ones, 100 * ones, 200 * ones, 10 * ones, 10 * ones,
                                            12 * ones)
        assert len(bad) == n and all(f"Lemma 5.1, link {i + 1}:" in bad[i] for i in range(n))


@pytest.mark.parametrize("changes, expected", [
    ({"V_bound": 12.0}, "Lemma 5.1, link 1: L_B[1] = 200 <= M_c M_v (1 + M_c M_v / 2) + K_B / 2"),
    ({"K_B": 0.5}, "Lemma 5.1, link 1: K_B[1] = 0.5 <= 1"),
    ({"L_B": 40.0}, "Lemma 5.1, link 1: L_B[1] = 40"),
    ({"k": 50.0}, "Lemma 5.2, joint 1: 2 I_m L = 42 <= max(2, m_c^2 + k[1]) = 51"),
    # (the "2" in the max holds whenever ell > 0: 2 I_m L = 2 I_m ell + 2)
    ({"ell": 1.0}, "Lemma 5.2, joint 1: 2 I_m L = 2.2 <= max(2, m_c^2 + k[1]) = 11"),
    ({"lam": 0.01}, "Theorem 6.3, joint 1: 4 lambda[1] = 0.04 <= 1/alpha_M"),
])
def test_each_condition_is_named_when_violated(changes, expected):
    chain = paper_chain()
    gains = {"L_B": 200.0, "K_B": 100.0, "ell": 200.0, "k": 10.0, "lam": 10.0, "V_bound": 5.0}
    gains.update(changes)
    args = {name: np.array([value, {"V_bound": 5.0, "L_B": 200.0, "K_B": 100.0, "ell": 200.0, "k": 10.0,
                                    "lam": 10.0}[name]]) for name, value in gains.items()}
    problems = vdc.gain_condition_violations(chain, args["L_B"], args["K_B"], args["ell"], args["k"],
                                             args["lam"], args["V_bound"])
    assert any(p.startswith(expected) for p in problems), problems
    assert not any("link 2" in p or "joint 2" in p for p in problems)   # only element 1 was changed


def test_observer_conditions_24_28():
    chain = paper_chain()
    problems = vdc.observer_condition_violations(chain, np.array([5.0, 200.0]), np.array([200.0, 200.0]),
                                                 np.array([5.0, 5.0]))
    assert len(problems) == 1 and problems[0].startswith("link observer (24), link 1: L_B[1] = 5 <= M_c M_v")


def test_bad_model_parameters_are_named():
    with pytest.raises(ValueError, match=r"^I\[2\] = 0.0: must be > 0"):
        vdc.make_chain([1, 1], [1, 1], [1, 0], [0.1, 0.1])
    with pytest.raises(ValueError, match=r"^l\[1\] = -1.0"):
        vdc.make_chain([-1, 1], [1, 1], [1, 1], [0.1, 0.1])
    with pytest.raises(ValueError, match=r"^I_m\[1\] = nan"):
        vdc.make_chain([1, 1], [1, 1], [1, 1], [np.nan, 0.1])


# -------------------------------------------------------------------- Lyapunov
def test_lyapunov_42_is_zero_at_zero_error_and_quadratic():
    chain = paper_chain()
    rng = np.random.default_rng(0)
    V = rng.normal(size=(1, 2, 3))
    dq = rng.normal(size=(1, 2))
    q = rng.normal(size=(1, 2))
    ell = np.full(2, 200.0)
    assert vdc.lyapunov(chain, ell, V, V, V, dq, dq, dq, q, q)[0] == 0.0
    e = rng.normal(size=(1, 2, 3))
    v1 = vdc.lyapunov(chain, ell, V + e, V, V, dq, dq, dq, q, q)[0]
    v2 = vdc.lyapunov(chain, ell, V + 2 * e, V, V, dq, dq, dq, q, q)[0]
    assert v2 == pytest.approx(4 * v1) and v1 > 0
    # the paper's initial state: q = 0, q_hat = q_d = -0.2, all velocities 0: v = 2 (ell/2 0.04 + I_m/2 40^2)
    z = np.zeros((1, 2, 3))
    v0 = vdc.lyapunov(chain, ell, z, z, z, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)),
                      np.full((1, 2), -0.2), np.zeros((1, 2)))[0]
    assert v0 == pytest.approx(2 * (100 * 0.04 + 0.05 * 1600))


# ------------------------------------------------------- the FMUs' float kernels
@pytest.mark.parametrize("seed", RNG_SEEDS[:2])
def test_mass_inverse_identities_of_47(seed):
    """M_B^-1 C_B(omega) V = omega (-(v_y + l omega), v_x, 0) and M_B^-1 G_B = g (sin, cos, 0):
    the closed forms of the link observer's kernel."""
    rng = np.random.default_rng(seed)
    m, l, I = rng.uniform(0.2, 3.0, 3)
    V, theta = rng.normal(size=3), rng.uniform(-3, 3)
    M_inv = np.linalg.inv(vdc.mass_matrix(m, l, I))
    vx, vy, w = V
    np.testing.assert_allclose(M_inv @ vdc.coriolis_matrix(m, l, w) @ V, [-w * (vy + l * w), w * vx, 0.0],
                               atol=1e-12)
    np.testing.assert_allclose(M_inv @ vdc.gravity_vector(m, l, 9.81, theta),
                               [9.81 * math.sin(theta), 9.81 * math.cos(theta), 0.0], atol=1e-12)


@pytest.mark.parametrize("method", ["rk4", "euler"])
@pytest.mark.parametrize("moving, g", [(False, 9.81), (True, 0.0)])
def test_observer_kernel_is_the_integrator_on_the_rates(method, moving, g):
    """observer_advance (one joint or link at a time, in the coordinates of the estimates)
    against integrate.rk4 / euler on the whole flat right-hand side (25), (17), with the
    measurements q, P held or linear in time over the step (as the master's interpolate and
    extrapolate holds give them). (G_B is taken at the step's mid-point by the kernel and at
    each stage by the flat rates, so the moving measurements are compared without gravity.)"""
    n, H, h_int = 3, 2e-3, 1e-3
    rng = np.random.default_rng(11)
    chain = random_chain(n, rng, g=g)
    ell, L_B = rng.uniform(50, 300, n), rng.uniform(50, 300, n)
    x = rng.normal(size=8 * n)
    q, P = rng.normal(size=n), rng.normal(size=3 * n)
    q_rate, P_rate = (5.0 * rng.normal(size=n), 5.0 * rng.normal(size=3 * n)) if moving else (np.zeros(n), np.zeros(3 * n))
    tau, tau_a, F_star = rng.normal(0, 5, n), rng.normal(0, 5, n), rng.normal(0, 5, 3 * n)

    def rates(s, x):
        return chain.observer_rates(x, q + s * q_rate, tau, tau_a, F_star, P + s * P_rate, ell, L_B)

    expected = rk4(rates, 0.0, x, H, h_int) if method == "rk4" else euler(rates, 0.0, x, H)
    links = [vdc._link_lists(v) for v in (P, P + H * P_rate, F_star)]
    gains = chain.observer_gains(ell, L_B)
    new, (dq_hat, V_hat) = chain.observer_advance(vdc.observer_state(x, n), method, H, h_int, q.tolist(),
                                                  q_rate.tolist(), links[0], links[1], tau.tolist(),
                                                  tau_a.tolist(), links[2], gains)
    # the outputs it hands back are observer_outputs_of at the step's end, to the bit
    assert (dq_hat, V_hat) == chain.observer_outputs_of(new, (q + H * q_rate).tolist(), links[1], gains)
    new = vdc.flat_observer_state(new)
    np.testing.assert_allclose(new, expected, rtol=1e-10, atol=1e-12)
    assert np.abs(np.array(new) - x).max() > 1e-3          # it did integrate


def test_plant_torque_response_is_a_new_recursion():
    """plant_outputs_at (the tau-dependent part of the recursion over the q, qdot-dependent
    part an earlier one kept) is plant_outputs at the new tau, to the last bit."""
    n = 6
    rng = np.random.default_rng(5)
    chain = random_chain(n, rng)
    q, dq = rng.uniform(-2, 2, n).tolist(), rng.normal(size=n).tolist()
    tau_1, tau_2 = rng.normal(0, 10, n).tolist(), rng.normal(0, 10, n).tolist()
    direct = chain.plant_outputs(q, dq, tau_2)
    via = chain.plant_outputs_at(chain.plant_outputs(q, dq, tau_1)[4], tau_2)
    assert via[:4] == direct[:4]
    assert via[0] != chain.plant_outputs(q, dq, tau_1)[0]


@pytest.mark.parametrize("h_int", [2e-3, 7e-4])
def test_plant_step_is_rk4_on_the_flat_state(h_int):
    """plant_step (RK4 written out over q, qdot, with P only summed) is integrate.rk4 on the
    flat state (q, qdot, P_x, P_y) with d/dt = (qdot, qddot, V_x, V_y), to the last bit, with
    and without the first stage's rates given; P_phi is theta = the running sum of q, which
    is RK4 on omega to rounding."""
    n, H = 5, 2e-3
    rng = np.random.default_rng(8)
    chain = random_chain(n, rng)
    q, dq, tau = (rng.normal(size=n).tolist() for _ in range(3))
    P = (rng.normal(size=n).tolist(), rng.normal(size=n).tolist(), np.cumsum(q).tolist())

    def rates(_, x):
        ddq, Vx, Vy = chain.plant_rates(x[:n], x[n:2 * n], tau)[:3]
        return x[n:2 * n] + ddq + Vx + Vy

    expected = rk4(rates, 0.0, q + dq + P[0] + P[1], H, h_int)
    # the first stage: given, from scratch, or over what plant_outputs at this (q, qdot) left
    # (for another tau, as the controller sets a new one after the outputs were read)
    for first, outputs_at in ((None, None), (chain.plant_rates(q, dq, tau), None),
                              (None, (q, dq, [2.0 * t for t in tau])), (None, (dq, q, tau))):
        if outputs_at is not None:
            chain.plant_outputs(*outputs_at)
        q1, dq1, P1 = chain.plant_step(q, dq, P, tau, H, h_int, first)
        assert q1 + dq1 + P1[0] + P1[1] == expected
    assert expected[:n] != q
    assert P1[2] == np.cumsum(q1).tolist()

    def with_omega(_, x):           # P_phi' = omega_i = qdot_1 + ... + qdot_i, integrated too
        return rates(_, x[:4 * n]) + np.cumsum(x[n:2 * n]).tolist()

    np.testing.assert_allclose(P1[2], rk4(with_omega, 0.0, q + dq + P[0] + P[1] + P[2], H, h_int)[4 * n:],
                               rtol=1e-14, atol=1e-14)


def test_rk4_stability_check_of_the_observers():
    """|R(z)| = 1 at the real-axis limit; the section 7 gains at h_int = 1 ms are well inside
    (fastest link mode -2.618 L_B = -524 1/s), L_B = 1064 is just outside."""
    assert vdc.rk4_growth(-vdc.RK4_REAL_AXIS_LIMIT) == pytest.approx(1.0, abs=1e-12)
    assert vdc.rk4_growth(-2.7) < 1 < vdc.rk4_growth(-2.8)
    chain = paper_chain(2)
    assert vdc.observer_integration_violations(chain, [200.0, 1063.0], [200.0, 200.0], 1e-3) == []
    problems = vdc.observer_integration_violations(chain, [200.0, 1064.0], [200.0, 200.0], 1e-3)
    assert len(problems) == 1 and problems[0].startswith(
        "link observer (17), link 2: RK4 with h_int = 0.001 s is unstable for L_B[2] = 1064")
    joint = vdc.observer_integration_violations(chain, [200.0, 200.0], [200.0, 2e5], 1e-3)
    assert len(joint) == 1 and joint[0].startswith("joint observer (25), joint 2: RK4 with h_int = 0.001 s")


def test_condition_44_along_a_run_is_the_velocity_limit():
    """(44) holds exactly below velocity_limit."""
    chain = paper_chain(2)
    limit = float(vdc.velocity_limit(200.0, 100.0, math.sqrt(2)))
    V = np.array([[[limit * 0.999, 0.0, 0.0], [0.0, limit * 1.001, 0.0]]])
    margin = vdc.condition_44(chain, [200.0, 200.0], [100.0, 100.0], V)
    assert margin.shape == (1, 2) and margin[0, 0] > 0 > margin[0, 1]
