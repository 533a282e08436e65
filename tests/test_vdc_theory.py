"""Theorem 6.3's conditions (robomodels.vdc_theory) and the observers' link positions from q
(robomodels.vdc_sensing), on the model alone (no FMU)."""
import math

import numpy as np
import pytest

from robomodels import vdc, vdc_sensing, vdc_theory

SECTION_7 = dict(L_B=[200.0, 200.0], K_B=[100.0, 100.0], ell=[200.0, 200.0], lam=[10.0, 10.0])
DQ_D_MAX = [math.pi / 4, math.pi / 5]   # |qdot_d,i| <= b_i omega_i of section 7's trajectory


def paper_chain(n=2):
    return vdc.make_chain([1.0] * n, [1.0] * n, [1.0] * n, [0.1] * n)


def test_region_41_for_section_7():
    chain = paper_chain()
    alpha_m, alpha_M = vdc_theory.inertia_bounds(chain, SECTION_7["ell"])
    assert alpha_m == pytest.approx(0.1)
    assert alpha_M == pytest.approx((3 + math.sqrt(5)) / 2)            # max eig of M_B (47)
    assert vdc_theory.transform_bound(chain) == pytest.approx((1 + math.sqrt(5)) / 2)
    radius = vdc_theory.attraction_radius(chain, **SECTION_7, dq_d_max=DQ_D_MAX)
    assert radius == pytest.approx(0.0933, abs=5e-5)
    # at the radius the proof's velocity bound reaches the limit of (44) on the binding link
    bound = vdc_theory.velocity_bounds(chain, SECTION_7["ell"], SECTION_7["lam"], DQ_D_MAX, radius)
    limit = vdc.velocity_limit(200.0, 100.0, chain.M_c)
    assert np.max(bound / limit) == pytest.approx(1.0)
    # section 7 starts at ||x(0)|| = |s(0)| sqrt(2) = 200 * 0.2 * sqrt(2) = 56.6: 600 times outside
    message = vdc_theory.region_warning(radius, 40.0 * math.sqrt(2))
    assert message == ("starts outside Theorem 6.3's guaranteed region (41): ||x(0)|| = 56.6 > 0.0933 (606x); "
                       "convergence is not guaranteed by the theorem")
    assert vdc_theory.region_warning(radius, 0.5 * radius) is None


def test_alpha_p_and_the_lemma_constants():
    chain = paper_chain()
    c = vdc_theory.rate_constants(chain, SECTION_7["L_B"], SECTION_7["K_B"], SECTION_7["ell"], [10.0, 10.0],
                                  [1.0, 2.0])
    np.testing.assert_allclose(c["M1"], 49.5)
    np.testing.assert_allclose(c["m"], 0.1 * 210.0 - (1.0 + 10.0) / 2)
    x = math.sqrt(2) * 2.0
    assert c["M2"][1] == pytest.approx(200.0 - x * (1 + x / 2) - 50.0)
    assert c["alpha_p"] == 0.5
    # (44) violated: M_i,2 < 0 and alpha_p goes negative
    assert vdc_theory.rate_constants(chain, SECTION_7["L_B"], SECTION_7["K_B"], SECTION_7["ell"], [10.0, 10.0],
                                     [12.0, 12.0])["alpha_p"] < 0


@pytest.mark.parametrize("n", [2, 4])
def test_virtual_power_flows_of_required_minus_actual_cancel(n):
    """(52): (V_r - V)^T (F_r* - F*) = p_B,i - p_T,i and (54)/(55): (qdot_r - qdot)(tau_a,r - tau_a)
    = p_B,i - p_A,i-1, so that sum_i [(36) + (40)] has no VPF left; at random states."""
    rng = np.random.default_rng(n)
    chain = vdc.make_chain(rng.uniform(0.5, 1.5, n), rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n),
                           rng.uniform(0.05, 0.2, n))
    T = 6
    q, dq, tau, q_hat, dq_hat, q_d, dq_d, ddq_d = (rng.normal(size=(T, n)) for _ in range(8))
    V_hat = rng.normal(size=(T, n, 3))
    dV, dF, dFs, ddq, dtau_a = (np.zeros((T, n, 3)), np.zeros((T, n, 3)), np.zeros((T, n, 3)), np.zeros((T, n)),
                                np.zeros((T, n)))
    for t in range(T):
        out = vdc.control(chain, [10.0] * n, [100.0] * n, [10.0] * n, q[t], q_hat[t], dq_hat[t], V_hat[t],
                          q_d[t], dq_d[t], ddq_d[t])
        plant = chain.plant_signals(q[t], dq[t], tau[t])
        dV[t] = out.V_r - plant["V"]
        dFs[t] = out.F_r_star - plant["F_star"]
        dF[t] = out.F_r - chain.backward(q[t], plant["F_star"])
        ddq[t] = out.dq_r - dq[t]
        dtau_a[t] = out.tau_a_r - plant["tau_a"]
    p_B, p_T = vdc_theory.virtual_power_flows(chain, q, dV, dF)
    scale = np.abs(p_B).max()
    np.testing.assert_allclose(np.einsum("tia,tia->ti", dV, dFs), p_B - p_T, atol=1e-12 * scale)   # (52)
    p_A = np.concatenate([np.zeros((T, 1)), p_T[:, :-1]], axis=1)
    np.testing.assert_allclose(ddq * dtau_a, p_B - p_A, atol=1e-12 * scale)                        # (54), (55)
    assert np.all(p_T[:, -1] == 0.0)


def test_subsystem_functions_sum_to_42():
    chain = paper_chain()
    rng = np.random.default_rng(1)
    link = [rng.normal(size=(5, 2, 3)) for _ in range(3)]
    joint = [rng.normal(size=(5, 2)) for _ in range(5)]
    v_B, v_a = vdc_theory.subsystem_functions(chain, SECTION_7["ell"], *link, *joint)
    np.testing.assert_allclose((v_B + v_a).sum(axis=1), vdc.lyapunov(chain, SECTION_7["ell"], *link, *joint))


def test_link_positions_from_q_integrate_the_body_velocity():
    """^{B_i}P accumulated chord by chord from sampled q converges to the integral of ^{B_i}V (8)
    at second order in the sampling step; the authors' function of q does not."""
    chain = paper_chain(3)
    l = chain.l.tolist()
    w = np.array([1.3, -2.1, 0.7])
    path = lambda t: np.sin(w * t) + 0.3 * t          # noqa: E731
    rate = lambda t: w * np.cos(w * t) + 0.3          # noqa: E731

    def V(t):
        return chain.outward(path(t), rate(t))

    t_end, fine = 2.0, 20000                           # the exact integral by Simpson's rule
    ts = np.linspace(0.0, t_end, fine + 1)
    Vs = np.array([V(t) for t in ts])
    weights = np.ones(fine + 1)
    weights[1:-1:2], weights[2:-1:2] = 4, 2
    exact = (weights[:, None, None] * Vs).sum(axis=0) * (t_end / fine) / 3
    exact[:, 2] += np.cumsum(path(0.0))               # P(0) = (0, 0, theta_i(0))

    errors = []
    for steps in (100, 200):
        P = vdc_sensing.LinkPositions(l, path(0.0).tolist())
        for t in np.linspace(0.0, t_end, steps + 1)[1:]:
            P.commit(path(t).tolist())
        errors.append(np.abs(np.array(P.P).T - exact).max())
    assert errors[0] < 3e-4 and errors[0] / errors[1] == pytest.approx(4.0, rel=0.1)   # measured: 1.8e-4, 4.0

    authors = np.array(vdc_sensing.authors_link_positions(l, path(t_end).tolist())).T
    start = np.array(vdc_sensing.authors_link_positions(l, path(0.0).tolist())).T
    assert np.abs((authors - start)[1:, :2] - exact[1:, :2]).max() > 0.1
    np.testing.assert_allclose(vdc_sensing.authors_link_positions([1.0, 1.0], [0.3, 0.5]),
                               [[0.0, math.sin(0.3)], [0.0, math.cos(0.3)], [0.3, 0.8]])
