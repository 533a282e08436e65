"""Structural properties P1-P4 of the appendix robot (Khelfi et al. 1996, eqs (1)-(5)).

Every check derives the expected quantity independently of ``robomodels.bn2dof``:
finite differences of ``inertia`` / ``potential_energy``, the closed-form 2x2
eigenvalue formula, and the appendix numbers typed in from the paper.
"""
import numpy as np
import pytest

from robomodels import bn2dof

MODEL = bn2dof.Coefficients()
# A model that differs from the appendix, to make sure nothing is hard-wired to 0.51 etc.
OTHER = bn2dof.Coefficients(phi11=5.0, phi12=0.3, phi22=1.1, phi_c=0.8, grav1=3.0, grav12=1.2,
                            g=9.81, Fv=np.array([0.4, 2.5]))
MODELS = [pytest.param(MODEL, id="appendix"), pytest.param(OTHER, id="other")]
# phi_c < 0 moves both inertia extremes from q2 = 0 to q2 = pi.
FLIPPED = bn2dof.Coefficients(phi11=8.0, phi12=0.76, phi22=0.62, phi_c=-0.5)
P1_MODELS = MODELS + [pytest.param(FLIPPED, id="negative-phi_c")]


def random_states(n, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, size=(n, 2))
    dq = rng.uniform(-3.0, 3.0, size=(n, 2))
    return q, dq


def eig2_sym(m):
    """Eigenvalues (low, high) of a symmetric 2x2 matrix by the closed formula."""
    a, b, d = m[0, 0], m[0, 1], m[1, 1]
    mean = 0.5 * (a + d)
    radius = np.hypot(0.5 * (a - d), b)
    return mean - radius, mean + radius


def dinertia_dq(model, q, k, h=1e-6):
    """Central finite difference dPhi/dq_k."""
    e = np.zeros(2)
    e[k] = h
    return (bn2dof.inertia(model, q + e) - bn2dof.inertia(model, q - e)) / (2 * h)


# ----------------------------------------------------------------- P1 (2)
@pytest.mark.parametrize("model", P1_MODELS)
def test_P1_inertia_symmetric_positive_definite_within_bounds(model):
    phi_1, phi_2 = bn2dof.bounds_of_inertia(model)
    assert 0 < phi_1 < phi_2
    q, _ = random_states(200, seed=1)
    for qi in q:
        m = bn2dof.inertia(model, qi)
        assert m.shape == (2, 2)
        assert m[0, 1] == m[1, 0]
        low, high = eig2_sym(m)
        np.testing.assert_allclose((low, high), np.linalg.eigvalsh(m), rtol=1e-12)
        assert low > 0
        assert phi_1 - 1e-12 <= low and high <= phi_2 + 1e-12


@pytest.mark.parametrize("model", P1_MODELS)
def test_P1_bounds_match_closed_form_on_fine_grid(model):
    # Phi depends on q2 only; scan q2 finely and use the 2x2 eigenvalue formula.
    q2 = np.linspace(-np.pi, np.pi, 200_001)
    c2 = np.cos(q2)
    a = model.phi11 + 2 * model.phi_c * c2
    b = model.phi12 + model.phi_c * c2
    d = model.phi22
    mean, radius = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    expected = ((mean - radius).min(), (mean + radius).max())
    np.testing.assert_allclose(bn2dof.bounds_of_inertia(model), expected, rtol=1e-9)
    # Phi is affine in cos q2, so lambda_min is concave and lambda_max convex in cos q2:
    # the extremes sit at cos q2 = +-1 (q2 = 0, pi).
    ends = [eig2_sym(bn2dof.inertia(model, np.array([0.0, v]))) for v in (0.0, np.pi)]
    np.testing.assert_allclose(expected, (min(e[0] for e in ends), max(e[1] for e in ends)),
                               rtol=1e-12)


def test_P1_extremes_at_q2_pi_for_negative_phi_c():
    # Phi(q2 = pi) = [[9, 1.26], [1.26, 0.62]] holds both extremes: 4.81 -+ sqrt(4.19^2 + 1.26^2)
    phi_1, phi_2 = bn2dof.bounds_of_inertia(FLIPPED)
    low, high = eig2_sym(np.array([[9.0, 1.26], [1.26, 0.62]]))
    assert (phi_1, phi_2) == pytest.approx((low, high), rel=1e-12)
    assert phi_1 < eig2_sym(bn2dof.inertia(FLIPPED, np.zeros(2)))[0]


def test_P1_appendix_bounds_numbers():
    phi_1, phi_2 = bn2dof.bounds_of_inertia(MODEL)
    # At q2 = 0: Phi = [[9.79, 1.27], [1.27, 0.62]]; at q2 = pi: [[7.75, 0.25], [0.25, 0.62]].
    low0, high0 = eig2_sym(np.array([[9.79, 1.27], [1.27, 0.62]]))
    lowpi, highpi = eig2_sym(np.array([[7.75, 0.25], [0.25, 0.62]]))
    assert phi_1 == pytest.approx(min(low0, lowpi), rel=1e-12)
    assert phi_2 == pytest.approx(max(high0, highpi), rel=1e-12)
    # both extremes at q2 = 0: 5.205 -+ sqrt(4.585^2 + 1.27^2)
    assert phi_1 == pytest.approx(0.447361, abs=1e-6)
    assert phi_2 == pytest.approx(9.962639, abs=1e-6)


# ----------------------------------------------------------------- P2 (3)
@pytest.mark.parametrize("model", MODELS)
def test_P2_phidot_minus_2C_is_skew_symmetric(model):
    q, dq = random_states(50, seed=2)
    h = 1e-6
    worst = 0.0
    for qi, dqi in zip(q, dq):
        # d/dt Phi(q(t)) = d/ds Phi(q + s q') at s = 0, by central difference
        phidot = (bn2dof.inertia(model, qi + h * dqi) - bn2dof.inertia(model, qi - h * dqi)) / (2 * h)
        m = phidot - 2 * bn2dof.coriolis(model, qi, dqi)
        worst = max(worst, np.abs(m + m.T).max())
        # and it is not trivially zero: the off-diagonal part is what is skew
        assert np.abs(m).max() > 0 or abs(np.sin(qi[1])) < 1e-12
    assert worst < 1e-7


# ----------------------------------------------------------------- P3 (4)
@pytest.mark.parametrize("model", MODELS)
def test_P3_C_is_symmetric_in_its_vector_arguments(model):
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(-np.pi, np.pi, 2)
        x, y = rng.normal(size=2) * 3, rng.normal(size=2) * 3
        np.testing.assert_allclose(bn2dof.coriolis(model, q, x) @ y,
                                   bn2dof.coriolis(model, q, y) @ x, rtol=1e-12, atol=1e-13)


# --------------------------------------------------- C from Christoffel symbols, G from U
@pytest.mark.parametrize("model", MODELS)
def test_C_equals_christoffel_matrix_of_finite_difference_inertia(model):
    q, dq = random_states(50, seed=4)
    for qi, dqi in zip(q, dq):
        dphi = [dinertia_dq(model, qi, k) for k in range(2)]  # dphi[k][a, b] = dPhi_ab/dq_k
        expected = np.zeros((2, 2))
        for k in range(2):          # row
            for j in range(2):      # column
                for i in range(2):  # summed against q'_i
                    c_ijk = 0.5 * (dphi[i][k, j] + dphi[j][k, i] - dphi[k][i, j])
                    expected[k, j] += c_ijk * dqi[i]
        np.testing.assert_allclose(bn2dof.coriolis(model, qi, dqi), expected, atol=1e-8)


def test_C_matches_appendix_formula():
    q, dq = random_states(20, seed=5)
    for (q1, q2), (d1, d2) in zip(q, dq):
        s = np.sin(q2)
        appendix = np.array([[-0.51 * s * d2, -0.51 * s * (d1 + d2)], [0.51 * s * d1, 0.0]])
        np.testing.assert_allclose(bn2dof.coriolis(MODEL, np.array([q1, q2]), np.array([d1, d2])),
                                   appendix, rtol=1e-14, atol=1e-15)


@pytest.mark.parametrize("model", MODELS)
def test_G_is_gradient_of_potential_energy(model):
    q, _ = random_states(50, seed=6)
    h = 1e-6
    for qi in q:
        grad = np.array([(bn2dof.potential_energy(model, qi + h * e)
                          - bn2dof.potential_energy(model, qi - h * e)) / (2 * h) for e in np.eye(2)])
        np.testing.assert_allclose(bn2dof.gravity(model, qi), grad, atol=1e-7)


# ------------------------------------------------------------- appendix numbers
def test_appendix_inertia_and_gravity_numbers():
    np.testing.assert_allclose(bn2dof.inertia(MODEL, np.array([0.3, 0.0])),
                               [[9.79, 1.27], [1.27, 0.62]], rtol=1e-14)
    np.testing.assert_allclose(bn2dof.gravity(MODEL, np.array([np.pi / 2, 0.0])),
                               10 * np.array([8.23, 0.63]), rtol=1e-14)
    np.testing.assert_allclose(bn2dof.gravity(MODEL, np.zeros(2)), [0.0, 0.0], atol=1e-15)
    # q2 = pi/2: cos q2 = 0, Phi = constant parts
    np.testing.assert_allclose(bn2dof.inertia(MODEL, np.array([0.0, np.pi / 2])),
                               [[8.77, 0.76], [0.76, 0.62]], rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(MODEL.Fv, [1.0, 1.0])


# --------------------------------------------------------------- eq (1)
@pytest.mark.parametrize("model", MODELS)
def test_acceleration_solves_equation_1(model):
    q, dq = random_states(100, seed=7)
    rng = np.random.default_rng(8)
    for qi, dqi in zip(q, dq):
        tau = rng.uniform(-100, 100, 2)
        ddq = bn2dof.acceleration(model, qi, dqi, tau)
        lhs = (bn2dof.inertia(model, qi) @ ddq + bn2dof.coriolis(model, qi, dqi) @ dqi
               + model.Fv * dqi + bn2dof.gravity(model, qi))
        np.testing.assert_allclose(lhs, tau, rtol=1e-10, atol=1e-10)
        # inverse_inertia really is the inverse
        np.testing.assert_allclose(bn2dof.inverse_inertia(model, qi) @ bn2dof.inertia(model, qi),
                                   np.eye(2), atol=1e-13)
        # drift_acceleration = acceleration at zero torque (alpha of (11))
        np.testing.assert_allclose(bn2dof.drift_acceleration(model, qi, dqi),
                                   bn2dof.acceleration(model, qi, dqi, np.zeros(2)), rtol=1e-14)


# ----------------------------------------------------------------- P4 (5)
@pytest.mark.parametrize("model", MODELS)
def test_P4_coriolis_bound(model):
    # C(q, x) = phi_c sin(q2) K(x),  K(x) = [[-x2, -(x1 + x2)], [x1, 0]], so
    # ||C||_2 <= ||C||_F = phi_c |sin q2| sqrt(x2^2 + (x1+x2)^2 + x1^2)
    #                    = phi_c |sin q2| sqrt(2 x1^2 + 2 x2^2 + 2 x1 x2)
    #                   <= phi_c sqrt(3) ||x||          (2 x1 x2 <= x1^2 + x2^2)
    # hence mu = sqrt(3) phi_c <= 2 phi_c.
    rng = np.random.default_rng(9)
    q = np.column_stack([rng.uniform(-np.pi, np.pi, 20000), rng.uniform(-np.pi, np.pi, 20000)])
    x = rng.normal(size=(20000, 2)) * rng.uniform(0.01, 10, size=(20000, 1))
    ratios = np.array([np.linalg.norm(bn2dof.coriolis(model, qi, xi), 2) / np.linalg.norm(xi)
                       for qi, xi in zip(q, x)])
    sup = ratios.max()
    mu = np.sqrt(3.0) * model.phi_c
    assert sup <= mu * (1 + 1e-12)
    assert sup <= 2 * model.phi_c
    # The bound is not vacuous: the true sup is max over unit x of ||K(x)||_2 ~= 1.6445
    # (measured on a fine grid), so the random sup must come close to 1.64 phi_c.
    assert sup >= 1.6 * model.phi_c
    # Fine deterministic grid at sin q2 = 1:
    t = np.linspace(0, 2 * np.pi, 20001)
    grid = max(np.linalg.norm(bn2dof.coriolis(model, np.array([0.0, np.pi / 2]),
                                              np.array([np.cos(a), np.sin(a)])), 2) for a in t)
    assert grid == pytest.approx(1.64449 * model.phi_c, rel=1e-4)
    assert grid <= mu
