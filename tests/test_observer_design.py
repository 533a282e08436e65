"""Design conditions of the reduced-order observer (Khelfi et al. 1996, section 3) and of the
high-gain observer (Deza & Gauthier 1991) it is compared with."""
import numpy as np
import pytest

from robomodels import bn2dof, high_gain, reduced_order
from robomodels.errors import ModelError

A_I = np.array([[0.0, 1.0], [0.0, 0.0]])  # (9)
H_I = np.array([[1.0, 0.0]])              # (10)

DESIGNS = [
    pytest.param((0.0, 0.0), (1.0, 1.0), (-30.0, -30.0), id="paper-default"),
    pytest.param((2.5, -4.0), (1.0, 3.0), (-30.0, -10.0), id="nonzero-R1"),
    pytest.param((0.0, 7.0), (-2.0, -0.5), (-5.0, -60.0), id="negative-R2"),
    pytest.param((-1.5, 0.25), (0.01, -40.0), (-1e-3, -1e3), id="extreme"),
]

MODEL = bn2dof.Coefficients()


@pytest.mark.parametrize("R1, R2, N", DESIGNS)
def test_design_conditions(R1, R2, N):
    d = reduced_order.design(R1, R2, N)
    R1, R2, N = map(np.asarray, (R1, R2, N))
    for i in range(2):
        T = d.T[i][None, :]            # row T_i
        M = d.M[i][:, None]            # column M_i
        E = d.E[i][:, None]            # column E_i
        k, L = d.k[i], d.L[i]
        scale = 1 + abs(N[i]) * abs(R2[i]) + abs(R1[i])
        # (17) N_i T_i + L_i H_i = T_i A_i
        np.testing.assert_allclose(N[i] * T + L * H_I, T @ A_I, atol=1e-12 * scale**2)
        # (20) [T_i; H_i] [M_i E_i] = I
        np.testing.assert_allclose(np.vstack([T, H_I]) @ np.hstack([M, E]), np.eye(2),
                                   atol=1e-12 * scale)
        # (42) N_i = (R_i1 - k_i) / R_i2
        assert (R1[i] - k) / R2[i] == pytest.approx(N[i], rel=1e-12)
        # (40) T_i = [R_i1 - k_i, R_i2]
        np.testing.assert_allclose(d.T[i], [R1[i] - k, R2[i]], rtol=1e-15)
        # (65) E_i = [1, -N_i]
        np.testing.assert_array_equal(d.E[i], [1.0, -N[i]])
        # (66) L_i = -(R_i1 - k_i)^2 / R_i2
        assert L == pytest.approx(-(R1[i] - k) ** 2 / R2[i], rel=1e-12)
        # (41) M_i = [0, 1/R_i2]
        np.testing.assert_allclose(d.M[i], [0.0, 1.0 / R2[i]], rtol=1e-15)
        # (32): [T_i; H_i] = [[1, -k_i], [0, 1]] [R_i; H_i]
        np.testing.assert_allclose(np.vstack([T, H_I]),
                                   np.array([[1, -k], [0, 1]]) @ np.array([[R1[i], R2[i]], [1, 0]]),
                                   atol=1e-12 * scale)
        # (36)-(38): N_i = psi_i - k_i Omega_i, psi = R A M, Omega = H A M
        R_row = np.array([[R1[i], R2[i]]])
        psi = (R_row @ A_I @ M).item()
        omega = (H_I @ A_I @ M).item()
        assert psi - k * omega == pytest.approx(N[i], rel=1e-12)


def random_cases(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = rng.uniform(-np.pi, np.pi, 2)
        dq = rng.uniform(-3, 3, 2)
        tau = rng.uniform(-50, 50, 2)
        yield rng, q, dq, tau


@pytest.mark.parametrize("R1, R2, N", DESIGNS[:3])
def test_error_dynamics_identity_27_43(R1, R2, N):
    """e = z - T x obeys e' = N e + R2 (alpha(x_hat) - alpha(x)) for any z and true x."""
    d = reduced_order.design(R1, R2, N)
    worst = 0.0
    for rng, q, dq, tau in random_cases(100, seed=11):
        x_T = d.T[:, 0] * q + d.T[:, 1] * dq                    # T x, per joint
        z = x_T + rng.normal(size=2) * 2.0                       # some estimate
        e = z - x_T
        ddq = bn2dof.acceleration(MODEL, q, dq, tau)            # true dynamics
        e_dot = reduced_order.z_rate(d, MODEL, z, q, tau) - (d.T[:, 0] * dq + d.T[:, 1] * ddq)
        q_hat, dq_hat = reduced_order.estimate(d, z, q)
        np.testing.assert_array_equal(q_hat, q)                  # (15): q_hat = q
        # (48): x_hat - x = M e, i.e. dq_hat - dq = e / R2 (69)
        np.testing.assert_allclose(dq_hat - dq, e / d.R2, rtol=1e-9, atol=1e-9)
        expected = d.N * e + d.R2 * (bn2dof.drift_acceleration(MODEL, q_hat, dq_hat)
                                     - bn2dof.drift_acceleration(MODEL, q, dq))
        scale = 1 + np.abs(d.N * z).max() + np.abs(d.L * q).max()
        worst = max(worst, np.abs(e_dot - expected).max() / scale)
    assert worst < 1e-10


@pytest.mark.parametrize("R1, R2, N", DESIGNS)
def test_error_stays_zero_when_estimate_is_exact(R1, R2, N):
    d = reduced_order.design(R1, R2, N)
    for _, q, dq, tau in random_cases(50, seed=12):
        z = reduced_order.initial_z(d, q, dq)                    # z = T x  => e = 0
        q_hat, dq_hat = reduced_order.estimate(d, z, q)
        np.testing.assert_allclose(dq_hat, dq, rtol=1e-9, atol=1e-9)
        ddq = bn2dof.acceleration(MODEL, q, dq, tau)
        e_dot = reduced_order.z_rate(d, MODEL, z, q, tau) - (d.T[:, 0] * dq + d.T[:, 1] * ddq)
        scale = 1 + np.abs(d.N * z).max() + np.abs(d.L * q).max() + np.abs(d.R2 * ddq).max()
        assert np.abs(e_dot).max() <= 1e-12 * scale


def test_design_rejects_singular_R_and_unstable_pole():
    with pytest.raises(ModelError, match=r"R2\[2\]"):
        reduced_order.design([0, 0], [1.0, 0.0], [-30, -30])
    with pytest.raises(ModelError, match=r"N\[1\]"):
        reduced_order.design([0, 0], [1.0, 1.0], [0.0, -30])
    with pytest.raises(ModelError, match=r"N\[1\]"):
        reduced_order.design([0, 0], [1.0, 1.0], [5.0, -30])
    with pytest.raises(ModelError, match=r"R2\[1\]"):
        reduced_order.design([0, 0], [np.nan, 1.0], [-30, -30])
    with pytest.raises(ModelError, match=r"R1\[2\]"):
        reduced_order.design([0, np.inf], [1.0, 1.0], [-30, -30])


# ------------------------------------------------------------------ high gain
@pytest.mark.parametrize("theta", [0.5, 1.0, 30.0, 60.0, 250.0])
def test_gauthier_S_solves_lyapunov_equation_and_is_spd(theta):
    S = high_gain.gauthier_S(theta)
    residual = theta * S + A_I.T @ S + S @ A_I - H_I.T @ H_I
    assert np.abs(residual).max() < 1e-12 * max(1.0, theta)
    np.testing.assert_array_equal(S, S.T)
    assert np.linalg.eigvalsh(S).min() > 0
    k = high_gain.gain(theta)
    np.testing.assert_allclose(k, [2 * theta, theta**2], rtol=1e-12)
    # linearised error matrix A - k H has the double eigenvalue -theta
    err = A_I - k[:, None] @ H_I
    np.testing.assert_allclose(err, [[-2 * theta, 1.0], [-theta**2, 0.0]], rtol=1e-12)
    assert np.trace(err) == pytest.approx(-2 * theta, rel=1e-12)
    assert np.linalg.det(err) == pytest.approx(theta**2, rel=1e-12)
    # double eigenvalue: (err + theta I) is nilpotent, nonzero
    shifted = err + theta * np.eye(2)
    assert np.abs(shifted @ shifted).max() < 1e-9 * theta**2
    np.testing.assert_allclose(np.linalg.eigvals(err).real, [-theta, -theta], rtol=1e-6)


@pytest.mark.parametrize("theta", [0.0, -1.0, np.nan, np.inf])
def test_gain_rejects_bad_theta(theta):
    with pytest.raises(ModelError, match="theta"):
        high_gain.gain(theta)


def test_high_gain_state_rate_is_exact_on_true_state():
    k = high_gain.gain(30.0)
    for _, q, dq, tau in random_cases(20, seed=13):
        rate = high_gain.state_rate(MODEL, k, np.concatenate([q, dq]), q, tau)
        np.testing.assert_allclose(rate, np.concatenate([dq, bn2dof.acceleration(MODEL, q, dq, tau)]),
                                   rtol=1e-14, atol=1e-14)


# ------------------------------------------------------- Lyapunov (28)-(31), (56)
@pytest.mark.parametrize("N", [(-30.0, -30.0), (-5.0, -60.0), (-0.5, -2.0)])
def test_lyapunov_decrease_linear_part(N):
    # (29) N^T S + S N = -2 Q with N = diag(N_i) and Q = I (54): 2 N_i S_i = -2,
    # so S = diag(-1/N_i) (> 0 since N_i < 0), and lambda_M(S) = -1/max(N_i) (55).
    N = np.asarray(N)
    S = np.diag(-1.0 / N)
    np.testing.assert_allclose(np.diag(N).T @ S + S @ np.diag(N), -2 * np.eye(2), rtol=1e-15)
    assert np.linalg.eigvalsh(S).max() == pytest.approx(-1.0 / N.max(), rel=1e-15)
    rng = np.random.default_rng(14)
    t = np.linspace(0, 5.0 / np.abs(N).min(), 400)
    for _ in range(20):
        e0 = rng.normal(size=2)
        e = np.exp(np.outer(t, N)) * e0                          # e' = N e
        V = np.einsum("ti,ij,tj->t", e, S, e)
        assert np.all(np.diff(V) < 0)
        # V' = e^T (N S + S N) e = -2 ||e||^2 (31) with the nonlinear part removed
        V_dot = 2 * np.einsum("ti,ij,tj->t", e, S, e * N)
        np.testing.assert_allclose(V_dot, -2 * np.sum(e * e, axis=1), rtol=1e-12)
        # (56) with kappa = 0: V' <= -2 / lambda_M(S) V = 2 max(N) V, hence
        # V(t) <= V(0) exp(2 max(N) t) (57)
        assert np.all(V_dot <= 2 * N.max() * V * (1 - 1e-12))
        assert np.all(V <= V[0] * np.exp(2 * N.max() * t) * (1 + 1e-12))
